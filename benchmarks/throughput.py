"""Benchmark: env steps per second of TAE-Stress-v1 against highway-env's highway-v0 and highway-fast-v0.

All envs run in one process, interleaved: each round gives every env ``--seconds`` of wall clock in turn (the order
rotates between rounds), and the reported figure is the median steps/s over the rounds (every round's value is
kept). TAE-Stress-v1 and highway-v0 run at the same config for each ``--counts`` vehicles count (4 lanes, 10 Hz
simulation, 1 Hz policy, 40 s episodes); highway-fast-v0 runs at its own defaults (20 vehicles, 3 lanes, 5 Hz
simulation, 30 s episodes, collision checks of background vehicles off) as a second baseline for 20 vehicles. Every
env gets the same ego actions (seeded random DiscreteMetaAction ints) and is reset with a seed from the same sequence
when an episode ends; reset time counts in the wall clock. Rendering is off.

    python -m benchmarks.throughput --json benchmarks/results/throughput.json
    tae-stress bench throughput --json OUT
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from benchmarks.report import header, publish
from generators.errors import BadInput

TAE_ENV = "TAE-Stress-v1"
HIGHWAY_ENV = "highway-v0"
HIGHWAY_FAST_ENV = "highway-fast-v0"
#: Config shared by TAE-Stress-v1 and highway-v0 (plus vehicles_count).
COMMON_CONFIG = {"lanes_count": 4, "simulation_frequency": 10, "policy_frequency": 1, "duration": 40}
#: Vehicles count of highway-fast-v0's defaults.
FAST_VEHICLES = 20
#: Acceptance targets: (name, env measured, baseline env, vehicles, minimum ratio, goal ratio).
TARGETS = (
    ("tae_50_vs_highway_v0_50", TAE_ENV, HIGHWAY_ENV, 50, 10.0, 20.0),
    ("tae_20_vs_highway_fast_v0", TAE_ENV, HIGHWAY_FAST_ENV, 20, 1.0, None),
)
NOTES = [
    "highway-v0 checks every vehicle pair for collisions each simulation step (highway-env's default); "
    "highway-fast-v0 checks only the ego's collisions; TAE-Stress-v1 checks every pair with a broad phase.",
    "Reset time (when an episode ends) counts in the wall clock; the first reset of each env and env construction "
    "are not timed.",
    "Same ego actions for every env: seeded random DiscreteMetaAction ints; reset seeds from the same generator.",
    "Rendering off; TAE-Stress-v1 uses 1 torch and BLAS thread (its default torch_threads) and its default "
    "inference backend (cpu).",
    "TAE-Stress-v1 also ends an episode when the ego leaves the road (its offroad_terminal default True; "
    "highway-env's is False); the episode ends per env are in terminated / truncated.",
]


def env_cases(counts: Sequence[int]) -> list[dict[str, Any]]:
    """The measured envs: TAE-Stress-v1 and highway-v0 per vehicles count, then highway-fast-v0 at its defaults."""
    cases = []
    for n in counts:
        config = {**COMMON_CONFIG, "vehicles_count": int(n)}
        cases.append({"env": TAE_ENV, "vehicles": int(n), "config": config, "collision_checks": "all pairs"})
        cases.append({"env": HIGHWAY_ENV, "vehicles": int(n), "config": config, "collision_checks": "all pairs"})
    cases.append({"env": HIGHWAY_FAST_ENV, "vehicles": FAST_VEHICLES, "config": None, "collision_checks": "ego only"})
    return cases


def _make_env(case: dict[str, Any]):
    import gymnasium as gym
    import highway_env

    import tae_env  # noqa: F401  (registers TAE-Stress-v1)

    gym.register_envs(highway_env)
    if case["config"] is None:
        return gym.make(case["env"])
    return gym.make(case["env"], config=dict(case["config"]))


class _Runner:
    """One env with its own action generator; runs for a wall-clock budget and counts steps and resets."""

    def __init__(self, case: dict[str, Any], seed: int) -> None:
        self.case = case
        self.env = _make_env(case)
        self.rng = np.random.default_rng(seed)
        self.n_actions = int(self.env.action_space.n)
        self.env.reset(seed=self._reset_seed())
        self.rates: list[float] = []
        self.steps = 0
        self.resets = 0
        self.terminated = 0
        self.truncated = 0
        self.seconds = 0.0

    def _reset_seed(self) -> int:
        return int(self.rng.integers(2**31 - 1))

    def run_round(self, seconds: float) -> float:
        """Step for ``seconds`` of wall clock (resets included); returns this round's steps/s."""
        steps = 0
        t0 = time.perf_counter()
        elapsed = 0.0
        while elapsed < seconds:
            _, _, terminated, truncated, _ = self.env.step(int(self.rng.integers(self.n_actions)))
            steps += 1
            if terminated or truncated:
                self.env.reset(seed=self._reset_seed())
                self.resets += 1
                self.terminated += bool(terminated)
                self.truncated += bool(truncated and not terminated)
            elapsed = time.perf_counter() - t0
        rate = steps / elapsed
        self.rates.append(rate)
        self.steps += steps
        self.seconds += elapsed
        return rate

    def close(self) -> None:
        self.env.close()


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def _ratio(a: float | None, b: float | None) -> float | None:
    return None if a is None or b is None or b <= 0 else a / b


def measure_throughput(
    seconds: float = 8.0,
    rounds: int = 5,
    counts: Sequence[int] = (20, 50),
    seed: int = 0,
    log: Callable[[str], None] | None = _log,
) -> dict[str, Any]:
    """Measure env steps/s of every case of :func:`env_cases`, interleaved over ``rounds`` rounds of ``seconds`` s.

    Returns ``settings``, ``notes``, ``runs`` (per env: median and per-round steps/s, ratios to the baselines) and
    ``targets`` (acceptance targets with ``pass``; ``None`` where the needed case was not measured). ``log`` gets one
    line per round and env (default: stderr; ``None`` for silence).
    """
    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise BadInput(f"--seconds {seconds!r}: expected seconds per round > 0")
    if isinstance(rounds, bool) or not isinstance(rounds, int) or rounds < 1:
        raise BadInput(f"--rounds {rounds!r}: expected an integer >= 1")
    counts = list(counts)
    if not counts or any(isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= 500 for n in counts):
        raise BadInput(f"--counts {counts!r}: expected one or more vehicles counts, integers in [0, 500]")
    if len(set(counts)) != len(counts):
        raise BadInput(f"--counts {counts!r}: repeated vehicles count; give each count once")
    cases = env_cases(counts)
    runners = []
    try:
        for case in cases:
            if log:
                log(f"building {case['env']} ({case['vehicles']} vehicles)")
            runners.append(_Runner(case, seed))
        for r in range(rounds):
            shift = r % len(runners)
            for runner in runners[shift:] + runners[:shift]:
                rate = runner.run_round(seconds)
                if log:
                    log(
                        f"round {r + 1}/{rounds}  {runner.case['env']:<16} {runner.case['vehicles']:>3} vehicles: "
                        f"{rate:8.2f} steps/s"
                    )
    finally:
        for runner in runners:
            runner.close()

    median = {(x.case["env"], x.case["vehicles"]): statistics.median(x.rates) for x in runners}
    runs = []
    for x in runners:
        env, n = x.case["env"], x.case["vehicles"]
        runs.append(
            {
                "env": env,
                "vehicles": n,
                "config": x.case["config"] if x.case["config"] is not None else "highway-fast-v0 defaults",
                "simulation_frequency": int(x.env.unwrapped.config["simulation_frequency"]),
                "lanes_count": int(x.env.unwrapped.config["lanes_count"]),
                "collision_checks": x.case["collision_checks"],
                "steps_per_s_median": median[(env, n)],
                "steps_per_s_rounds": x.rates,
                "steps": x.steps,
                "resets": x.resets,
                "terminated": x.terminated,
                "truncated": x.truncated,
                "seconds": x.seconds,
                "ratio_to_highway_v0": _ratio(median[(env, n)], median.get((HIGHWAY_ENV, n))),
                "ratio_to_highway_fast_v0": (
                    _ratio(median[(env, n)], median.get((HIGHWAY_FAST_ENV, FAST_VEHICLES)))
                    if n == FAST_VEHICLES
                    else None
                ),
            }
        )
    targets = []
    for name, env, baseline, n, minimum, goal in TARGETS:
        base_n = FAST_VEHICLES if baseline == HIGHWAY_FAST_ENV else n
        ratio = _ratio(median.get((env, n)), median.get((baseline, base_n)))
        targets.append(
            {
                "name": name,
                "measured": f"{env} at {n} vehicles / {baseline} at {base_n} vehicles (steps/s)",
                "ratio": ratio,
                "minimum_ratio": minimum,
                "goal_ratio": goal,
                "pass": None if ratio is None else ratio >= minimum,
                "goal_met": None if ratio is None or goal is None else ratio >= goal,
            }
        )
    return {
        "settings": {
            "seconds_per_round": float(seconds),
            "rounds": rounds,
            "counts": counts,
            "seed": seed,
            "common_config": COMMON_CONFIG,
            "action_type": "DiscreteMetaAction",
            "render": False,
        },
        "notes": NOTES,
        "runs": runs,
        "targets": targets,
    }


def _fmt(value: float | None, suffix: str = "") -> str:
    return "-" if value is None else f"{value:.2f}{suffix}"


def markdown_table(result: dict[str, Any]) -> str:
    """The measured rates and the acceptance targets as markdown tables, with the notes below."""
    lines = [
        "| env | vehicles | sim Hz | collision checks | steps/s (median) | rounds (steps/s) | vs highway-v0 "
        "| vs highway-fast-v0 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for run in result["runs"]:
        rounds = ", ".join(f"{v:.1f}" for v in run["steps_per_s_rounds"])
        lines.append(
            f"| {run['env']} | {run['vehicles']} | {run['simulation_frequency']} | {run['collision_checks']} "
            f"| {run['steps_per_s_median']:.2f} | {rounds} | {_fmt(run['ratio_to_highway_v0'], 'x')} "
            f"| {_fmt(run['ratio_to_highway_fast_v0'], 'x')} |"
        )
    lines += ["", "| target | ratio | minimum | goal | result |", "|---|---|---|---|---|"]
    for t in result["targets"]:
        verdict = "not measured" if t["pass"] is None else ("pass" if t["pass"] else "FAIL")
        if t["goal_met"] is not None:
            verdict += ", goal met" if t["goal_met"] else ", goal not met"
        lines.append(
            f"| {t['measured']} | {_fmt(t['ratio'], 'x')} | {t['minimum_ratio']:g}x "
            f"| {'-' if t['goal_ratio'] is None else format(t['goal_ratio'], 'g') + 'x'} | {verdict} |"
        )
    lines.append("")
    lines += [f"- {note}" for note in result["notes"]]
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of the benchmark (shared by ``python -m benchmarks.throughput`` and ``tae-stress bench``)."""
    parser.add_argument("--seconds", type=float, default=8.0, help="wall-clock seconds per env and round (default 8)")
    parser.add_argument("--rounds", type=int, default=5, help="interleaved rounds; the median is reported (default 5)")
    parser.add_argument(
        "--counts", type=int, nargs="+", default=[20, 50], help="vehicles counts of TAE-Stress-v1 and highway-v0"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the ego actions and reset seeds (default 0)")
    parser.add_argument("--json", help="write the result here (atomically)")


def run(args: argparse.Namespace, argv: list[str] | None, command: str | None = None) -> dict[str, Any]:
    """Measure with parsed ``args``, print the JSON and the table, write ``--json``; returns the result."""
    measured = measure_throughput(args.seconds, args.rounds, args.counts, args.seed)
    result = {**header("throughput", argv), **measured}
    if command is not None:
        result["command"] = command
    table = markdown_table(result)
    result["table_markdown"] = table
    publish(result, args.json)
    print("\n" + table)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        run(args, argv)
    except BadInput as exc:
        print(f"throughput: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
