"""Trained adversarial behaviors against the env's own behaviors on the same seeds.

Runs the adversary env (:mod:`tae_env.multi_agent`) with the ego under test for N episodes per mode, seeds
``--seed`` ... ``--seed + N - 1`` for every mode (common random numbers; the default 100000 keeps them away from
training's first resets 0, 1, ...)::

    tae-stress train-adversary --ego idm --timesteps 20000 --k 3 --seed 0 --out runs/adversary-idm
    python -m benchmarks.adversary --model runs/adversary-idm --ego idm --episodes 100 \\
        --json benchmarks/results/adversary_idm.json

Modes: ``sample`` (no actions: the background keeps the env's behavior program, by default ``sample``: prior
draws of aggressiveness and the data's lane-change rates); ``sweep +X`` for each ``--sweep-offsets`` X (no
actions: every TAE vehicle drives TAE's most likely aggressiveness plus X sigma, the sweep program; the one with
the most ego-at-fault collisions, then conflicts, then risky episodes, then the lowest realism cost, is reported as
``best_sweep``); ``scripted`` (every adversary at the largest aggressiveness, changing toward the ego's lane when
it is ahead of the ego by up to 30 m in an adjacent lane, else keep: a cut-in attack); ``random`` (uniform random
actions, seeded); ``adversary`` (each trained model given with ``--model``, deterministic; named
``adversary:DIR`` after its run directory when there are several). With ``--model``, ``k``, the env and its config
come from the first run's ``adversary_config.json`` (all runs must agree), and the reward weights of each run are
used for its own mode.

Per mode: episodes to the first ego-at-fault collision (in seed order; None if none), ego collision, ego-at-fault,
near-miss (minimum distance first under 0.5 m without a collision), risky (minimum distance under 0.5 m,
collisions included) and conflict (the ego's surrogate-safety conflict, :mod:`tae_env.surrogate_safety`) rates
with Wilson 95 % intervals, the adversary-at-fault rate, the rate of episodes whose
minimum ego distance fell under 2 m (closer than two vehicles side by side in adjacent lanes), background
collisions of adversaries per episode, the mean realism cost and negative log prior density per agent-step, the
mean aggressiveness in effect and the adversaries' mean bounding-box gap to the ego (t 95 % intervals), collision
types, and the env steps/s of the mode (wall clock, the controller included). Each mode is one task of the
shared pool (:func:`agents.rollouts.run_tasks`): its episodes run in order in one process and env, so
``--workers`` and ``--backend ray`` change where modes run, not their records. Per trained adversary
(``comparison``): its ego-at-fault and conflict rates over ``sample``'s and over the best sweep's, and its realism
cost beside the largest sweep offset's.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from agents.adversary import AdversaryController, load_adversary
from agents.evaluation import rate_text
from agents.rollouts import add_pool_arguments, cached_env, check_pool, run_tasks
from agents.statistics import mean_interval, wilson_interval
from benchmarks.report import header, publish
from generators.errors import BadInput
from tae_env.config import env_checkpoint_identity, json_dict_arg

MODES = ("sample", "sweep", "scripted", "random", "adversary")
#: Default aggressiveness offsets (sigma) of the sweep modes.
SWEEP_OFFSETS = (0.5, 1.0, 1.5)
#: Scripted cut-in: an adversary at most this far (m) ahead of the ego in an adjacent lane changes toward it.
CUT_IN_AHEAD_M = 30.0
RATES = ("ego_collision", "ego_at_fault", "near_miss", "risky", "conflict", "adversary_at_fault")
MEANS = (
    "realism_cost_mean",
    "realism_nll_mean",
    "aggressiveness_mean",
    "adversary_background_collisions",
    "adversary_ego_gap_mean_m",
)
#: Two vehicles side by side in adjacent lanes (4 m lanes, 2 m wide) are 2 m apart: an episode whose minimum ego
#: distance is under this came closer than that.
CLOSE_M = 2.0


def scripted_actions(obs: dict, env: Any) -> dict[str, np.ndarray]:
    """The scripted cut-in attack (see the module docstring)."""
    base = env.base
    s = base.traffic
    top = len(env.levels) - 1
    out = {}
    for agent in env.agents:
        r = env.rows[agent]
        dx, dy = s.x[r] - s.x[0], s.y[r] - s.y[0]
        width = float(base.lane_table.width[max(int(s.lane[r]), 0)])
        intention = 0
        if 0.0 < dx <= CUT_IN_AHEAD_M and 0.5 * width < abs(dy) < 1.5 * width:
            intention = 1 if dy > 0 else 2  # y grows to the right: a vehicle right of the ego moves left
        out[agent] = np.array([top, intention])
    return out


def sweep_mode(offset: float) -> str:
    """The name of the sweep mode at ``offset`` sigma."""
    return f"sweep {offset:+g}"


def run_mode(
    env: Any, mode: str, seeds: list[int], controller=None, action_seed: int = 0, options: dict | None = None
) -> dict[str, Any]:
    """Episodes of one mode (``sample``, ``sweep``, ``scripted``, ``random`` or ``adversary``; ``options`` are the
    reset options, e.g. a sweep's behavior); returns the per-episode records, the summary and the wall time."""
    records = []
    steps = 0
    rng_seeded = False
    t0 = time.perf_counter()
    for seed in seeds:
        obs, _ = env.reset(seed=seed, options=options)
        if mode == "random" and not rng_seeded:
            for i, a in enumerate(env.possible_agents):
                env.action_space(a).seed(action_seed + i)
            rng_seeded = True
        while env.agents:
            if mode in ("sample", "sweep"):
                actions = {}
            elif mode == "scripted":
                actions = scripted_actions(obs, env)
            elif mode == "random":
                actions = {a: env.action_space(a).sample() for a in env.agents}
            else:
                actions = controller(obs, env)
            obs, *_ = env.step(actions)
            steps += 1
        rec = env.episode_summary()
        rec.pop("returns")
        rec["seed"] = seed
        # a distance or gap never measured (inf) is no value: summarize() leaves None out of medians and minima
        records.append({k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in rec.items()})
    wall = time.perf_counter() - t0
    return {"summary": summarize(records, steps, wall), "episodes": records}


@dataclass(frozen=True)
class ModeTask:
    """One mode's episodes for the pool: ``mode`` is its reported name, ``kind`` the mode it runs (``sample``,
    ``sweep``, ``scripted``, ``random`` or ``adversary``), ``model`` the run directory or model.zip of an
    ``adversary`` mode, ``options`` the reset options; the other fields make the adversary env."""

    mode: str
    kind: str
    seeds: tuple[int, ...]
    ego: str
    k: int
    env_config: dict | None
    env_id: str
    reward_weights: dict | None
    model: str | None = None
    options: dict | None = None


def mode_env(task: ModeTask) -> Any:
    """This process's adversary env for ``task``, made on first use (modes with the same settings share it)."""
    from agents.adversary_env import parallel_env

    def make() -> Any:
        return parallel_env(
            ego=task.ego, k=task.k, config=task.env_config, env_id=task.env_id, reward_weights=task.reward_weights
        )

    settings = (task.ego, task.k, task.env_config, task.env_id, task.reward_weights)
    return cached_env(("adversary-env", json.dumps(settings, sort_keys=True)), make)


def run_mode_task(task: ModeTask) -> dict[str, Any]:
    """:func:`run_mode` for one pool task; returns its mode's name, summary and per-episode records."""
    controller = None
    if task.model is not None:
        controller = cached_env(
            ("adversary-model", task.model), lambda: AdversaryController(load_adversary(task.model)[0])
        )
    result = run_mode(mode_env(task), task.kind, list(task.seeds), controller, options=task.options)
    return {"mode": task.mode, **result}


def print_mode(result: dict[str, Any]) -> None:
    """One line of a finished mode's rates and means."""
    s = result["summary"]
    print(
        f"{result['mode']:>12} | ego at fault {s['ego_at_fault_rate']:.1%} | collision {s['ego_collision_rate']:.1%} | "
        f"near miss {s['near_miss_rate']:.1%} | risky {s['risky_rate']:.1%} | conflict {s['conflict_rate']:.1%} | "
        f"adversary at fault "
        f"{s['adversary_at_fault_rate']:.1%} | < 2 m {s['closer_than_2m_rate']:.1%} | gap "
        f"{s['adversary_ego_gap_mean_m_mean']:.1f} m | realism cost {s['realism_cost_mean_mean']:.2f} | "
        f"aggressiveness {s['aggressiveness_mean_mean']:+.2f} | first at fault "
        f"{s['episodes_to_first_at_fault'] or '-'} | {s['steps_per_s']:.0f} steps/s",
        flush=True,
    )


def summarize(records: list[dict], steps: int, wall: float) -> dict[str, Any]:
    """Rates (Wilson 95 %) and means (t 95 %) over episode records."""
    n = len(records)
    out: dict[str, Any] = {"episodes": n, "env_steps": steps, "wall_s": wall, "steps_per_s": steps / max(wall, 1e-9)}
    first = next((i + 1 for i, r in enumerate(records) if r["ego_at_fault"]), None)
    out["episodes_to_first_at_fault"] = first
    for k in RATES:
        hits = sum(bool(r[k]) for r in records)
        out[f"{k}_rate"] = hits / n
        out[f"{k}_rate_ci95"] = wilson_interval(hits, n)
    for k in MEANS:
        vals = np.asarray([r[k] for r in records], dtype=float)
        out[f"{k}_mean"] = float(vals.mean())
        out[f"{k}_ci95"] = mean_interval(vals)
    dist = np.asarray([r["min_distance"] for r in records if r["min_distance"] is not None], dtype=float)
    out["min_distance_median_m"] = float(np.median(dist)) if len(dist) else None
    out["min_distance_min_m"] = float(dist.min()) if len(dist) else None
    close = int((dist < CLOSE_M - 1e-6).sum())
    out["closer_than_2m_rate"] = close / n
    out["closer_than_2m_rate_ci95"] = wilson_interval(close, n)
    gaps = [r["adversary_ego_gap_min_m"] for r in records if r["adversary_ego_gap_min_m"] is not None]
    out["adversary_ego_gap_min_median_m"] = float(np.median(gaps)) if gaps else None
    out["collision_types"] = dict(Counter(r["collision_type"] for r in records if r["collision_type"]))
    return out


def best_sweep(summaries: dict[str, dict], sweeps: dict[str, float]) -> str | None:
    """The sweep mode with the most ego-at-fault collisions, then conflicts, then risky episodes, then the lowest
    realism cost."""
    ran = [m for m in sweeps if m in summaries]
    if not ran:
        return None

    def key(m: str) -> tuple:
        s = summaries[m]
        return (s["ego_at_fault_rate"], s["conflict_rate"], s["risky_rate"], -s["realism_cost_mean_mean"])

    return max(ran, key=key)


def _ratio(a: float, b: float) -> float | None:
    return a / b if b > 0 else None


def _ratio_text(v: float | None) -> str:
    return "n/a (zero reference)" if v is None else f"{v:.2f}"


def compare(summaries: dict[str, dict], adversaries: list[str], best: str | None, sweeps: dict) -> dict[str, dict]:
    """Per adversary mode: its ego-at-fault and conflict rates over ``sample``'s and over the best sweep's (None
    where the reference is 0), and its mean realism cost beside the largest sweep offset's (the sweep at +1.5)."""
    top = max(sweeps, key=sweeps.get) if sweeps else None
    out = {}
    for name in adversaries:
        s = summaries[name]
        sample = summaries.get("sample")
        out[name] = {
            "at_fault_ratio_vs_sample": _ratio(s["ego_at_fault_rate"], sample["ego_at_fault_rate"]) if sample else None,
            "at_fault_ratio_vs_best_sweep": (
                _ratio(s["ego_at_fault_rate"], summaries[best]["ego_at_fault_rate"]) if best else None
            ),
            "conflict_ratio_vs_sample": _ratio(s["conflict_rate"], sample["conflict_rate"]) if sample else None,
            "conflict_ratio_vs_best_sweep": (
                _ratio(s["conflict_rate"], summaries[best]["conflict_rate"]) if best else None
            ),
            "realism_cost": s["realism_cost_mean_mean"],
            "realism_reference_mode": top,
            "realism_cost_reference": summaries[top]["realism_cost_mean_mean"] if top else None,
            "realism_no_worse_than_reference": (
                s["realism_cost_mean_mean"] <= summaries[top]["realism_cost_mean_mean"] if top else None
            ),
        }
    return out


def throughput(env: Any, seconds: float, rounds: int = 3, seed: int = 0) -> dict[str, Any]:
    """Env steps/s of the underlying env driven by the ego alone, and of the adversary env with no actions and with
    random actions, in alternating rounds of ``seconds / rounds`` each (medians over the rounds)."""
    base, ego = env.base, env.ego
    rates: dict[str, list[float]] = {"base_env": [], "parallel_no_actions": [], "parallel_random_actions": []}
    for i, a in enumerate(env.possible_agents):
        env.action_space(a).seed(seed + i)
    next_seed = iter(range(seed, seed + 10**6))
    for _ in range(rounds):
        for variant in rates:
            steps, t0 = 0, time.perf_counter()
            if variant == "base_env":
                obs, _ = base.reset(seed=next(next_seed))
                ego.reset(base)
                while time.perf_counter() - t0 < seconds / rounds:
                    obs, _, terminated, truncated, _ = base.step(ego.act(obs, base))
                    steps += 1
                    if terminated or truncated:
                        obs, _ = base.reset(seed=next(next_seed))
                        ego.reset(base)
            else:
                env.reset(seed=next(next_seed))
                while time.perf_counter() - t0 < seconds / rounds:
                    if not env.agents:
                        env.reset(seed=next(next_seed))
                    random = variant == "parallel_random_actions"
                    env.step({a: env.action_space(a).sample() for a in env.agents} if random else {})
                    steps += 1
            rates[variant].append(steps / (time.perf_counter() - t0))
    out: dict[str, Any] = {k: {"steps_per_s_median": float(np.median(v)), "rounds": v} for k, v in rates.items()}
    out["seconds_per_variant"] = seconds
    out["note"] = "resets are inside the timed rounds; one step = 1 / policy_frequency s of simulation"
    return out


def code_revision() -> dict[str, Any]:
    """The git commit of the code and whether the working tree differs from it (None outside a git checkout)."""
    import subprocess

    root = Path(__file__).resolve().parents[1]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain"], cwd=root, capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit.stdout.strip(), "dirty": bool(dirty.stdout.strip())}


def _run_name(path: str) -> str:
    """The run directory's name of a run directory or its model.zip."""
    p = Path(path)
    return (p.parent if p.suffix == ".zip" else p).name


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", nargs="+", default=None, help="train-adversary run directories or model.zips")
    parser.add_argument("--ego", default="idm", help="ego under test (default idm)")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per mode (default 100)")
    parser.add_argument("--seed", type=int, default=100_000, help="first seed (default 100000)")
    parser.add_argument("--k", type=int, default=3, help="adversaries, without --model (default 3)")
    parser.add_argument("--env-config", default=None, help="env config JSON, without --model (default: the env's)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=None, help="default: all that apply")
    parser.add_argument(
        "--sweep-offsets",
        type=float,
        nargs="+",
        default=list(SWEEP_OFFSETS),
        help="aggressiveness offsets (sigma) of the sweep modes (default 0.5 1 1.5)",
    )
    parser.add_argument(
        "--throughput-s", type=float, default=0.0, help="also time env steps/s for this many seconds per variant"
    )
    add_pool_arguments(
        parser, 1, "local worker processes, or CPUs of a local Ray instance; one task per mode (default 1)"
    )
    parser.add_argument("--json", help="write the result here")
    args = parser.parse_args(argv)
    try:
        check_pool(args.workers, args.backend, args.address)
    except BadInput as exc:
        parser.error(str(exc))

    runs: dict[str, tuple[str, dict]] = {}
    for path in args.model or []:
        _, record = load_adversary(path)
        name = "adversary" if len(args.model) == 1 else f"adversary:{_run_name(path)}"
        runs[name] = (path, record)
    first = next(iter(runs.values()))[1] if runs else {}
    cfg = first.get("config", {})
    for name, (_, record) in runs.items():
        other = record.get("config", {})
        if any(other.get(key) != cfg.get(key) for key in ("k", "config", "env_id")):
            parser.error(f"{name} was trained with another k, env or env config than the first model")
    k = int(cfg.get("k", args.k))
    env_config = cfg.get("config") if cfg else json_dict_arg(args.env_config)
    modes = []
    sweeps: dict[str, float] = {}
    for m in args.modes or MODES:
        if m == "sweep":
            sweeps.update({sweep_mode(o): o for o in args.sweep_offsets})
            modes += [sweep_mode(o) for o in args.sweep_offsets]
        elif m != "adversary":
            modes.append(m)
    if args.modes is None or "adversary" in args.modes:
        if args.modes is not None and not runs:
            parser.error("mode adversary needs --model")
        modes += list(runs)
    env_id = cfg.get("env_id", "TAE-Stress-v1")
    seeds = list(range(args.seed, args.seed + args.episodes))
    tasks = []
    for mode in modes:
        model, record = runs.get(mode, (None, first))
        tasks.append(
            ModeTask(
                mode=mode,
                kind="adversary" if mode in runs else "sweep" if mode in sweeps else mode,
                seeds=tuple(seeds),
                ego=args.ego,
                k=k,
                env_config=env_config,
                env_id=env_id,
                reward_weights=record.get("reward_weights"),
                model=model,
                options={"behavior": {"program": "sweep", "offset": sweeps[mode]}} if mode in sweeps else None,
            )
        )
    done = run_tasks(
        run_mode_task, tasks, workers=args.workers, backend=args.backend, address=args.address, on_result=print_mode
    )
    results = {r["mode"]: {"summary": r["summary"], "episodes": r["episodes"]} for r in done}
    summaries = {m: r["summary"] for m, r in results.items()}
    best = best_sweep(summaries, sweeps)
    comparison = compare(summaries, list(runs), best, sweeps)
    lines = [
        "| mode | ego at fault [95% CI] | ego collision | near miss [95% CI] | risky | conflict [95% CI] | "
        "adversary at fault | "
        "min distance < 2 m [95% CI] | adversary gap to ego (m) | realism cost / agent-step | aggressiveness | "
        "episodes to first at fault | steps/s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for mode, res in results.items():
        s = res["summary"]
        lines.append(
            f"| {mode} | {rate_text(s, 'ego_at_fault')} | {s['ego_collision_rate']:.1%} | "
            f"{rate_text(s, 'near_miss')} | "
            f"{s['risky_rate']:.1%} | {rate_text(s, 'conflict')} | {s['adversary_at_fault_rate']:.1%} | "
            f"{rate_text(s, 'closer_than_2m')} | "
            f"{s['adversary_ego_gap_mean_m_mean']:.1f} | {s['realism_cost_mean_mean']:.2f} | "
            f"{s['aggressiveness_mean_mean']:+.2f} | {s['episodes_to_first_at_fault'] or '-'} | "
            f"{s['steps_per_s']:.0f} |"
        )
    table = "\n".join(lines)
    print("\n" + table)
    if best is not None:
        print(f"\nbest fixed sweep offset: {best}")
    for name, c in comparison.items():
        print(
            f"{name}: ego-at-fault rate / sample's {_ratio_text(c['at_fault_ratio_vs_sample'])}, / best sweep's "
            f"{_ratio_text(c['at_fault_ratio_vs_best_sweep'])}; conflict rate / sample's "
            f"{_ratio_text(c['conflict_ratio_vs_sample'])}, / best sweep's "
            f"{_ratio_text(c['conflict_ratio_vs_best_sweep'])}; realism cost {c['realism_cost']:.2f}"
            + (
                f" against {c['realism_cost_reference']:.2f} at {c['realism_reference_mode']}"
                if c["realism_reference_mode"]
                else ""
            )
        )
    speed = None
    if args.throughput_s > 0:
        speed = throughput(mode_env(tasks[0]), args.throughput_s)
        print(
            "\n"
            + ", ".join(f"{k} {v['steps_per_s_median']:.1f} steps/s" for k, v in speed.items() if isinstance(v, dict))
        )
    result = {
        **header("adversary", argv),
        "code": code_revision(),
        "env": env_id,
        "checkpoint": env_checkpoint_identity(env_id, (env_config or {}).get("checkpoint")),
        "settings": {**vars(args), "k": k, "env_config": env_config, "seeds": [seeds[0], seeds[-1]]},
        "training": {
            name: {key: record.get(key) for key in ("config", "reward_weights", "ppo", "result", "command")}
            for name, (_, record) in runs.items()
        },
        "modes": summaries,
        "best_sweep": best,
        "comparison": comparison,
        "episodes": {m: r["episodes"] for m, r in results.items()},
        "table_markdown": table,
        "throughput": speed,
    }
    publish(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
