"""Stable-Baselines3 training of ego policies (PPO, DQN) in TAE-Stress envs and plain highway-env envs.

Library entry point :func:`train` (configured by :class:`~agents.training_config.TrainAgentConfig`), command-line
hook :func:`~agents.training_config.add_arguments` (the ``train-agent`` subcommand, handled by :func:`run_from_args`;
both also importable from here) and :func:`load_policy` for saved models. The run's envs are built in
:mod:`agents.training_envs`, its callbacks in :mod:`agents.training_callbacks`.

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
import importlib.metadata
import importlib.util
import json
import os
import re
import shlex
import sys
import time
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
from stable_baselines3 import DQN, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.vec_env import VecEnv

from agents.package_versions import installed_versions
from agents.training_callbacks import (
    AtomicCheckpointCallback,
    CurriculumCallback,
    FixedSeedEvalCallback,
    TqdmCallback,
    atomic_save,
)
from agents.training_config import (
    FLAGS,
    HYPERPARAMETERS,
    RUN_FIELDS,
    TrainAgentConfig,
    add_arguments,
    config_from_args,
)
from agents.training_envs import build_eval_env, build_vec_env, eval_seeds
from generators.atomic_io import atomic_write_json
from generators.errors import BadInput

__all__ = ["ALGO_CLASSES", "TrainAgentConfig", "add_arguments", "load_policy", "run_from_args", "train"]

CHECKPOINT_PREFIX = "rl_model"
_CHECKPOINT_RE = re.compile(rf"^{CHECKPOINT_PREFIX}_(\d+)_steps\.zip$")
ALGO_CLASSES: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "dqn": DQN}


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
        raise BadInput(f"--out {out} is a file; give a directory")
    entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
    if not config.resume:
        if entries:
            shown = ", ".join(entries[:5]) + (", ..." if len(entries) > 5 else "")
            raise BadInput(
                f"--out {out} is not empty (holds {shown}); pass --resume to continue the run it holds, "
                "or give a new or empty directory"
            )
        return None
    meta_path = out / "train_config.json"
    if not meta_path.exists():
        if entries:
            raise BadInput(
                f"--resume: {out} holds no train_config.json, so it is not a train-agent run; "
                "give the directory of the run to continue, or a new or empty one"
            )
        return None
    try:
        stored = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise BadInput(f"--resume: cannot read {meta_path} ({exc}); give the directory of an intact run") from exc
    diffs = _config_diff(stored.get("config", {}), config)
    if diffs:
        changeable = ", ".join(FLAGS[k] for k in FLAGS if k not in RUN_FIELDS and k != "out")
        raise BadInput(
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
            raise BadInput(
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
            "versions": installed_versions(),
            "history": history,
        }
        config_path = out / "train_config.json"
        atomic_write_json(config_path, meta)

        checkpoint = AtomicCheckpointCallback(
            save_freq=max(config.checkpoint_freq // config.n_envs, 1),
            save_path=str(ckpt_dir),
            name_prefix=CHECKPOINT_PREFIX,
            save_replay_buffer=config.algo == "dqn",
        )
        callbacks: list[BaseCallback] = [checkpoint] if config.checkpoint_freq > 0 else []
        evaluation = None
        if eval_env is not None:
            evaluation = FixedSeedEvalCallback(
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
                callbacks.append(TqdmCallback())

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
        atomic_save(model_path, model.save)
        cur_max = None
        if config.curriculum:
            cur_max = float(max(venv.env_method("get_max_offset")))
        meta["history"][-1]["end_timesteps"] = done
        atomic_write_json(config_path, meta)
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
    raise BadInput(f"{path} is not a loadable PPO or DQN model ({'; '.join(errors)})")


def run_from_args(args: argparse.Namespace) -> int:
    """Run ``train-agent`` and print a short summary; returns 0 (bad settings raise ``BadInput``)."""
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
