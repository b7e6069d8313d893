"""The envs of a ``train-agent`` run: the curriculum and fixed-seed wrappers and the training and evaluation VecEnvs."""

from __future__ import annotations

import copy
import functools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-env's ids)
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecEnv, VecMonitor

import tae_env  # noqa: F401  (registers the ids)
from agents.training_config import CURRICULUM_FINAL_MAX_OFFSET, EVAL_SEED_BASE, TrainAgentConfig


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
