"""Stable-Baselines3 training of ego policies (PPO, DQN) in TAE-Stress envs and plain highway-env envs.

Library entry point :func:`train` (configured by :class:`TrainAgentConfig`), command-line hook :func:`add_arguments`
(the ``train-agent`` subcommand, handled by :func:`run_from_args`) and :func:`load_policy` for saved models.

A run directory ``OUT`` holds::

    model.zip            final model (written atomically)
    best_model.zip       best model on the held-out evaluation episodes
    evaluations.npz      every evaluation: timesteps, results (episode returns), ep_lengths
    checkpoints/         rl_model_<timesteps>_steps.zip (+ rl_model_replay_buffer_<timesteps>_steps.pkl for DQN)
    train_config.json    the config, hyperparameters, package versions and the commands of the run
    tb/                  TensorBoard logs (only when tensorboard is installed)
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import importlib.metadata
import importlib.util
import json
import math
import os
import platform
import re
import shlex
import sys
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
import numpy as np
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, CheckpointCallback, EvalCallback
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor

import tae_env
from tae_env.config import BEHAVIOR_PROGRAMS, json_dict_arg, validate_config

ALGOS = ("ppo", "dqn")
ALGO_CLASSES: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "dqn": DQN}
#: TAE-Stress env ids (the ``behavior`` and ``curriculum`` options apply to these only).
TAE_ENV_IDS = tuple(tae_env.ENV_IDS)
DEVICES = ("cpu", "cuda", "auto")
#: Evaluation episode i (0-based) of every evaluation is seeded with EVAL_SEED_BASE + i.
EVAL_SEED_BASE = 10_000
#: The curriculum's largest aggressiveness offset (prior sigma), reached at the end of training.
CURRICULUM_FINAL_MAX_OFFSET = 1.5
#: Behavior programs the curriculum can start from.
CURRICULUM_PROGRAMS = ("sample", "sweep")
CHECKPOINT_PREFIX = "rl_model"
_CHECKPOINT_RE = re.compile(rf"^{CHECKPOINT_PREFIX}_(\d+)_steps\.zip$")

#: PPO hyperparameters (highway-env's PPO example): rollouts of 256 steps per sub-env, minibatches of 64, 10 epochs,
#: learning rate 5e-4, discount 0.8, separate policy and value MLPs of 256-256.
PPO_KWARGS: dict[str, Any] = {
    "n_steps": 256,
    "batch_size": 64,
    "n_epochs": 10,
    "learning_rate": 5e-4,
    "gamma": 0.8,
    "policy_kwargs": {"net_arch": [256, 256]},
}
#: DQN hyperparameters (highway-env's DQN example): replay buffer 15000 transitions, learning starts after 200
#: steps, one gradient step of a 32-batch per env step, target network update every 50 steps, epsilon decaying over
#: the first 70 % of training, learning rate 5e-4, discount 0.8, Q-network MLP 256-256.
DQN_KWARGS: dict[str, Any] = {
    "buffer_size": 15_000,
    "learning_starts": 200,
    "batch_size": 32,
    "train_freq": 1,
    "gradient_steps": 1,
    "target_update_interval": 50,
    "exploration_fraction": 0.7,
    "learning_rate": 5e-4,
    "gamma": 0.8,
    "policy_kwargs": {"net_arch": [256, 256]},
}
HYPERPARAMETERS = {"ppo": PPO_KWARGS, "dqn": DQN_KWARGS}

#: Fields that define a run: ``--resume`` refuses a directory whose stored values differ.
RUN_FIELDS = (
    "algo",
    "env_id",
    "behavior",
    "offset",
    "vehicles",
    "n_envs",
    "seed",
    "eval_episodes",
    "curriculum",
    "config",
)
#: The command-line flag of each config field (for messages).
FLAGS = {
    "algo": "--algo",
    "env_id": "--env",
    "behavior": "--behavior",
    "offset": "--offset",
    "vehicles": "--vehicles",
    "timesteps": "--timesteps",
    "n_envs": "--n-envs",
    "seed": "--seed",
    "out": "--out",
    "eval_freq": "--eval-freq",
    "eval_episodes": "--eval-episodes",
    "checkpoint_freq": "--checkpoint-freq",
    "curriculum": "--curriculum",
    "resume": "--resume",
    "quiet": "--quiet",
    "device": "--device",
    "config": "--env-config",
}


def _bad(name: str, value: Any, allowed: str) -> ValueError:
    return ValueError(
        f"TrainAgentConfig.{name} ({FLAGS.get(name, name)}) = {value!r} is not allowed; expected {allowed}"
    )


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _env_ids() -> tuple[list[str], list[str]]:
    """The registered TAE-Stress ids and highway-env ids."""
    highway = sorted(
        k
        for k, spec in gym.registry.items()
        if isinstance(spec.entry_point, str) and spec.entry_point.startswith("highway_env.")
    )
    return list(TAE_ENV_IDS), highway


def _json_normal(obj: Any) -> Any:
    """``obj`` as it reads back from JSON (tuples become lists)."""
    return json.loads(json.dumps(obj, allow_nan=False))


@dataclass(frozen=True)
class TrainAgentConfig:
    """Settings of one training run; invalid values raise ``ValueError`` naming the field and what is allowed.

    ``out``: run directory. ``algo``: ppo or dqn. ``env_id``: a TAE-Stress id or a highway-env id (e.g.
    highway-fast-v0, the IDM-traffic baseline). ``behavior`` / ``offset`` (sigma, sweep only): the TAE-Stress
    behavior program (None = the env's default, sample). ``vehicles``: background vehicles (``vehicles_count``;
    None = the env's default). ``timesteps``: total env steps of the run (PPO rounds up to whole rollouts).
    ``n_envs``: sub-envs (SubprocVecEnv when > 1). ``seed``: root seed of the model, the sub-envs (seed + i) and the
    curriculum. ``eval_freq``: env steps between evaluations (0 = no evaluation); an evaluation also runs at the end.
    ``eval_episodes``: episodes per evaluation, seeded ``EVAL_SEED_BASE + i``. ``checkpoint_freq``: env steps
    between checkpoints (0 = none; the final one is always written). ``curriculum``: widen the aggressiveness
    range during training (see :class:`CurriculumWrapper`). ``resume``: continue the run in ``out``. ``quiet``: no
    progress output. ``device``: torch device of the model. ``config``: env config merged over the defaults.
    """

    out: str
    algo: str = "ppo"
    env_id: str = "TAE-Stress-v0"
    behavior: str | None = None
    offset: float | None = None
    vehicles: int | None = None
    timesteps: int = 100_000
    n_envs: int = 1
    seed: int = 0
    eval_freq: int = 10_000
    eval_episodes: int = 10
    checkpoint_freq: int = 10_000
    curriculum: bool = False
    resume: bool = False
    quiet: bool = False
    device: str = "cpu"
    config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not isinstance(self.out, (str, os.PathLike)) or not str(self.out):
            raise _bad("out", self.out, "a directory path")
        object.__setattr__(self, "out", os.fspath(self.out))
        if self.algo not in ALGOS:
            raise _bad("algo", self.algo, f"one of {ALGOS}")
        tae_ids, highway_ids = _env_ids()
        if self.env_id not in tae_ids and self.env_id not in highway_ids:
            raise _bad(
                "env_id",
                self.env_id,
                f"a TAE-Stress id {tae_ids} or a highway-env id such as highway-fast-v0, highway-v0, merge-v0 "
                f"({len(highway_ids)} registered)",
            )
        if self.behavior is not None:
            if not self.is_tae:
                raise _bad("behavior", self.behavior, f"None for {self.env_id} (behavior programs are TAE-Stress only)")
            if self.behavior not in BEHAVIOR_PROGRAMS:
                raise _bad("behavior", self.behavior, f"None or one of {BEHAVIOR_PROGRAMS}")
        if self.offset is not None:
            if isinstance(self.offset, bool) or not isinstance(self.offset, (int, float)):
                raise _bad("offset", self.offset, "None or a finite number (sigma)")
            if self.behavior != "sweep":
                raise _bad("offset", self.offset, 'None unless behavior is "sweep"')
            if not (math.isfinite(self.offset) and -6.0 <= self.offset <= 6.0):
                raise _bad("offset", self.offset, "a number in [-6, 6] (sigma)")
            object.__setattr__(self, "offset", float(self.offset))
        if self.vehicles is not None and (not _is_int(self.vehicles) or not 0 <= self.vehicles <= 500):
            raise _bad("vehicles", self.vehicles, "None or an integer in [0, 500]")
        for name, lo in (
            ("timesteps", 1),
            ("n_envs", 1),
            ("seed", 0),
            ("eval_freq", 0),
            ("eval_episodes", 1),
            ("checkpoint_freq", 0),
        ):
            value = getattr(self, name)
            if not _is_int(value) or value < lo:
                raise _bad(name, value, f"an integer >= {lo}")
            object.__setattr__(self, name, int(value))
        for name in ("curriculum", "resume", "quiet"):
            if not isinstance(getattr(self, name), bool):
                raise _bad(name, getattr(self, name), "True or False")
        if self.device not in DEVICES:
            raise _bad("device", self.device, f"one of {DEVICES}")
        self._check_env_config()

    def _check_env_config(self) -> None:
        cfg = self.config
        if not isinstance(cfg, Mapping) or not all(isinstance(k, str) for k in cfg):
            raise _bad("config", cfg, "a dict of env config keys (str) merged over the env's defaults")
        try:
            cfg = _json_normal(dict(cfg))
        except (TypeError, ValueError) as exc:
            raise _bad("config", self.config, f"a JSON-serializable dict ({exc})") from exc
        object.__setattr__(self, "config", cfg)
        if self.vehicles is not None and "vehicles_count" in cfg:
            raise _bad("config", cfg, "no 'vehicles_count' key when vehicles is set (give one of them)")
        if self.behavior is not None and "behavior" in cfg and not isinstance(cfg["behavior"], dict):
            raise _bad(
                "config", cfg, "a 'behavior' dict (e.g. with 'values' for fixed) or no 'behavior' when behavior is set"
            )
        if not self.is_tae:
            if self.curriculum:
                raise _bad("curriculum", True, f"False for {self.env_id} (the curriculum is TAE-Stress only)")
            return
        try:
            full = validate_config(self.env_config(), _scenario(self.env_id))
        except ValueError as exc:
            raise ValueError(
                f"TrainAgentConfig.config (--env-config) is not a valid {self.env_id} config: {exc}"
            ) from exc
        if self.curriculum and full["behavior"]["program"] not in CURRICULUM_PROGRAMS:
            raise _bad(
                "curriculum",
                True,
                f"False with behavior program {full['behavior']['program']!r} (the curriculum starts from "
                f"{' or '.join(CURRICULUM_PROGRAMS)})",
            )

    @property
    def is_tae(self) -> bool:
        """Whether the env is a TAE-Stress env."""
        return self.env_id in TAE_ENV_IDS

    def env_config(self) -> dict[str, Any]:
        """The env config passed to ``gym.make``: ``config`` plus ``vehicles`` and ``behavior`` / ``offset`` (merged
        into a ``behavior`` dict of ``config``, e.g. one with the ``values`` of the fixed program)."""
        cfg = copy.deepcopy(dict(self.config))
        if self.vehicles is not None:
            cfg["vehicles_count"] = self.vehicles
        if self.behavior is not None:
            spec: dict[str, Any] = {**cfg.get("behavior", {}), "program": self.behavior}
            if self.offset is not None:
                spec["offset"] = self.offset
            cfg["behavior"] = spec
        return cfg

    def base_behavior(self) -> dict[str, Any] | None:
        """The full, validated behavior spec of a TAE-Stress env (None for other envs)."""
        if not self.is_tae:
            return None
        return validate_config(self.env_config(), _scenario(self.env_id))["behavior"]

    def to_json(self) -> dict[str, Any]:
        """The config as a JSON-ready dict."""
        return _json_normal(dataclasses.asdict(self))


def _scenario(env_id: str) -> str:
    """``highway`` or ``merge``: the scenario of a TAE-Stress id."""
    from gymnasium.envs.registration import load_env_creator

    return load_env_creator(tae_env.ENV_IDS[env_id]).SCENARIO


# --- wrappers -------------------------------------------------------------------------------------------------------
def curriculum_max_offset(progress: float, final: float = CURRICULUM_FINAL_MAX_OFFSET) -> float:
    """Largest curriculum offset (sigma) at a training progress in [0, 1]: linear from 0 to ``final``."""
    return float(final) * float(np.clip(progress, 0.0, 1.0))


class CurriculumWrapper(gym.Wrapper):
    """Draws the background aggressiveness offset of every episode from U(0, max_offset(progress)).

    Each ``reset`` without a ``behavior`` option injects ``options={"behavior": {"program": "sweep", "offset": o}}``
    (keeping the base behavior's ``affected``, and its ``intention`` when it is a sweep), so the long tail of
    aggressive drivers is reached gradually as training goes on. ``set_progress(p)`` (called through
    ``VecEnv.env_method``, also across SubprocVecEnv processes) sets the progress p in [0, 1]; offsets come from a
    numpy Generator seeded with ``seed``. The reset info carries ``curriculum_offset`` (sigma).
    """

    def __init__(
        self,
        env: gym.Env,
        seed: int | Sequence[int],
        *,
        progress: float = 0.0,
        final_max_offset: float = CURRICULUM_FINAL_MAX_OFFSET,
        base_behavior: Mapping[str, Any] | None = None,
    ) -> None:
        super().__init__(env)
        self.rng = np.random.default_rng(seed)
        self.final_max_offset = float(final_max_offset)
        self.progress = 0.0
        self.set_progress(progress)
        base = dict(base_behavior or {})
        self._carry: dict[str, Any] = {}
        if base.get("affected", "all") != "all":
            self._carry["affected"] = base["affected"]
        if base.get("program") == "sweep" and base.get("intention") is not None:
            self._carry["intention"] = base["intention"]
        self.last_offset: float | None = None

    def set_progress(self, progress: float) -> None:
        """Set the training progress (fraction of the run's timesteps done, clipped to [0, 1])."""
        progress = float(progress)
        if not math.isfinite(progress):
            raise ValueError(f"progress = {progress!r} is not allowed; expected a finite number in [0, 1]")
        self.progress = float(np.clip(progress, 0.0, 1.0))

    def get_max_offset(self) -> float:
        """Largest offset (sigma) drawn at the present progress."""
        return curriculum_max_offset(self.progress, self.final_max_offset)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        options = dict(options or {})
        offset = None
        if "behavior" not in options:
            offset = float(self.rng.uniform(0.0, self.get_max_offset()))
            options["behavior"] = {"program": "sweep", "offset": offset, **self._carry}
        self.last_offset = offset
        obs, info = self.env.reset(seed=seed, options=options)
        info["curriculum_offset"] = offset
        return obs, info


class FixedSeedsWrapper(gym.Wrapper):
    """Seeds successive episodes with ``seeds[0], seeds[1], ...`` (cyclically); ``rewind()`` starts over.

    The seed passed to ``reset`` is ignored: the evaluation callback rewinds before every evaluation, so each one
    replays the same held-out episodes. The reset info carries ``episode_seed``.
    """

    def __init__(self, env: gym.Env, seeds: Sequence[int]) -> None:
        super().__init__(env)
        if not seeds:
            raise ValueError("seeds must be a non-empty list of integers")
        self.seeds = [int(s) for s in seeds]
        self.index = 0
        self.used: list[int] = []

    def rewind(self) -> None:
        """The next reset uses ``seeds[0]``."""
        self.index = 0

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        episode_seed = self.seeds[self.index % len(self.seeds)]
        self.index += 1
        self.used.append(episode_seed)
        obs, info = self.env.reset(seed=episode_seed, options=options)
        info["episode_seed"] = episode_seed
        return obs, info


def eval_seeds(episodes: int) -> list[int]:
    """Held-out seeds of the evaluation episodes."""
    return [EVAL_SEED_BASE + i for i in range(episodes)]


# --- envs -----------------------------------------------------------------------------------------------------------
def _make_env(
    env_id: str,
    env_config: dict[str, Any],
    action_seed: int,
    curriculum: dict[str, Any] | None = None,
    seeds: list[int] | None = None,
) -> gym.Env:
    """One sub-env: ``gym.make(env_id, config=env_config)``, optionally curriculum- or fixed-seed-wrapped."""
    env = gym.make(env_id, config=copy.deepcopy(env_config))
    env.action_space.seed(action_seed)
    if curriculum is not None:
        env = CurriculumWrapper(env, **curriculum)
    if seeds is not None:
        env = FixedSeedsWrapper(env, seeds)
    return env


def build_vec_env(
    config: TrainAgentConfig, *, seed: int | None = None, progress: float = 0.0, n_envs: int | None = None
) -> VecEnv:
    """The training VecEnv: ``VecMonitor`` over DummyVecEnv (one sub-env) or SubprocVecEnv (several).

    Sub-env i is seeded with ``seed + i`` at its first reset (its action space too); ``seed`` defaults to
    ``config.seed``. With ``config.curriculum`` each sub-env is wrapped in :class:`CurriculumWrapper` (Generator
    seeded with ``[seed, i]``) starting at ``progress``.
    """
    seed = config.seed if seed is None else int(seed)
    n = config.n_envs if n_envs is None else int(n_envs)
    env_config = config.env_config()
    base = config.base_behavior()
    fns = []
    for i in range(n):
        cur = None
        if config.curriculum:
            cur = {"seed": [seed, i], "progress": progress, "base_behavior": base}
        fns.append(functools.partial(_make_env, config.env_id, env_config, seed + i, curriculum=cur))
    venv: VecEnv = SubprocVecEnv(fns) if n > 1 else DummyVecEnv(fns)
    venv.seed(seed)
    return VecMonitor(venv)


def build_eval_env(config: TrainAgentConfig) -> VecEnv:
    """The evaluation VecEnv: one sub-env with the configured behavior (no curriculum), episodes seeded with the
    held-out :func:`eval_seeds`."""
    seeds = eval_seeds(config.eval_episodes)
    fn = functools.partial(_make_env, config.env_id, config.env_config(), EVAL_SEED_BASE, seeds=seeds)
    return VecMonitor(DummyVecEnv([fn]))


# --- callbacks ------------------------------------------------------------------------------------------------------
class CurriculumCallback(BaseCallback):
    """Sends the training progress ``num_timesteps / total_timesteps`` to the sub-envs' ``set_progress``.

    Progress is sent at the start and whenever it has grown by ``min_delta`` (so SubprocVecEnv is not called
    every step).
    """

    def __init__(self, total_timesteps: int, min_delta: float = 0.01) -> None:
        super().__init__(verbose=0)
        self.total_timesteps = int(total_timesteps)
        self.min_delta = float(min_delta)
        self.sent: float | None = None

    def _progress(self) -> float:
        return float(np.clip(self.num_timesteps / self.total_timesteps, 0.0, 1.0))

    def _send(self, force: bool = False) -> None:
        p = self._progress()
        if force or self.sent is None or p - self.sent >= self.min_delta or (p >= 1.0 > self.sent):
            self.training_env.env_method("set_progress", p)
            self.sent = p

    def _on_training_start(self) -> None:
        self._send(force=True)

    def _on_step(self) -> bool:
        self._send()
        return True


class _FixedSeedEvalCallback(EvalCallback):
    """``EvalCallback`` that rewinds the eval env's :class:`FixedSeedsWrapper` before every evaluation."""

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.env_method("rewind")
        return super()._on_step()

    def preload(self, path: Path, up_to: int) -> None:
        """Continue the evaluation history of ``path`` (entries at or before ``up_to`` timesteps)."""
        with np.load(path) as data:
            keep = data["timesteps"] <= up_to
            self.evaluations_timesteps = [int(t) for t in data["timesteps"][keep]]
            self.evaluations_results = [list(map(float, r)) for r in data["results"][keep]]
            self.evaluations_length = [list(map(int, r)) for r in data["ep_lengths"][keep]]
        if self.evaluations_results:
            self.best_mean_reward = max(float(np.mean(r)) for r in self.evaluations_results)
            self.last_mean_reward = float(np.mean(self.evaluations_results[-1]))

    def evaluate_now(self, num_timesteps: int) -> None:
        """Run one evaluation outside the step schedule (at the end of training)."""
        self.num_timesteps = num_timesteps
        freq, self.eval_freq = self.eval_freq, 1
        try:
            self._on_step()
        finally:
            self.eval_freq = freq


def _atomic_save(path: Path, save: Callable[[Any], None]) -> None:
    """Call ``save(file)`` on a temporary file beside ``path``, then rename it onto ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            save(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _atomic_write_json(path: Path, obj: Any) -> None:
    data = (json.dumps(obj, indent=2, sort_keys=True, allow_nan=False) + "\n").encode()
    _atomic_save(path, lambda fh: fh.write(data))


class _AtomicCheckpointCallback(CheckpointCallback):
    """``CheckpointCallback`` whose files are written atomically (the replay buffer before the model)."""

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            self.save_now()
        return True

    def save_now(self) -> Path:
        """Write the checkpoint of the present timestep; returns the model path."""
        os.makedirs(self.save_path, exist_ok=True)
        buffer = getattr(self.model, "replay_buffer", None)
        if self.save_replay_buffer and buffer is not None:
            _atomic_save(Path(self._checkpoint_path("replay_buffer_", extension="pkl")), self.model.save_replay_buffer)
        path = Path(self._checkpoint_path(extension="zip"))
        _atomic_save(path, self.model.save)
        return path


class _TqdmCallback(BaseCallback):
    """Plain-tqdm progress bar (SB3's own bar needs rich)."""

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.pbar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps, unit="step")

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.pbar.close()


# --- run directory --------------------------------------------------------------------------------------------------
def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for dist in ("tae-stress", "stable-baselines3", "gymnasium", "highway-env", "torch", "numpy"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def _checkpoints(directory: Path) -> list[tuple[int, Path]]:
    """(timesteps, path) of the checkpoints in ``directory``, newest first."""
    if not directory.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in directory.iterdir() if (m := _CHECKPOINT_RE.match(p.name))]
    return sorted(found, reverse=True)


def _config_diff(stored: Mapping[str, Any], config: TrainAgentConfig) -> list[str]:
    now = config.to_json()
    diffs = []
    for name in RUN_FIELDS:
        old = stored.get(name, "<missing>")
        if old != now[name]:
            diffs.append(f"{name} ({FLAGS[name]}): stored {old!r}, now {now[name]!r}")
    return diffs


def _check_out(config: TrainAgentConfig) -> dict[str, Any] | None:
    """Check the run directory; returns the stored train_config.json of a run to resume (None = fresh run)."""
    out = Path(config.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; give a directory")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if not config.resume:
        if entries:
            shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
            raise ValueError(
                f"--out {out} is not empty (holds {shown}); pass --resume to continue the run it holds, "
                "or give a new or empty directory"
            )
        return None
    meta_path = out / "train_config.json"
    if not meta_path.exists():
        if entries:
            raise ValueError(
                f"--resume: {out} holds no train_config.json, so it is not a train-agent run; "
                "give the directory of the run to continue, or a new or empty one"
            )
        return None
    try:
        stored = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"--resume: cannot read {meta_path} ({exc}); give the directory of an intact run") from exc
    diffs = _config_diff(stored.get("config", {}), config)
    if diffs:
        changeable = ", ".join(FLAGS[k] for k in FLAGS if k not in RUN_FIELDS and k != "out")
        raise ValueError(
            f"--resume: {out} holds a run with a different config: {'; '.join(diffs)}. Resume with the same "
            f"settings (only {changeable} may change) or give another --out"
        )
    return stored


def _load_newest(
    config: TrainAgentConfig, env: VecEnv, tb: str | None, notes: list[str]
) -> tuple[BaseAlgorithm, Path] | None:
    """The newest loadable checkpoint of the run (with its DQN replay buffer), or None."""
    cls = ALGO_CLASSES[config.algo]
    directory = Path(config.out) / "checkpoints"
    for steps, path in _checkpoints(directory):
        try:
            model = cls.load(path, env=env, device=config.device, tensorboard_log=tb)
        except Exception as exc:  # a checkpoint cut short: fall back to the one before
            notes.append(f"checkpoint {path.name} could not be loaded ({type(exc).__name__}: {exc}); skipped")
            continue
        buffer = directory / f"{CHECKPOINT_PREFIX}_replay_buffer_{steps}_steps.pkl"
        if config.algo == "dqn":
            if buffer.exists():
                model.load_replay_buffer(buffer)
            else:
                notes.append(f"no replay buffer saved with {path.name}; the resumed DQN starts with an empty buffer")
        return model, path
    return None


def _tensorboard_available() -> bool:
    try:
        from torch.utils.tensorboard import SummaryWriter  # noqa: F401
    except ImportError:
        return False
    return True


# --- training -------------------------------------------------------------------------------------------------------
def train(config: TrainAgentConfig, *, command: str | None = None) -> dict[str, Any]:
    """Train (or, with ``config.resume``, continue) an ego policy; writes the run directory ``config.out``.

    Hyperparameters: :data:`PPO_KWARGS` (n_steps 256 per sub-env, batch 64, 10 epochs, lr 5e-4, gamma 0.8, MLP
    256-256) and :data:`DQN_KWARGS` (buffer 15000, learning_starts 200, batch 32, train_freq 1, target update every
    50 steps, exploration_fraction 0.7, lr 5e-4, gamma 0.8, MLP 256-256). A resumed run continues from the newest
    checkpoint (``reset_num_timesteps=False``) until ``config.timesteps`` in total, reseeding the model and the
    sub-envs with ``seed + the checkpoint's timesteps`` (not bit-identical to an uninterrupted run).

    Returns a summary: ``num_timesteps``, ``timesteps_this_run``, ``wall_time_s`` (s), ``learn_time_s`` (s),
    ``timesteps_per_s`` (this run's timesteps per second of ``learn``, evaluations and checkpoints
    included), ``best_mean_reward`` / ``last_mean_reward`` (None without evaluation),
    ``eval_seeds``, the paths (``model_path``, ``best_model_path``, ``evaluations_path``, ``checkpoints_dir``,
    ``tensorboard_dir``, ``config_path``; None where nothing was written), ``resumed_from``,
    ``curriculum_max_offset`` (sigma, at the end; None without curriculum), ``notes`` and ``model`` (the trained
    SB3 model; its envs are closed).
    """
    t_start = time.perf_counter()
    stored = _check_out(config)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    notes: list[str] = []
    tb_dir: str | None = str(out / "tb")
    if not _tensorboard_available():
        tb_dir = None
        notes.append("tensorboard is not installed: no TensorBoard logs (pip install tensorboard)")
    if command is None:
        command = f"python: train({config!r})"

    cls = ALGO_CLASSES[config.algo]
    ckpt_dir = out / "checkpoints"
    newest = _checkpoints(ckpt_dir)
    start_guess = newest[0][0] if (stored is not None and newest) else 0
    venv = build_vec_env(config, seed=config.seed + start_guess, progress=start_guess / config.timesteps)
    eval_env = build_eval_env(config) if config.eval_freq > 0 else None
    try:
        if config.algo == "dqn" and not isinstance(venv.action_space, gym.spaces.Discrete):
            raise ValueError(
                f"DQN needs a Discrete action space; {config.env_id} has {venv.action_space} "
                '(use --algo ppo, or the env\'s default {"type": "DiscreteMetaAction"} action)'
            )
        loaded = _load_newest(config, venv, tb_dir, notes) if stored is not None else None
        if loaded is not None:
            model, resumed_from = loaded
            model.set_random_seed(config.seed + model.num_timesteps)
        else:
            model, resumed_from = (
                cls(
                    "MlpPolicy",
                    venv,
                    seed=config.seed,
                    device=config.device,
                    tensorboard_log=tb_dir,
                    verbose=0,
                    **copy.deepcopy(HYPERPARAMETERS[config.algo]),
                ),
                None,
            )
        start = int(model.num_timesteps)
        history = list(stored.get("history", [])) if stored is not None else []
        history.append({"command": command, "start_timesteps": start, "target_timesteps": config.timesteps})
        meta = {
            "config": config.to_json(),
            "command": command,
            "hyperparameters": HYPERPARAMETERS[config.algo],
            "eval_seeds": eval_seeds(config.eval_episodes),
            "versions": _versions(),
            "history": history,
        }
        config_path = out / "train_config.json"
        _atomic_write_json(config_path, meta)

        checkpoint = _AtomicCheckpointCallback(
            save_freq=max(config.checkpoint_freq // config.n_envs, 1),
            save_path=str(ckpt_dir),
            name_prefix=CHECKPOINT_PREFIX,
            save_replay_buffer=config.algo == "dqn",
        )
        callbacks: list[BaseCallback] = [checkpoint] if config.checkpoint_freq > 0 else []
        evaluation = None
        if eval_env is not None:
            evaluation = _FixedSeedEvalCallback(
                eval_env,
                n_eval_episodes=config.eval_episodes,
                eval_freq=max(config.eval_freq // config.n_envs, 1),
                log_path=str(out),
                best_model_save_path=str(out),
                deterministic=True,
                verbose=0 if config.quiet else 1,
            )
            if stored is not None and (out / "evaluations.npz").exists():
                evaluation.preload(out / "evaluations.npz", start)
            callbacks.append(evaluation)
        if config.curriculum:
            callbacks.append(CurriculumCallback(config.timesteps))
        progress_bar = False
        if not config.quiet:
            if importlib.util.find_spec("rich") is not None and importlib.util.find_spec("tqdm") is not None:
                progress_bar = True
            elif importlib.util.find_spec("tqdm") is not None:
                callbacks.append(_TqdmCallback())

        t_learn = time.perf_counter()
        remaining = config.timesteps - start
        if remaining > 0:
            model.learn(
                total_timesteps=remaining,
                callback=CallbackList(callbacks),
                reset_num_timesteps=start == 0,
                progress_bar=progress_bar,
                tb_log_name=config.algo.upper(),
            )
        else:
            notes.append(f"the run is already at {start} >= {config.timesteps} timesteps: nothing to train")
        learn_s = time.perf_counter() - t_learn
        done = int(model.num_timesteps)

        newest = _checkpoints(ckpt_dir)
        if not newest or newest[0][0] != done:  # the final checkpoint, so that --resume can extend the run
            checkpoint.num_timesteps = done
            if getattr(checkpoint, "model", None) is None:
                checkpoint.init_callback(model)
            checkpoint.save_now()
        if evaluation is not None and (
            not evaluation.evaluations_timesteps or evaluation.evaluations_timesteps[-1] != done
        ):
            if getattr(evaluation, "model", None) is None:
                evaluation.init_callback(model)
            evaluation.evaluate_now(done)
        model_path = out / "model.zip"
        _atomic_save(model_path, model.save)
        cur_max = None
        if config.curriculum:
            cur_max = float(max(venv.env_method("get_max_offset")))
        meta["history"][-1]["end_timesteps"] = done
        _atomic_write_json(config_path, meta)
    finally:
        venv.close()
        if eval_env is not None:
            eval_env.close()

    has_eval = evaluation is not None and bool(evaluation.evaluations_timesteps)
    return {
        "algo": config.algo,
        "env_id": config.env_id,
        "num_timesteps": done,
        "timesteps_this_run": done - start,
        "wall_time_s": time.perf_counter() - t_start,
        "learn_time_s": learn_s,
        "timesteps_per_s": (done - start) / learn_s if learn_s > 0 and done > start else None,
        "best_mean_reward": float(evaluation.best_mean_reward) if has_eval else None,
        "last_mean_reward": float(evaluation.last_mean_reward) if has_eval else None,
        "eval_seeds": eval_seeds(config.eval_episodes) if has_eval else [],
        "out": str(out),
        "model_path": str(model_path),
        "best_model_path": str(out / "best_model.zip") if (out / "best_model.zip").exists() else None,
        "evaluations_path": str(out / "evaluations.npz") if has_eval else None,
        "checkpoints_dir": str(ckpt_dir),
        "tensorboard_dir": tb_dir,
        "config_path": str(config_path),
        "resumed_from": str(resumed_from) if resumed_from is not None else None,
        "curriculum_max_offset": cur_max,
        "notes": notes,
        "model": model,
    }


def load_policy(path: str | os.PathLike, env: gym.Env | VecEnv | None = None, device: str = "cpu") -> BaseAlgorithm:
    """Load a saved PPO or DQN model (the algorithm is read from the zip's policy class; else PPO, then DQN)."""
    import zipfile

    path = Path(path)
    guess: type[BaseAlgorithm] | None = None
    try:
        with zipfile.ZipFile(path) as zf:
            module = json.loads(zf.read("data")).get("policy_class", {}).get("__module__", "")
        guess = {"stable_baselines3.ppo.policies": PPO, "stable_baselines3.dqn.policies": DQN}.get(module)
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, AttributeError):
        guess = None
    order = [guess] if guess is not None else [PPO, DQN]
    errors = []
    for cls in order:
        try:
            return cls.load(path, env=env, device=device)
        except Exception as exc:  # not this algorithm's zip
            errors.append(f"{cls.__name__}: {type(exc).__name__}: {exc}")
    raise ValueError(f"{path} is not a loadable PPO or DQN model ({'; '.join(errors)})")


# --- command line ---------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Describe the ``train-agent`` subcommand in ``p`` and add its arguments (it sets ``func=run_from_args``)."""
    p.description = (
        "Train an ego policy with stable-baselines3 (PPO or DQN, MlpPolicy, highway-env's "
        "hyperparameters) on the Kinematics observation. Writes OUT/model.zip (final), OUT/best_model.zip and "
        "OUT/evaluations.npz (evaluations on held-out episodes seeded 10000, 10001, ...), OUT/checkpoints/, "
        "OUT/train_config.json and, if tensorboard is installed, OUT/tb. Continue an interrupted or finished "
        "run with --resume and a larger --timesteps."
    )
    p.add_argument("--algo", choices=ALGOS, default="ppo", help="learning algorithm (default ppo)")
    p.add_argument(
        "--env",
        default="TAE-Stress-v0",
        help="env id: TAE-Stress-v0, TAE-Stress-Merge-v0, or a highway-env id such as highway-fast-v0 "
        "(IDM traffic, the baseline) (default TAE-Stress-v0)",
    )
    p.add_argument(
        "--behavior",
        choices=BEHAVIOR_PROGRAMS,
        default=None,
        help="TAE-Stress only: behavior program of the background vehicles: sample (prior draws), encode (TAE's "
        "most likely values), sweep (encoded plus --offset), fixed (explicit values: give "
        '{"behavior": {"values": [...]}} in --env-config) '
        "(default: the env's, sample)",
    )
    p.add_argument(
        "--offset",
        type=float,
        default=None,
        metavar="SIGMA",
        help="sweep only: aggressiveness offset in prior sigma (+ = bolder)",
    )
    p.add_argument("--vehicles", type=int, default=None, metavar="N", help="background vehicles (default: the env's)")
    p.add_argument(
        "--timesteps",
        type=int,
        default=100_000,
        metavar="N",
        help="total env steps of the run, also with --resume (default 1e5)",
    )
    p.add_argument(
        "--n-envs",
        type=int,
        default=1,
        metavar="K",
        help="parallel sub-envs: 1 = in process, K > 1 = K worker processes (default 1)",
    )
    p.add_argument(
        "--seed", type=int, default=0, metavar="S", help="root seed of the model, sub-envs and curriculum (default 0)"
    )
    p.add_argument(
        "--out", required=True, metavar="DIR", help="run directory (new or empty; or the run to continue with --resume)"
    )
    p.add_argument(
        "--eval-freq",
        type=int,
        default=10_000,
        metavar="N",
        help="env steps between evaluations, plus one at the end; 0 = no evaluation (default 10000)",
    )
    p.add_argument(
        "--eval-episodes",
        type=int,
        default=10,
        metavar="N",
        help="episodes per evaluation, always the same held-out seeds 10000+i (default 10)",
    )
    p.add_argument(
        "--checkpoint-freq",
        type=int,
        default=10_000,
        metavar="N",
        help="env steps between checkpoints in OUT/checkpoints (DQN: with its replay buffer); 0 = only the "
        "final one (default 10000)",
    )
    p.add_argument(
        "--curriculum",
        action="store_true",
        help="TAE-Stress with behavior sample or sweep: each training episode's aggressiveness offset is drawn "
        "from U(0, m) sigma and applied as a sweep (TAE's encoded aggressiveness plus the offset), m growing "
        "linearly from 0 to 1.5 over the run; evaluation episodes keep --behavior",
    )
    p.add_argument(
        "--env-config",
        default=None,
        metavar="JSON",
        help="env config merged over the defaults: a JSON dict or a .json file, e.g. '{\"duration\": 20}'",
    )
    p.add_argument("--device", choices=DEVICES, default="cpu", help="torch device of the model (default cpu)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its newest checkpoint up to --timesteps (same settings required)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar or evaluation messages")
    p.set_defaults(func=run_from_args)
    return p


def config_from_args(args: argparse.Namespace) -> TrainAgentConfig:
    """The :class:`TrainAgentConfig` of parsed ``train-agent`` arguments."""
    return TrainAgentConfig(
        out=args.out,
        algo=args.algo,
        env_id=args.env,
        behavior=args.behavior,
        offset=args.offset,
        vehicles=args.vehicles,
        timesteps=args.timesteps,
        n_envs=args.n_envs,
        seed=args.seed,
        eval_freq=args.eval_freq,
        eval_episodes=args.eval_episodes,
        checkpoint_freq=args.checkpoint_freq,
        curriculum=args.curriculum,
        resume=args.resume,
        quiet=args.quiet,
        device=args.device,
        config=json_dict_arg(args.env_config, files=True),
    )


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``train-agent`` and print a short summary; returns 0 (bad settings raise ``ValueError``)."""
    config = config_from_args(args)
    command = shlex.join([Path(sys.argv[0]).name or "tae-stress", *sys.argv[1:]])
    with warnings.catch_warnings():
        if config.quiet:
            warnings.simplefilter("ignore")
        result = train(config, command=command)
    rate = result["timesteps_per_s"]
    print(
        f"{config.algo.upper()} on {config.env_id}: {result['num_timesteps']} timesteps "
        f"({result['timesteps_this_run']} this run) in {result['wall_time_s']:.1f} s wall, "
        + (f"{rate:.0f} timesteps/s while learning" if rate else "nothing learned")
    )
    if result["best_mean_reward"] is not None:
        seeds = result["eval_seeds"]
        print(
            f"best eval mean reward {result['best_mean_reward']:.3f} (last {result['last_mean_reward']:.3f}; "
            f"{len(seeds)} episodes, seeds {seeds[0]}-{seeds[-1]})"
        )
    else:
        print("no evaluation (--eval-freq 0)")
    if result["resumed_from"]:
        print(f"resumed from {result['resumed_from']}")
    if result["curriculum_max_offset"] is not None:
        print(f"curriculum: offsets up to {result['curriculum_max_offset']:.2f} sigma at the end")
    print(f"model: {result['model_path']}")
    if result["best_model_path"]:
        print(f"best model: {result['best_model_path']}")
    if result["evaluations_path"]:
        print(f"evaluations: {result['evaluations_path']}")
    print(f"checkpoints: {result['checkpoints_dir']}")
    print(f"config: {result['config_path']}")
    print(f"tensorboard: {result['tensorboard_dir'] or 'off'}")
    for note in result["notes"]:
        print(f"note: {note}")
    return 0
