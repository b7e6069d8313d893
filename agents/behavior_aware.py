"""The behavior-aware planner: TAE predicts the neighbours, a meta-action is chosen by its predicted safety margin,
and an IDM car-following layer executes it.

Two layers, as in a typical driving stack:

- **Decision** (every policy step): the neighbours' next 3 s come from TAE in TAE-Stress envs (the env's own batched
  encoder and decoder, from each neighbour's 2 s history: its lane-keeping trajectory with its encoded aggressiveness,
  plus the lane change of any neighbour whose predicted probability of one is at least ``CHANGE_PROBABILITY``), and
  at constant velocity in other envs. For each available meta-action the ego's own future is rolled out with the
  execution layer's model: the lateral move to the action's target lane (slower at low speed) and IDM
  car-following behind whichever predicted vehicle is ahead in the ego's path at each step (so predicted cut-ins
  are braked for). An action is
  *safe* when no neighbour comes within ``SAFE_MARGIN_M`` along the lane and ``SAFE_SIDE_GAP_M`` across it at
  the same time (predicted outlines, over the horizon).
- **Execution** (every simulation frame): :class:`PlannedVehicle`, highway-env's IDM vehicle with its own lane
  changes (MOBIL) switched off; LANE_LEFT / LANE_RIGHT set its target lane and FASTER / SLOWER its desired speed
  (one step of the action type's ``target_speeds``), while IDM brakes for the actual leader in the lanes it occupies.

Choice: among safe actions that keep the lane, the one with the most predicted progress (FASTER only if it gains at
least ``SPEED_GAIN_M``); a lane change instead when it is safe, needs no braking harder than
``LANE_CHANGE_MAX_BRAKING_MPS2`` (MOBIL's safe deceleration) or than keeping the lane does, and gains at least
``LANE_CHANGE_GAIN_M`` more; if no
lane-keeping action is safe, a safe lane change; if nothing is safe, the action that stays in (or returns to) the
lane the ego occupies with the largest margin (ties: the latest predicted loss of the margin, then the lower speed).
A lane change is only begun into a future predicted safe, since the vehicle changing lanes is the one at fault.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

from agents.ego_policy import (
    FASTER,
    IDLE,
    LANE_LEFT,
    LANE_RIGHT,
    META_ACTIONS,
    SLOWER,
    EgoPolicy,
    replace_ego,
    unwrapped,
)
from generators.errors import BadInput


class PlannedVehicle(IDMVehicle):
    """IDM car-following with lane changes and desired speed commanded by meta-actions (no MOBIL).

    ``act("LANE_LEFT" | "LANE_RIGHT")`` sets the target lane (if reachable), ``act("FASTER" | "SLOWER")`` moves the
    desired speed one step along ``target_speeds`` (m/s); any other action (``"IDLE"``, None, a dict) only drives.
    """

    def __init__(self, *args, target_speeds=None, **kwargs) -> None:
        kwargs["enable_lane_change"] = False
        super().__init__(*args, **kwargs)
        self.target_speeds = np.asarray(target_speeds if target_speeds is not None else [20.0, 25.0, 30.0], float)
        self.speed_index = int(np.argmin(np.abs(self.target_speeds - self.target_speed)))
        self.target_speed = float(self.target_speeds[self.speed_index])

    @classmethod
    def create_from(cls, vehicle, target_speeds=None) -> PlannedVehicle:
        """A planned vehicle in ``vehicle``'s dynamic state (its target speeds unless given)."""
        speeds = target_speeds if target_speeds is not None else getattr(vehicle, "target_speeds", None)
        return cls(
            vehicle.road,
            vehicle.position,
            heading=vehicle.heading,
            speed=vehicle.speed,
            target_lane_index=vehicle.target_lane_index,
            target_speed=vehicle.target_speed,
            route=vehicle.route,
            target_speeds=speeds,
        )

    def act(self, action: Any = None) -> None:
        if isinstance(action, str):
            if action in ("FASTER", "SLOWER"):
                step = 1 if action == "FASTER" else -1
                self.speed_index = int(np.clip(self.speed_index + step, 0, len(self.target_speeds) - 1))
                self.target_speed = float(self.target_speeds[self.speed_index])
            elif action in ("LANE_LEFT", "LANE_RIGHT"):
                self.target_lane_index = self.lane_after(action)
        super().act()

    def lane_after(self, action: str) -> tuple:
        """The target lane index after meta-action ``action`` (the neighbouring lane for ``"LANE_LEFT"`` /
        ``"LANE_RIGHT"`` if it exists and is reachable, else the present target)."""
        if action not in ("LANE_LEFT", "LANE_RIGHT"):
            return self.target_lane_index
        start, end, lane_id = self.target_lane_index
        lanes = len(self.road.network.graph[start][end])
        lane_id = int(np.clip(lane_id + (1 if action == "LANE_RIGHT" else -1), 0, lanes - 1))
        target = (start, end, lane_id)
        return target if self.road.network.get_lane(target).is_reachable_from(self.position) else self.target_lane_index

    def step(self, dt: float) -> None:
        """Advance ``dt`` seconds; IDM's braking stops the vehicle but never reverses it (highway-env's vehicles
        may roll back to -40 m/s)."""
        if isinstance(self.action, dict) and "acceleration" in self.action:
            self.action["acceleration"] = max(float(self.action["acceleration"]), -max(self.speed, 0.0) / dt)
        super().step(dt)


class BehaviorAwarePolicy(EgoPolicy):
    """TAE-predicted neighbours, meta-actions chosen by predicted safety margin, IDM execution (module docstring).

    At ``reset`` the env's ego is replaced by a :class:`PlannedVehicle` in the same state (as the ``idm`` policy
    replaces it by highway-env's IDM vehicle); ``act`` returns DiscreteMetaAction indices.
    """

    name = "behavior-aware"
    HORIZON_S = 3.0
    DT_S = 0.1
    SAFE_MARGIN_M = 4.0  # bumper gap along the lane an action's predicted future must keep
    SAFE_SIDE_GAP_M = 1.0  # side gap that counts as clear (lane centres are 4 m apart, vehicles 2 m wide)
    CHANGE_PROBABILITY = 0.2
    LANE_TIME_CONSTANT_S = 0.8  # how fast the ego's lateral offset to its target lane decays (highway-env's
    # lateral and heading time constants, 0.6 s + 0.2 s) ...
    MAX_LATERAL_SPEED_SHARE = np.sin(np.pi / 4)  # ... at a lateral speed of at most this share of its speed
    LANE_CHANGE_GAIN_M = 3.0  # predicted progress over the horizon a lane change must add
    LANE_CHANGE_MAX_BRAKING_MPS2 = 2.0  # a lane change must not need harder braking (MOBIL's b_safe)
    SPEED_GAIN_M = 0.5  # predicted progress FASTER must add over IDLE
    PATH_HALF_WIDTH_SLACK_M = 0.5  # a neighbour is in the ego's path when |dy| < mean width + this

    def reset(self, env) -> None:
        base = unwrapped(env)
        ego = base.vehicle
        if isinstance(ego, PlannedVehicle):
            return
        speeds = getattr(getattr(base, "action_type", None), "target_speeds", None)
        planned = PlannedVehicle.create_from(ego, target_speeds=speeds)
        planned.color = getattr(ego, "color", None)
        replace_ego(base, planned)

    def act(self, obs: np.ndarray, env) -> Any:
        base = unwrapped(env)
        if not hasattr(base.action_space, "n"):
            raise BadInput("the behavior-aware policy drives DiscreteMetaAction egos; use that action type")
        a = self.assess(env)
        return self._choose(base.vehicle, a["actions"], a["margin"], a["progress"], a["unsafe_after"], a["braking"])

    def assess(self, env) -> dict:
        """Each available meta-action's predicted future: ``actions`` (indices), ``paths`` [A, T, 2] ego positions
        (m), ``margin`` [A] smallest predicted gap (m, see :meth:`_gaps`), ``unsafe_after`` [A] time (s) until the
        gap first falls under ``SAFE_MARGIN_M`` (the horizon if never), ``progress`` [A] (m along x) and
        ``braking`` [A] hardest braking (m/s^2)."""
        base = unwrapped(env)
        if not isinstance(base.vehicle, PlannedVehicle):
            self.reset(env)
        ego = base.vehicle
        now, others, sizes = self._predict_others(base)
        actions = self._candidate_actions(base)
        futures = [self._ego_future(base, ego, a, now, others, sizes) for a in actions]
        paths = np.stack([f[0] for f in futures])
        gaps = self._gaps(paths, (ego.LENGTH, ego.WIDTH), others, sizes)  # [A, T]
        unsafe = gaps < self.SAFE_MARGIN_M
        return {
            "actions": actions,
            "paths": paths,
            "margin": gaps.min(axis=1),
            "unsafe_after": np.where(unsafe.any(axis=1), unsafe.argmax(axis=1), gaps.shape[1]) * self.DT_S,
            "progress": paths[:, -1, 0] - ego.position[0],
            "braking": np.array([f[1] for f in futures]),
        }

    # --- decision -----------------------------------------------------------------------------------------
    def _choose(
        self,
        ego,
        actions: list[int],
        margins: np.ndarray,
        progress: np.ndarray,
        unsafe_after: np.ndarray,
        braking: np.ndarray,
    ) -> int:
        """The meta-action to take, from each candidate's predicted margin (m), progress (m), time (s) until its gap
        first falls under ``SAFE_MARGIN_M`` and hardest braking (m/s^2)."""
        safe = margins >= self.SAFE_MARGIN_M
        keep = [i for i, a in enumerate(actions) if a in (IDLE, FASTER, SLOWER)]
        change = [i for i, a in enumerate(actions) if a in (LANE_LEFT, LANE_RIGHT)]
        best_keep = None
        for i in keep:  # candidates come as IDLE, FASTER, SLOWER
            if not safe[i]:
                continue
            if best_keep is None:
                best_keep = i
            elif actions[i] == FASTER and progress[i] >= progress[best_keep] + self.SPEED_GAIN_M:
                best_keep = i
            elif actions[i] == SLOWER and actions[best_keep] != IDLE and progress[i] > progress[best_keep]:
                best_keep = i
        # a lane change must not need braking harder than MOBIL's safe limit, unless staying needs as hard
        limit = max([self.LANE_CHANGE_MAX_BRAKING_MPS2, *(braking[i] for i in keep if actions[i] == IDLE)])
        safe_changes = [i for i in change if safe[i] and braking[i] <= limit]
        if safe_changes:
            best_change = max(safe_changes, key=lambda i: progress[i])
            floor = progress[best_keep] + self.LANE_CHANGE_GAIN_M if best_keep is not None else -np.inf
            if progress[best_change] >= floor:
                return actions[best_change]
        if best_keep is not None:
            return actions[best_keep]
        # nothing safe: stay in (or return to) the lane the ego occupies, with the largest margin, then the latest
        # predicted loss of the margin, then the lower speed
        staying = [i for i, a in enumerate(actions) if self._target_lane(ego, a) == ego.lane_index] or keep
        speed_rank = {SLOWER: 2, IDLE: 1, FASTER: 0, LANE_LEFT: 1, LANE_RIGHT: 1}
        return actions[max(staying, key=lambda i: (margins[i], unsafe_after[i], speed_rank[actions[i]]))]

    def _candidate_actions(self, base) -> list[int]:
        getter = getattr(base.action_type, "get_available_actions", None)
        available = set(getter()) if getter is not None else set(META_ACTIONS)
        return [a for a in (IDLE, FASTER, SLOWER, LANE_LEFT, LANE_RIGHT) if a in available]

    @staticmethod
    def _target_lane(ego: PlannedVehicle, action: int) -> tuple:
        """The lane index ``action`` (a DiscreteMetaAction index) would steer ``ego`` to."""
        return ego.lane_after({LANE_LEFT: "LANE_LEFT", LANE_RIGHT: "LANE_RIGHT"}.get(action, "IDLE"))

    # --- the ego's predicted future -----------------------------------------------------------------------
    def _ego_future(
        self, base, ego: PlannedVehicle, action: int, now: np.ndarray, others: np.ndarray, sizes: np.ndarray
    ) -> tuple[np.ndarray, float]:
        """[T, 2] predicted ego positions (m) under ``action`` and the hardest braking on the way (m/s^2, >= 0).

        The lateral move to the target lane: the offset decays with ``LANE_TIME_CONSTANT_S``, sideways at most
        ``MAX_LATERAL_SPEED_SHARE`` of the speed (highway-env's steering control). Along the lane: IDM behind the
        predicted vehicle ahead in the ego's path. ``now`` [M, 2] and ``others`` [M, T, 2] are the neighbours'
        positions, ``sizes`` [M, 2] their lengths and widths (m)."""
        steps = int(round(self.HORIZON_S / self.DT_S))
        dt = self.DT_S
        lane = base.road.network.get_lane(self._target_lane(ego, action))
        s0, _ = lane.local_coordinates(ego.position)
        y_target = float(lane.position(s0, 0.0)[1])
        index = ego.speed_index + (1 if action == FASTER else -1 if action == SLOWER else 0)
        v_desired = float(ego.target_speeds[int(np.clip(index, 0, len(ego.target_speeds) - 1))])
        if lane.speed_limit is not None:
            v_desired = min(v_desired, float(lane.speed_limit))
        a_max, b_comf = ego.COMFORT_ACC_MAX, -ego.COMFORT_ACC_MIN
        x, y, v = float(ego.position[0]), float(ego.position[1]), float(max(ego.speed, 0.0))
        prev_x = now[:, 0]
        half_width = 0.5 * (sizes[:, 1] + ego.WIDTH) + self.PATH_HALF_WIDTH_SLACK_M
        out = np.empty((steps, 2))
        hardest = 0.0
        for k in range(steps):
            lateral = min(abs(y_target - y) / self.LANE_TIME_CONSTANT_S, self.MAX_LATERAL_SPEED_SHARE * v)
            y += np.sign(y_target - y) * min(lateral * dt, abs(y_target - y))
            ox, oy = others[:, k, 0], others[:, k, 1]
            acc = a_max * (1.0 - (v / max(v_desired, 1e-3)) ** ego.DELTA)
            ahead = (ox > x) & (np.abs(oy - y) < half_width)
            if ahead.any():
                j = np.flatnonzero(ahead)[np.argmin(ox[ahead])]
                v_lead = (ox[j] - prev_x[j]) / dt
                d = max(ox[j] - x, 1e-3)  # centre to centre, as highway-env's IDM
                d_star = ego.DISTANCE_WANTED + v * ego.TIME_WANTED + v * (v - v_lead) / (2.0 * np.sqrt(a_max * b_comf))
                acc -= a_max * (d_star / d) ** 2
            acc = float(np.clip(acc, -ego.ACC_MAX, ego.ACC_MAX))
            hardest = max(hardest, -acc if v > 0.0 else 0.0)
            v = max(v + acc * dt, 0.0)
            x += v * dt
            out[k] = (x, y)
            prev_x = ox
        return out, hardest

    # --- the neighbours' predicted futures ----------------------------------------------------------------
    def _predict_others(self, base) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Neighbours within 120 m: positions now [M, 2], predicted [M, T, 2] (m) every ``DT_S``, sizes [M, 2]
        (length, width, m). A neighbour predicted to change lanes appears twice (keeping and changing)."""
        steps = int(round(self.HORIZON_S / self.DT_S))
        if getattr(base, "state", None) is not None and hasattr(base, "policy"):  # a TAE-Stress env: TAE
            return self._tae_predictions(base, steps)
        t = np.arange(1, steps + 1) * self.DT_S
        ego = base.vehicle
        near = [v for v in base.road.vehicles if v is not ego and np.linalg.norm(v.position - ego.position) <= 120.0]
        if not near:
            return np.zeros((0, 2)), np.zeros((0, steps, 2)), np.zeros((0, 2))
        now = np.asarray([v.position for v in near], dtype=float)
        vel = np.asarray([v.velocity for v in near], dtype=float)
        sizes = np.asarray([(v.LENGTH, v.WIDTH) for v in near], dtype=float)
        return now, now[:, None, :] + vel[:, None, :] * t[None, :, None], sizes

    def _tae_predictions(self, base, steps: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = base.traffic
        rows = np.flatnonzero(s.active & (np.arange(s.n) > 0) & (np.hypot(s.x - s.x[0], s.y - s.y[0]) < 120.0))
        if not len(rows):
            return np.zeros((0, 2)), np.zeros((0, steps, 2)), np.zeros((0, 2))
        now = [np.stack([s.x[rows], s.y[rows]], 1)]
        trajs = [np.repeat(now[0][:, None, :], steps, axis=1)]  # static until predicted (obstacles stay)
        sizes = [np.stack([s.length[rows], s.width[rows]], 1)]
        moving = rows[s.kind[rows] != 3]
        if len(moving):
            states, mask = base.history.ordered()
            sz = np.stack([s.length, s.width], 1)
            ctx = base.tae_policy.encode(states, mask, sz, moving)
            keep = base.tae_policy.decode(ctx, np.full(len(moving), np.nan), np.zeros(len(moving), dtype=np.int64))
            at = np.searchsorted(rows, moving)
            trajs[0][at] = np.where(keep["finite"][:, None, None], keep["plan"][:, :steps], trajs[0][at])
            probs = ctx["window_intention_probs"]
            for k in (1, 2):
                changing = probs[:, k] >= self.CHANGE_PROBABILITY
                if changing.any():
                    n = int(changing.sum())
                    sub = base.tae_policy.select_context(ctx, changing)
                    out = base.tae_policy.decode(sub, np.full(n, np.nan), np.full(n, k, dtype=np.int64))
                    ok = out["finite"]
                    if ok.any():
                        now.append(np.stack([s.x[moving[changing]], s.y[moving[changing]]], 1)[ok])
                        trajs.append(out["plan"][ok, :steps])
                        sizes.append(np.stack([s.length[moving[changing]], s.width[moving[changing]]], 1)[ok])
        return np.concatenate(now), np.concatenate(trajs), np.concatenate(sizes)

    def _gaps(self, paths: np.ndarray, ego_size: tuple, others: np.ndarray, sizes: np.ndarray) -> np.ndarray:
        """Smallest predicted gap (m) of each ego path [A, T, 2] to the others [M, T, 2] at each step -> [A, T] (inf
        where there are no others).

        Outlines are axis-aligned boxes of the vehicles' lengths and widths (headings stay small). The gap of a pair
        is the larger of its bumper gap along x and its side gap across, the latter scaled by ``SAFE_MARGIN_M /
        SAFE_SIDE_GAP_M``: a neighbour is too close when it is within ``SAFE_MARGIN_M`` along and within
        ``SAFE_SIDE_GAP_M`` across, so vehicles passing in adjacent lanes (2 m apart) are not."""
        if len(others) == 0:
            return np.full(paths.shape[:2], np.inf)
        dx = np.abs(others[None, :, :, 0] - paths[:, None, :, 0]) - 0.5 * (sizes[None, :, None, 0] + ego_size[0])
        dy = np.abs(others[None, :, :, 1] - paths[:, None, :, 1]) - 0.5 * (sizes[None, :, None, 1] + ego_size[1])
        side = np.maximum(dy, 0.0) * (self.SAFE_MARGIN_M / self.SAFE_SIDE_GAP_M)
        return np.maximum(np.maximum(dx, 0.0), side).min(axis=1)
