"""The ``train-agent`` run: its settings (:class:`TrainAgentConfig`, checked on construction; each field that is a
command-line option declares it), the algorithms' hyperparameters and :func:`add_arguments`, without importing
stable-baselines3.

Training itself is :mod:`agents.training`.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import functools
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import tae_env
from generators.errors import BadInput
from generators.field_options import add_options, option_fields, option_flag, option_values
from tae_env.config import BEHAVIOR_PROGRAMS, env_version, json_dict_arg, validate_config

ALGOS = ("ppo", "dqn")
#: TAE-Stress env ids (the ``behavior`` and ``curriculum`` options apply to these only).
TAE_ENV_IDS = tuple(tae_env.ENV_IDS)
DEVICES = ("cpu", "cuda", "auto")
#: Evaluation episode i (0-based) of every evaluation is seeded with EVAL_SEED_BASE + i.
EVAL_SEED_BASE = 10_000
#: The curriculum's largest aggressiveness offset (prior sigma), reached at the end of training.
CURRICULUM_FINAL_MAX_OFFSET = 1.5
#: Behavior programs the curriculum can start from.
CURRICULUM_PROGRAMS = ("sample", "sweep")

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


def _bad(name: str, value: Any, allowed: str) -> BadInput:
    return BadInput(f"TrainAgentConfig.{name} ({FLAGS.get(name, name)}) = {value!r} is not allowed; expected {allowed}")


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def _env_ids() -> tuple[list[str], list[str]]:
    """The registered TAE-Stress ids and highway-env ids."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-env's ids)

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
    """Settings of one training run; invalid values raise ``BadInput`` naming the field and what is allowed.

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

    out: str = field(
        metadata={"help": "run directory (new or empty; or the run to continue with --resume)", "metavar": "DIR"}
    )
    algo: str = field(default="ppo", metadata={"help": "learning algorithm (default ppo)", "choices": ALGOS})
    env_id: str = field(
        default="TAE-Stress-v1",
        metadata={
            "help": "env id: TAE-Stress-v1, TAE-Stress-Merge-v1, or a highway-env id such as highway-fast-v0 "
            "(IDM traffic, the baseline) (default TAE-Stress-v1)",
            "flag": "--env",
        },
    )
    behavior: str | None = field(
        default=None,
        metadata={
            "help": "TAE-Stress only: behavior program of the background vehicles: sample (prior draws), encode "
            "(TAE's most likely values), sweep (encoded plus --offset), fixed (explicit values: give "
            '{"behavior": {"values": [...]}} in --env-config) '
            "(default: the env's, sample)",
            "choices": BEHAVIOR_PROGRAMS,
        },
    )
    offset: float | None = field(
        default=None,
        metadata={"help": "sweep only: aggressiveness offset in prior sigma (+ = bolder)", "metavar": "SIGMA"},
    )
    vehicles: int | None = field(
        default=None, metadata={"help": "background vehicles (default: the env's)", "metavar": "N"}
    )
    timesteps: int = field(
        default=100_000,
        metadata={"help": "total env steps of the run, also with --resume (default 1e5)", "metavar": "N"},
    )
    n_envs: int = field(
        default=1,
        metadata={
            "help": "parallel sub-envs: 1 = in process, K > 1 = K worker processes (default 1)",
            "metavar": "K",
        },
    )
    seed: int = field(
        default=0, metadata={"help": "root seed of the model, sub-envs and curriculum (default 0)", "metavar": "S"}
    )
    eval_freq: int = field(
        default=10_000,
        metadata={
            "help": "env steps between evaluations, plus one at the end; 0 = no evaluation (default 10000)",
            "metavar": "N",
        },
    )
    eval_episodes: int = field(
        default=10,
        metadata={
            "help": "episodes per evaluation, always the same held-out seeds 10000+i (default 10)",
            "metavar": "N",
        },
    )
    checkpoint_freq: int = field(
        default=10_000,
        metadata={
            "help": "env steps between checkpoints in OUT/checkpoints (DQN: with its replay buffer); 0 = only the "
            "final one (default 10000)",
            "metavar": "N",
        },
    )
    curriculum: bool = field(
        default=False,
        metadata={
            "help": "TAE-Stress with behavior sample or sweep: each training episode's aggressiveness offset is "
            "drawn from U(0, m) sigma and applied as a sweep (TAE's encoded aggressiveness plus the offset), m "
            "growing linearly from 0 to 1.5 over the run; evaluation episodes keep --behavior"
        },
    )
    resume: bool = field(
        default=False,
        metadata={
            "help": "continue the run in --out from its newest checkpoint up to --timesteps (same settings required)"
        },
    )
    quiet: bool = field(default=False, metadata={"help": "no progress bar or evaluation messages"})
    device: str = field(default="cpu", metadata={"help": "torch device of the model (default cpu)", "choices": DEVICES})
    config: dict[str, Any] = field(
        default_factory=dict,
        metadata={
            "help": "env config merged over the defaults: a JSON dict or a .json file, e.g. '{\"duration\": 20}'",
            "flag": "--env-config",
            "metavar": "JSON",
            "parse": functools.partial(json_dict_arg, files=True),
        },
    )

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
            full = validate_config(self.env_config(), _scenario(self.env_id), env_version(self.env_id))
        except ValueError as exc:
            raise BadInput(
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
        return validate_config(self.env_config(), _scenario(self.env_id), env_version(self.env_id))["behavior"]

    def to_json(self) -> dict[str, Any]:
        """The config as a JSON-ready dict."""
        return _json_normal(dataclasses.asdict(self))


#: The command-line flag of each config field (for messages), in field order.
FLAGS = {f.name: option_flag(f) for f in option_fields(TrainAgentConfig)}

#: The order of the ``train-agent`` options in its ``--help``.
OPTION_ORDER = (
    "algo",
    "env_id",
    "behavior",
    "offset",
    "vehicles",
    "timesteps",
    "n_envs",
    "seed",
    "out",
    "eval_freq",
    "eval_episodes",
    "checkpoint_freq",
    "curriculum",
    "config",
    "device",
    "resume",
    "quiet",
)


def _scenario(env_id: str) -> str:
    """``highway`` or ``merge``: the scenario of a TAE-Stress id."""
    from gymnasium.envs.registration import load_env_creator

    return load_env_creator(tae_env.ENV_IDS[env_id]).SCENARIO


# --- command line ---------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Describe the ``train-agent`` subcommand in ``p`` and add its arguments; the caller sets ``func``
    (:func:`agents.training.run_from_args`)."""
    p.description = (
        "Train an ego policy with stable-baselines3 (PPO or DQN, MlpPolicy, highway-env's "
        "hyperparameters) on the Kinematics observation. Writes OUT/model.zip (final), OUT/best_model.zip and "
        "OUT/evaluations.npz (evaluations on held-out episodes seeded 10000, 10001, ...), OUT/checkpoints/, "
        "OUT/train_config.json and, if tensorboard is installed, OUT/tb. Continue an interrupted or finished "
        "run with --resume and a larger --timesteps."
    )
    add_options(p, TrainAgentConfig, OPTION_ORDER)
    return p


def config_from_args(args: argparse.Namespace) -> TrainAgentConfig:
    """The :class:`TrainAgentConfig` of parsed ``train-agent`` arguments."""
    return TrainAgentConfig(**option_values(args, TrainAgentConfig))
