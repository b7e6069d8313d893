"""The ``train-adversary`` run: its settings (:class:`AdversaryTrainConfig`, whose fields declare the command-line
options) and :func:`add_arguments`, without importing stable-baselines3. Training itself is :mod:`agents.adversary`."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field, fields

from generators.errors import BadInput
from generators.field_options import add_options, option_values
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

    out: str = field(metadata={"help": "run directory (new, or without model.zip)", "metavar": "DIR"})
    ego: str = field(default="idm", metadata={"help": "ego under test: idm, keep-lane, behavior-aware or an SB3 .zip"})
    timesteps: int = field(default=20_000, metadata={"help": "agent-slot steps (default 20000)", "metavar": "N"})
    k: int = field(default=3, metadata={"help": "adversaries: the K TAE vehicles nearest the ego", "metavar": "K"})
    seed: int = field(default=0, metadata={"help": "seed of the model and the envs (default 0)", "metavar": "S"})
    n_envs: int = field(default=1, metadata={"help": "envs stepped in process (default 1)", "metavar": "E"})
    n_steps: int = field(default=128, metadata={"help": "PPO rollout steps per slot (default 128)", "metavar": "T"})
    env_id: str = field(
        default="TAE-Stress-v1",
        metadata={"help": "underlying env: TAE-Stress-v1 (default) or TAE-Stress-Merge-v1", "flag": "--env"},
    )
    config: dict = field(
        default_factory=dict,
        metadata={
            "help": "env config as JSON, e.g. '{\"vehicles_count\": 20}'",
            "flag": "--env-config",
            "metavar": "JSON",
            "parse": json_dict_arg,
        },
    )
    reward_weights: dict = field(
        default_factory=dict,
        metadata={
            "help": "other reward weights as JSON, keys among ego_at_fault, near_miss, conflict, adversary_at_fault, "
            "background_collision, offroad, proximity (a dense shaping term, 0 by default), e.g. "
            "'{\"proximity\": 0.05}'",
            "metavar": "JSON",
            "parse": json_dict_arg,
        },
    )
    log_every: int = field(default=2000, metadata={"help": "timesteps between progress lines", "metavar": "N"})
    quiet: bool = field(default=False, metadata={"help": "no progress lines"})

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
    add_options(p, AdversaryTrainConfig, ("ego", "timesteps", "k", "seed", "out", "n_envs", "n_steps", "env_id"))
    add_options(p, AdversaryTrainConfig, ("config",))
    p.add_argument(
        "--realism-weight",
        type=float,
        default=defaults.realism,
        help=f"weight of the realism cost per step (default {defaults.realism})",
    )
    add_options(p, AdversaryTrainConfig, ("reward_weights", "log_every", "quiet"))
    return p


def config_from_args(args: argparse.Namespace) -> AdversaryTrainConfig:
    """The :class:`AdversaryTrainConfig` of parsed ``train-adversary`` arguments (``--realism-weight`` is the
    ``realism`` key of ``reward_weights``)."""
    values = option_values(args, AdversaryTrainConfig)
    values["reward_weights"]["realism"] = args.realism_weight
    return AdversaryTrainConfig(**values)
