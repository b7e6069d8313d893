"""What a sweep runs: its config (policy, env, seeds, aggressiveness offsets, the intention switch) and its settings,
the columns of the sweep (see :mod:`benchmarks.sweep`)."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from generators.errors import BadInput
from tae_env.config import json_dict_arg

DEFAULT_OFFSETS = (-3.0, -2.0, -1.0, 0.0, 0.5, 1.0, 1.5)
#: Episodes per setting of the default run (8 settings x 50 episodes fit in 10 minutes on 2 shared CPU cores).
DEFAULT_EPISODES = 50
DEFAULT_OUT = "sweep-results"
SWITCH_NAME = "intention switch"


def parse_affected(text: str, flag: str = "--switch-affected") -> Any:
    """``"all"`` or the integer K of an option's text; anything else raises ``BadInput`` naming ``flag``."""
    if text == "all":
        return text
    try:
        return int(text)
    except ValueError:
        raise BadInput(f"{flag} must be 'all' or an integer K >= 1, got {text!r}") from None


def _offset_name(offset: float) -> str:
    return "offset 0" if offset == 0 else f"offset {offset:+g}"


@dataclass(frozen=True)
class Setting:
    """One column of the sweep: a ``sweep`` behavior program."""

    name: str
    offset: float
    intention: str | None = None
    affected: Any = "all"

    def behavior(self) -> dict[str, Any]:
        """The env's behavior program of this setting."""
        spec: dict[str, Any] = {"program": "sweep", "offset": self.offset, "affected": self.affected}
        if self.intention is not None:
            spec["intention"] = self.intention
        return spec

    @property
    def is_reference(self) -> bool:
        return self.offset == 0 and self.intention is None


@dataclass(frozen=True)
class SweepConfig:
    """What to run (everything that determines the results; workers and backend do not).

    Attributes:
        policy: ``idm``, ``keep-lane``, ``behavior-aware``, ``replay`` (the IDM+MOBIL ego's ``sample``-traffic
            trajectory of each seed, replayed without reacting: :mod:`agents.replay`) or the path of an SB3 ``.zip``.
        env: ``TAE-Stress-v1`` or ``TAE-Stress-Merge-v1``.
        env_config: extra env config (not ``behavior``: the sweep sets it per setting).
        episodes: episodes per setting, seeds ``seed`` ... ``seed + episodes - 1``.
        offsets: aggressiveness offsets (sigma); 0 is added if missing; sorted.
        intention_switch: also run the intention-switch setting.
        switch_intention: the lane change it forces, ``left`` or ``right``.
        switch_affected: ``"all"`` TAE vehicles or the k nearest the ego.
    """

    policy: str = field(
        default="idm",
        metadata={
            "help": "ego: idm, keep-lane, behavior-aware, replay (the IDM+MOBIL ego's trajectory in sample traffic, "
            "replayed without reacting; prints the Table II analogue), or the path of an SB3 .zip (default idm)"
        },
    )
    env: str = field(default="TAE-Stress-v1", metadata={"help": "TAE-Stress-v1 or TAE-Stress-Merge-v1"})
    env_config: dict = field(
        default_factory=dict,
        metadata={"help": "extra env config as JSON, e.g. '{\"vehicles_count\": 30}'", "parse": json_dict_arg},
    )
    episodes: int = field(
        default=DEFAULT_EPISODES,
        metadata={"help": f"episodes per setting, the same seeds for every setting (default {DEFAULT_EPISODES})"},
    )
    seed: int = field(default=0, metadata={"help": "first seed (default 0)"})
    offsets: tuple[float, ...] = field(
        default=DEFAULT_OFFSETS,
        metadata={
            "help": "aggressiveness offsets in prior sigma, + = bolder (default -3 -2 -1 0 0.5 1 1.5; 0 is always run)",
            "type": float,
            "nargs": "*",
        },
    )
    intention_switch: bool = field(
        default=True,
        metadata={
            "help": "drop the intention-switch setting (forced lane changes)",
            "flag": "--no-intention-switch",
            "action": "store_false",
        },
    )
    switch_intention: str = field(
        default="left",
        metadata={"help": "lane change forced by the intention switch (default left)", "choices": ("left", "right")},
    )
    switch_affected: Any = field(
        default="all",
        metadata={
            "help": "'all' TAE vehicles or K: the K nearest the ego get the forced lane change (default all)",
            "parse": parse_affected,
        },
    )

    def __post_init__(self) -> None:
        from agents.policies import POLICY_NAMES
        from tae_env import ENV_IDS

        if self.policy not in POLICY_NAMES and not Path(self.policy).is_file():
            raise BadInput(
                f"unknown policy {self.policy!r}; use one of {', '.join(POLICY_NAMES)} or the path of an existing "
                "SB3 .zip model"
            )
        if self.env not in ENV_IDS:
            raise BadInput(f"the sweep needs a TAE-Stress env ({', '.join(ENV_IDS)}), not {self.env!r}")
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise BadInput(f"episodes must be an integer >= 1, got {self.episodes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise BadInput(f"seed must be an integer >= 0, got {self.seed!r}")
        if not isinstance(self.env_config, dict):
            raise BadInput(f"env_config must be a dict of env config keys, got {type(self.env_config).__name__}")
        if "behavior" in self.env_config:
            raise BadInput("the sweep sets the behavior program per setting: drop 'behavior' from the env config")
        from tae_env.config import env_version, validate_config

        validate_config(self.env_config, "merge" if "Merge" in self.env else "highway", env_version(self.env))
        offsets = tuple(self.offsets) if self.offsets is not None else ()
        if not offsets:
            raise BadInput("offsets is empty: give at least one aggressiveness offset, e.g. --offsets -1 0 1")
        clean = []
        for x in offsets:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or abs(x) > 6:
                raise BadInput(f"offsets must be numbers in [-6, 6] (prior sigma), got {x!r}")
            clean.append(float(x) + 0.0)  # + 0.0 turns -0.0 into 0.0
        if len(set(clean)) != len(clean):
            raise BadInput(f"offsets must be distinct, got {list(offsets)}")
        object.__setattr__(self, "offsets", tuple(sorted({*clean, 0.0})))
        if self.switch_intention not in ("left", "right"):
            raise BadInput(f"switch_intention must be 'left' or 'right', got {self.switch_intention!r}")
        k = self.switch_affected
        if k != "all" and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise BadInput(f"switch_affected must be 'all' or an integer k >= 1, got {k!r}")

    def settings(self) -> list[Setting]:
        """The settings in table order: the offsets ascending, then the intention switch."""
        out = [Setting(_offset_name(x), x) for x in self.offsets]
        if self.intention_switch:
            out.append(Setting(SWITCH_NAME, 0.0, self.switch_intention, self.switch_affected))
        return out

    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.episodes))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["offsets"] = list(self.offsets)
        return d
