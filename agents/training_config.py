"""The ``train-agent`` run: its settings (:class:`TrainAgentConfig`, checked on construction), the algorithms'
hyperparameters and the command-line options (:func:`add_arguments`), without importing stable-baselines3.

Training itself is :mod:`agents.training`.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import tae_env
from generators.errors import BadInput
from tae_env.config import BEHAVIOR_PROGRAMS, json_dict_arg, validate_config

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
        return validate_config(self.env_config(), _scenario(self.env_id))["behavior"]

    def to_json(self) -> dict[str, Any]:
        """The config as a JSON-ready dict."""
        return _json_normal(dataclasses.asdict(self))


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
