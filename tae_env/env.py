"""TAE-Stress-v0 and TAE-Stress-Merge-v0: highway-env roads whose background traffic is driven by TAE.

The Gymnasium classes hold the API (config, spaces, reset, step, render, close, pickling); the episode's state is a
:class:`tae_env.scene.Scene` stepped by the functions of :mod:`tae_env.spawning`, :mod:`tae_env.behavior_programs`,
:mod:`tae_env.lane_changes`, :mod:`tae_env.replanning`, :mod:`tae_env.tracking`, :mod:`tae_env.metrics` and
:mod:`tae_env.rendering`.
"""

from __future__ import annotations

import threading

import gymnasium as gym
import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import observation_factory
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.road import RoadNetwork

from generators.errors import BadInput
from generators.lane_change_decision import decision_of
from tae_env import behavior_programs, metrics, rendering, tracking
from tae_env.config import validate_behavior, validate_config
from tae_env.lane_changes import INTENTION_WINDOW_S, LANE_END_WARNING_M
from tae_env.metrics import EpisodeMetrics, FrameKinematics
from tae_env.observation import FastObservationType
from tae_env.replanning import FALLBACK_REASONS, LANE_CENTRING_S, replan
from tae_env.road_geometry import LaneTable
from tae_env.scene import DriverState, LaneContext, Scene
from tae_env.spawning import make_ego, spawn_scene
from tae_env.tae_policy import TAEPolicy, load_model
from tae_env.tracking import EMERGENCY_DECEL_MPS2
from tae_env.traffic import OBSTACLE, TAE, HistoryBuffer, TrafficState
from tae_env.vehicles import ArrayRoad, ArrayVehicle

__all__ = [
    "EMERGENCY_DECEL_MPS2",
    "FALLBACK_REASONS",
    "HIGHWAY_LENGTH_M",
    "INTENTION_WINDOW_S",
    "LANE_CENTRING_S",
    "LANE_END_WARNING_M",
    "MERGE_END_X_M",
    "OBSTACLE",
    "TAEStressEnv",
    "TAEStressMergeEnv",
]

#: Highway road length (m); longer when the duration needs it.
HIGHWAY_LENGTH_M = 10_000.0
#: Merge scenario: the episode ends when the ego has passed the merge (highway-env's rule, m).
MERGE_END_X_M = 370.0

_ROADS: dict[tuple, tuple] = {}
_ROADS_LOCK = threading.Lock()


def _road_assets(
    key: tuple, make_network, model, backend: str, threads: int | None, decision=None
) -> tuple[RoadNetwork, LaneTable, TAEPolicy]:
    """Network, lane table and TAE policy of a road, built once per process (they are static; the policy's
    inference is serialized by its lock, see :class:`tae_env.tae_policy.TAEPolicy`)."""
    full_key = (*key, id(model), backend, threads)
    with _ROADS_LOCK:
        if full_key not in _ROADS:
            network = make_network()
            policy = TAEPolicy(model, network, backend=backend, threads=threads, lane_change_decision=decision)
            _ROADS[full_key] = (network, LaneTable(network), policy)
        return _ROADS[full_key]


class _TAEStress:
    """Shared implementation of the TAE-Stress envs (mixed in before highway-env's env class).

    Public state (read; change it through :meth:`set_behavior`): :attr:`traffic`, :attr:`drivers`,
    :attr:`history`, :attr:`lane_context`, :attr:`lane_table`, :attr:`tae_policy`, :attr:`tae_prior`,
    :attr:`metrics`, :attr:`time_s`, ``bg_rows`` (rows of the background vehicles), ``bg_objects`` (their
    highway-env vehicle objects), ``behaviors`` (the reset's behavior table), ``spawn_draws``, ``proposal_tilted``,
    ``log_likelihood_ratio`` and ``spawned_count`` (see :class:`tae_env.spawning.SpawnDraws`).
    """

    SCENARIO = "highway"
    VERSION = "v0"
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported; use one of {self.metadata['render_modes']}"
            )
        cfg = validate_config(config, self.SCENARIO, self.VERSION)
        self.model, self.model_metadata = load_model(cfg["checkpoint"], self.VERSION)
        if cfg["lane_change_model"] == "decision" and decision_of(self.model_metadata) is None:
            raise BadInput(
                f"config['lane_change_model'] = 'decision' needs a checkpoint with a lane-change decision, and "
                f"{cfg['checkpoint'] or 'the bundled v0 checkpoint'} has none: train one with `tae-stress "
                "train-generator --lane-change-decision` or use lane_change_model 'gap_rule'"
            )
        self.scene: Scene | None = None
        self._episode_behavior: dict | None = None
        AbstractEnv.__init__(self, config=cfg, render_mode=render_mode)

    # --- public state -----------------------------------------------------------------------------------------
    @property
    def traffic(self) -> TrafficState | None:
        """Kinematic arrays of every row (row 0 the ego, then the background vehicles, then obstacles); None before
        the first reset."""
        return None if self.scene is None else self.scene.traffic

    @property
    def drivers(self) -> DriverState:
        """Per-row driver state: behavior latents, intentions and lane changes (see :class:`DriverState`)."""
        return self.scene.drivers

    @property
    def history(self) -> HistoryBuffer:
        """10 Hz history of every row, TAE's input (``history.ordered()``: states [N, 20, 5], mask [N, 20])."""
        return self.scene.history

    @property
    def lane_context(self) -> LaneContext:
        """Each row's lane centre y (m), lane heading (rad), leader row and bumper gap (m) in this frame."""
        return self.scene.lane_context

    @property
    def lane_table(self) -> LaneTable:
        """The road's lanes as arrays (widths, ends, neighbours; ``lane_exists``, ``locate``)."""
        return self.scene.lanes

    @property
    def tae_policy(self) -> TAEPolicy:
        """The TAE planner of this road (``encode``, ``decode``, ``select_context``, ``intention_prior``)."""
        return self.scene.policy

    @property
    def tae_prior(self) -> tuple[float, float]:
        """(mu, sigma) of TAE's time-headway prior: ln tau = mu + sigma * u, aggressiveness = -u."""
        return self.scene.tae_prior

    @property
    def metrics(self) -> EpisodeMetrics:
        """The episode's metrics accumulated so far (:meth:`episode_metrics` is their summary)."""
        return self.scene.metrics

    @property
    def time_s(self) -> float:
        """Simulated time since reset (s)."""
        return self.scene.time_s

    # --- configuration --------------------------------------------------------------------------------------
    @classmethod
    def default_config(cls) -> dict:
        from tae_env.config import default_config

        base = super().default_config()  # highway-env's internal keys
        base.update(default_config(cls.SCENARIO, cls.VERSION))
        base.update({"controlled_vehicles": 1, "manual_control": False, "offscreen_rendering": None})
        return base

    def update_metadata(self, video_real_time_ratio: int = 2) -> None:
        """``metadata`` is a class constant here (highway-env would mutate it)."""

    def define_spaces(self) -> None:
        obs_cfg = dict(self.config["observation"])
        if obs_cfg.get("type") == "Kinematics":
            self.observation_type = FastObservationType(self, obs_cfg)
        else:
            self.observation_type = observation_factory(self, obs_cfg)
        self.action_type = action_factory(self, self.config["action"])
        # keep the same space objects across resets (users seed them once)
        obs_space, act_space = self.observation_type.space(), self.action_type.space()
        if getattr(self, "observation_space", None) != obs_space:
            self.observation_space = obs_space
        if getattr(self, "action_space", None) != act_space:
            self.action_space = act_space

    # --- episode ---------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        gym.Env.reset(self, seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - {"behavior", "config"})
        if unknown:
            raise ValueError(f"unknown reset options {unknown}; allowed: ['behavior', 'config']")
        if "config" in options:
            merged = {k: v for k, v in self.config.items() if k in validate_config(None, self.SCENARIO, self.VERSION)}
            merged.update(options["config"])
            self.configure(validate_config(merged, self.SCENARIO, self.VERSION))
        self._episode_behavior = (
            validate_behavior(options["behavior"], self.config["vehicles_count"], key="options.behavior")
            if "behavior" in options
            else self.config["behavior"]
        )
        self.time = 0.0
        self.steps = 0
        self.done = False
        self.define_spaces()
        self._reset()
        self.define_spaces()
        obs = self.observation_type.observe()
        info = self._step_info()
        info["behaviors"] = self.behaviors
        info["log_likelihood_ratio"] = self.log_likelihood_ratio
        if self.render_mode == "human":
            self.render()
        return obs, info

    def _make_network(self) -> RoadNetwork:
        if self.SCENARIO == "merge":
            MergeEnv._make_road(self)
            return self.road.network
        length = max(HIGHWAY_LENGTH_M, 1500.0 + 45.0 * float(self.config["duration"]))
        return RoadNetwork.straight_road_network(self.config["lanes_count"], length=length, speed_limit=30)

    def _assets(self, make_network) -> tuple[RoadNetwork, LaneTable, TAEPolicy]:
        key = (self.SCENARIO, self.config["lanes_count"], float(self.config["duration"]))
        cfg = self.config
        decision = decision_of(self.model_metadata)
        return _road_assets(key, make_network, self.model, cfg["inference_backend"], cfg["torch_threads"], decision)

    def _reset(self) -> None:
        cfg = self.config
        network, lanes, policy = self._assets(self._make_network)
        self.road = ArrayRoad(network=network, np_random=self.np_random, record_history=cfg["show_trajectories"])
        if self.SCENARIO == "merge":
            from highway_env.vehicle.objects import Obstacle

            end = network.get_lane(("b", "c", 2))
            self.road.objects.append(Obstacle(self.road, end.position(end.length, 0)))
        spec = self._episode_behavior
        scene, draws = spawn_scene(self.np_random, cfg, self.SCENARIO, lanes, policy, spec, list(self.road.objects))
        self.scene = scene
        self.spawn_draws, self.proposal_tilted = draws.spawn_draws, draws.proposal_tilted
        self.log_likelihood_ratio, self.spawned_count = draws.log_likelihood_ratio, draws.spawned_count
        s = scene.traffic
        n_moving = draws.spawned_count + 1
        ego = make_ego(self.action_type, self.road, s, cfg["ego_vehicle_type"])
        self.controlled_vehicles = [ego]
        self.bg_objects = [ArrayVehicle(self.road, s, r, lanes.index) for r in range(1, n_moving)]
        self.road.vehicles = [ego, *self.bg_objects]
        self.road.state = s
        self.bg_rows = np.arange(1, n_moving)
        behavior_programs.assign_behaviors(scene, spec, draws.spawn_u, draws.spawn_chain)
        if cfg["spawn_spacing"] == "commanded":  # the queues were respaced: the ego goes where its row went
            ego.position = np.array([s.x[0], s.y[0]])
            ego.heading = float(s.heading[0])
            ego.lane_index = self.road.network.get_closest_lane_index(ego.position, ego.heading)
            ego.lane = self.road.network.get_lane(ego.lane_index)
        self.behaviors = behavior_programs.behavior_table(scene, self.bg_rows)
        rendering.colour_background(self.bg_objects, self.bg_rows, s, scene.drivers.u_fixed)
        replan(scene, self.np_random)

    def set_behavior(self, rows, aggressiveness, intention) -> None:
        """Set the behavior latents of TAE vehicles from now on; the next replan (every ``replan_interval``) uses
        them.

        Args:
            rows: state rows of TAE background vehicles (an int or a sequence; see ``bg_rows``).
            aggressiveness: score(s) in prior sigma (+ = bolder, shorter time headway), one per row or one for all.
            intention: 0 keep, 1 left, 2 right (one per row or one for all). A lane change that is not already
                under way in that direction starts (through the usual feasibility and gap-acceptance checks; a
                change toward a missing lane becomes keep and counts as infeasible); keep stops any change. The
                rows are no longer free: after a finished change they keep their lane until told otherwise.

        Rows that are inactive or crashed are ignored. Raises ``ValueError`` for rows that are not TAE vehicles,
        non-finite scores or other intentions. The reset-time ``behaviors`` table is not changed.
        """
        if self.scene is None:
            raise RuntimeError("call reset() before set_behavior()")
        rows, agg = behavior_programs.set_behavior(self.scene, rows, aggressiveness, intention)
        for r, a in zip(rows.tolist(), agg.tolist(), strict=True):
            self.bg_objects[r - 1].color = rendering.aggressiveness_colour(a)

    def _simulate(self, action=None) -> None:
        cfg = self.config
        sim = cfg["simulation_frequency"]
        frames = int(round(sim / cfg["policy_frequency"]))
        replan_frames = int(round(cfg["replan_interval"] * sim))
        history_every = sim // 10
        dt = 1.0 / sim
        scene = self.scene
        s = scene.traffic
        ego = self.vehicle
        scene.metrics.ssm.begin_step()
        for k in range(frames):
            if scene.frame % replan_frames == 0 and scene.frame > 0:
                replan(scene, self.np_random)
            if k == 0 and action is not None:
                self.action_type.act(action)
            else:
                ego.act()
            ego.step(dt)
            tracking.step_background(scene, dt)
            s.x[0], s.y[0] = ego.position
            s.heading[0], s.speed[0] = ego.heading, ego.speed
            s.accel[0] = float(ego.action.get("acceleration", 0.0)) if isinstance(ego.action, dict) else 0.0
            scene.frame += 1
            gone = set(tracking.update_lanes(scene).tolist())
            if gone:
                self.road.vehicles = [v for v in self.road.vehicles if getattr(v, "_row", -1) not in gone]
            kin = FrameKinematics(s)
            if scene.frame % history_every == 0:
                scene.history.record(s, kin.vx, kin.vy)
                metrics.sample_headways(scene)
            ego.crashed = metrics.record_collisions(scene, ego.crashed, kin)
            metrics.measure_ego(scene, dt, kin)
            self.steps += 1
            # a crashed ego keeps simulating the frames of this step (highway-env does) and brakes to a stop
            if k < frames - 1:
                self._automatic_rendering()
        self.enable_auto_render = False

    # --- gym API ----------------------------------------------------------------------------------------------
    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.scene is None:
            raise RuntimeError("call reset() before step()")
        crashed_before = self.vehicle.crashed
        self.time += 1.0 / self.config["policy_frequency"]
        self._simulate(action)
        obs = self.observation_type.observe()
        reward = float(self._reward(action))
        if self.vehicle.crashed and not crashed_before:
            reward -= self.config["collision_penalty"]
        terminated = self._is_terminated()
        truncated = self._is_truncated()
        info = self._step_info()
        info["rewards"] = self._rewards(action)
        if terminated or truncated:
            info["episode_metrics"] = self.episode_metrics()
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def _is_terminated(self) -> bool:
        ego = self.vehicle
        off = self.config["offroad_terminal"] and not bool(self.traffic.on_road[0])
        passed = self.SCENARIO == "merge" and float(ego.position[0]) > MERGE_END_X_M
        return bool(ego.crashed or off or passed)

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"] - 1e-9)

    def _step_info(self) -> dict:
        m = self.metrics
        col = m.collision or {}
        return {
            "speed": float(self.traffic.speed[0]),
            "crashed": bool(self.vehicle.crashed),
            "at_fault": bool(col.get("at_fault", False)),
            "collision_type": col.get("type"),
            "risky": m.risky,
            "min_distance": float(m.min_distance),
            "min_ttc": float(m.min_ttc),
            "background_collisions": len(m.background_pairs),
            "time_s": self.time_s,
            **m.ssm.step_info(),
        }

    def episode_metrics(self) -> dict:
        """The episode's metrics so far (the final step's ``info['episode_metrics']``)."""
        out = self.metrics.summary(self.behaviors, np.arange(self.traffic.n))
        out["vehicles_spawned"] = self.spawned_count
        out["log_likelihood_ratio"] = self.log_likelihood_ratio
        return out

    # --- rendering ----------------------------------------------------------------------------------------------
    def render(self) -> np.ndarray | None:
        if self.render_mode is None:
            gym.logger.warn('render() without a render mode; make the env with render_mode="rgb_array"')
            return None
        from highway_env.envs.common.graphics import EnvViewer

        if self.viewer is None:
            self.viewer = EnvViewer(self)
        self.enable_auto_render = True
        self.viewer.display()
        if self.config["show_plans"] and self.scene is not None:
            rendering.draw_plans(self.viewer, self.bg_objects, self.bg_rows, self.traffic)
        if not self.viewer.offscreen:
            self.viewer.handle_events()
        if self.render_mode == "rgb_array":
            return self.viewer.get_image()
        return None

    # --- pickling -------------------------------------------------------------------------------------------------
    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for k in ("viewer", "_record_video_wrapper", "model"):
            state[k] = None
        if self.scene is not None:
            state["scene"] = Scene(**{**self.scene.__dict__, "policy": None})
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.model, self.model_metadata = load_model(self.config["checkpoint"], self.VERSION)
        if self.scene is not None:
            _, _, self.scene.policy = self._assets(lambda: self.road.network)


class TAEStressEnv(_TAEStress, HighwayEnv):
    """TAE-Stress-v0: a highway whose background vehicles are driven by TAE, with controllable behaviors.

    ## Description
    A straight multi-lane highway (highway-env's road). The background vehicles are replanned every
    ``replan_interval`` seconds (0.5 s) by one batched pass of TAE, the behavior-aware adversarial autoencoder, from a
    10 Hz history of every vehicle, their neighbours and the lane graph; a tracking controller with feedforward and
    feedback follows each 3 s plan through the kinematic bicycle model. Each vehicle's behavior latents (an
    aggressiveness score in prior-sigma units, higher = shorter time headway, and an intention keep / left / right)
    are set for the episode by a behavior program. A share ``idm_share`` of the vehicles is driven by IDM with
    MOBIL lane changes instead.

    ## Action Space
    highway-env's ``DiscreteMetaAction`` (default, ``Discrete(5)``: LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER) or
    ``ContinuousAction`` (``Box(-1, 1, (2,))``: acceleration, steering). With ``ego_vehicle_type`` set (e.g.
    ``"highway_env.vehicle.behavior.IDMVehicle"``) the ego drives itself and the action is ignored.

    ## Observation Space
    Kinematics (default): ``Box(-1, 1, (5, 5), float32)``, rows ego then the 4 nearest vehicles ahead within 200 m,
    features presence, x, y, vx, vy (others relative to the ego), normalized as highway-env does. Options
    ``features`` (presence, x, y, vx, vy, heading, cos_h, sin_h), ``vehicles_count``, ``features_range``,
    ``absolute``, ``see_behind``. Other highway-env observation types are passed to highway-env.

    ## Rewards
    highway-env's highway reward (collision, right lane, high speed; normalized to [0, 1] and multiplied by
    on-road), minus ``collision_penalty`` (1.0) on the step the ego crashes: in [-1, 1] by default.

    ## Starting State
    Vehicles are queued in random lanes with speeds U(23, 25) m/s and front-to-front gaps of time headways drawn from
    TAE's log-normal prior (divided by ``vehicles_density``; with ``spawn_spacing="commanded"`` each TAE vehicle's gap
    is then set to the headway its behavior program commands, e.g. a swept driver's offset headway); the ego starts at
    ``ego_spawn_fraction`` of its lane's queue at 25 m/s. Histories start as constant-velocity extrapolations.

    ## Episode End
    Terminated when the ego crashes or, with ``offroad_terminal`` (default True), leaves the road. Truncated at
    ``duration`` seconds (40).

    ## Arguments ``gym.make("TAE-Stress-v0", config={...}, render_mode=None | "rgb_array" | "human")``. highway-env
    keys: observation, action, simulation_frequency (10 Hz, a multiple of 10), policy_frequency (1 Hz), duration,
    lanes_count (4), vehicles_count (50), vehicles_density, initial_lane_id, collision_reward, right_lane_reward,
    high_speed_reward, lane_change_reward, reward_speed_range, normalize_reward, offroad_terminal, screen_width,
    screen_height, centering_position, scaling, show_trajectories, render_agent, real_time_rendering. Own keys:
    ``behavior`` (a program name or ``{"program": "sample" | "encode" | "sweep" | "fixed", "offset": sigma (sweep),
    "intention": None | "keep" | "left" | "right" (sweep), "values": [{"headway_s" or "aggressiveness", "intention"},
    ...] (fixed, nearest to the ego first), "affected": "all" | k, "shift": sigma, "shift_vehicles": "all" | k,
    "defensive": share (sample)}``; override per episode with ``reset(options={"behavior": ...})``), checkpoint,
    replan_interval, idm_share, ego_vehicle_type, ego_spawn_fraction,
    collision_penalty, risky_distance (0.5 m), gap_acceptance (``{"fraction": 0.3, "min_gap_m": 4.0, "horizon_s": 1.0,
    "imposed_decel_mps2": 1.0, "decel_exponent": 4.0}``: a lane change waits for front and rear bumper gaps of at least
    ``max(min_gap_m, fraction * tau * v)`` in which neither the new follower nor the changer itself, closing for
    ``horizon_s`` seconds before braking, has to brake harder than ``imposed_decel_mps2 * (tau_median / tau) **
    decel_exponent`` m/s^2 (MOBIL's safety criterion, bolder for aggressive drivers: 1 m/s^2 at the median headway, 5.8
    at 0.645 times it); a change whose gap closes before it reaches the lane boundary is given up; ``imposed_decel_mps2
    = 0`` uses the gaps projected over ``horizon_s`` at the present speeds instead), lane_change_model (``"gap_rule"``:
    the intention rates above and that gap rule; ``"decision"``: the checkpoint's score-conditioned lane-change
    decision, :mod:`generators.lane_change_decision`, draws each free driver's changes at its score and the neighbouring
    lanes' gaps, and the driver re-checks its gaps against critical gaps drawn at the start until the lane line; needs a
    checkpoint trained with ``--lane-change-decision``), desired_speed_score (``"encoded"``: each driver's desired
    speed, kept for the episode, is decoded at reset with the score TAE encodes; ``"commanded"``: with the score its
    behavior program sets, so a swept driver also cruises as its offset score does), spawn_spacing (``"prior"``:
    vehicles start at the headways of their spawn draws; ``"commanded"``: at those their behavior programs command,
    :func:`tae_env.spawning.respace_to_commanded`), lane_change_safety (``"none"``: the decision's own
    critical gaps only; ``"population"``, v1's default: a change the
    decision starts or continues must also pass the synthetic population's safety test at the driver's score,
    :func:`tae_env.lane_changes.population_safe`; counted in ``decision_safety_rejections``), reaction_time_s (0 s:
    a TAE driver who needs emergency braking brakes that many seconds after the danger began; the danger ends when
    the braking needed falls under half the 3 m/s^2 level), show_plans, torch_threads (torch and BLAS threads of
    TAE's inference, 1: set for each inference call and restored after, so the process's settings stay as they were;
    None runs it with them), inference_backend (``"cpu"``: TAE's compiled CPU twin; ``"torchscript"`` or
    ``"eager"``: the torch module; the same plans to float32 rounding). Unknown keys and bad values raise
    ``ValueError``.

    Programs: ``sample`` draws each vehicle's aggressiveness from the prior and its intention from the training
    data's class frequencies (with ``shift`` s, the background draws come from N(-s, 1) instead of the prior
    N(0, 1) of the score u, a proposal s sigma more aggressive for importance sampling, for the ``shift_vehicles``
    nearest the ego's spawn place; with ``defensive`` a, from the defensive mixture a N(0, 1) + (1 - a) N(-s, 1),
    whose likelihood ratio stays below 1 / a per draw; ``info["log_likelihood_ratio"]`` at reset and in
    ``episode_metrics`` is ln p/q of the episode's draws);
    ``encode`` keeps TAE's most likely values (encoded at reset; intentions re-encoded at every replan); ``sweep``
    adds ``offset`` sigma to the encoded aggressiveness and optionally forces an intention; ``fixed`` sets explicit
    values. Commanded lane changes end (back to keep) when done; infeasible ones (no lane on that side) become keep
    and are counted. Vehicles whose lane ends change toward the continuing lane.

    Every step's ``info`` has ``crashed``, ``risky``, ``min_distance`` (m), ``min_ttc`` (s), ``at_fault``,
    ``collision_type`` and ``background_collisions`` so far, and the ego's surrogate safety measures over the
    step's frames: ``time_headway`` (s), ``drac`` (m/s^2), ``ttc`` (s), ``pet`` (s), ``accel`` (m/s^2),
    ``hard_braking`` and ``conflict``; the reset info has ``behaviors`` (per vehicle), and the final step's info
    ``episode_metrics`` (see :mod:`tae_env.metrics` and :mod:`tae_env.surrogate_safety` for the rules).

    ## Version History
    * v0: initial version (bundled TAE ``generators/data/tae_default.safetensors``). TAE's inference moved to the
      ``cpu`` backend by default within v0: the same plans to float32 rounding, and the same outcome in every
      episode of the benchmark sweeps (``inference_backend="torchscript"`` runs the torch module as before).
      Collision fault within v0: an offset collision in which neither vehicle drifts toward the other now blames
      the rear vehicle (before: the first of the pair's rows).
      Package 0.2.0 bundles a retrained TAE (sha256 ``db6be3c1...``), so its traffic differs from 0.1.0's.
      Package 0.3.0 bundles a TAE retrained with braking urgency in its rollout (sha256 ``37563401...``). Only the
      current checkpoint ships; results of an earlier package are rerun with its checkpoint from git history, e.g.
      ``git show a90defe:generators/data/tae_0.2.0.safetensors > tae_0.2.0.safetensors`` (or ``tae_0.1.0``) and
      ``config={"checkpoint": "tae_0.2.0.safetensors"}`` (see benchmarks/README.md, "Checkpoints").
      Within v0 and v1: ``episode_metrics`` gained ``decision_safety_rejections`` (the new key
      ``lane_change_safety``, v0's default ``"none"``) and ``decision_accepted_gaps_m`` (the bumper gaps, m, to the
      new leader and follower of each change the decision started), and the ``cpu`` backend's decoder inlines its
      car-following callees, which moved its results in the last bits only (episode rewards within 2e-13).
    """

    SCENARIO = "highway"

    def _create_road(self) -> None:  # highway-env hook, unused: roads are built in _reset
        raise NotImplementedError


class TAEStressMergeEnv(_TAEStress, MergeEnv):
    """TAE-Stress-Merge-v0: highway-env's merge road (two main lanes and an access ramp) with TAE traffic.

    Same as TAE-Stress-v0 (see :class:`TAEStressEnv`) except: the road is highway-env's merge road with its
    obstacle at the end of the merging lane; vehicles queue on the two main lanes and the ramp (10 by default;
    those that do not fit are not spawned, see ``episode_metrics['vehicles_spawned']``); the reward is highway-env's
    merge reward (with the altruistic merging-speed term over TAE vehicles on the merging lane) minus the
    collision penalty; the episode also terminates when the ego has passed x = 370 m (highway-env's rule); the
    duration is 20 s; vehicles leaving the end of the road are removed.

    ## Version History
    * v0: initial version; the ``cpu`` inference backend by default, the rear vehicle's fault in offset
      collisions without drift and the retrained TAEs of packages 0.2.0 and 0.3.0, as for TAE-Stress-v0.
    """

    SCENARIO = "merge"

    def _rewards(self, action) -> dict[str, float]:
        s = self.traffic
        scaled_speed = utils.lmap(self.vehicle.speed, self.config["reward_speed_range"], [0, 1])
        merge_lane = self.lane_table.index.index(("b", "c", 2))
        on_merge = (s.kind == TAE) & s.active & (s.lane == merge_lane)
        merging = float(np.sum((s.target_speed[on_merge] - s.speed[on_merge]) / s.target_speed[on_merge]))
        return {
            "collision_reward": float(self.vehicle.crashed),
            "right_lane_reward": float(self.vehicle.lane_index[2]),
            "high_speed_reward": float(scaled_speed),
            "lane_change_reward": float(action in (0, 2)) if np.ndim(action) == 0 else 0.0,
            "merging_speed_reward": merging,
        }


class TAEStressEnvV1(TAEStressEnv):
    """TAE-Stress-v1: as TAE-Stress-v0 (see :class:`TAEStressEnv`) with the latent governing the whole driver.

    ## Version History
    * v1: the bundled TAE is ``generators/data/tae_v1.safetensors`` (retrained on the population with a real long
      tail, its rollout sampled on constant-acceleration substeps, with a score-conditioned lane-change decision);
      defaults ``lane_change_model="decision"`` (TAE decides each free driver's lane changes, their timing and the
      gaps it accepts; the env's gap formula is unused) and ``desired_speed_score="commanded"`` (a driver's desired
      speed is decoded at the score its behavior program sets) and ``spawn_spacing="commanded"`` (a driver starts
      at the headway its program commands, so swept traffic needs no warm-up). Every other key is as in v0, which
      stays frozen with its own checkpoint.
      Within v1: the bundled TAE was retrained on the population whose drivers follow the ACC model and make tight
      cut-ins (``47c4f8a0...`` before, in git history at ``3d8cf5c``), and the default ``lane_change_safety``
      became ``"population"``: the decision's changes also pass the population's safety test, as the changes of
      the drivers it learned from did. Then it was retrained with the rollout's gentle braking behind a leader
      that is not slower (``cut_in_braking_mps2=2``, sha256 ``ee164864...``; the one before, ``b32ec9df...``, is
      in git history at ``0b50c88``), which removes most dips below 15 m/s after same-speed cut-ins.
    """

    VERSION = "v1"


class TAEStressMergeEnvV1(TAEStressMergeEnv):
    """TAE-Stress-Merge-v1: TAE-Stress-Merge-v0's road with TAE-Stress-v1's drivers (see :class:`TAEStressEnvV1`).

    ## Version History
    * v1: as TAE-Stress-v1.
    """

    VERSION = "v1"
