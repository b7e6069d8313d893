"""Fast Kinematics observation built from the arrays (highway-env's semantics, no pandas in the step).

Same layout as highway-env's ``KinematicObservation``: row 0 is the ego (absolute values), the next rows are the
nearest vehicles within 200 m (relative to the ego unless ``absolute``), sorted by distance, zero-padded; features are
mapped from ``features_range`` to [-1, 1] and clipped. The space is a bounded ``Box``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from generators.errors import BadInput
from tae_env.config import KINEMATIC_FEATURES
from tae_env.traffic import TrafficState

PERCEPTION_DISTANCE_M = 200.0
MAX_SPEED_MPS = 40.0
_OPTIONS = (
    "type",
    "features",
    "vehicles_count",
    "features_range",
    "absolute",
    "order",
    "normalize",
    "clip",
    "see_behind",
)


class FastKinematics:
    """Kinematics observation of row 0 of a :class:`TrafficState`.

    Args:
        config: highway-env's Kinematics options (``features``, ``vehicles_count``, ``features_range``,
            ``absolute``, ``order`` = "sorted", ``normalize``, ``clip``, ``see_behind``).
        lanes_count: lanes of the road, for the default y range (m).
    """

    def __init__(self, config: Mapping[str, Any], lanes_count: int, lane_width: float = 4.0) -> None:
        unknown = sorted(set(config) - set(_OPTIONS))
        if unknown:
            raise BadInput(f"unsupported Kinematics observation options {unknown}; allowed: {sorted(_OPTIONS)}")
        self.features = list(config.get("features", ["presence", "x", "y", "vx", "vy"]))
        bad = [f for f in self.features if f not in KINEMATIC_FEATURES]
        if bad:
            raise BadInput(f"unsupported Kinematics features {bad}; allowed: {list(KINEMATIC_FEATURES)}")
        self.count = int(config.get("vehicles_count", 5))
        if self.count < 1:
            raise BadInput(f"observation vehicles_count must be >= 1, got {self.count}")
        self.absolute = bool(config.get("absolute", False))
        if config.get("order", "sorted") != "sorted":
            raise BadInput(f"observation order {config.get('order')!r} is not supported; use 'sorted'")
        self.normalize = bool(config.get("normalize", True))
        self.clip = bool(config.get("clip", True))
        self.see_behind = bool(config.get("see_behind", False))
        rng = {
            "x": [-5.0 * MAX_SPEED_MPS, 5.0 * MAX_SPEED_MPS],
            "y": [-lane_width * lanes_count, lane_width * lanes_count],
            "vx": [-2.0 * MAX_SPEED_MPS, 2.0 * MAX_SPEED_MPS],
            "vy": [-2.0 * MAX_SPEED_MPS, 2.0 * MAX_SPEED_MPS],
        }
        rng.update({k: list(v) for k, v in dict(config.get("features_range") or {}).items()})
        self.range = rng
        if not (self.normalize and self.clip):
            raise BadInput("the Kinematics observation needs normalize=True and clip=True for a bounded Box space")

    def space(self) -> spaces.Box:
        """Box(-1, 1, (vehicles_count, features)) float32."""
        return spaces.Box(low=-1.0, high=1.0, shape=(self.count, len(self.features)), dtype=np.float32)

    def observe(self, s: TrafficState) -> np.ndarray:
        """[vehicles_count, features] float32 observation of row 0."""
        cols = {
            "presence": lambda: np.ones(s.n),
            "x": lambda: s.x,
            "y": lambda: s.y,
            "vx": lambda: s.vx,
            "vy": lambda: s.vy,
            "heading": lambda: s.heading,
            "cos_h": lambda: np.cos(s.heading),
            "sin_h": lambda: np.sin(s.heading),
        }
        table = np.stack([cols[f]() for f in self.features], axis=1)  # [N, F]
        dist = np.hypot(s.x - s.x[0], s.y - s.y[0])
        ok = s.active & (dist < PERCEPTION_DISTANCE_M)
        ok[0] = False
        if not self.see_behind:
            ok &= (s.x - s.x[0]) > -2.0 * s.length[0]
        rows = ok.nonzero()[0]
        rows = rows[np.argsort(dist[rows], kind="stable")][: self.count - 1]
        others = table[rows].copy()
        if not self.absolute:
            for k, f in enumerate(self.features):
                if f in ("x", "y", "vx", "vy"):
                    others[:, k] -= table[0, k]
        obs = np.zeros((self.count, len(self.features)))
        obs[0] = table[0]
        obs[1 : 1 + len(rows)] = others
        for k, f in enumerate(self.features):
            if f in self.range:
                lo, hi = self.range[f]
                obs[: 1 + len(rows), k] = np.clip(-1.0 + 2.0 * (obs[: 1 + len(rows), k] - lo) / (hi - lo), -1.0, 1.0)
        return np.clip(obs, -1.0, 1.0).astype(np.float32)


class FastObservationType:
    """highway-env ``ObservationType`` adapter over :class:`FastKinematics` for an env with a ``traffic`` state."""

    def __init__(self, env, config: Mapping[str, Any]) -> None:
        self.env = env
        self.builder = FastKinematics(config, env.config["lanes_count"])

    def space(self) -> spaces.Box:
        """The observation space (a bounded ``Box``)."""
        return self.builder.space()

    def observe(self) -> np.ndarray:
        """The observation of the env's current traffic (zeros before the first reset)."""
        state = self.env.traffic
        if state is None:
            return np.zeros(self.space().shape, dtype=np.float32)
        return self.builder.observe(state)
