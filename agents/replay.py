"""The replay ego of the TAE paper's Table II: an ego that drives a logged trajectory without reacting.

For each episode seed the ego replays, frame by frame, the trajectory that highway-env's IDM+MOBIL ego
(:class:`agents.policies.IDMMobilPolicy`) drove in the *reference traffic*: the same env id, env config and seed with
the behavior program ``sample``. The TAE vehicles react to it; it does not react to them. Where the episode's
traffic is the reference traffic (``sample``, the same seed), the replayed episode equals the reference episode; any
other behavior program changes the traffic around the same ego track, and the risky and collision rates measure
what that change alone does (the paper's "ideal planner that exactly follows the reference trajectory"). In the
sweep (:mod:`benchmarks.sweep`) the setting the changes are measured against, offset 0, is the ``sweep`` program at
offset 0 (TAE's encoded most-likely behaviors), not ``sample``: its risky rate p0 is above 0 only because that
traffic differs from the reference traffic (in the reference traffic the replayed ego is risky exactly where the
IDM+MOBIL ego was).

- :class:`ReplayLog`: the reference ego's state per simulation frame (x, y in m, heading in rad, speed in m/s,
  acceleration in m/s^2 and steering in rad, [F + 1] each: frame 0 after the reset, frame k after k frames).
- :func:`reference_log`: the log of (env id, config, seed), recorded once by running the reference episode and kept
  in this process (and, with ``cache_dir``, in a ``.npz`` file there, so other processes and resumed sweeps reuse it).
- :class:`ReplayVehicle`: a highway-env vehicle whose ``step(dt)`` sets its state from the log by time: no dynamics,
  no reaction, actions ignored. After the log's last frame it keeps the last heading and speed; once it has crashed
  it brakes to a stop as every crashed highway-env vehicle does (the episode terminates as for any ego).
- :func:`install_replay_ego`: puts a :class:`ReplayVehicle` in the ego's place (:func:`agents.ego_policy.replace_ego`)
  after a reset; :class:`agents.policies.ReplayPolicy` (``make_policy("replay")``) does it at every reset.

    >>> policy = make_policy("replay")      # agents.policies.ReplayPolicy
    >>> obs, info = env.reset(seed=3, options={"behavior": {"program": "sweep", "offset": 1.5}})
    >>> policy.reset(env)       # runs (or reuses) the seed-3 reference episode, then replays its ego track
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle

from agents.ego_policy import EgoPolicy, replace_ego, unwrapped
from generators.errors import BadInput

__all__ = [
    "LOG_FIELDS",
    "REFERENCE_BEHAVIOR",
    "ReplayLog",
    "ReplayVehicle",
    "episode_identity",
    "install_replay_ego",
    "record_reference",
    "reference_key",
    "reference_log",
    "reference_path",
]

#: The behavior program of the reference traffic.
REFERENCE_BEHAVIOR = "sample"
#: The per-frame ego state a log holds (units: m, m, rad, m/s, m/s^2, rad).
LOG_FIELDS = ("x", "y", "heading", "speed", "acceleration", "steering")
#: Logs one process keeps (least recently used dropped first); a 40 s, 10 Hz log takes about 20 kB.
CACHED_LOGS = 4096
#: Tolerance (m, rad, m/s) of the check that the episode's ego starts where the reference ego started.
START_TOLERANCE = 1e-6

_LOGS: OrderedDict[tuple[str, int], ReplayLog] = OrderedDict()


@dataclass(frozen=True)
class ReplayLog:
    """The reference ego's state per simulation frame of ``dt`` seconds.

    Attributes:
        dt: simulation step (s).
        x, y, heading, speed, acceleration, steering: [F + 1] arrays (m, m, rad, m/s, m/s^2, rad); frame 0 is the
            state after the reset, frame k after k frames; acceleration and steering are the commands applied in
            frame k (0 at frame 0).
        crashed: whether the reference ego crashed (its log then ends with the braking of the crashed vehicle).
        wall_s: seconds the reference episode took to run.
    """

    dt: float
    x: np.ndarray
    y: np.ndarray
    heading: np.ndarray
    speed: np.ndarray
    acceleration: np.ndarray
    steering: np.ndarray
    crashed: bool
    wall_s: float

    @property
    def frames(self) -> int:
        """Number of simulated frames F (the arrays hold F + 1 states)."""
        return len(self.x) - 1

    def save(self, path: str | Path) -> None:
        """Write the log to ``path`` (``.npz``), atomically."""
        from generators.atomic_io import atomic_path

        arrays = {k: np.asarray(getattr(self, k), dtype=np.float64) for k in LOG_FIELDS}
        meta = np.asarray([self.dt, float(self.crashed), self.wall_s], dtype=np.float64)
        with atomic_path(Path(path), suffix=".npz") as tmp, open(tmp, "wb") as fh:
            np.savez(fh, meta=meta, **arrays)

    @classmethod
    def load(cls, path: str | Path) -> ReplayLog:
        """Read a log written by :meth:`save`."""
        with np.load(path, allow_pickle=False) as data:
            dt, crashed, wall_s = (float(v) for v in data["meta"])
            return cls(dt=dt, crashed=bool(crashed), wall_s=wall_s, **{k: data[k].copy() for k in LOG_FIELDS})


class ReplayVehicle(Vehicle):
    """A highway-env vehicle that sets its state from a :class:`ReplayLog` by time instead of integrating dynamics.

    ``step(dt)`` advances its clock by ``dt`` (which must be the log's step) and takes the logged state of that
    frame; ``act`` ignores every action. Past the log's end it goes on at the last logged heading and speed; once
    crashed it brakes to a stop with highway-env's dynamics.
    """

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0, log: ReplayLog | None = None) -> None:
        super().__init__(road, position, heading, speed)
        self.log = log
        self.frame = 0
        self.action = {"steering": 0.0, "acceleration": 0.0}

    @classmethod
    def from_log(cls, road, log: ReplayLog) -> ReplayVehicle:
        """A vehicle at the log's frame 0 on ``road``."""
        vehicle = cls(road, np.array([log.x[0], log.y[0]]), float(log.heading[0]), float(log.speed[0]), log=log)
        vehicle.color = VehicleGraphics.EGO_COLOR
        return vehicle

    def act(self, action: Any = None) -> None:
        """Actions are ignored: the vehicle drives its log."""

    def step(self, dt: float) -> None:
        """Take the state of the next logged frame (after the log: constant heading and speed; crashed: brake)."""
        log = self.log
        if log is None:
            raise RuntimeError("a ReplayVehicle needs a log to step; make it with ReplayVehicle.from_log")
        if not math.isclose(dt, log.dt, rel_tol=1e-9, abs_tol=1e-12):
            raise BadInput(f"the replay log was recorded at {log.dt} s per frame, not {dt} s; use the same config")
        self.frame += 1
        if self.crashed:
            super().step(dt)
            return
        if self.frame <= log.frames:
            k = self.frame
            self.position = np.array([log.x[k], log.y[k]], dtype=float)
            self.heading, self.speed = float(log.heading[k]), float(log.speed[k])
            self.action = {"steering": float(log.steering[k]), "acceleration": float(log.acceleration[k])}
        else:
            self.position = self.position + self.speed * dt * np.array([math.cos(self.heading), math.sin(self.heading)])
            self.action = {"steering": 0.0, "acceleration": 0.0}
        self.on_state_update()


class _RecordingIDMVehicle(IDMVehicle):
    """highway-env's IDM+MOBIL vehicle, unchanged, that appends its state to ``rows`` after every step."""

    rows: list[tuple[float, ...]]

    def record(self) -> None:
        a = self.action if isinstance(self.action, dict) else {}
        self.rows.append(
            (
                float(self.position[0]),
                float(self.position[1]),
                float(self.heading),
                float(self.speed),
                float(a.get("acceleration", 0.0)),
                float(a.get("steering", 0.0)),
            )
        )

    def step(self, dt: float) -> None:
        super().step(dt)
        self.record()


class _ReferenceEgo(EgoPolicy):
    """highway-env's IDM+MOBIL ego, made from the env's ego as :class:`agents.policies.IDMMobilPolicy` makes it
    (``IDMVehicle.create_from``), that records its state every frame; it is sent no action (the env then lets the
    ego's own model act in every frame, as the IDLE action an IDM ego ignores does)."""

    def reset(self, env) -> None:
        base = unwrapped(env)
        vehicle = _RecordingIDMVehicle.create_from(base.vehicle)
        vehicle.color = VehicleGraphics.EGO_COLOR
        vehicle.rows = []
        vehicle.record()
        replace_ego(base, vehicle)
        self.vehicle = vehicle

    def act(self, obs: np.ndarray, env) -> None:
        return None


def episode_identity(env) -> tuple[str, dict]:
    """(env id, env config) of a TAE-Stress env (its user-facing config keys, as validated); the reference traffic
    of an episode is this env and config with the ``sample`` behavior program and the episode's seed."""
    from tae_env import ENV_IDS
    from tae_env.config import default_config

    base = unwrapped(env)
    entry = f"{type(base).__module__}:{type(base).__name__}"
    ids = [k for k, v in ENV_IDS.items() if v == entry]
    if not ids or not hasattr(base, "SCENARIO"):
        raise BadInput(f"the replay ego needs a TAE-Stress env ({', '.join(ENV_IDS)}), not {type(base).__name__}")
    spec = getattr(base, "spec", None)
    env_id = spec.id if spec is not None and spec.id in ids else ids[0]
    return env_id, {k: base.config[k] for k in default_config(base.SCENARIO, base.VERSION)}


def _normalized(env_id: str, config: dict) -> dict:
    """The full validated config of ``env_id`` without the behavior program (the reference always uses ``sample``)."""
    from tae_env import ENV_IDS
    from tae_env.config import env_version, validate_config

    if env_id not in ENV_IDS:
        raise BadInput(f"the replay ego needs a TAE-Stress env ({', '.join(ENV_IDS)}), not {env_id!r}")
    cfg = validate_config(dict(config), "merge" if "Merge" in env_id else "highway", env_version(env_id))
    cfg.pop("behavior")
    return cfg


def reference_key(env_id: str, config: dict) -> str:
    """A 16-hex-digit key of the reference traffic of (``env_id``, ``config``): the env id, the validated config
    (behavior left out), the TAE checkpoint's sha256 and the package version."""
    from generators import __version__
    from tae_env.config import env_checkpoint_identity

    cfg = _normalized(env_id, config)
    ident = {
        "env": env_id,
        "config": cfg,
        "checkpoint_sha256": env_checkpoint_identity(env_id, cfg.get("checkpoint"))["sha256"],
        "package_version": __version__,
    }
    text = json.dumps(ident, sort_keys=True, default=repr)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def reference_path(cache_dir: str | Path, env_id: str, config: dict, seed: int) -> Path:
    """Where :func:`reference_log` keeps the log of (``env_id``, ``config``, ``seed``) under ``cache_dir``."""
    return Path(cache_dir) / f"{reference_key(env_id, config)}-seed{int(seed)}.npz"


def record_reference(env_id: str, config: dict, seed: int) -> ReplayLog:
    """Run the reference episode (``sample`` behaviors, ``seed``, IDM+MOBIL ego) and return its ego log."""
    import gymnasium as gym

    import tae_env  # noqa: F401  (registers the ids)
    from agents.rollouts import cached_env, play_episode

    cfg = {**_normalized(env_id, config), "behavior": REFERENCE_BEHAVIOR}
    key = ("replay-reference", env_id, json.dumps(cfg, sort_keys=True, default=repr))
    env = cached_env(key, lambda: gym.make(env_id, config=cfg).unwrapped)
    policy = _ReferenceEgo()
    t0 = time.perf_counter()
    play_episode(env, int(seed), policy)
    wall = time.perf_counter() - t0
    rows = np.asarray(policy.vehicle.rows, dtype=np.float64)
    cols = {k: rows[:, i].copy() for i, k in enumerate(LOG_FIELDS)}
    dt = 1.0 / float(env.config["simulation_frequency"])
    return ReplayLog(dt=dt, crashed=bool(policy.vehicle.crashed), wall_s=wall, **cols)


def reference_log(env_id: str, config: dict, seed: int, cache_dir: str | Path | None = None) -> ReplayLog:
    """The reference ego log of (``env_id``, ``config``, ``seed``): from this process's cache, else from
    ``cache_dir`` (if given and the file exists), else recorded by :func:`record_reference` (and saved there)."""
    key = (reference_key(env_id, config), int(seed))
    if key in _LOGS:
        _LOGS.move_to_end(key)
        return _LOGS[key]
    path = None if cache_dir is None else reference_path(cache_dir, env_id, config, seed)
    if path is not None and path.is_file():
        log = ReplayLog.load(path)
    else:
        log = record_reference(env_id, config, seed)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            log.save(path)
    _LOGS[key] = log
    while len(_LOGS) > CACHED_LOGS:
        _LOGS.popitem(last=False)
    return log


def install_replay_ego(env, cache_dir: str | Path | None = None) -> ReplayLog:
    """Put a :class:`ReplayVehicle` driving the reference log of ``env``'s episode (its env id, config and seed) in
    the ego's place; call it right after a seeded ``env.reset``. Returns the log.

    Raises BadInput for an env that is not TAE-Stress, and when the ego does not start where the reference ego did
    (an env reset without a seed: the reference episode is identified by the seed).
    """
    base = unwrapped(env)
    env_id, config = episode_identity(base)
    seed = base.np_random_seed
    log = reference_log(env_id, config, seed, cache_dir)
    ego = base.vehicle
    start = np.array([ego.position[0], ego.position[1], ego.heading, ego.speed])
    logged = np.array([log.x[0], log.y[0], log.heading[0], log.speed[0]])
    if not np.allclose(start, logged, rtol=0.0, atol=START_TOLERANCE):
        raise BadInput(
            f"the ego starts at {start.tolist()} but the reference ego of seed {seed} started at {logged.tolist()}; "
            "reset the env with an explicit seed before ReplayPolicy.reset (the reference episode is identified by it)"
        )
    replace_ego(base, ReplayVehicle.from_log(base.road, log))
    return log
