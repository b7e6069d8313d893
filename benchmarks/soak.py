"""Soak benchmark: step the default env for a long run across resets; count exceptions and resident-memory growth.

Steps ``gym.make(ENV)`` (default ``TAE-Stress-v1`` at its default config) with seeded random actions; when an
episode ends it resets with the next seed (``--seed``, ``--seed + 1``, ...). An exception in ``step`` or ``reset``
is caught, counted and kept with its traceback, and the run goes on from a reset with the next seed; none is
allowed. Resident memory (RSS, from ``/proc/self/statm``, after a garbage collection) is sampled once the warm-up
(the first ``--warmup-fraction`` of the steps) is done and at the end; its growth between the two is the memory
figure (goal: under 5 %). Reset time counts in the wall clock of steps/s.

    python -m benchmarks.soak --json benchmarks/results/soak.json   # 100,000 steps, about 30 min of one core
"""

from __future__ import annotations

import argparse
import gc
import os
import resource
import sys
import time
import traceback
from collections.abc import Callable
from datetime import datetime, timezone
from importlib import metadata
from typing import Any

import gymnasium as gym

from benchmarks.report import header
from generators.atomic_io import atomic_write_json
from generators.errors import BadInput

DEFAULT_ENV = "TAE-Stress-v1"
DEFAULT_STEPS = 100_000
DEFAULT_JSON = "benchmarks/results/soak.json"
#: Share of the steps run before the first memory sample.
DEFAULT_WARMUP_FRACTION = 0.05
#: Acceptance goal: resident memory at the end at most this many percent above the sample after warm-up.
RSS_GROWTH_GOAL_PERCENT = 5.0
#: At most this many exceptions keep their traceback in the result (all are counted).
TRACEBACKS_KEPT = 20
#: RSS samples taken over the run (besides the two that the growth compares), for the trend.
RSS_TRACE_POINTS = 20


def resident_memory_bytes() -> tuple[int, str]:
    """Resident set size of this process in bytes, and where it was read from.

    ``/proc/self/statm`` (the current RSS) where it exists; else ``resource``'s peak RSS, which can only grow.
    """
    try:
        with open("/proc/self/statm") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE"), "/proc/self/statm"
    except OSError:
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak * (1 if sys.platform == "darwin" else 1024), "resource.getrusage ru_maxrss (peak)"


def _sampled_rss() -> int:
    gc.collect()
    return resident_memory_bytes()[0]


def check_settings(steps: int, warmup_fraction: float) -> None:
    """Raise ``BadInput`` naming the fix when the soak's settings cannot run."""
    if steps < 1:
        raise BadInput(f"steps must be at least 1, got {steps}; pass --steps N with N >= 1")
    if not 0.0 < warmup_fraction < 1.0:
        raise BadInput(f"warmup fraction must lie in (0, 1), got {warmup_fraction}; pass e.g. --warmup-fraction 0.05")


def soak(
    steps: int = DEFAULT_STEPS,
    seed: int = 0,
    warmup_fraction: float = DEFAULT_WARMUP_FRACTION,
    env_id: str = DEFAULT_ENV,
    make_env: Callable[[], gym.Env] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Step an env ``steps`` times across resets; returns the measured fields of the result.

    The env is ``gym.make(env_id)`` at its default config, or what ``make_env()`` returns. Keys: ``steps``,
    ``resets``, ``exceptions`` (count), ``exception_records`` (step, episode seed, type, message, traceback of the
    first ``TRACEBACKS_KEPT``), ``rss_bytes`` (``after_warmup``, ``end``, ``trace`` of ``[step, bytes]``),
    ``rss_growth_percent``, ``wall_s``, ``steps_per_s``.
    """
    from tqdm import tqdm

    check_settings(steps, warmup_fraction)
    import tae_env  # noqa: F401  (registers the env ids)

    env = make_env() if make_env is not None else gym.make(env_id)
    env.action_space.seed(seed)
    warmup_steps = max(1, int(steps * warmup_fraction))
    trace_every = max(1, steps // RSS_TRACE_POINTS)
    episode_seed, resets, exceptions, records = seed, 0, 0, []
    rss_after_warmup, trace = None, []
    needs_reset = True
    start = time.perf_counter()
    with tqdm(total=steps, desc="soak", unit="step", disable=not progress, mininterval=1.0) as bar:
        for step in range(steps):
            try:
                if needs_reset:
                    env.reset(seed=episode_seed)
                    needs_reset = False
                _, _, terminated, truncated, _ = env.step(env.action_space.sample())
                if terminated or truncated:
                    episode_seed += 1
                    resets += 1
                    needs_reset = True
            except Exception as exc:
                exceptions += 1
                if len(records) < TRACEBACKS_KEPT:
                    records.append(
                        {
                            "step": step,
                            "episode_seed": episode_seed,
                            "type": type(exc).__name__,
                            "message": str(exc),
                            "traceback": traceback.format_exc(),
                        }
                    )
                episode_seed += 1
                needs_reset = True
            bar.update(1)
            done = step + 1
            if done == warmup_steps:
                rss_after_warmup = _sampled_rss()
                trace.append([done, rss_after_warmup])
            elif done % trace_every == 0 and done > warmup_steps:
                trace.append([done, _sampled_rss()])
    wall_s = time.perf_counter() - start
    env.close()
    rss_end = _sampled_rss()
    if trace[-1][0] != steps:
        trace.append([steps, rss_end])
    return {
        "env_id": env.spec.id if env.spec is not None else type(env.unwrapped).__name__,
        "seed": seed,
        "steps": steps,
        "warmup_steps": warmup_steps,
        "resets": resets,
        "exceptions": exceptions,
        "exception_records": records,
        "rss_source": resident_memory_bytes()[1],
        "rss_bytes": {"after_warmup": rss_after_warmup, "end": rss_end, "trace": trace},
        "rss_growth_percent": 100.0 * (rss_end - rss_after_warmup) / rss_after_warmup,
        "wall_s": wall_s,
        "steps_per_s": steps / wall_s,
    }


def describe_run(argv: list[str] | None, env_id: str = DEFAULT_ENV) -> dict[str, Any]:
    """The self-describing fields of a result: command, package version, the bundled checkpoint of ``env_id``
    (which its default config drives), machine, date (UTC)."""
    from tae_env.config import env_checkpoint_identity

    described = header("soak", argv)  # benchmark, command, machine
    described["command"] = described["command"].strip()
    return {
        **described,
        "package_version": metadata.version("tae-stress"),
        "checkpoint": env_checkpoint_identity(env_id),
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def run(args: argparse.Namespace, argv: list[str] | None = None) -> dict[str, Any]:
    """Soak with parsed ``args``, write ``args.json`` atomically and print a summary; returns the result."""
    measured = soak(args.steps, args.seed, args.warmup_fraction, args.env, progress=not args.no_progress)
    result = {
        **describe_run(argv, args.env),
        **measured,
        "goals": {"exceptions": 0, "rss_growth_percent_below": RSS_GROWTH_GOAL_PERCENT},
    }
    result["passed"] = result["exceptions"] == 0 and result["rss_growth_percent"] < RSS_GROWTH_GOAL_PERCENT
    atomic_write_json(args.json, result)
    rss = result["rss_bytes"]
    print(
        f"{result['steps']} steps of {result['env_id']} in {result['wall_s']:.0f} s ({result['steps_per_s']:.1f} "
        f"steps/s), {result['resets']} resets, {result['exceptions']} exceptions; "
        f"RSS {rss['after_warmup'] / 2**20:.1f} MiB after warm-up, {rss['end'] / 2**20:.1f} MiB at the end "
        f"({result['rss_growth_percent']:+.2f} %, goal < {RSS_GROWTH_GOAL_PERCENT:g} %): "
        f"{'passed' if result['passed'] else 'FAILED'}; wrote {args.json}"
    )
    return result


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m benchmarks.soak",
        description=__doc__.splitlines()[0],
        epilog="Exit status 0 when no exception was raised and memory grew less than the goal, 1 otherwise.",
    )
    parser.add_argument("--steps", type=int, default=DEFAULT_STEPS, help=f"env steps (default {DEFAULT_STEPS})")
    parser.add_argument("--seed", type=int, default=0, help="seed of the actions and of the first reset (default 0)")
    warmup_help = f"share of the steps before the first memory sample (default {DEFAULT_WARMUP_FRACTION})"
    parser.add_argument("--warmup-fraction", type=float, default=DEFAULT_WARMUP_FRACTION, help=warmup_help)
    parser.add_argument("--env", default=DEFAULT_ENV, help=f"Gymnasium id, default config ({DEFAULT_ENV})")
    parser.add_argument("--json", default=DEFAULT_JSON, help=f"result file, written atomically ({DEFAULT_JSON})")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        check_settings(args.steps, args.warmup_fraction)
    except BadInput as exc:
        parser.error(str(exc))
    return 0 if run(args, argv)["passed"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
