"""Adversarial behavior agents: parameter-shared PPO (stable-baselines3) in the TAE-Stress adversary env.

The agents of :mod:`tae_env.multi_agent` (the ``k`` TAE vehicles nearest the ego steering their own aggressiveness
and intention) share one PPO policy: :class:`ParallelVecEnv` turns PettingZoo ``ParallelEnv`` s into an SB3
``VecEnv`` with one entry per agent slot (``n_envs * k`` entries)::

    tae-stress train-adversary --ego idm --timesteps 20000 --k 3 --seed 0 --out runs/adversary-idm

writes ``OUT/model.zip`` (the PPO model) and ``OUT/adversary_config.json`` (the config, hyperparameters, reward
weights, package versions, the command, and the run's figures). :func:`load_adversary` reads a run back and
:class:`AdversaryController` maps the observations of the live agents to their actions.

Dead agent slots (the agent's vehicle crashed or left, or fewer than ``k`` TAE vehicles were spawned) report a zero
observation, reward 0 and ``done`` on every step until their env's episode ends, so that each such step is a
one-step episode with return 0; their actions are ignored. An env whose episode is over (no live agents) is reset at
once (auto-reset, SB3's convention: the returned observation is the new episode's first, the last one is in
``infos[i]["terminal_observation"]``; ``infos[i]["TimeLimit.truncated"]`` marks the duration limit, which PPO
bootstraps through). The first reset of env ``e`` uses seed ``seed + e``; later resets continue its generator.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from agents.adversary_config import AdversaryTrainConfig, add_arguments, config_from_args
from agents.package_versions import TRAINING_DISTRIBUTIONS, installed_versions
from generators.atomic_io import atomic_path, atomic_write_json
from generators.errors import BadInput

#: Episode events summed over a run (keys of ``episode_summary()``).
COUNTED = (
    "ego_collision",
    "ego_at_fault",
    "near_miss",
    "conflict",
    "adversary_at_fault",
    "adversary_background_collisions",
)
CONFIG_NAME = "adversary_config.json"
MODEL_NAME = "model.zip"

__all__ = ["AdversaryController", "AdversaryTrainConfig", "ParallelVecEnv", "add_arguments", "load_adversary",
           "run_from_args", "train_adversary"]  # fmt: skip

#: PPO hyperparameters: rollouts of ``n_steps`` per agent slot, minibatches of 64, 10 epochs, learning rate 3e-4,
#: discount 0.95 per 1 s step (a horizon of about 20 s), GAE 0.95, entropy bonus 0.01 (the MultiDiscrete action
#: needs exploration), policy and value MLPs of 64-64.
PPO_KWARGS: dict[str, Any] = {
    "batch_size": 64,
    "n_epochs": 10,
    "learning_rate": 3e-4,
    "gamma": 0.95,
    "gae_lambda": 0.95,
    "ent_coef": 0.01,
    "policy_kwargs": {"net_arch": [64, 64]},
}


class ParallelVecEnv(VecEnv):
    """PettingZoo ``ParallelEnv`` s as one SB3 ``VecEnv``: entry ``e * k + j`` is agent slot ``possible_agents[j]``
    of env ``e`` (see the module docstring for dead slots, auto-reset and seeding).

    Every env must have the same ``possible_agents`` count and the same observation and action spaces for all
    agents (parameter sharing). ``episode_log`` keeps the last 1000 env episodes' ``episode_summary()`` (when the
    env has that method), ``totals`` sums their :data:`COUNTED` events over the run; ``episodes`` counts finished
    env episodes.
    """

    def __init__(self, env_fns: Sequence[Callable[[], Any]]) -> None:
        if not env_fns:
            raise ValueError("ParallelVecEnv needs at least one env constructor")
        self.envs = [fn() for fn in env_fns]
        first = self.envs[0]
        self.agents_per_env = len(first.possible_agents)
        obs_space = first.observation_space(first.possible_agents[0])
        act_space = first.action_space(first.possible_agents[0])
        for e in self.envs:
            if len(e.possible_agents) != self.agents_per_env:
                raise ValueError("every env needs the same number of possible agents")
            for a in e.possible_agents:
                if e.observation_space(a) != obs_space or e.action_space(a) != act_space:
                    raise ValueError(f"agent {a!r} has other spaces than {first.possible_agents[0]!r}")
        super().__init__(len(self.envs) * self.agents_per_env, obs_space, act_space)
        self.buf_obs = np.zeros((self.num_envs, *obs_space.shape), dtype=obs_space.dtype)
        self.ep_returns = np.zeros(self.num_envs)
        self.ep_lengths = np.zeros(self.num_envs, dtype=np.int64)
        self.episode_log: deque = deque(maxlen=1000)
        self.totals = dict.fromkeys(COUNTED, 0)
        self.episodes = 0
        self._actions: np.ndarray | None = None
        self._t0 = time.perf_counter()

    # --- slots ------------------------------------------------------------------------------------------------------
    def _slot(self, e: int, j: int) -> int:
        return e * self.agents_per_env + j

    def _fill(self, e: int, obs: Mapping[str, np.ndarray]) -> None:
        env = self.envs[e]
        for j, agent in enumerate(env.possible_agents):
            i = self._slot(e, j)
            self.buf_obs[i] = obs[agent] if agent in obs and agent in env.agents else 0
            self.ep_returns[i] = 0.0
            self.ep_lengths[i] = 0

    def _reset_env(self, e: int, seed: int | None, options: dict | None) -> None:
        obs, _ = self.envs[e].reset(seed=seed, options=options or None)
        self._fill(e, obs)

    # --- VecEnv API ---------------------------------------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed the next reset: env ``e`` gets ``seed + e`` (its slots report that seed); None = unseeded."""
        if seed is None:
            self._seeds = [None] * self.num_envs
            return self._seeds
        self._seeds = [seed + i // self.agents_per_env for i in range(self.num_envs)]
        return self._seeds

    def reset(self) -> np.ndarray:
        for e in range(len(self.envs)):
            i = self._slot(e, 0)
            self._reset_env(e, self._seeds[i], self._options[i])
        self._reset_seeds()
        self._reset_options()
        return self.buf_obs.copy()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        if self._actions is None:
            raise RuntimeError("step_async() first")
        rewards = np.zeros(self.num_envs, dtype=np.float32)
        dones = np.zeros(self.num_envs, dtype=bool)
        infos: list[dict] = [{} for _ in range(self.num_envs)]
        for e, env in enumerate(self.envs):
            live = list(env.agents)
            if not live:  # e.g. no TAE vehicle spawned: a fresh episode
                self._reset_env(e, None, None)
                live = list(env.agents)
            actions = {a: self._actions[self._slot(e, env.possible_agents.index(a))] for a in live}
            obs, rew, term, trunc, info = env.step(actions) if live else ({}, {}, {}, {}, {})  # no TAE vehicle
            for j, agent in enumerate(env.possible_agents):
                i = self._slot(e, j)
                if agent not in live:  # a dead slot: a one-step episode with return 0
                    zero = np.zeros_like(self.buf_obs[i])
                    dones[i] = True
                    infos[i] = {"dead": True, "terminal_observation": zero, "TimeLimit.truncated": False}
                    self.buf_obs[i] = 0
                    continue
                rewards[i] = rew[agent]
                self.ep_returns[i] += rew[agent]
                self.ep_lengths[i] += 1
                infos[i] = dict(info.get(agent, {}))
                if term[agent] or trunc[agent]:
                    dones[i] = True
                    infos[i]["terminal_observation"] = np.asarray(obs[agent]).copy()
                    infos[i]["TimeLimit.truncated"] = bool(trunc[agent] and not term[agent])
                    infos[i]["episode"] = {
                        "r": float(self.ep_returns[i]),
                        "l": int(self.ep_lengths[i]),
                        "t": round(time.perf_counter() - self._t0, 6),
                    }
                    self.buf_obs[i] = 0
                    self.ep_returns[i] = 0.0
                    self.ep_lengths[i] = 0
                else:
                    self.buf_obs[i] = obs[agent]
            if live and not env.agents:
                self.episodes += 1
                if hasattr(env, "episode_summary"):
                    summary = env.episode_summary()
                    self.episode_log.append(summary)
                    for key in COUNTED:
                        self.totals[key] += int(summary[key])
                self._reset_env(e, None, None)
        self._actions = None
        return self.buf_obs.copy(), rewards, dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def _env_of(self, indices) -> list[Any]:
        return [self.envs[i // self.agents_per_env] for i in self._get_indices(indices)]

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [getattr(env, attr_name) for env in self._env_of(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for env in self._env_of(indices):
            setattr(env, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        return [getattr(env, method_name)(*method_args, **method_kwargs) for env in self._env_of(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]


# --- training ---------------------------------------------------------------------------------------------------------
def make_env_fn(config: AdversaryTrainConfig) -> Callable[[], Any]:
    """Constructor of one adversary env of a run."""
    from agents.adversary_env import parallel_env

    def make() -> Any:
        return parallel_env(
            ego=config.ego,
            k=config.k,
            config=dict(config.config),
            env_id=config.env_id,
            reward_weights=dict(config.reward_weights),
        )

    return make


def episode_counts(log: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Counts over env episode summaries (:data:`COUNTED`) and their mean realism cost and aggressiveness."""
    n = len(log)
    out: dict[str, Any] = {"episodes": n, **{key: sum(int(r[key]) for r in log) for key in COUNTED}}
    out["realism_cost_mean"] = float(np.mean([r["realism_cost_mean"] for r in log])) if n else None
    out["aggressiveness_mean"] = float(np.mean([r["aggressiveness_mean"] for r in log])) if n else None
    return out


class _Progress(BaseCallback):
    """Prints a progress line every ``every`` timesteps (and at the end) from the vec env's episode log."""

    def __init__(self, vec: ParallelVecEnv, total: int, every: int, quiet: bool) -> None:
        super().__init__()
        self.vec, self.total, self.every, self.quiet = vec, total, every, quiet
        self.next_at = every
        self.t0 = time.perf_counter()
        self.returns: deque = deque(maxlen=100)

    def _on_step(self) -> bool:
        for info in self.locals.get("infos", []):
            if "episode" in info:
                self.returns.append(info["episode"]["r"])
        if self.every and not self.quiet and self.num_timesteps >= self.next_at:
            self.next_at += self.every
            self.print_line()
        return True

    def print_line(self) -> None:
        """Run totals, then the mean agent return (last 100 agent episodes) and the mean realism cost per
        agent-step and aggressiveness (last 20 env episodes)."""
        c = self.vec.totals
        recent = episode_counts(list(self.vec.episode_log)[-20:])
        rate = self.num_timesteps / max(time.perf_counter() - self.t0, 1e-9)
        ret = f"{np.mean(self.returns):+.3f}" if self.returns else "n/a"
        cost = f"{recent['realism_cost_mean']:.2f}" if recent["episodes"] else "n/a"
        agg = f"{recent['aggressiveness_mean']:+.2f}" if recent["episodes"] else "n/a"
        print(
            f"timesteps {self.num_timesteps}/{self.total} | {rate:.0f}/s | env episodes {self.vec.episodes} | "
            f"ego at fault {c['ego_at_fault']} | near misses {c['near_miss']} | conflicts {c['conflict']} | "
            f"adversary at fault "
            f"{c['adversary_at_fault']} | background collisions {c['adversary_background_collisions']} | "
            f"agent return {ret} | realism cost {cost} | aggressiveness {agg}",
            flush=True,
        )


def train_adversary(config: AdversaryTrainConfig, *, command: str | None = None) -> dict[str, Any]:
    """Train the shared adversary policy; writes ``OUT/model.zip`` and ``OUT/adversary_config.json``."""
    out = Path(config.out)
    if (out / MODEL_NAME).exists():
        raise BadInput(f"{out / MODEL_NAME} exists; pass a new or empty --out directory")
    out.mkdir(parents=True, exist_ok=True)
    from tae_env.multi_agent import RewardWeights

    vec = ParallelVecEnv([make_env_fn(config) for _ in range(config.n_envs)])
    vec.seed(config.seed)
    kwargs = dict(PPO_KWARGS)
    buffer = config.n_steps * vec.num_envs
    kwargs["batch_size"] = max(d for d in range(1, min(kwargs["batch_size"], buffer) + 1) if buffer % d == 0)
    model = PPO("MlpPolicy", vec, n_steps=config.n_steps, seed=config.seed, device="cpu", verbose=0, **kwargs)
    progress = _Progress(vec, config.timesteps, config.log_every, config.quiet)
    t0 = time.perf_counter()
    model.learn(total_timesteps=config.timesteps, callback=progress)
    wall = time.perf_counter() - t0
    if config.log_every and not config.quiet:
        progress.print_line()
    with atomic_path(out / MODEL_NAME, suffix=".zip") as tmp:
        model.save(tmp)
    counts = {"episodes": vec.episodes, **vec.totals}
    counts.update({k: v for k, v in episode_counts(vec.episode_log).items() if k.endswith("_mean")})
    counts["means_over_last_episodes"] = len(vec.episode_log)
    result = {
        "model_path": str(out / MODEL_NAME),
        "config_path": str(out / CONFIG_NAME),
        "num_timesteps": int(model.num_timesteps),
        "env_steps": int(model.num_timesteps // vec.num_envs * len(vec.envs)),
        "wall_time_s": wall,
        "timesteps_per_s": model.num_timesteps / max(wall, 1e-9),
        "training_episodes": counts,
        "last_agent_returns_mean": float(np.mean(progress.returns)) if progress.returns else None,
    }
    record = {
        "config": dataclasses.asdict(config),
        "reward_weights": dataclasses.asdict(RewardWeights(**config.reward_weights)),
        "ppo": {**kwargs, "n_steps": config.n_steps, "policy": "MlpPolicy"},
        "slots": vec.num_envs,
        "versions": installed_versions((*TRAINING_DISTRIBUTIONS, "pettingzoo")),
        "command": command,
        "result": result,
    }
    atomic_write_json(out / CONFIG_NAME, record)
    vec.close()
    return result


def load_adversary(path: str | Path) -> tuple[PPO, dict[str, Any]]:
    """The PPO model of a run (its directory or its ``model.zip``) and the run's stored record ({} if none)."""
    path = Path(path)
    model_path = path / MODEL_NAME if path.is_dir() else path
    if not model_path.is_file():
        raise BadInput(f"no adversary model at {model_path}; train one with `tae-stress train-adversary`")
    record_path = model_path.parent / CONFIG_NAME
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    return PPO.load(str(model_path), device="cpu"), record


class AdversaryController:
    """Actions of the live agents of an adversary env from a trained model (deterministic by default)."""

    def __init__(self, model: PPO, deterministic: bool = True) -> None:
        self.model = model
        self.deterministic = deterministic

    def __call__(self, obs: Mapping[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        agents = [a for a in env.agents if a in obs]
        if not agents:
            return {}
        actions, _ = self.model.predict(np.stack([obs[a] for a in agents]), deterministic=self.deterministic)
        return {a: actions[i] for i, a in enumerate(agents)}


# --- command line -----------------------------------------------------------------------------------------------------
def run_from_args(args: argparse.Namespace) -> int:
    """Run ``train-adversary`` and print a summary; returns 0 (bad settings raise ``BadInput``)."""
    config = config_from_args(args)
    command = shlex.join(["tae-stress", *sys.argv[1:]])
    result = train_adversary(config, command=command)
    c = result["training_episodes"]
    print(
        f"PPO adversary (k={config.k}) vs {config.ego}: {result['num_timesteps']} timesteps "
        f"({result['env_steps']} env steps) in {result['wall_time_s']:.1f} s, {result['timesteps_per_s']:.0f}/s; "
        f"{c['episodes']} env episodes, ego at fault {c['ego_at_fault']}, near misses {c['near_miss']}, "
        f"conflicts {c['conflict']}"
    )
    print(f"model: {result['model_path']}")
    print(f"config: {result['config_path']}")
    return 0
