"""The state of one episode as documented dataclasses: traffic, drivers, lane context, history, plan tracking.

The env's modules (:mod:`tae_env.spawning`, :mod:`tae_env.behavior_programs`, :mod:`tae_env.lane_changes`,
:mod:`tae_env.replanning`, :mod:`tae_env.tracking`, :mod:`tae_env.metrics`, :mod:`tae_env.rendering`) are functions
over a :class:`Scene`. Row 0 is the ego, rows 1.. the background vehicles, then the obstacles; every per-vehicle
array is [N] over those rows unless stated.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np

from tae_env import traffic
from tae_env.traffic import IDM, OBSTACLE, TAE, HistoryBuffer, TrafficState

if TYPE_CHECKING:
    from tae_env.metrics import EpisodeMetrics
    from tae_env.road_geometry import LaneTable
    from tae_env.tae_policy import TAEPolicy

__all__ = ["OBSTACLE", "DriverState", "EpisodeKinds", "LaneContext", "PlanTracking", "Scene"]


@dataclass
class DriverState:
    """Per-row driver state of the TAE and IDM vehicles, each [N] unless stated.

    Attributes:
        u_fixed: standard score of ln tau each TAE driver decodes with (NaN = TAE's encoded value; aggressiveness is
            ``-u_fixed`` in prior sigma).
        intention: -1 free (the lane-change process decides), 0 keep, 1 / 2 a lane change left / right.
        baseline: the intention a row returns to after a lane change (-1 free, 0 an explicit keep).
        initial_intention: ``intention`` after the behavior program at reset.
        program: behavior program of each row (object array of str).
        use_prior_rates: lane-change rates from the training data's class frequencies instead of TAE's.
        intention_dir_y: lateral direction of a lane change (-1 left, +1 right).
        intention_start_y: lane-centre y (m) where the lane change began.
        lane_change_active: the change found its gap and is under way.
        critical_z: [N, 2] critical-gap quantiles (front, rear) of each row's lane change under TAE's lane-change
            decision (NaN = not drawn yet; see :func:`tae_env.lane_changes.decision_gap_acceptance`).
        decided: the row's lane change was started by TAE's lane-change decision.
        v_desired: desired speed (m/s) decoded at reset and kept for the episode (NaN = TAE's decoded value).
        change_probs: [N, 3] TAE's calibrated 5 s intention probabilities (keep, left, right) of the last replan.
        danger_since: time (s) at which each driver's emergency began (inf = none).
        idm_target_y: lane-centre y (m) an IDM vehicle is changing to (NaN = none).
        last_lane_change: time (s) of each row's last change of lane centre (-inf = never).
        plan_fallback: index into ``FALLBACK_REASONS`` of why a row does not follow its plan this interval.
        plan_override: bits of ``OVERRIDE_KINDS`` (:mod:`tae_env.replanning`) the env applied to a row's plan at
            the last replan.
    """

    u_fixed: np.ndarray
    intention: np.ndarray
    baseline: np.ndarray
    initial_intention: np.ndarray
    program: np.ndarray
    use_prior_rates: np.ndarray
    intention_dir_y: np.ndarray
    intention_start_y: np.ndarray
    lane_change_active: np.ndarray
    critical_z: np.ndarray
    decided: np.ndarray
    v_desired: np.ndarray
    change_probs: np.ndarray
    danger_since: np.ndarray
    idm_target_y: np.ndarray
    last_lane_change: np.ndarray
    plan_fallback: np.ndarray
    plan_override: np.ndarray

    @classmethod
    def empty(cls, n: int) -> DriverState:
        """Drivers of ``n`` rows before any behavior program: free, TAE's values, no lane change under way."""
        change_probs = np.zeros((n, 3))
        change_probs[:, 0] = 1.0
        return cls(
            u_fixed=np.full(n, np.nan),
            intention=np.full(n, -1, dtype=np.int64),
            baseline=np.full(n, -1, dtype=np.int64),
            initial_intention=np.full(n, -1, dtype=np.int64),
            program=np.array(["encode"] * n, dtype=object),
            use_prior_rates=np.zeros(n, dtype=bool),
            intention_dir_y=np.zeros(n),
            intention_start_y=np.zeros(n),
            lane_change_active=np.zeros(n, dtype=bool),
            critical_z=np.full((n, 2), np.nan),
            decided=np.zeros(n, dtype=bool),
            v_desired=np.full(n, np.nan),
            change_probs=change_probs,
            danger_since=np.full(n, np.inf),
            idm_target_y=np.full(n, np.nan),
            last_lane_change=np.full(n, -np.inf),
            plan_fallback=np.zeros(n, dtype=np.int64),
            plan_override=np.zeros(n, dtype=np.int64),
        )


@dataclass
class LaneContext:
    """Each row's lane and leader in the present frame (updated every frame).

    Attributes:
        centre_y: [N] y (m) of the lane centre at each row's x; heading: [N] the lane's heading there (rad).
        lead: [N] leader row (-1 = none); lead_gap: [N] bumper-to-bumper gap to it (m, inf = none).
    """

    centre_y: np.ndarray
    heading: np.ndarray
    lead: np.ndarray
    lead_gap: np.ndarray


@dataclass
class EpisodeKinds:
    """Masks over the rows fixed for the episode (kinds and sizes do not change).

    Attributes:
        tae: [N] TAE vehicles; background: [N] TAE or IDM vehicles (moved by the array engine); moving: [N] not an
        obstacle; has_idm, has_obstacles: any such row; leader_reach: [N, N] :func:`tae_env.traffic.leader_reach`.
    """

    tae: np.ndarray
    background: np.ndarray
    moving: np.ndarray
    has_idm: bool
    has_obstacles: bool
    leader_reach: np.ndarray

    @classmethod
    def of(cls, s: TrafficState) -> EpisodeKinds:
        """The masks of a freshly spawned state."""
        tae = s.kind == TAE
        moving = s.kind != OBSTACLE
        return cls(
            tae=tae,
            background=tae | (s.kind == IDM),
            moving=moving,
            has_idm=bool((s.kind == IDM).any()),
            has_obstacles=not bool(moving.all()),
            leader_reach=traffic.leader_reach(s.width),
        )


@dataclass
class PlanTracking:
    """The plans of the last replan as the tracking controller uses them.

    Attributes:
        plan_time: time (s) of the last replan; rows: [R] rows following their plan; profiles: their
        :func:`tae_env.traffic.plan_profiles`, each [R, 30]; reset_context: the reset's encoder context, reused by
        the first replan at the same instant (None after it).
    """

    plan_time: float = 0.0
    rows: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    profiles: dict[str, np.ndarray] = field(default_factory=dict)
    reset_context: dict | None = None


@dataclass
class Scene:
    """One episode's state and the static assets it is simulated with.

    Attributes:
        traffic: the vehicles' kinematic arrays; drivers: their driver state; history: 10 Hz history of every row
        (TAE's input); lane_context: lanes and leaders of the present frame; kinds: masks fixed for the episode;
        tracking: the last replan's plans; lanes: the road's lane table; policy: TAE; metrics: the episode's
        metrics; config: the env's validated config; frame: simulation frames since reset; ego_touching: the ego's
        outline touched another in the last frame.
    """

    traffic: TrafficState
    drivers: DriverState
    history: HistoryBuffer
    lane_context: LaneContext
    kinds: EpisodeKinds
    lanes: LaneTable
    policy: TAEPolicy
    metrics: EpisodeMetrics
    config: Mapping[str, Any]
    tracking: PlanTracking = field(default_factory=PlanTracking)
    frame: int = 0
    ego_touching: bool = False

    @property
    def time_s(self) -> float:
        """Simulated time since reset (s)."""
        return self.frame / self.config["simulation_frequency"]

    @property
    def tae_prior(self) -> tuple[float, float]:
        """(mu, sigma) of TAE's log-normal time-headway prior: ln tau = mu + sigma * u."""
        return self.policy.mu, self.policy.sigma
