"""TAE-Stress-v0 and TAE-Stress-Merge-v0: highway-env roads whose background traffic is driven by TAE."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from highway_env import utils
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import action_factory
from highway_env.envs.common.observation import observation_factory
from highway_env.envs.highway_env import HighwayEnv
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from tae_env import collisions, traffic
from tae_env.config import INTENTIONS, validate_behavior, validate_config
from tae_env.metrics import RECENT_LANE_CHANGE_S, EpisodeMetrics, classify_collision
from tae_env.observation import FastKinematics
from tae_env.road_geometry import LaneTable
from tae_env.tae_policy import TAEPolicy, load_model, set_threads
from tae_env.traffic import EGO, IDM, TAE, HistoryBuffer, TrafficState
from tae_env.vehicles import ArrayRoad, ArrayVehicle

OBSTACLE = 3
#: Highway road length (m); longer when the duration needs it.
HIGHWAY_LENGTH_M = 10_000.0
#: A lane that ends within this distance (m) makes its TAE vehicles change toward the continuing lane.
LANE_END_WARNING_M = 150.0
#: Merge scenario: the episode ends when the ego has passed the merge (highway-env's rule, m).
MERGE_END_X_M = 370.0
#: Length (s) of the window over which intention labels and probabilities are defined (2 s history + 3 s future).
INTENTION_WINDOW_S = 5.0
#: Why a TAE vehicle is not following its TAE plan in a frame (index 0 = it is).
FALLBACK_REASONS = ("none", "non_finite_plan", "plan_leaves_road", "emergency_braking")
#: A TAE vehicle whose closing speed needs more than this deceleration (m/s^2) to stop 2 m behind its leader
#: brakes with that deceleration (an override of TAE's longitudinal command, counted as a fallback).
EMERGENCY_DECEL_MPS2 = 3.0
#: Time constant (s) with which keep-lane plans return to the lane centre.
LANE_CENTRING_S = 1.5

_ROADS: dict[tuple, tuple] = {}


def _road_assets(key: tuple, make_network, model, backend: str) -> tuple[RoadNetwork, LaneTable, TAEPolicy]:
    """Network, lane table and TAE policy of a road, built once per process (they are static)."""
    full_key = (*key, id(model), backend)
    if full_key not in _ROADS:
        network = make_network()
        _ROADS[full_key] = (network, LaneTable(network), TAEPolicy(model, network, backend=backend))
    return _ROADS[full_key]


def _aggressiveness_colour(score: float) -> tuple[int, int, int]:
    """RGB from defensive (blue, score -2) through neutral (yellow, 0) to aggressive (red, +2)."""
    t = float(np.clip((score + 2.0) / 4.0, 0.0, 1.0))
    if t < 0.5:
        k = t / 0.5
        return int(60 + 195 * k), int(120 + 100 * k), int(230 - 180 * k)
    k = (t - 0.5) / 0.5
    return 255, int(220 - 190 * k), int(50 - 20 * k)


class _FrameKinematics:
    """Trigonometry of one frame's state, computed once and shared by the history, collision and metric steps.

    Attributes (each [N]): ``vx``, ``vy`` (m/s) and ``half_extents`` (half sizes along x and y of each outline's
    axis-aligned bounding box, m), the same values as ``TrafficState.vx`` / ``vy`` and
    :func:`tae_env.collisions.half_extents_from`.
    """

    def __init__(self, s: TrafficState) -> None:
        c, sn = np.cos(s.heading), np.sin(s.heading)
        self.vx, self.vy = s.speed * c, s.speed * sn
        self.half_extents = collisions.half_extents_from(c, sn, s.length, s.width)


class _FastObservationType:
    """highway-env ``ObservationType`` adapter over :class:`FastKinematics`."""

    def __init__(self, env: _TAEStress, config: Mapping[str, Any]) -> None:
        self.env = env
        self.builder = FastKinematics(config, env.config["lanes_count"])

    def space(self) -> gym.spaces.Box:
        return self.builder.space()

    def observe(self) -> np.ndarray:
        state = getattr(self.env, "state", None)
        if state is None:
            return np.zeros(self.space().shape, dtype=np.float32)
        return self.builder.observe(state)


class _TAEStress:
    """Shared implementation of the TAE-Stress envs (mixed in before highway-env's env class)."""

    SCENARIO = "highway"
    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 10}

    def __init__(self, config: dict | None = None, render_mode: str | None = None) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode {render_mode!r} is not supported; use one of {self.metadata['render_modes']}"
            )
        cfg = validate_config(config, self.SCENARIO)
        if cfg["torch_threads"] is not None:
            set_threads(cfg["torch_threads"])
        self.model, self.model_metadata = load_model(cfg["checkpoint"])
        self.state: TrafficState | None = None
        self._episode_behavior: dict | None = None
        AbstractEnv.__init__(self, config=cfg, render_mode=render_mode)

    # --- configuration --------------------------------------------------------------------------------------
    @classmethod
    def default_config(cls) -> dict:
        from tae_env.config import default_config

        base = super().default_config()  # highway-env's internal keys
        base.update(default_config(cls.SCENARIO))
        base.update({"controlled_vehicles": 1, "manual_control": False, "offscreen_rendering": None})
        return base

    def update_metadata(self, video_real_time_ratio: int = 2) -> None:
        """``metadata`` is a class constant here (highway-env would mutate it)."""

    def define_spaces(self) -> None:
        obs_cfg = dict(self.config["observation"])
        if obs_cfg.get("type") == "Kinematics":
            self.observation_type = _FastObservationType(self, obs_cfg)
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
            merged = {k: v for k, v in self.config.items() if k in validate_config(None, self.SCENARIO)}
            merged.update(options["config"])
            self.configure(validate_config(merged, self.SCENARIO))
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

    def _reset(self) -> None:
        key = (self.SCENARIO, self.config["lanes_count"], float(self.config["duration"]))
        network, self.lanes, self.policy = _road_assets(
            key, self._make_network, self.model, self.config["inference_backend"]
        )
        self.road = ArrayRoad(
            network=network, np_random=self.np_random, record_history=self.config["show_trajectories"]
        )
        if self.SCENARIO == "merge":
            from highway_env.vehicle.objects import Obstacle

            end = network.get_lane(("b", "c", 2))
            self.road.objects.append(Obstacle(self.road, end.position(end.length, 0)))
        self._spawn()
        self.metrics = EpisodeMetrics(self.config["risky_distance"])
        self.frame = 0
        self._ego_touching = False
        self._assign_behaviors()
        self._replan()

    def _spawn(self) -> None:
        """Place the ego and the background vehicles in lane queues with prior-drawn time headways."""
        rng = self.np_random
        cfg = self.config
        mu, sigma = self.policy.mu, self.policy.sigma
        lt = self.lanes
        chains = lt.chains()
        if self.SCENARIO == "merge":
            ego_chain = next(i for i, c in enumerate(chains) if lt.index[c[0]] == ("a", "b", 1))
        else:
            lane_id = cfg["initial_lane_id"]
            ego_chain = int(lane_id) if lane_id is not None else int(rng.integers(len(chains)))
        n_bg = int(cfg["vehicles_count"])
        chain_of = rng.integers(len(chains), size=n_bg)
        speeds = rng.uniform(Vehicle.DEFAULT_INITIAL_SPEEDS[0], Vehicle.DEFAULT_INITIAL_SPEEDS[1], size=n_bg)
        u_spawn = rng.standard_normal(n_bg + 1)
        idm = rng.random(n_bg) < cfg["idm_share"]
        jitter = rng.uniform(0.0, 20.0, size=len(chains))
        # an importance-sampling proposal: the tilted background draws come from N(-shift, 1), not N(0, 1)
        spec = self._episode_behavior
        shift = spec["shift"] if spec["program"] == "sample" else 0.0
        tilted = np.zeros(n_bg + 1, dtype=bool)
        if shift != 0.0:
            tilted[self._nearest_in_queue(chains, chain_of, ego_chain, jitter, spec["shift_vehicles"])] = True
        u_spawn[tilted] -= shift
        self.proposal_tilted = np.flatnonzero(tilted)  # ids into spawn_draws drawn from the proposal
        self.spawn_draws = u_spawn.copy()  # [1 + vehicles_count] scores drawn at spawn (0 = the ego's spacing)
        self.log_likelihood_ratio = float(np.sum(shift * u_spawn[tilted] + 0.5 * shift * shift))  # ln p/q
        tau = np.exp(mu + sigma * u_spawn)
        # queue per chain, from the back: (vehicle, is_ego); the ego sits at ego_spawn_fraction of its queue
        speed_all = np.concatenate([[25.0], speeds])
        gap = np.maximum(tau * speed_all, 12.0) / cfg["vehicles_density"]
        xs = np.full(n_bg + 1, np.nan)
        for c, chain in enumerate(chains):
            members = self._queue_members(chain_of, ego_chain, c)
            x = lt.x_start[chain[0]] + 10.0 + jitter[c]
            end = lt.x_end[chain[-1]] - 80.0
            for m in members:
                if x > end and m != 0:
                    continue  # the lane is full: this vehicle is not spawned
                xs[m] = x
                x += gap[m]
        spawned = np.isfinite(xs)
        if not spawned[0]:
            raise ValueError("the ego does not fit on the road; lower vehicles_count or vehicles_density")
        if self.SCENARIO == "highway":
            xs -= np.nanmin(xs) - 10.0
        rows = np.concatenate([[0], np.flatnonzero(spawned[1:]) + 1])
        self.spawned_count = len(rows) - 1
        obstacles = list(self.road.objects)
        n = len(rows) + len(obstacles)
        s = TrafficState(n)
        chain_all = np.concatenate([[ego_chain], chain_of])
        s.x[: len(rows)] = xs[rows]
        for c, chain in enumerate(chains):
            on = chain_all[rows] == c
            s.y[: len(rows)][on] = lt.chain_centre(chain, xs[rows][on])
        s.speed[: len(rows)] = speed_all[rows]
        s.active[: len(rows)] = True
        s.kind[0] = EGO
        s.kind[1 : len(rows)] = np.where(idm[rows[1:] - 1], IDM, TAE)
        s.target_speed[: len(rows)] = speed_all[rows]
        lane, off, on_road, centre, lane_heading = lt.locate(s.x, s.y)
        s.heading[: len(rows)] = lane_heading[: len(rows)]
        for k, ob in enumerate(obstacles):
            r = len(rows) + k
            s.x[r], s.y[r] = ob.position
            s.heading[r] = ob.heading
            s.length[r], s.width[r] = ob.LENGTH, ob.WIDTH
            s.active[r] = True
            s.kind[r] = OBSTACLE
        s.lane, s.lane_offset, s.on_road = lane, off, on_road
        self.state = s
        # kinds and sizes are fixed for the episode: masks and the leader reach are computed once
        self._tae_kind = s.kind == TAE
        self._bg_kind = self._tae_kind | (s.kind == IDM)  # background vehicles moved by the array engine
        self._has_idm = bool((s.kind == IDM).any())
        self._moving_kind = s.kind != OBSTACLE
        self._has_obstacles = not bool(self._moving_kind.all())
        self._leader_reach = traffic.leader_reach(s.width)
        self.spawn_u = u_spawn[rows]
        self.lane_centre_y, self.lane_heading = centre, lane_heading
        self.lead, self.lead_gap = traffic.leaders(s, self._leader_reach)
        self.plan_fallback = np.zeros(n, dtype=np.int64)
        self.danger_since = np.full(n, np.inf)  # s: when each driver's emergency started (inf = none)
        self.idm_target_y = np.full(n, np.nan)  # lane-centre y an IDM vehicle is changing to (NaN = none)
        self.last_lane_change = np.full(n, -np.inf)
        self.history = HistoryBuffer(n)
        self.history.backfill(s)

        # ego: highway-env vehicle, row 0
        ego_cls = self.action_type.vehicle_class
        ego = ego_cls(self.road, np.array([s.x[0], s.y[0]]), float(s.heading[0]), float(s.speed[0]))
        if cfg["ego_vehicle_type"] is not None:
            try:
                ego = utils.class_from_path(cfg["ego_vehicle_type"]).create_from(ego)
            except (ImportError, AttributeError, ValueError) as exc:
                raise ValueError(
                    f"config['ego_vehicle_type'] = {cfg['ego_vehicle_type']!r} is not a highway-env vehicle class "
                    f"path ({exc}); e.g. 'highway_env.vehicle.behavior.IDMVehicle'"
                ) from exc
        from highway_env.vehicle.graphics import VehicleGraphics

        ego.color = VehicleGraphics.EGO_COLOR  # also for IDM egos, which highway-env would draw like IDM traffic
        self.controlled_vehicles = [ego]
        self.bg_objects = [ArrayVehicle(self.road, s, r, lt.index) for r in range(1, len(rows))]
        self.road.vehicles = [ego, *self.bg_objects]
        self.road.state = s
        self.bg_rows = np.arange(1, len(rows))

    def _queue_members(self, chain_of: np.ndarray, ego_chain: int, c: int) -> list[int]:
        """Vehicle ids (0 = ego, background i + 1) of chain ``c``'s spawn queue, from the back."""
        members = list(np.flatnonzero(chain_of == c) + 1)
        if c == ego_chain:
            members.insert(int(round(self.config["ego_spawn_fraction"] * len(members))), 0)
        return members

    def _nearest_in_queue(
        self, chains: list, chain_of: np.ndarray, ego_chain: int, jitter: np.ndarray, k: int | str
    ) -> np.ndarray:
        """Ids of the ``k`` background vehicles ("all" = every one) nearest the ego's place in the spawn queues, by
        nominal positions (every gap at the prior's median headway and 25 m/s, plus 5 m per chain apart), so that
        the choice does not depend on the aggressiveness draws."""
        if k == "all":
            return np.arange(1, len(chain_of) + 1)
        gap = max(math.exp(self.policy.mu) * 25.0, 12.0) / self.config["vehicles_density"]
        nominal = np.zeros(len(chain_of) + 1)
        lane_apart = np.zeros(len(chain_of) + 1)
        for c, chain in enumerate(chains):
            members = self._queue_members(chain_of, ego_chain, c)
            nominal[members] = self.lanes.x_start[chain[0]] + jitter[c] + gap * np.arange(len(members))
            lane_apart[members] = abs(c - ego_chain)
        dist = np.abs(nominal[1:] - nominal[0]) + 5.0 * lane_apart[1:]
        return np.argsort(dist, kind="stable")[: int(k)] + 1

    # --- behaviors --------------------------------------------------------------------------------------------
    def _assign_behaviors(self) -> None:
        """Set each TAE vehicle's aggressiveness score, desired speed and intention mode for the episode.

        Intention state per row: ``intention`` -1 = free (the lane-change process decides, see
        :meth:`_lane_change_process`), 0 = keep, 1 / 2 = a lane change left / right, commanded or drawn;
        ``baseline`` is what a row returns to after a lane change (-1 free, or 0 for an explicit keep).
        """
        s = self.state
        spec = self._episode_behavior
        n = s.n
        self.u_fixed = np.full(n, np.nan)
        self.intention = np.full(n, -1, dtype=np.int64)
        self.baseline = np.full(n, -1, dtype=np.int64)
        self.use_prior_rates = np.zeros(n, dtype=bool)  # lane-change rates from the data (sample) instead of TAE
        self.intention_dir_y = np.zeros(n)  # lateral direction of a lane change (-1 left, +1 right)
        self.intention_start_y = np.zeros(n)
        self.lane_change_active = np.zeros(n, dtype=bool)  # the change found its gap and is under way
        self.v_desired = np.full(n, np.nan)
        self._reset_context = None
        self.change_probs = np.zeros((n, 3))
        self.change_probs[:, 0] = 1.0
        self.initial_intention = np.full(n, -1, dtype=np.int64)
        tae_rows = np.flatnonzero(s.kind == TAE)
        self.program = np.array(["encode"] * n, dtype=object)
        if len(tae_rows):
            states, mask = self.history.ordered()
            sizes = np.stack([s.length, s.width], 1)
            ctx = self.policy.encode(states, mask, sizes, tae_rows)
            self._reset_context = ctx  # the first replan happens at the same instant: reuse it
            enc = self.policy.decode(ctx, np.full(len(tae_rows), np.nan), np.zeros(len(tae_rows), dtype=np.int64))
            u_enc = np.full(n, np.nan)
            u_enc[tae_rows] = enc["u"]
            self.v_desired[tae_rows] = enc["v_desired"]  # the driver's desired speed, kept for the episode
            self.u_fixed[tae_rows] = u_enc[tae_rows]  # encode: the most likely value, fixed for the episode
            self.change_probs[tae_rows] = enc["window_intention_probs"]
            dist = np.hypot(s.x[tae_rows] - s.x[0], s.y[tae_rows] - s.y[0])
            order = tae_rows[np.argsort(dist, kind="stable")]
            k = len(order) if spec["affected"] == "all" else min(int(spec["affected"]), len(order))
            chosen = order[:k]
            self.program[chosen] = spec["program"]
            prog = spec["program"]
            if prog == "sweep":
                self.u_fixed[chosen] = u_enc[chosen] - spec["offset"]  # score = -u: +offset = more aggressive
                if spec["intention"] is not None:
                    self.intention[chosen] = INTENTIONS.index(spec["intention"])
                    if spec["intention"] == "keep":
                        self.baseline[chosen] = 0
            elif prog == "sample":
                self.u_fixed[chosen] = self.spawn_u[chosen]
                self.use_prior_rates[chosen] = True
            elif prog == "fixed":
                values = spec["values"]
                for i, r in enumerate(chosen):
                    v = values[min(i, len(values) - 1)]
                    if "headway_s" in v:
                        self.u_fixed[r] = (math.log(v["headway_s"]) - self.policy.mu) / self.policy.sigma
                    else:
                        self.u_fixed[r] = -v["aggressiveness"]
                    self.intention[r] = INTENTIONS.index(v["intention"])
                    if v["intention"] == "keep":
                        self.baseline[r] = 0
            self._start_lane_changes(tae_rows[self.intention[tae_rows] > 0], count_infeasible=True)
            self.initial_intention[:] = self.intention
        self.behaviors = self._behavior_table()
        for obj, r in zip(self.bg_objects, self.bg_rows, strict=True):
            obj.color = _aggressiveness_colour(-self.u_fixed[r]) if s.kind[r] == TAE else (100, 200, 255)

    def _lane_change_process(self, rows: np.ndarray) -> None:
        """Free rows start a lane change with the probability of one in this replan interval.

        TAE's intention probabilities (or, under ``sample``, the training data's class frequencies) are for a 5 s
        window; a free vehicle starts a left / right change in an interval of ``replan_interval`` seconds with
        probability ``p_k * replan_interval / 5 s``, so the lane-change rate matches them.
        """
        free = rows[(self.intention[rows] < 0) & (self.state.lane[rows] >= 0)]
        if not len(free):
            return
        prior = self.policy.intention_prior / self.policy.intention_prior.sum()
        probs = np.where(self.use_prior_rates[free, None], prior[None, :], self.change_probs[free])
        scale = self.config["replan_interval"] / INTENTION_WINDOW_S
        draw = self.np_random.random(len(free))
        p_left, p_right = probs[:, 1] * scale, probs[:, 2] * scale
        left = draw < p_left
        right = ~left & (draw < p_left + p_right)
        go = free[left | right]
        if len(go):
            self.intention[go] = np.where(left[left | right], 1, 2)
            self._start_lane_changes(go, count_infeasible=False)

    def _start_lane_changes(self, rows: np.ndarray, count_infeasible: bool) -> None:
        """Check the lane changes of ``rows``: infeasible ones (no lane on that side) go back to their baseline
        (commanded ones are counted); the others start once the target lane has a gap the driver accepts (see
        :meth:`_gaps_accepted`)."""
        if not len(rows):
            return
        s = self.state
        direction = np.where(self.intention[rows] == 1, -1.0, 1.0)
        width = self.lanes.width[s.lane[rows].clip(0)]
        feasible = self.lanes.lane_exists(s.x[rows] + 2.0 * s.speed[rows], self.lane_centre_y[rows] + direction * width)
        if count_infeasible:
            self.metrics.infeasible_intentions += int((~feasible).sum())
            self.intention[rows[~feasible]] = 0
        else:
            self.intention[rows[~feasible]] = self.baseline[rows[~feasible]]
        ok = rows[feasible]
        self.intention_dir_y[ok] = direction[feasible]
        self.intention_start_y[ok] = self.lane_centre_y[ok]
        self.lane_change_active[ok] = False

    def _gaps_accepted(self, rows: np.ndarray) -> np.ndarray:
        """[R] bool: the lane each row wants to move to has an acceptable gap.

        A driver accepts a front and a rear bumper gap of at least ``max(min_gap_m, fraction * tau * v)`` with its
        own time headway tau (s) and the speed v of the vehicle behind the gap (its own for the front gap), after
        ``horizon_s`` seconds of closing at the present speeds (config ``gap_acceptance``): aggressive drivers cut in
        closer.
        Vehicles within 2 m of the target lane's centre count.
        """
        s = self.state
        mu, sigma = self.policy.mu, self.policy.sigma
        target_y = self.intention_start_y[rows] + self.intention_dir_y[rows] * self.lanes.width[s.lane[rows].clip(0)]
        tau = np.exp(mu + sigma * np.nan_to_num(self.u_fixed[rows]))
        others = s.active & (s.kind != OBSTACLE)
        dx = s.x[None, :] - s.x[rows, None]  # [R, N]
        in_lane = (np.abs(s.y[None, :] - target_y[:, None]) < 2.0) & others[None, :]
        in_lane[np.arange(len(rows)), rows] = False
        half = 0.5 * (s.length[None, :] + s.length[rows, None])
        # gaps as they will be at the end of the manoeuvre if everyone keeps their speed
        closing = s.speed[None, :] - s.speed[rows, None]  # [R, N]: + = the other is faster
        ga = self.config["gap_acceptance"]
        need_front = np.maximum(ga["min_gap_m"], ga["fraction"] * tau * s.speed[rows])
        if ga["imposed_decel_mps2"] > 0.0:
            # the new follower (and the changer toward its new leader) keeps closing for horizon_s seconds, then
            # brakes; the driver accepts the braking this asks for up to b(tau) = b_ref (tau_median / tau)^exponent
            react = ga["horizon_s"]
            front_now = np.where(in_lane & (dx >= 0), dx - half, np.inf)
            rear_now = np.where(in_lane & (dx < 0), -dx - half, np.inf)
            front_row, rear_row = front_now.argmin(axis=1), rear_now.argmin(axis=1)
            front, rear = front_now.min(axis=1), rear_now.min(axis=1)
            idx = np.arange(len(rows))
            close_f = np.where(np.isfinite(front), np.maximum(-closing[idx, front_row], 0.0), 0.0)
            close_r = np.where(np.isfinite(rear), np.maximum(closing[idx, rear_row], 0.0), 0.0)
            need_rear = np.maximum(ga["min_gap_m"], ga["fraction"] * tau * s.speed[rear_row])
            room_f = np.maximum(front - close_f * react - ga["min_gap_m"], 0.1)
            room_r = np.maximum(rear - close_r * react - ga["min_gap_m"], 0.1)
            b = ga["imposed_decel_mps2"] * (math.exp(mu) / tau) ** ga["decel_exponent"]
            ok_decel = (close_f**2 / (2 * room_f) <= b) & (close_r**2 / (2 * room_r) <= b)
            return (front >= need_front) & (rear >= need_rear) & ok_decel
        horizon = ga["horizon_s"]
        front_gap = np.where(in_lane & (dx >= 0), dx - half + np.minimum(closing, 0.0) * horizon, np.inf)
        rear_gap = np.where(in_lane & (dx < 0), -dx - half - np.maximum(closing, 0.0) * horizon, np.inf)
        front = front_gap.min(axis=1)
        rear = rear_gap.min(axis=1)
        rear_row = rear_gap.argmin(axis=1)
        need_rear = np.maximum(ga["min_gap_m"], ga["fraction"] * tau * s.speed[rear_row])
        return (front >= need_front) & (rear >= need_rear)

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
        if self.state is None:
            raise RuntimeError("call reset() before set_behavior()")
        s = self.state
        rows = np.atleast_1d(np.asarray(rows, dtype=np.int64))
        agg = np.broadcast_to(np.asarray(aggressiveness, dtype=float), rows.shape)
        want = np.broadcast_to(np.asarray(intention, dtype=np.int64), rows.shape)
        if len(np.unique(rows)) != len(rows):
            raise ValueError(f"rows {rows.tolist()} must not repeat")
        if ((rows < 0) | (rows >= s.n)).any() or (s.kind[rows] != TAE).any():
            raise ValueError(f"rows {rows.tolist()} must all be TAE background vehicles (kind TAE)")
        if not np.isfinite(agg).all():
            raise ValueError(f"aggressiveness {agg.tolist()} must be finite")
        if ((want < 0) | (want > 2)).any():
            raise ValueError(f"intention {want.tolist()} must be 0 (keep), 1 (left) or 2 (right)")
        live = s.active[rows] & ~s.crashed[rows]
        rows, agg, want = rows[live], agg[live], want[live]
        if not len(rows):
            return
        self.u_fixed[rows] = -agg
        self.program[rows] = "set_behavior"
        self.use_prior_rates[rows] = False
        self.baseline[rows] = 0
        starts = (want > 0) & (self.intention[rows] != want)
        keep = rows[want == 0]
        self.intention[keep] = 0
        self.lane_change_active[keep] = False
        self.intention[rows[starts]] = want[starts]
        self._start_lane_changes(rows[starts], count_infeasible=True)
        for r, a in zip(rows.tolist(), agg.tolist(), strict=True):
            self.bg_objects[r - 1].color = _aggressiveness_colour(a)

    def _behavior_table(self) -> list[dict]:
        s = self.state
        mu, sigma = self.policy.mu, self.policy.sigma
        out = []
        for r in self.bg_rows:
            entry: dict[str, Any] = {"id": int(r), "controller": "tae" if s.kind[r] == TAE else "idm"}
            if s.kind[r] == TAE:
                u = float(self.u_fixed[r])
                entry.update(
                    {
                        "program": str(self.program[r]),
                        "aggressiveness": -u,
                        "headway_s": float(math.exp(mu + sigma * u)),
                        "intention": "free" if self.initial_intention[r] < 0 else INTENTIONS[self.initial_intention[r]],
                        "lane_change_rates": "data" if self.use_prior_rates[r] else "tae",
                    }
                )
            out.append(entry)
        return out

    # --- simulation -------------------------------------------------------------------------------------------
    def _idm_lane_changes(self) -> None:
        """MOBIL lane changes of the IDM vehicles, decided at every replan (as highway-env's IDM vehicles do)."""
        s = self.state
        if not self._has_idm:
            return
        done = ~np.isnan(self.idm_target_y) & (np.abs(s.y - np.nan_to_num(self.idm_target_y)) < 0.3)
        self.idm_target_y[done] = np.nan
        rows = ((s.kind == IDM) & s.active & ~s.crashed & np.isnan(self.idm_target_y) & (s.lane >= 0)).nonzero()[0]
        if not len(rows):
            return
        own = traffic.idm_acceleration(s, self.lead, self.lead_gap)[rows]
        width = self.lanes.width[s.lane[rows]]
        best = np.full(len(rows), -np.inf)
        target = np.full(len(rows), np.nan)
        for side in (-1.0, 1.0):
            y = self.lane_centre_y[rows] + side * width
            y = np.where(self.lanes.lane_exists(s.x[rows], y), y, np.nan)
            gain = traffic.mobil_targets(s, rows, y, own)
            better = gain > np.maximum(best, traffic.MOBIL_THRESHOLD)
            best = np.where(better, gain, best)
            target = np.where(better, y, target)
        self.idm_target_y[rows] = target

    def _replan(self) -> None:
        """One batched TAE pass for every TAE vehicle; non-finite or off-road plans fall back to IDM."""
        s = self.state
        self._idm_lane_changes()
        self._update_intentions()
        rows = (self._tae_kind & s.active & ~s.crashed).nonzero()[0]
        s.plan_ok[:] = False
        self.plan_fallback[:] = 0
        self.plan_time = self.time_s
        self.profile_rows = np.zeros(0, dtype=np.int64)
        if not len(rows):
            return
        self._lane_change_process(rows)
        pending = rows[(self.intention[rows] > 0) & ~self.lane_change_active[rows]]
        if len(pending):
            self.lane_change_active[pending[self._gaps_accepted(pending)]] = True
        # a change still short of the lane boundary whose gap has closed is given up (the driver steers back and
        # waits for another gap)
        under_way = rows[
            self.lane_change_active[rows] & (np.abs(self.lane_centre_y[rows] - self.intention_start_y[rows]) < 0.5)
        ]
        if len(under_way):
            self.lane_change_active[under_way[~self._gaps_accepted(under_way)]] = False
        commanded = self.intention[rows]
        # free rows and changes still waiting for their gap decode as keep
        model_intention = np.where(((commanded > 0) & ~self.lane_change_active[rows]) | (commanded < 0), 0, commanded)
        ctx, self._reset_context = self._reset_context, None
        if ctx is None or not np.array_equal(ctx["targets"], rows):
            states, mask = self.history.ordered()
            ctx = self.policy.encode(states, mask, np.stack([s.length, s.width], 1), rows)
        out = self.policy.decode(ctx, self.u_fixed[rows], model_intention, self.v_desired[rows])
        plan = out["plan"]
        finite = out["finite"]
        self.change_probs[rows] = out["window_intention_probs"]
        keep = finite & (model_intention == 0)
        if keep.any():
            plan[keep, :, 1] = self._lane_anchored_lateral(rows[keep], plan[keep, :, 0])
        change = finite & (model_intention > 0)
        if change.any():
            plan[change, :, 1] = self._lane_change_lateral(rows[change], plan[change, :, 1])
        end_ok = np.ones(len(rows), dtype=bool)
        if finite.any():
            # the last plan point before the end of the road must lie on a lane
            fp = plan[finite]
            last = np.maximum((fp[:, :, 0] <= self.lanes.road_end_x - 1.0).sum(axis=1) - 1, 0)
            end = fp[np.arange(len(fp)), last]
            end_ok[finite] = self.lanes.lane_exists(end[:, 0], end[:, 1])
        ok = finite & end_ok
        self.plan_fallback[rows[~finite]] = FALLBACK_REASONS.index("non_finite_plan")
        self.plan_fallback[rows[finite & ~end_ok]] = FALLBACK_REASONS.index("plan_leaves_road")
        good = rows[ok]
        s.plan[good, 0, 0] = s.x[good]
        s.plan[good, 0, 1] = s.y[good]
        s.plan[good, 1:] = plan[ok]
        s.plan_ok[good] = True
        self.profile_rows = good
        self.profiles = traffic.plan_profiles(s.plan[good], s.heading[good])
        tail = (plan[ok, -1] - plan[ok, -2]) / traffic.PLAN_DT_S
        s.target_speed[good] = traffic.clip(np.hypot(tail[:, 0], tail[:, 1]), 1.0, traffic.MAX_SPEED_MPS)

    def _lane_anchored_lateral(self, rows: np.ndarray, plan_x: np.ndarray) -> np.ndarray:
        """Lateral reference [R, 30] (m) of keep-lane plans: the lane centreline at the plan's x, approached from
        the present offset with time constant ``LANE_CENTRING_S``.

        TAE's decoder extrapolates the present lateral velocity; in closed loop that extrapolation compounds into
        drift, so a keep-lane plan keeps TAE's longitudinal profile and is anchored to its lane laterally.
        """
        s = self.state
        lane = np.maximum(s.lane[rows], 0)
        if self.lanes.parallel_straight:  # the centreline y does not depend on x
            centre = self.lanes.y0[lane][:, None]
        else:
            centre, _ = self.lanes.centre(np.repeat(lane, plan_x.shape[1]), plan_x.reshape(-1))
            centre = centre.reshape(plan_x.shape)
        t = np.arange(1, plan_x.shape[1] + 1) * traffic.PLAN_DT_S
        decay = np.exp(-t / LANE_CENTRING_S)[None, :]
        return centre + s.lane_offset[rows, None] * decay

    def _lane_change_lateral(self, rows: np.ndarray, plan_y: np.ndarray) -> np.ndarray:
        """Lateral reference [R, 30] (m) of lane-change plans: TAE's lateral profile toward the target lane,
        saturated smoothly (tanh) at the target lane's centre, which TAE's 3 s plans otherwise overshoot."""
        s = self.state
        target = self.intention_start_y[rows] + self.intention_dir_y[rows] * self.lanes.width[s.lane[rows].clip(0)]
        y0 = s.y[rows, None]
        remaining = (target - s.y[rows])[:, None]
        d = plan_y - y0
        same_way = (np.sign(d) == np.sign(remaining)) & (np.abs(remaining) > 0.1)
        safe_r = np.where(np.abs(remaining) > 0.1, remaining, 1.0)
        return np.where(same_way, y0 + safe_r * np.tanh(d / safe_r), plan_y)

    def _update_intentions(self) -> None:
        """Finish completed lane changes (back to keep) and start route lane changes before a lane ends."""
        s = self.state
        lt = self.lanes
        active = ((self.intention > 0) & s.active).nonzero()[0]
        if len(active):
            shift = (self.lane_centre_y[active] - self.intention_start_y[active]) * self.intention_dir_y[active]
            done = active[shift > 2.0]
            self.intention[done] = self.baseline[done]
            self.lane_change_active[done] = False
            self.metrics.lane_changes_done += len(done)
        rows = (self._tae_kind & s.active & (s.lane >= 0) & (self.intention <= 0)).nonzero()[0]
        if len(rows):
            lane = s.lane[rows]
            ends = (lt.successor[lane] < 0) & (lt.x_end[lane] < lt.road_end_x - 1.0)
            soon = ends & (lt.x_end[lane] - s.x[rows] < LANE_END_WARNING_M)
            side = np.where(lt.left[lane] >= 0, 1, np.where(lt.right[lane] >= 0, 2, 0))
            go = rows[soon & (side > 0)]
            if len(go):
                self.intention[go] = side[soon & (side > 0)]
                self._start_lane_changes(go, count_infeasible=False)

    @property
    def time_s(self) -> float:
        return self.frame / self.config["simulation_frequency"]

    def _simulate(self, action=None) -> None:
        cfg = self.config
        sim = cfg["simulation_frequency"]
        frames = int(round(sim / cfg["policy_frequency"]))
        replan_frames = int(round(cfg["replan_interval"] * sim))
        history_every = sim // 10
        dt = 1.0 / sim
        s = self.state
        ego = self.vehicle
        for k in range(frames):
            if self.frame % replan_frames == 0 and self.frame > 0:
                self._replan()
            if k == 0 and action is not None:
                self.action_type.act(action)
            else:
                ego.act()
            ego.step(dt)
            self._step_background(dt)
            s.x[0], s.y[0] = ego.position
            s.heading[0], s.speed[0] = ego.heading, ego.speed
            s.accel[0] = float(ego.action.get("acceleration", 0.0)) if isinstance(ego.action, dict) else 0.0
            self.frame += 1
            self._update_lanes()
            kin = _FrameKinematics(s)
            if self.frame % history_every == 0:
                self.history.record(s, kin.vx, kin.vy)
                self._sample_headways()
            self._check_collisions(kin)
            self._ego_metrics(dt, kin)
            self.steps += 1
            if ego.crashed:
                # keep simulating the frames of this step (highway-env does), the ego brakes to a stop
                pass
            if k < frames - 1:
                self._automatic_rendering()
        self.enable_auto_render = False

    def _step_background(self, dt: float) -> None:
        s = self.state
        bg = (s.active & self._bg_kind).nonzero()[0]
        if not len(bg):
            return
        lead, gap = self.lead, self.lead_gap
        tae = self._tae_kind[bg]
        on_plan = tae & s.plan_ok[bg]
        tracked = bg[on_plan]
        reason = self.plan_fallback.copy()
        if len(tracked):
            t = (self.frame - round(self.plan_time * self.config["simulation_frequency"])) * dt
            rows = self.profile_rows
            if len(tracked) != len(rows) or not (tracked == rows).all():  # rows left since the replan (exits)
                pick = np.searchsorted(rows, tracked)
                self.profile_rows, self.profiles = tracked, {k: v[pick] for k, v in self.profiles.items()}
            s.accel[tracked], s.steering[tracked] = traffic.track_plans(s, tracked, t, self.profiles)
            applied = np.where(
                s.crashed, -s.speed, traffic.clip(s.accel, -traffic.MAX_BRAKE_MPS2, traffic.MAX_ACCEL_MPS2)
            )
            need = traffic.required_deceleration(s, lead, gap, lead_accel=applied, rows=tracked)
            brake = need > EMERGENCY_DECEL_MPS2
            react = self.config["reaction_time_s"]
            if react > 0.0:
                # a driver brakes only ``reaction_time_s`` after the danger began; it ends when the braking it
                # needs falls under half the emergency level
                now = self.frame * dt
                since = self.danger_since[tracked]
                since = np.where(brake & np.isinf(since), now, since)
                since = np.where(need < 0.5 * EMERGENCY_DECEL_MPS2, np.inf, since)
                self.danger_since[tracked] = since
                brake &= now - since >= react - 1e-9
            if brake.any():
                rows = tracked[brake]
                s.accel[rows] = np.minimum(s.accel[rows], -need[brake])
                reason[rows] = FALLBACK_REASONS.index("emergency_braking")
        idm = bg[~on_plan]
        if len(idm):
            s.accel[idm] = traffic.idm_acceleration(s, lead, gap)[idm]
            s.steering[idm] = traffic.lane_keeping_steering(s, idm, self.lane_heading[idm], self.idm_target_y[idm])
        traffic.bicycle_step(s, bg, dt)
        bg_tae = bg[tae & ~s.crashed[bg]]  # crashed vehicles are out of play, not counted
        self.metrics.tae_designated_steps += len(bg_tae)
        counts = np.bincount(reason[bg_tae], minlength=len(FALLBACK_REASONS)).tolist()
        self.metrics.tae_steps += counts[0]
        for k in range(1, len(counts)):
            if counts[k]:
                self.metrics.fallbacks[FALLBACK_REASONS[k]] += counts[k]

    def _update_lanes(self) -> None:
        s = self.state
        lane, off, on_road, centre, heading = self.lanes.locate(s.x, s.y)
        if self._has_obstacles:  # obstacles keep their lane values
            moving = self._moving_kind
            s.lane = np.where(moving, lane, s.lane)
            s.lane_offset = np.where(moving, off, s.lane_offset)
            s.on_road = np.where(moving, on_road, s.on_road)
            changed = moving & (np.abs(centre - self.lane_centre_y) > 2.0)
        else:
            s.lane, s.lane_offset, s.on_road = lane, off, on_road
            changed = np.abs(centre - self.lane_centre_y) > 2.0
        self.last_lane_change[changed] = self.time_s
        self.lane_centre_y = centre
        self.lane_heading = heading
        bg = s.active & self._bg_kind
        self.metrics.background_steps += int(np.count_nonzero(bg))
        self.metrics.offroad_steps += int(np.count_nonzero(bg & ~s.on_road))
        exited = bg & (s.x > self.lanes.road_end_x - 1.0)
        if exited.any():
            s.active[exited] = False
            gone = {int(r) for r in np.flatnonzero(exited)}
            self.road.vehicles = [v for v in self.road.vehicles if getattr(v, "_row", -1) not in gone]
        self.lead, self.lead_gap = traffic.leaders(s, self._leader_reach)

    def _lateral_speed(self, rows: np.ndarray | None = None) -> np.ndarray:
        """Speed across the lane (m/s, + = right) of every row, or of ``rows``."""
        s = self.state
        if rows is None:
            return s.speed * np.sin(s.heading - self.lane_heading)
        return s.speed[rows] * np.sin(s.heading[rows] - self.lane_heading[rows])

    def _sample_headways(self) -> None:
        s = self.state
        rows = (self._tae_kind & s.active & ~s.crashed).nonzero()[0]
        if not len(rows):
            return
        lead = self.lead[rows]
        has = lead >= 0
        rows, lead, gap = rows[has], lead[has], self.lead_gap[rows][has]
        front_gap = gap + s.length[lead]  # bumper gap + leader length = front-to-front
        v = s.speed[rows]
        hw = front_gap / np.maximum(v, 0.5)
        steady = (
            (v >= 3.0)
            & (hw < 6.0)
            & (np.abs(v - s.speed[lead]) <= 2.0)
            & (np.abs(s.accel[rows]) <= 1.5)
            & (np.abs(self._lateral_speed(rows)) < 0.3)
        )
        self.metrics.add_headways(hw[steady])

    def _check_collisions(self, kin: _FrameKinematics | None = None) -> None:
        s = self.state
        half = None if kin is None else kin.half_extents
        i, j = collisions.colliding_pairs(s.x, s.y, s.heading, s.length, s.width, s.active, half_extents=half)
        self._ego_touching = bool(len(i)) and bool(((i == 0) | (j == 0)).any())
        if not len(i):
            return
        cache: dict[str, np.ndarray] = {}

        def typed(a: int, b: int) -> tuple[str, int]:
            """Collision type and the row at fault (against an obstacle: the moving vehicle)."""
            if OBSTACLE in (s.kind[a], s.kind[b]):
                return "obstacle", (a if s.kind[b] == OBSTACLE else b)
            if not cache:
                cache["lat"] = self._lateral_speed()
                cache["recent"] = (self.time_s - self.last_lane_change) < RECENT_LANE_CHANGE_S
            return classify_collision(a, b, s.x, s.y, cache["lat"], cache["recent"], s.width)

        for a, b in zip(np.minimum(i, j).tolist(), np.maximum(i, j).tolist(), strict=True):
            if a == 0:
                if self.metrics.collision is None:
                    kind, fault = typed(0, b)
                    self.metrics.collision = {"partner": b, "type": kind, "at_fault": fault == 0, "time_s": self.time_s}
                self.vehicle.crashed = True
                s.crashed[b] = s.kind[b] != OBSTACLE
            elif (a, b) not in self.metrics.background_pairs:
                self.metrics.background_pairs.add((a, b))
                self.metrics.background_collision_types[typed(a, b)[0]] += 1
                for r in (a, b):
                    s.crashed[r] = s.kind[r] != OBSTACLE
        s.crashed[0] = self.vehicle.crashed

    def _ego_metrics(self, dt: float, kin: _FrameKinematics | None = None) -> None:
        s = self.state
        m = self.metrics
        kin = kin or _FrameKinematics(s)
        if self._ego_touching:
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
        m.frames += 1
        m.ego_distance_m += float(s.speed[0]) * dt
        m.ego_speed_sum += float(s.speed[0])
        if not s.on_road[0]:
            m.ego_offroad_steps += 1

    # --- gym API ----------------------------------------------------------------------------------------------
    def step(self, action) -> tuple[np.ndarray, float, bool, bool, dict]:
        if self.state is None:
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
        off = self.config["offroad_terminal"] and not bool(self.state.on_road[0])
        passed = self.SCENARIO == "merge" and float(ego.position[0]) > MERGE_END_X_M
        return bool(ego.crashed or off or passed)

    def _is_truncated(self) -> bool:
        return bool(self.time >= self.config["duration"] - 1e-9)

    def _step_info(self) -> dict:
        m = self.metrics
        col = m.collision or {}
        return {
            "speed": float(self.state.speed[0]),
            "crashed": bool(self.vehicle.crashed),
            "at_fault": bool(col.get("at_fault", False)),
            "collision_type": col.get("type"),
            "risky": m.risky,
            "min_distance": float(m.min_distance),
            "min_ttc": float(m.min_ttc),
            "background_collisions": len(m.background_pairs),
            "time_s": self.time_s,
        }

    def episode_metrics(self) -> dict:
        """The episode's metrics so far (the final step's ``info['episode_metrics']``)."""
        out = self.metrics.summary(self.behaviors, np.arange(self.state.n))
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
        if self.config["show_plans"] and self.state is not None:
            self._draw_plans()
        if not self.viewer.offscreen:
            self.viewer.handle_events()
        if self.render_mode == "rgb_array":
            return self.viewer.get_image()
        return None

    def _draw_plans(self) -> None:
        import pygame

        surface = self.viewer.sim_surface
        s = self.state
        for obj, r in zip(self.bg_objects, self.bg_rows, strict=True):
            if not (s.active[r] and s.plan_ok[r]):
                continue
            pts = [surface.vec2pix(p) for p in s.plan[r, ::3]]
            pygame.draw.lines(surface, obj.color or (200, 200, 200), False, pts, 2)
        if not self.viewer.offscreen:
            self.viewer.screen.blit(surface, (0, 0))

    # --- pickling -------------------------------------------------------------------------------------------------
    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for k in ("viewer", "_record_video_wrapper", "model", "policy"):
            state[k] = None
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.model, self.model_metadata = load_model(self.config["checkpoint"])
        key = (self.SCENARIO, self.config["lanes_count"], float(self.config["duration"]))
        if self.road is not None:
            _, _, self.policy = _road_assets(
                key, lambda: self.road.network, self.model, self.config["inference_backend"]
            )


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
    TAE's log-normal prior (divided by ``vehicles_density``); the ego starts at ``ego_spawn_fraction`` of its lane's
    queue at 25 m/s. Histories start as constant-velocity extrapolations.

    ## Episode End
    Terminated when the ego crashes or, with ``offroad_terminal`` (default True), leaves the road. Truncated at
    ``duration`` seconds (40).

    ## Arguments
    ``gym.make("TAE-Stress-v0", config={...}, render_mode=None | "rgb_array" | "human")``. highway-env keys:
    observation, action, simulation_frequency (10 Hz, a multiple of 10), policy_frequency (1 Hz), duration,
    lanes_count (4), vehicles_count (50), vehicles_density, initial_lane_id, collision_reward, right_lane_reward,
    high_speed_reward, lane_change_reward, reward_speed_range, normalize_reward, offroad_terminal, screen_width,
    screen_height, centering_position, scaling, show_trajectories, render_agent, real_time_rendering. Own keys:
    ``behavior`` (a program name or ``{"program": "sample" | "encode" | "sweep" | "fixed", "offset": sigma (sweep),
    "intention": None | "keep" | "left" | "right" (sweep), "values": [{"headway_s" or "aggressiveness",
    "intention"}, ...] (fixed, nearest to the ego first), "affected": "all" | k, "shift": sigma (sample)}``;
    override per episode with ``reset(options={"behavior": ...})``), checkpoint, replan_interval, idm_share,
    ego_vehicle_type, ego_spawn_fraction, collision_penalty, risky_distance (0.5 m), gap_acceptance
    (``{"fraction": 0.3, "min_gap_m": 4.0, "horizon_s": 1.0, "imposed_decel_mps2": 1.0, "decel_exponent": 4.0}``:
    a lane change waits for front and rear bumper gaps of at least ``max(min_gap_m, fraction * tau * v)`` in which
    neither the new follower nor the changer itself, closing for ``horizon_s`` seconds before braking, has to brake
    harder than ``imposed_decel_mps2 * (tau_median / tau) ** decel_exponent`` m/s^2 (MOBIL's safety criterion, bolder
    for aggressive drivers: 1 m/s^2 at the median headway, 5.8 at 0.645 times it); a change whose gap closes before it
    reaches the lane boundary is given up; ``imposed_decel_mps2 = 0`` uses the gaps projected over ``horizon_s``
    at the present speeds instead), reaction_time_s (0 s: a TAE driver who needs emergency braking brakes that many
    seconds after the danger began; the danger ends when the braking needed falls under half the 3 m/s^2 level),
    show_plans, torch_threads (torch and BLAS threads, 1), inference_backend (``"cpu"``: TAE's compiled CPU twin;
    ``"torchscript"`` or ``"eager"``: the torch module; the same plans to float32 rounding). Unknown keys and bad
    values raise ``ValueError``.

    Programs: ``sample`` draws each vehicle's aggressiveness from the prior and its intention from the training
    data's class frequencies (with ``shift`` s, the background draws come from N(-s, 1) instead of the prior
    N(0, 1) of the score u, a proposal s sigma more aggressive for importance sampling;
    ``info["log_likelihood_ratio"]`` at reset and in ``episode_metrics`` is ln p/q of the episode's draws);
    ``encode`` keeps TAE's most likely values (encoded at reset; intentions re-encoded at every replan); ``sweep``
    adds ``offset`` sigma to the encoded aggressiveness and optionally forces an intention; ``fixed`` sets explicit
    values. Commanded lane changes end (back to keep) when done; infeasible ones (no lane on that side) become keep
    and are counted. Vehicles whose lane ends change toward the continuing lane.

    Every step's ``info`` has ``crashed``, ``risky``, ``min_distance`` (m), ``min_ttc`` (s), ``at_fault``,
    ``collision_type`` and ``background_collisions`` so far; the reset info has ``behaviors`` (per vehicle), and
    the final step's info ``episode_metrics`` (see :mod:`tae_env.metrics` for the rules).

    ## Version History
    * v0: initial version (bundled TAE ``generators/data/tae_default.safetensors``). TAE's inference moved to the
      ``cpu`` backend by default within v0: the same plans to float32 rounding, and the same outcome in every
      episode of the benchmark sweeps (``inference_backend="torchscript"`` runs the torch module as before).
      Collision fault within v0: an offset collision in which neither vehicle drifts toward the other now blames
      the rear vehicle (before: the first of the pair's rows).
      Package 0.2.0 bundles a retrained TAE (sha256 ``db6be3c1...``), so its traffic differs from 0.1.0's; results
      of 0.1.0 are rerun with ``config={"checkpoint": str(generators.model_store.previous_checkpoint_path("0.1.0"))}``.
      Package 0.3.0 bundles a TAE retrained with braking urgency in its rollout (sha256 ``37563401...``); results of
      0.2.0 are rerun with ``previous_checkpoint_path("0.2.0")`` in the same way.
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
        s = self.state
        scaled_speed = utils.lmap(self.vehicle.speed, self.config["reward_speed_range"], [0, 1])
        merge_lane = self.lanes.index.index(("b", "c", 2))
        on_merge = (s.kind == TAE) & s.active & (s.lane == merge_lane)
        merging = float(np.sum((s.target_speed[on_merge] - s.speed[on_merge]) / s.target_speed[on_merge]))
        return {
            "collision_reward": float(self.vehicle.crashed),
            "right_lane_reward": float(self.vehicle.lane_index[2]),
            "high_speed_reward": float(scaled_speed),
            "lane_change_reward": float(action in (0, 2)) if np.ndim(action) == 0 else 0.0,
            "merging_speed_reward": merging,
        }
