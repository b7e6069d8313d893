"""The ``train-adversary`` run: its settings (:class:`AdversaryTrainConfig`) and command-line options
(:func:`add_arguments`), without importing stable-baselines3. Training itself is :mod:`agents.adversary`."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, fields

from generators.errors import BadInput
from tae_env.config import json_dict_arg


@dataclass(frozen=True)
class AdversaryTrainConfig:
    """A ``train-adversary`` run.

    Attributes:
        out: run directory (new or without a model.zip).
        ego: the ego under test: ``idm``, ``keep-lane``, ``behavior-aware`` or an SB3 ``.zip``.
        timesteps: total agent-slot steps (SB3 timesteps; one env step makes ``k * n_envs`` of them).
        k: adversaries per env. seed: seed of the model and the envs' first resets.
        n_envs: envs stepped in this process (each one contributes k slots).
        n_steps: PPO rollout length per slot.
        env_id / config: the underlying TAE-Stress env and its config.
        reward_weights: overrides of :class:`tae_env.multi_agent.RewardWeights`.
        log_every: timesteps between progress lines (0 = none).
    """

    out: str
    ego: str = "idm"
    timesteps: int = 20_000
    k: int = 3
    seed: int = 0
    n_envs: int = 1
    n_steps: int = 128
    env_id: str = "TAE-Stress-v0"
    config: dict = field(default_factory=dict)
    reward_weights: dict = field(default_factory=dict)
    log_every: int = 2000
    quiet: bool = False

    def __post_init__(self) -> None:
        for name in ("timesteps", "k", "n_envs", "n_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise BadInput(f"{name} must be an integer >= 1, got {value!r}")
        if not isinstance(self.log_every, int) or self.log_every < 0:
            raise BadInput(f"log_every must be an integer >= 0, got {self.log_every!r}")
        if not isinstance(self.config, dict):
            raise BadInput(f"config must be a dict of env config keys, got {type(self.config).__name__}")
        from tae_env.multi_agent import RewardWeights

        allowed = sorted(f.name for f in fields(RewardWeights))
        unknown = sorted(set(self.reward_weights) - set(allowed))
        if unknown:
            raise BadInput(f"unknown reward weights {unknown}; use keys among {allowed}")
        RewardWeights(**self.reward_weights)  # raises BadInput for bad values


# --- command line -----------------------------------------------------------------------------------------------------
def add_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Describe the ``train-adversary`` subcommand in ``p`` and add its arguments; the caller sets ``func``
    (:func:`agents.adversary.run_from_args`)."""
    from tae_env.multi_agent import RewardWeights

    defaults = RewardWeights()
    p.description = (
        "Train one PPO policy (stable-baselines3, shared by all agents) that steers the aggressiveness "
        "and intention of the K TAE vehicles nearest the ego (the PettingZoo env tae_env.multi_agent) against a "
        "fixed ego. Reward: + ego-at-fault collisions and near misses, - adversary-at-fault collisions, "
        "background collisions, off-road, and a realism cost (negative log prior density of the chosen latents). "
        "Writes OUT/model.zip and OUT/adversary_config.json; prints progress lines."
    )
    p.add_argument("--ego", default="idm", help="ego under test: idm, keep-lane, behavior-aware or an SB3 .zip")
    p.add_argument("--timesteps", type=int, default=20_000, metavar="N", help="agent-slot steps (default 20000)")
    p.add_argument("--k", type=int, default=3, metavar="K", help="adversaries: the K TAE vehicles nearest the ego")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="seed of the model and the envs (default 0)")
    p.add_argument("--out", required=True, metavar="DIR", help="run directory (new, or without model.zip)")
    p.add_argument("--n-envs", type=int, default=1, metavar="E", help="envs stepped in process (default 1)")
    p.add_argument("--n-steps", type=int, default=128, metavar="T", help="PPO rollout steps per slot (default 128)")
    p.add_argument(
        "--env", default="TAE-Stress-v0", help="underlying env: TAE-Stress-v0 or TAE-Stress-Merge-v0 (default v0)"
    )
    p.add_argument(
        "--env-config", default=None, metavar="JSON", help="env config as JSON, e.g. '{\"vehicles_count\": 20}'"
    )
    p.add_argument(
        "--realism-weight",
        type=float,
        default=defaults.realism,
        help=f"weight of the realism cost per step (default {defaults.realism})",
    )
    p.add_argument(
        "--reward-weights",
        default=None,
        metavar="JSON",
        help="other reward weights as JSON, keys among ego_at_fault, near_miss, adversary_at_fault, "
        "background_collision, offroad, proximity (a dense shaping term, 0 by default), e.g. '{\"proximity\": 0.05}'",
    )
    p.add_argument("--log-every", type=int, default=2000, metavar="N", help="timesteps between progress lines")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    return p


def config_from_args(args: argparse.Namespace) -> AdversaryTrainConfig:
    """The :class:`AdversaryTrainConfig` of parsed ``train-adversary`` arguments."""
    weights = json_dict_arg(args.reward_weights, "--reward-weights")
    weights["realism"] = args.realism_weight
    return AdversaryTrainConfig(
        out=args.out,
        ego=args.ego,
        timesteps=args.timesteps,
        k=args.k,
        seed=args.seed,
        n_envs=args.n_envs,
        n_steps=args.n_steps,
        env_id=args.env,
        config=json_dict_arg(args.env_config, "--env-config"),
        reward_weights=weights,
        log_every=args.log_every,
        quiet=args.quiet,
    )
