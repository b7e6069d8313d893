"""Ego policies behind one small interface, usable in TAE-Stress envs and in plain highway-env envs.

An :class:`EgoPolicy` is told when an episode starts (``reset(env)``, after ``env.reset``) and maps each
observation to an action (``act(obs, env)``). Implementations:

- :class:`IDMMobilPolicy`: highway-env's IDM+MOBIL model drives the ego (the ego vehicle is replaced by
  ``IDMVehicle.create_from(ego)`` at reset; the actions it returns are ignored by that vehicle);
- :class:`KeepLanePolicy`: keep the lane at the present speed (the IDLE meta-action every step);
- :class:`BehaviorAwarePolicy`: predicts the neighbours with TAE (intention probabilities, aggressiveness and
  trajectories) and picks the meta-action whose predicted future keeps the largest safety margin;
- :class:`SB3Policy`: a saved stable-baselines3 model.

    >>> policy = make_policy("idm")          # or "keep-lane", "behavior-aware", or a path to an SB3 .zip
    >>> obs, info = env.reset(seed=0); policy.reset(env)
    >>> obs, reward, terminated, truncated, info = env.step(policy.act(obs, env))
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

#: DiscreteMetaAction indices of highway-env.
LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = 0, 1, 2, 3, 4
META_ACTIONS = (LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER)
POLICY_NAMES = ("idm", "keep-lane", "behavior-aware")


class EgoPolicy:
    """An ego driver: ``reset(env)`` after every ``env.reset``, then ``act(obs, env)`` each step."""

    name = "policy"

    def reset(self, env) -> None:
        """Prepare for a new episode of ``env`` (already reset)."""

    def act(self, obs: np.ndarray, env) -> Any:
        """The action for this step."""
        raise NotImplementedError


def _unwrapped(env):
    return getattr(env, "unwrapped", env)


class IDMMobilPolicy(EgoPolicy):
    """highway-env's IDM (longitudinal) + MOBIL (lane changes) model as the ego."""

    name = "idm"

    def reset(self, env) -> None:
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.graphics import VehicleGraphics

        base = _unwrapped(env)
        ego = base.vehicle
        if isinstance(ego, IDMVehicle):
            return
        idm = IDMVehicle.create_from(ego)
        idm.color = VehicleGraphics.EGO_COLOR
        road = base.road
        road.vehicles[road.vehicles.index(ego)] = idm
        base.controlled_vehicles[base.controlled_vehicles.index(ego)] = idm
        for owner in (getattr(base, "action_type", None), getattr(base, "observation_type", None)):
            for attr in ("controlled_vehicle", "observer_vehicle"):
                if owner is not None and getattr(owner, attr, None) is ego:
                    setattr(owner, attr, idm)

    def act(self, obs: np.ndarray, env) -> Any:
        return _idle_like(env)


class KeepLanePolicy(EgoPolicy):
    """Keep the lane at the present speed: IDLE every step (does not brake for leaders)."""

    name = "keep-lane"

    def act(self, obs: np.ndarray, env) -> Any:
        return _idle_like(env)


def _idle_like(env) -> Any:
    """IDLE for discrete meta actions, zero acceleration and steering for continuous ones."""
    space = _unwrapped(env).action_space
    if hasattr(space, "n"):
        return IDLE
    return np.zeros(space.shape, dtype=space.dtype)


class SB3Policy(EgoPolicy):
    """A stable-baselines3 model (PPO or DQN ``.zip``), acting deterministically."""

    def __init__(self, path: str | Path) -> None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"no SB3 model at {path}; pass a .zip written by `tae-stress train-agent`")
        from stable_baselines3 import DQN, PPO

        errors = []
        for cls in (PPO, DQN):
            try:
                self.model = cls.load(str(path), device="cpu")
                break
            except Exception as exc:  # noqa: BLE001 - try the next algorithm, report all at the end
                errors.append(f"{cls.__name__}: {exc}")
        else:
            raise ValueError(f"{path} is not a PPO or DQN model ({'; '.join(errors)})")
        self.name = f"sb3:{path.name}"

    def act(self, obs: np.ndarray, env) -> Any:
        action, _ = self.model.predict(obs, deterministic=True)
        return int(action) if np.ndim(action) == 0 else action


class BehaviorAwarePolicy(EgoPolicy):
    """Pick the meta-action whose predicted 3 s future keeps the largest safety margin to the neighbours.

    Neighbours are predicted with TAE in TAE-Stress envs (the env's own batched encoder: most-likely trajectory,
    plus, for a neighbour whose predicted probability of changing toward a lane is at least
    ``CHANGE_PROBABILITY``, the trajectory of that lane change), and at constant velocity in other envs. The ego's
    future for each meta-action is its lane-centre target and target speed reached with highway-env's controller
    time constants. The margin is the smallest gap between predicted outlines (approximated by the centre distance
    minus half lengths along x and half widths across) over the horizon; an action is safe when its margin is at
    least ``SAFE_MARGIN_M``. Among safe actions the fastest is taken (ties: keep the lane); if none is safe, the
    one with the largest margin.
    """

    name = "behavior-aware"
    HORIZON_S = 3.0
    DT_S = 0.1
    SAFE_MARGIN_M = 4.0
    CHANGE_PROBABILITY = 0.2
    SPEED_TIME_CONSTANT_S = 1.5  # how fast the ego's speed approaches its target (highway-env's speed control)
    LANE_TIME_CONSTANT_S = 1.0

    def act(self, obs: np.ndarray, env) -> Any:
        base = _unwrapped(env)
        if not hasattr(base.action_space, "n"):
            raise ValueError("the behavior-aware policy drives DiscreteMetaAction egos; use that action type")
        ego = base.vehicle
        others = self._predict_others(base)  # [M, T, 2] positions, [M, 2] sizes
        best_safe, best_any = None, None
        for action in self._candidate_actions(base):
            path = self._ego_future(base, ego, action)
            margin = self._margin(path, (ego.LENGTH, ego.WIDTH), *others)
            speed_rank = {FASTER: 2, IDLE: 1, LANE_LEFT: 1, LANE_RIGHT: 1, SLOWER: 0}[action]
            key = (speed_rank, action == IDLE, margin)
            if margin >= self.SAFE_MARGIN_M and (best_safe is None or key > best_safe[0]):
                best_safe = (key, action)
            if best_any is None or margin > best_any[0]:
                best_any = (margin, action)
        return best_safe[1] if best_safe is not None else best_any[1]

    # --- helpers -------------------------------------------------------------------------------------------
    def _candidate_actions(self, base) -> list[int]:
        getter = getattr(base.action_type, "get_available_actions", None)
        available = set(getter()) if getter is not None else set(META_ACTIONS)
        return [a for a in META_ACTIONS if a in available]

    def _ego_future(self, base, ego, action: int) -> np.ndarray:
        """[T, 2] predicted ego positions (m) under ``action``."""
        steps = int(round(self.HORIZON_S / self.DT_S))
        t = np.arange(1, steps + 1) * self.DT_S
        lane_index = ego.lane_index
        network = base.road.network
        lane_id = lane_index[2]
        if action == LANE_LEFT:
            lane_id -= 1
        elif action == LANE_RIGHT:
            lane_id += 1
        lanes = network.graph[lane_index[0]][lane_index[1]]
        lane_id = int(np.clip(lane_id, 0, len(lanes) - 1))
        target_lane = lanes[lane_id]
        speeds = list(getattr(ego, "target_speeds", [20.0, 25.0, 30.0]))
        index = int(np.argmin(np.abs(np.asarray(speeds) - getattr(ego, "target_speed", ego.speed))))
        if action == FASTER:
            index = min(index + 1, len(speeds) - 1)
        elif action == SLOWER:
            index = max(index - 1, 0)
        v_target = speeds[index]
        tc = self.SPEED_TIME_CONSTANT_S
        # speed relaxes exponentially to the target; dx is its integral over time
        dx = v_target * t + (ego.speed - v_target) * tc * (1.0 - np.exp(-t / tc))
        s0, _ = target_lane.local_coordinates(ego.position)
        y_target = target_lane.position(s0, 0.0)[1]
        y = y_target + (ego.position[1] - y_target) * np.exp(-t / self.LANE_TIME_CONSTANT_S)
        return np.stack([ego.position[0] + dx, y], axis=1)

    def _predict_others(self, base) -> tuple[np.ndarray, np.ndarray]:
        """Predicted neighbour trajectories [M, T, 2] (m) and sizes [M, 2] (length, width)."""
        steps = int(round(self.HORIZON_S / self.DT_S))
        t = np.arange(1, steps + 1) * self.DT_S
        state = getattr(base, "state", None)
        if state is not None and hasattr(base, "policy"):  # a TAE-Stress env: TAE predictions
            return self._tae_predictions(base, steps)
        ego = base.vehicle
        trajs, sizes = [], []
        for v in base.road.vehicles:
            if v is ego or np.linalg.norm(v.position - ego.position) > 120.0:
                continue
            trajs.append(v.position[None, :] + v.velocity[None, :] * t[:, None])
            sizes.append((v.LENGTH, v.WIDTH))
        if not trajs:
            return np.zeros((0, steps, 2)), np.zeros((0, 2))
        return np.asarray(trajs), np.asarray(sizes)

    def _tae_predictions(self, base, steps: int) -> tuple[np.ndarray, np.ndarray]:
        s = base.state
        rows = np.flatnonzero(s.active & (np.arange(s.n) > 0) & (np.hypot(s.x - s.x[0], s.y - s.y[0]) < 120.0))
        if not len(rows):
            return np.zeros((0, steps, 2)), np.zeros((0, 2))
        moving = rows[s.kind[rows] != 3]
        trajs = [np.repeat(np.stack([s.x[rows], s.y[rows]], 1)[:, None, :], steps, axis=1)]  # static fallback
        sizes = [np.stack([s.length[rows], s.width[rows]], 1)]
        if len(moving):
            states, mask = base.history.ordered()
            sz = np.stack([s.length, s.width], 1)
            ctx = base.policy.encode(states, mask, sz, moving)
            keep = base.policy.decode(ctx, np.full(len(moving), np.nan), np.zeros(len(moving), dtype=np.int64))
            trajs[0][np.searchsorted(rows, moving)] = keep["plan"][:, :steps]
            probs = ctx["window_intention_probs"]
            for k in (1, 2):
                likely = probs[:, k] >= self.CHANGE_PROBABILITY
                if likely.any():
                    n = int(likely.sum())
                    sub = base.policy.select_context(ctx, likely)
                    out = base.policy.decode(sub, np.full(n, np.nan), np.full(n, k, dtype=np.int64))
                    trajs.append(out["plan"][:, :steps])
                    sizes.append(np.stack([s.length[moving[likely]], s.width[moving[likely]]], 1))
        return np.concatenate(trajs), np.concatenate(sizes)

    @staticmethod
    def _margin(path: np.ndarray, ego_size: tuple, others: np.ndarray, sizes: np.ndarray) -> float:
        """Smallest predicted gap (m) between the ego's path [T, 2] and the others [M, T, 2]."""
        if len(others) == 0:
            return float("inf")
        dx = np.abs(others[:, :, 0] - path[None, :, 0]) - 0.5 * (sizes[:, None, 0] + ego_size[0])
        dy = np.abs(others[:, :, 1] - path[None, :, 1]) - 0.5 * (sizes[:, None, 1] + ego_size[1])
        gap = np.hypot(np.maximum(dx, 0.0), np.maximum(dy, 0.0))
        return float(gap.min())


def make_policy(name_or_path: str) -> EgoPolicy:
    """An ego policy by name (``idm``, ``keep-lane``, ``behavior-aware``) or from an SB3 ``.zip`` path."""
    if name_or_path == "idm":
        return IDMMobilPolicy()
    if name_or_path == "keep-lane":
        return KeepLanePolicy()
    if name_or_path == "behavior-aware":
        return BehaviorAwarePolicy()
    if name_or_path.endswith(".zip") or Path(name_or_path).is_file():
        return SB3Policy(name_or_path)
    raise ValueError(f"unknown policy {name_or_path!r}; use one of {POLICY_NAMES} or the path of an SB3 .zip model")
