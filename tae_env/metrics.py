"""Safety metrics of an episode: collisions with their type and fault, distances, TTC, headways, control share.

**Collision type and fault** (decided at the frame of first contact of a pair, from the pair's lateral motion
relative to the lane direction; a vehicle is *changing lanes* when it changed lane in the last
``RECENT_LANE_CHANGE_S`` seconds or moves laterally toward the other faster than ``LATERAL_MOTION_MPS``):

1. exactly one vehicle is changing lanes toward the other: ``cut-in`` if it is ahead of the other (its centre is
   further along x), else ``side-swipe``; the lane changer is at fault;
2. both are changing toward each other: ``side-swipe``; the one with the larger lateral speed toward the other is at
   fault;
3. neither: ``rear-end`` if their lateral offset is under half their mean width (one is behind the other), the rear
   vehicle at fault; otherwise ``side-swipe`` with the vehicle drifting faster toward the other at fault (the rear
   vehicle if neither drifts faster, as when both go straight).

**Risky**: the minimum outline distance between the ego and any vehicle fell under ``risky_distance`` (0.5 m, the
paper's definition). **Risky, any pair** (``risky_any_pair``): the minimum outline distance between any two active
rows of the scene, ``min_pair_distance`` (background pairs included, so a background collision counts; obstacles
count as for the ego), fell under ``risky_distance`` (:func:`min_pair_distance`; like ``min_distance``, exact to
``collisions.BELOW_TOLERANCE_M`` under the running minimum). **TTC**: longitudinal, for vehicles whose lateral
extents overlap the ego's.
**Time headway** (s, TAE vehicles while following, sampled at 10 Hz): front-to-front distance to the leader divided
by the follower's speed, counted when the follower is steady following (speed >= 3 m/s, headway < 6 s, speed
difference <= 2 m/s, |acceleration| <= 1.5 m/s^2, not changing lanes), as in the dataset's labels.
**TAE control share** (``tae_control_share``): the share of TAE vehicle-frames that follow TAE's plan as TAE
decoded it; a frame off its plan counts under ``fallbacks`` (by reason), a frame on a plan the env changed counts
under ``overrides`` (by kind, see ``tae_env.replanning.OVERRIDE_KINDS``; one frame may count under several).
**Surrogate safety measures** of the ego (same-lane time headway, DRAC, PET, hard braking, conflicts): see
:mod:`tae_env.surrogate_safety`.
"""

from __future__ import annotations

from collections import Counter
from typing import TYPE_CHECKING

import numpy as np

from tae_env import collisions, surrogate_safety
from tae_env.surrogate_safety import SurrogateSafety
from tae_env.traffic import OBSTACLE, TrafficState

if TYPE_CHECKING:
    from tae_env.scene import Scene

RECENT_LANE_CHANGE_S = 2.0
LATERAL_MOTION_MPS = 0.3
#: m/s: TAE vehicle-frames below this speed count in ``tae_slow_share`` (jams of unstable car following).
SLOW_SPEED_MPS = 15.0
HEADWAY_BINS_S = np.linspace(0.0, 6.0, 61)
#: s after reset from which realized headways also count in ``time_headway_hist_after_warm_up`` (spawned traffic
#: settles into its commanded spacing first).
HEADWAY_WARM_UP_S = 10.0


def classify_collision(
    a: int,
    b: int,
    x: np.ndarray,
    y: np.ndarray,
    lateral_speed: np.ndarray,
    changed_recently: np.ndarray,
    width: np.ndarray,
) -> tuple[str, int]:
    """Collision type and the row at fault for the colliding pair (a, b); see the module docstring.

    ``lateral_speed`` [N] is each row's speed across its lane (m/s, + = right); ``changed_recently`` [N] bool.
    """
    toward_a = lateral_speed[a] * np.sign(y[b] - y[a])
    toward_b = lateral_speed[b] * np.sign(y[a] - y[b])
    changing_a = bool(changed_recently[a] or toward_a > LATERAL_MOTION_MPS)
    changing_b = bool(changed_recently[b] or toward_b > LATERAL_MOTION_MPS)
    if changing_a != changing_b:
        changer, other = (a, b) if changing_a else (b, a)
        return ("cut-in" if x[changer] > x[other] else "side-swipe"), changer
    if changing_a and changing_b:
        return "side-swipe", (a if toward_a >= toward_b else b)
    rear = a if x[a] < x[b] else b
    if abs(y[a] - y[b]) < 0.25 * (width[a] + width[b]):
        return "rear-end", rear
    if toward_a == toward_b:  # neither drifts toward the other (e.g. both straight): the rear one ran into it
        return "side-swipe", rear
    return "side-swipe", (a if toward_a > toward_b else b)


class EpisodeMetrics:
    """Accumulates the metrics of one episode (ego = row 0)."""

    def __init__(self, risky_distance: float) -> None:
        self.risky_distance = risky_distance
        self.crashed = False
        self.collision: dict | None = None
        self.min_distance = float("inf")
        self.min_pair_distance = float("inf")  # m, over every pair of active rows (see the module docstring)
        self.min_ttc = float("inf")
        self.background_pairs: set[tuple[int, int]] = set()
        self.background_collision_types: Counter = Counter()
        self.offroad_steps = 0  # background vehicle-frames off the lanes
        self.background_steps = 0
        self.ego_offroad_steps = 0
        self.tae_steps = 0  # vehicle-frames of TAE vehicles following TAE's plan unchanged
        self.tae_designated_steps = 0  # vehicle-frames of vehicles designated TAE
        self.tae_distance_m = 0.0  # m driven by the TAE vehicles (not crashed), summed over vehicles
        self.tae_slow_steps = 0  # TAE vehicle-frames below SLOW_SPEED_MPS
        self.tae_speed_by_second: list[list[float]] = []  # per second of the episode: [speed sum (m/s), frames]
        self.fallbacks: Counter = Counter()  # TAE vehicle-steps not following their TAE plan, by reason
        self.overrides: Counter = Counter()  # TAE vehicle-steps following a plan the env changed, by kind
        self.infeasible_intentions = 0
        self.lane_changes_done = 0
        self.decision_lane_changes = 0
        self.decision_aborts = 0
        self.decision_safety_rejections = 0  # lane changes the decision wanted that the safety test stopped
        # bumper gaps (m) to the new leader and follower of each change the decision started; None: no neighbour
        self.decision_gaps_front: list[float | None] = []
        self.decision_gaps_rear: list[float | None] = []
        self.headway_counts = np.zeros(len(HEADWAY_BINS_S) - 1, dtype=np.int64)
        self.headway_counts_after_warm_up = np.zeros(len(HEADWAY_BINS_S) - 1, dtype=np.int64)
        self.headway_sum = 0.0
        self.headway_n = 0
        self.frames = 0
        self.ego_distance_m = 0.0
        self.ego_speed_sum = 0.0
        self.ssm = SurrogateSafety()  # the ego's surrogate safety measures (:mod:`tae_env.surrogate_safety`)

    @property
    def risky(self) -> bool:
        return self.min_distance < self.risky_distance

    @property
    def risky_any_pair(self) -> bool:
        return self.min_pair_distance < self.risky_distance

    def add_decision_gaps(self, front: np.ndarray, rear: np.ndarray) -> None:
        """Record the target lane's bumper gaps (m) [N] to the new leader and follower of N changes the decision
        started (NaN where the side has no neighbour, recorded as None)."""
        self.decision_gaps_front += [None if np.isnan(g) else float(g) for g in front]
        self.decision_gaps_rear += [None if np.isnan(g) else float(g) for g in rear]

    def add_tae_speeds(self, time_s: float, speeds: np.ndarray) -> None:
        """Record one frame's speeds (m/s) of the live TAE vehicles at ``time_s`` (s since reset): the share below
        ``SLOW_SPEED_MPS`` and the mean per second of the episode (traffic that holds its speed, or decays)."""
        self.tae_slow_steps += int(np.count_nonzero(speeds < SLOW_SPEED_MPS))
        second = int(time_s + 1e-9)
        while len(self.tae_speed_by_second) <= second:
            self.tae_speed_by_second.append([0.0, 0])
        self.tae_speed_by_second[second][0] += float(speeds.sum())
        self.tae_speed_by_second[second][1] += len(speeds)

    def add_headways(self, headways: np.ndarray, time_s: float = 0.0) -> None:
        """Record steady-following time headways (s) of TAE vehicles at one 10 Hz sample taken ``time_s`` seconds
        after reset (samples from ``HEADWAY_WARM_UP_S`` on also count in the after-warm-up histogram)."""
        if len(headways):
            width = HEADWAY_BINS_S[1] - HEADWAY_BINS_S[0]
            idx = np.floor((headways - HEADWAY_BINS_S[0]) / width).astype(np.int64)
            idx = idx[(idx >= 0) & (idx < len(self.headway_counts))]
            binned = np.bincount(idx, minlength=len(self.headway_counts))
            self.headway_counts += binned
            if time_s >= HEADWAY_WARM_UP_S - 1e-9:
                self.headway_counts_after_warm_up += binned
            self.headway_sum += float(headways.sum())
            self.headway_n += len(headways)

    def summary(self, behaviors: list[dict], ids: np.ndarray) -> dict:
        """The ``episode_metrics`` dict (JSON-safe except ``inf`` floats)."""
        col = self.collision or {}
        partner = col.get("partner")
        return {
            "collision": self.collision is not None,
            "at_fault": bool(col.get("at_fault", False)),
            "collision_type": col.get("type"),
            "collision_partner": None if partner is None else int(ids[partner]),
            "collision_time_s": col.get("time_s"),
            "risky": self.risky,
            "min_distance": self.min_distance,
            "risky_any_pair": self.risky_any_pair,
            "min_pair_distance": self.min_pair_distance,
            "min_ttc": self.min_ttc,
            "background_collisions": len(self.background_pairs),
            "background_collision_types": dict(self.background_collision_types),
            "offroad_steps": self.offroad_steps,
            "offroad_share": self.offroad_steps / max(self.background_steps, 1),
            "ego_offroad_steps": self.ego_offroad_steps,
            "tae_control_share": self.tae_steps / max(self.tae_designated_steps, 1),
            "fallbacks": dict(self.fallbacks),
            "overrides": dict(self.overrides),
            "infeasible_intentions": self.infeasible_intentions,
            "lane_changes_done": self.lane_changes_done,
            "decision_lane_changes": self.decision_lane_changes,
            "decision_aborts": self.decision_aborts,
            "decision_safety_rejections": self.decision_safety_rejections,
            "decision_accepted_gaps_m": {"front": self.decision_gaps_front, "rear": self.decision_gaps_rear},
            "tae_vehicle_km": self.tae_distance_m / 1000.0,
            "tae_slow_share": self.tae_slow_steps / max(self.tae_designated_steps, 1),
            "tae_mean_speed_by_second": [total / n if n else float("nan") for total, n in self.tae_speed_by_second],
            "mean_time_headway": self.headway_sum / self.headway_n if self.headway_n else float("nan"),
            "time_headway_samples": self.headway_n,
            "time_headway_hist": {"bins_s": HEADWAY_BINS_S.tolist(), "counts": self.headway_counts.tolist()},
            "time_headway_hist_after_warm_up": {
                "warm_up_s": HEADWAY_WARM_UP_S,
                "counts": self.headway_counts_after_warm_up.tolist(),
            },
            "ego_distance_m": self.ego_distance_m,
            "ego_mean_speed_mps": self.ego_speed_sum / max(self.frames, 1),
            "frames": self.frames,
            **self.ssm.summary(),
            "behaviors": behaviors,
        }


# --- per-frame measurement ---------------------------------------------------------------------------------------
class FrameKinematics:
    """Trigonometry of one frame's state, computed once and shared by the history, collision and metric steps.

    Attributes (each [N]): ``vx``, ``vy`` (m/s) and ``half_extents`` (half sizes along x and y of each outline's
    axis-aligned bounding box, m), the same values as ``TrafficState.vx`` / ``vy`` and
    :func:`tae_env.collisions.half_extents_from`.
    """

    def __init__(self, s: TrafficState) -> None:
        c, sn = np.cos(s.heading), np.sin(s.heading)
        self.vx, self.vy = s.speed * c, s.speed * sn
        self.half_extents = collisions.half_extents_from(c, sn, s.length, s.width)


def lateral_speed(scene: Scene, rows: np.ndarray | None = None) -> np.ndarray:
    """Speed across the lane (m/s, + = right) of every row [N], or of ``rows`` [R]."""
    s = scene.traffic
    lane_heading = scene.lane_context.heading
    if rows is None:
        return s.speed * np.sin(s.heading - lane_heading)
    return s.speed[rows] * np.sin(s.heading[rows] - lane_heading[rows])


def sample_headways(scene: Scene) -> None:
    """Record the time headways (s) of the TAE vehicles that are steady following (see the module docstring)."""
    s = scene.traffic
    rows = (scene.kinds.tae & s.active & ~s.crashed).nonzero()[0]
    if not len(rows):
        return
    lead = scene.lane_context.lead[rows]
    has = lead >= 0
    rows, lead, gap = rows[has], lead[has], scene.lane_context.lead_gap[rows][has]
    front_gap = gap + s.length[lead]  # bumper gap + leader length = front-to-front
    v = s.speed[rows]
    hw = front_gap / np.maximum(v, 0.5)
    steady = (
        (v >= 3.0)
        & (hw < 6.0)
        & (np.abs(v - s.speed[lead]) <= 2.0)
        & (np.abs(s.accel[rows]) <= 1.5)
        & (np.abs(lateral_speed(scene, rows)) < 0.3)
    )
    scene.metrics.add_headways(hw[steady], scene.time_s)


def record_collisions(scene: Scene, ego_crashed: bool, kin: FrameKinematics | None = None) -> bool:
    """Find this frame's touching outlines, type the new collisions and mark the rows crashed.

    Returns whether the ego has crashed (``ego_crashed`` before this frame, or touched now).
    """
    s, m = scene.traffic, scene.metrics
    half = None if kin is None else kin.half_extents
    i, j = collisions.colliding_pairs(s.x, s.y, s.heading, s.length, s.width, s.active, half_extents=half)
    scene.ego_touching = bool(len(i)) and bool(((i == 0) | (j == 0)).any())
    if not len(i):
        return ego_crashed
    cache: dict[str, np.ndarray] = {}

    def typed(a: int, b: int) -> tuple[str, int]:
        """Collision type and the row at fault (against an obstacle: the moving vehicle)."""
        if OBSTACLE in (s.kind[a], s.kind[b]):
            return "obstacle", (a if s.kind[b] == OBSTACLE else b)
        if not cache:
            cache["lat"] = lateral_speed(scene)
            cache["recent"] = (scene.time_s - scene.drivers.last_lane_change) < RECENT_LANE_CHANGE_S
        return classify_collision(a, b, s.x, s.y, cache["lat"], cache["recent"], s.width)

    for a, b in zip(np.minimum(i, j).tolist(), np.maximum(i, j).tolist(), strict=True):
        if a == 0:
            if m.collision is None:
                kind, fault = typed(0, b)
                m.collision = {"partner": b, "type": kind, "at_fault": fault == 0, "time_s": scene.time_s}
            ego_crashed = True
            s.crashed[b] = s.kind[b] != OBSTACLE
        elif (a, b) not in m.background_pairs:
            m.background_pairs.add((a, b))
            m.background_collision_types[typed(a, b)[0]] += 1
            for r in (a, b):
                s.crashed[r] = s.kind[r] != OBSTACLE
    s.crashed[0] = ego_crashed
    return ego_crashed


def min_pair_distance(
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    length: np.ndarray,
    width: np.ndarray,
    active: np.ndarray,
    below: float = float("inf"),
    half_extents: tuple[np.ndarray, np.ndarray] | None = None,
) -> float:
    """Smallest outline distance (m) over every pair of active rows (0 when two outlines overlap; inf with fewer
    than two active rows). All arrays [N].

    Vectorized over the N (N - 1) / 2 pairs: the distance between axis-aligned bounding boxes is a lower bound; the
    exact outline distance (and the overlap test) is computed only for pairs whose lower bound is under both
    ``below`` and the smallest upper bound (centre distance minus the inscribed radii). With ``below`` (a running
    minimum), a frame whose lower bounds are all at least ``below - collisions.BELOW_TOLERANCE_M`` returns that
    lower bound. ``half_extents``: the bounding-box half sizes [N] (:func:`tae_env.collisions.half_extents_from`).
    """
    rows = active.nonzero()[0]
    if len(rows) < 2:
        return float("inf")
    if half_extents is None:
        half_extents = collisions.half_extents_from(np.cos(heading), np.sin(heading), length, width)
    hx, hy = half_extents[0][rows], half_extents[1][rows]
    a, b = np.triu_indices(len(rows), 1)
    dx, dy = np.abs(x[rows][a] - x[rows][b]), np.abs(y[rows][a] - y[rows][b])
    box = np.hypot(np.maximum(dx - hx[a] - hx[b], 0.0), np.maximum(dy - hy[a] - hy[b], 0.0))
    box_min = float(box.min())
    if box_min >= below - collisions.BELOW_TOLERANCE_M:
        return box_min
    inscribed = 0.5 * np.minimum(length[rows], width[rows])
    upper = float((np.hypot(dx, dy) - inscribed[a] - inscribed[b]).min())
    cand = (box <= max(upper, 0.0)) & (box < below)
    i, j = rows[a[cand]], rows[b[cand]]
    ci = collisions.corners(x[i], y[i], heading[i], length[i], width[i])  # [P, 4, 2]
    cj = collisions.corners(x[j], y[j], heading[j], length[j], width[j])
    d = collisions.outline_distances(ci, cj)
    d = np.where(collisions.overlap_sat(ci, cj, heading[i], heading[j]), 0.0, d)
    return float(d.min())


def measure_ego(scene: Scene, dt: float, kin: FrameKinematics | None = None) -> None:
    """Update the ego's nearest outline distance (m), longitudinal TTC (s), surrogate safety measures
    (:func:`tae_env.surrogate_safety.measure`), distance, speed and off-road frames after a frame of ``dt`` seconds,
    and the scene's smallest distance between any two vehicles (:func:`min_pair_distance`)."""
    s, m = scene.traffic, scene.metrics
    kin = kin or FrameKinematics(s)
    if m.min_pair_distance > 0.0:
        pair = min_pair_distance(
            s.x, s.y, s.heading, s.length, s.width, s.active, below=m.min_pair_distance, half_extents=kin.half_extents
        )
        m.min_pair_distance = min(m.min_pair_distance, pair)
    if scene.ego_touching:
        d = 0.0
    else:
        d, _ = collisions.nearest_outline(
            0,
            s.x,
            s.y,
            s.heading,
            s.length,
            s.width,
            s.active,
            disjoint=True,
            below=m.min_distance,
            half_extents=kin.half_extents,
        )
    m.min_distance = min(m.min_distance, d)
    ttc = collisions.time_to_collision(0, s.x, s.y, kin.vx, s.length, s.width, s.active)
    m.min_ttc = min(m.min_ttc, ttc)
    surrogate_safety.measure(scene, dt, kin, ttc)
    m.frames += 1
    m.ego_distance_m += float(s.speed[0]) * dt
    m.ego_speed_sum += float(s.speed[0])
    if not s.on_road[0]:
        m.ego_offroad_steps += 1
