"""Evaluate an ego policy over fixed seeds: collision, at-fault and risky rates (Wilson 95 % intervals), mean speed
and distance travelled (t intervals). The same seeds serve every policy compared (common random numbers).

    tae-stress eval-agent --policy idm --env TAE-Stress-v1 --behavior sweep --offset 1.5 --episodes 200 --json r.json
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from agents.rollouts import cached_env, play_episode, run_tasks
from agents.statistics import mean_interval, wilson_interval
from generators.errors import BadInput
from tae_env.surrogate_safety import EPISODE_KEYS

#: Results format: version 2 writes infinities as "inf" / "-inf" (version 1 wrote null), see generators.atomic_io.
FORMAT = "tae-stress-eval-agent/2"
RATE_KEYS = ("collision", "at_fault", "risky")
#: Rates of :func:`summarize`: ``RATE_KEYS`` and the surrogate safety measures' conflict flag (None on a plain
#: highway-env env, which does not measure it).
SUMMARY_RATE_KEYS = (*RATE_KEYS, "conflict")
MEAN_KEYS = ("ego_mean_speed_mps", "ego_distance_m")


@dataclass(frozen=True)
class AgentEvalConfig:
    """What to evaluate.

    Attributes:
        policy: ``idm``, ``keep-lane``, ``behavior-aware``, ``replay`` or the path of an SB3 ``.zip``.
        env: a TAE-Stress id or a plain highway-env id (then ``behavior`` must stay None).
        behavior: the TAE-Stress behavior program (a name or dict, see the env docstring); None = the env's.
        episodes: number of episodes, seeds ``seed`` ... ``seed + episodes - 1``.
        config: extra env config (dict).
        replay_cache_dir: ``replay`` only: directory of the reference logs shared by processes (None: per process).
    """

    policy: str
    env: str = "TAE-Stress-v1"
    behavior: Any = None
    episodes: int = 100
    seed: int = 0
    config: dict = field(default_factory=dict)
    replay_cache_dir: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.episodes, int) or self.episodes < 1:
            raise BadInput(f"episodes must be an integer >= 1, got {self.episodes!r}")
        if not isinstance(self.config, dict):
            raise BadInput(f"config must be a dict of env config keys, got {type(self.config).__name__}")
        if self.behavior is not None and not self.env.startswith("TAE-Stress"):
            raise BadInput(f"behavior programs apply to TAE-Stress envs only, not {self.env!r}")


def _behavior_fields(behaviors: list[dict] | None) -> dict:
    """Summary of the reset's behaviors: TAE vehicles, their mean aggressiveness (sigma), forced lane changes."""
    tae = [b for b in behaviors or [] if b.get("controller") == "tae"]
    return {
        "tae_vehicles": len(tae),
        "mean_aggressiveness": float(np.mean([b["aggressiveness"] for b in tae])) if tae else None,
        "forced_lane_changes": sum(b.get("intention") in ("left", "right") for b in tae),
    }


def _make_env(cfg: AgentEvalConfig) -> tuple[Any, Any]:
    """The env and the ego policy of ``cfg``."""
    import gymnasium as gym
    import highway_env  # noqa: F401  (registers highway-env's ids)

    import tae_env  # noqa: F401  (registers the ids)
    from agents.policies import make_policy

    try:
        env = gym.make(cfg.env, config=dict(cfg.config)) if cfg.config else gym.make(cfg.env)
    except gym.error.Error as exc:
        raise BadInput(f"cannot make env {cfg.env!r} ({exc}); use TAE-Stress-v1, TAE-Stress-Merge-v1 or a "
                         "highway-env id such as highway-v0") from exc  # fmt: skip
    return env, make_policy(cfg.policy, cfg.replay_cache_dir)


def run_episode(task: tuple[AgentEvalConfig, int]) -> dict:
    """One episode of ``config`` with ``seed``; returns the per-episode record.

    Every record has the rate and mean keys, ``seed`` and ``steps``; TAE-Stress records also have
    ``collision_type``, ``min_distance``, ``min_ttc``, ``risky_any_pair`` and ``min_pair_distance`` (m; any two
    vehicles of the scene, see :mod:`tae_env.metrics`), ``background_collisions``, ``mean_time_headway`` (s, None
    without steady-following samples), and from the reset's behaviors ``tae_vehicles``, ``mean_aggressiveness``
    (sigma) and ``forced_lane_changes`` (TAE vehicles starting with a commanded lane change), and the ego's
    surrogate safety measures (:data:`tae_env.surrogate_safety.EPISODE_KEYS`). A plain highway-env
    env tracks collisions only: its ``at_fault`` and ``risky`` are None.
    """
    cfg, seed = task
    key = ("eval-agent", cfg.policy, cfg.replay_cache_dir, cfg.env, repr(sorted(cfg.config.items())))
    env, policy = cached_env(key, lambda: _make_env(cfg))
    options = {"behavior": cfg.behavior} if cfg.behavior is not None else None
    episode = play_episode(env, seed, policy, options)
    info = episode.info
    if "episode_metrics" in info:
        m = info["episode_metrics"]
        rec = {k: m[k] for k in (*RATE_KEYS, *MEAN_KEYS, "collision_type", "min_distance", "min_ttc")}
        rec["risky_any_pair"], rec["min_pair_distance"] = m["risky_any_pair"], m["min_pair_distance"]
        rec["background_collisions"] = int(m["background_collisions"])
        rec.update({k: m[k] for k in EPISODE_KEYS})  # the ego's surrogate safety measures
        headway = m["mean_time_headway"]
        rec["mean_time_headway"] = float(headway) if math.isfinite(headway) else None
        rec.update(_behavior_fields(episode.reset_info.get("behaviors")))
    else:
        rec = {
            "collision": bool(info.get("crashed", False)),
            "at_fault": None,
            "risky": None,
            "ego_mean_speed_mps": episode.mean_speed,
            "ego_distance_m": episode.distance_m,
        }
    rec["seed"] = seed
    rec["steps"] = episode.steps
    return rec


def rate_text(record: dict, key: str) -> str:
    """``record[key_rate]`` with its ``key_rate_ci95`` Wilson interval as ``12.3% [4.5%, 25.6%]`` (``n/a`` if None)."""
    if record.get(f"{key}_rate") is None:
        return "n/a"
    lo, hi = record[f"{key}_rate_ci95"]
    return f"{record[f'{key}_rate']:.1%} [{lo:.1%}, {hi:.1%}]"


def summarize(records: list[dict]) -> dict:
    """Rates with Wilson intervals and means with t intervals over episode records."""
    n = len(records)
    out: dict[str, Any] = {"episodes": n}
    for k in SUMMARY_RATE_KEYS:
        vals = [r[k] for r in records if r.get(k) is not None]
        if not vals:
            out[f"{k}_rate"] = None
            continue
        hits = int(sum(bool(v) for v in vals))
        out[f"{k}_rate"] = hits / len(vals)
        out[f"{k}_rate_ci95"] = wilson_interval(hits, len(vals))
    for k in MEAN_KEYS:
        vals = np.asarray([r[k] for r in records], dtype=float)
        out[f"{k}_mean"] = float(vals.mean())
        out[f"{k}_ci95"] = mean_interval(vals)
    return out


def evaluate(
    config: AgentEvalConfig, workers: int = 1, progress: bool = True, backend: str = "local", address: str | None = None
) -> dict:
    """Run the episodes (in ``workers`` processes, or Ray tasks) and return the summary with the per-episode
    records (``format``: :data:`FORMAT`)."""
    tasks = [(config, config.seed + i) for i in range(config.episodes)]
    t0 = time.perf_counter()
    desc = config.policy if progress else None
    records = run_tasks(run_episode, tasks, workers=workers, backend=backend, address=address, desc=desc)
    return {
        "format": FORMAT,
        "config": asdict(config),
        "seeds": [config.seed, config.seed + config.episodes - 1],
        "wall_s": time.perf_counter() - t0,
        "summary": summarize(records),
        "episodes": records,
    }


def markdown(result: dict) -> str:
    """A one-row markdown table of a result."""
    s = result["summary"]
    lo, hi = s["ego_mean_speed_mps_ci95"]
    dlo, dhi = s["ego_distance_m_ci95"]
    cfg = result["config"]
    return (
        "| policy | env | behavior | episodes | collision | at fault | risky | conflict | mean speed (m/s) | "
        "distance (m) |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
        f"| {cfg['policy']} | {cfg['env']} | {cfg['behavior']} | {s['episodes']} | {rate_text(s, 'collision')} | "
        f"{rate_text(s, 'at_fault')} | {rate_text(s, 'risky')} | {rate_text(s, 'conflict')} | "
        f"{s['ego_mean_speed_mps_mean']:.2f} [{lo:.2f}, {hi:.2f}] | "
        f"{s['ego_distance_m_mean']:.0f} [{dlo:.0f}, {dhi:.0f}] |"
    )
