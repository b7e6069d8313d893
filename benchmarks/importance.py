"""Importance-sampled naturalistic collision rate: rare collisions estimated from episodes under a proposal tilted
toward aggressive latents, against naive Monte Carlo.

Under the natural prior every background vehicle's aggressiveness score u (the standard score of ln time headway)
is drawn from N(0, 1). The proposal draws them from N(-shift, 1), ``shift`` sigma more aggressive (the env's
``{"program": "sample", "shift": shift}``); each episode is weighted by the likelihood ratio of its draws,
w = prod p(u_i) / q(u_i) = exp(sum(shift * u_i + shift^2 / 2)) (``episode_metrics["log_likelihood_ratio"]``), so
mean(w * 1[event]) is an unbiased estimate of the event's rate under the natural prior. The 95% interval is a
Student-t interval of that mean (and a seeded bootstrap percentile interval beside it).

Three runs on disjoint seeds: a long naive run (the reference), the IS run with N episodes, and the naive estimate
from the first N episodes of the reference. ``--defensive a`` draws the tilted scores from the defensive mixture
a N(0, 1) + (1 - a) N(-shift, 1) (Hesterberg 1995), whose weights stay below (1 / a) per tilted vehicle.
``--pilot-shifts`` chooses the shift on seeds of its own first (``--pilot-episodes`` per candidate): the one with
the smallest second moment mean(w^2 1[event]) of ``--pilot-event``'s IS terms (the per-episode variance up to the
same p^2) among those with at least ``PILOT_MIN_HITS`` hits; the reported runs never see the pilot's seeds.

Events: ``collision`` (the ego collides), ``any_collision`` (the ego or any pair of background vehicles collides),
``ttc_below_2s`` (the ego collides or its minimum time-to-collision falls under 2 s, a common surrogate of a
critical conflict) and ``conflict`` (the ego collides or
has a conflict of :mod:`tae_env.surrogate_safety`: TTC < 1.5 s, DRAC > 3.4 m/s^2 or a same-lane time headway under
0.5 s). Reported per event: the estimates with intervals, whether the IS estimate's interval covers the reference,
the per-episode variance of the IS terms against the naive variance p (1 - p) at the reference rate (their ratio is
the factor by which IS needs fewer episodes) with a 95 % interval from a joint bootstrap of both runs (each
resampled on its own), and the IS run's hits: how many, their weights' effective sample size
(sum w)^2 / sum w^2 and the largest weight's share of their sum. A ratio resting on a few hits, or on one heavy
weight, is not yet a result.

    tae-stress bench importance --env TAE-Stress-Merge-v1 --shift 0.6 --episodes 400 --reference-episodes 4000 \\
        --json benchmarks/results/importance.json
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from agents.rollouts import IDM_EGO, idm_ego_env, play_episode, run_tasks
from agents.statistics import bootstrap_interval, mean_interval, wilson_interval
from benchmarks.report import command_main, header, provenance, publish
from generators.atomic_io import atomic_write_json
from generators.errors import BadInput
from tae_env.config import env_checkpoint_identity, json_dict_arg

EVENTS = ("collision", "any_collision", "ttc_below_2s", "conflict")
CRITICAL_TTC_S = 2.0
BOOTSTRAP_RESAMPLES = 4000
IS_SEED_BASE = 1_000_000  # the IS run's seeds, disjoint from the reference run's
PILOT_SEED_BASE = 2_000_000  # the shift pilot's seeds, disjoint from both
PILOT_MIN_HITS = 3


def run_episode(task: tuple[str, float, int, dict, int | str, float]) -> dict:
    """One episode of ``env_id`` under ``sample`` behaviors with ``shift`` (and the ``defensive`` share) and
    ``seed``, highway-env's IDM+MOBIL vehicle as the ego; returns the events and ln p/q of the episode's draws."""
    env_id, shift, seed, config, tilted, defensive = task
    env = idm_ego_env(env_id, config)
    behavior = {"program": "sample", "shift": shift, "shift_vehicles": tilted}
    if shift != 0.0:
        behavior["defensive"] = defensive
    info = play_episode(env, seed, options={"behavior": behavior}).info
    m = info["episode_metrics"]
    return {
        "seed": seed,
        "shift": shift,
        "collision": bool(m["collision"]),
        "any_collision": bool(m["collision"] or m["background_collisions"] > 0),
        "ttc_below_2s": bool(m["collision"] or m["min_ttc"] < CRITICAL_TTC_S),
        "conflict": bool(m["collision"] or m["conflict"]),
        "log_likelihood_ratio": float(m["log_likelihood_ratio"]),
    }


def mean_bootstrap_interval(terms: np.ndarray, seed: int) -> list[float]:
    """Percentile bootstrap 95% interval of the mean of ``terms`` [N] (seeded; a constant sample's is its value)."""
    if terms.std() == 0.0:
        return [float(terms.mean()), float(terms.mean())]
    return bootstrap_interval((terms,), np.mean, np.random.default_rng(seed), BOOTSTRAP_RESAMPLES)


def _variance_ratio(ref: np.ndarray, terms: np.ndarray, axis: int = -1) -> np.ndarray:
    """Naive per-episode variance at the reference's rate over the IS terms' variance (vectorized over ``axis``)."""
    p = ref.mean(axis=axis)
    return p * (1.0 - p) / terms.var(axis=axis, ddof=1)


def hit_weights(w: np.ndarray) -> dict:
    """The IS run's hits: their number, the effective sample size of their weights ``w`` [hits] and the largest
    weight's share of their sum."""
    if not len(w):
        return {"hits": 0, "effective_sample_size": 0.0, "max_share": None}
    return {
        "hits": len(w),
        "effective_sample_size": float(w.sum() ** 2 / (w * w).sum()),
        "max_share": float(w.max() / w.sum()),
    }


def estimate(reference: list[dict], proposal: list[dict], n: int, seed: int = 0) -> dict:
    """The estimates per event from the reference (naive, long), its first ``n`` episodes and the IS run."""
    w = np.exp(np.array([r["log_likelihood_ratio"] for r in proposal]))
    out: dict = {
        "weights": {
            "mean": float(w.mean()),  # E_q[w] = 1 in expectation
            "effective_sample_size": float(w.sum() ** 2 / (w * w).sum()),
            "max_share": float(w.max() / w.sum()),
        }
    }
    for ev in EVENTS:
        ref = np.array([r[ev] for r in reference], dtype=float)
        naive = ref[:n]
        hit = np.array([r[ev] for r in proposal], dtype=float)
        terms = w * hit
        p_ref = float(ref.mean())
        ci_is = mean_interval(terms)
        var_naive = p_ref * (1.0 - p_ref)
        var_is = float(terms.var(ddof=1))
        out[ev] = {
            "reference": {"episodes": len(ref), "rate": p_ref, "ci95": wilson_interval(int(ref.sum()), len(ref))},
            "naive": {"episodes": n, "rate": float(naive.mean()), "ci95": wilson_interval(int(naive.sum()), n)},
            "importance": {
                "episodes": len(terms),
                "rate": float(terms.mean()),
                "ci95": ci_is,
                "ci95_bootstrap": mean_bootstrap_interval(terms, seed),
                "proposal_event_rate": float(hit.mean()),
            },
            "importance_covers_reference": bool(ci_is[0] <= p_ref <= ci_is[1]),
            "per_episode_variance": {"naive_at_reference_rate": var_naive, "importance": var_is},
            "variance_ratio_naive_over_importance": (var_naive / var_is) if var_is > 0 else None,
            "variance_ratio_ci95_joint_bootstrap": (
                bootstrap_interval((ref, terms), _variance_ratio, np.random.default_rng(seed), BOOTSTRAP_RESAMPLES)
                if var_is > 0
                else None
            ),
            "importance_hits": hit_weights(w[hit > 0]),
        }
    return out


def choose_shift(records: dict[float, list[dict]], event: str) -> dict:
    """The pilot's choice among candidate shifts: per shift ``records`` (episodes of :func:`run_episode`), the
    hits and the second moment mean(w^2 1[event]); the chosen one has the smallest among those with at least
    ``PILOT_MIN_HITS`` hits (None when no candidate has that many)."""
    rows = []
    for shift, recs in records.items():
        w = np.exp(np.array([r["log_likelihood_ratio"] for r in recs]))
        hit = np.array([r[event] for r in recs], dtype=float)
        rows.append(
            {
                "shift": shift,
                "episodes": len(recs),
                "hits": int(hit.sum()),
                "second_moment": float(np.mean(w * w * hit)),
            }
        )
    ok = [r for r in rows if r["hits"] >= PILOT_MIN_HITS]
    chosen = min(ok, key=lambda r: r["second_moment"])["shift"] if ok else None
    return {"event": event, "min_hits": PILOT_MIN_HITS, "candidates": rows, "chosen_shift": chosen}


def run(args: argparse.Namespace, argv: list[str] | None = None, command: str | None = None) -> dict:
    if args.episodes < 2 or args.reference_episodes < args.episodes:
        raise BadInput(
            f"need --episodes >= 2 and --reference-episodes >= --episodes, got {args.episodes} and "
            f"{args.reference_episodes}"
        )
    if args.shift <= 0.0:
        raise BadInput(f"--shift must be > 0 (sigma toward aggressive), got {args.shift}")
    config = json_dict_arg(args.env_config)
    tilted = args.tilted
    if tilted != "all":
        try:
            tilted = int(tilted)
        except ValueError:
            raise BadInput(f"--tilted {args.tilted!r}: expected 'all' or an integer k >= 0") from None
    if not 0.0 <= args.defensive < 1.0:
        raise BadInput(f"--defensive must be a share in [0, 1), got {args.defensive}")
    t0 = time.perf_counter()
    pilot = None
    if args.pilot_shifts:
        if any(s <= 0.0 for s in args.pilot_shifts) or args.pilot_episodes < 1:
            raise BadInput(f"--pilot-shifts must be > 0 and --pilot-episodes >= 1, got {args.pilot_shifts}")
        records = {}
        for s in args.pilot_shifts:
            tasks = [
                (args.env, s, PILOT_SEED_BASE + args.seed + i, config, tilted, args.defensive)
                for i in range(args.pilot_episodes)
            ]
            records[s] = run_tasks(run_episode, tasks, workers=args.workers, desc=f"pilot shift {s:+g}")
        pilot = choose_shift(records, args.pilot_event)
        if pilot["chosen_shift"] is None:
            raise BadInput(
                f"no pilot shift reached {PILOT_MIN_HITS} {args.pilot_event} hits in {args.pilot_episodes} episodes "
                f"({pilot['candidates']}); give larger shifts or more --pilot-episodes"
            )
        args.shift = pilot["chosen_shift"]
    ref_tasks = [(args.env, 0.0, args.seed + i, config, tilted, 0.0) for i in range(args.reference_episodes)]
    is_tasks = [
        (args.env, args.shift, IS_SEED_BASE + args.seed + i, config, tilted, args.defensive)
        for i in range(args.episodes)
    ]
    reference = run_tasks(run_episode, ref_tasks, workers=args.workers, desc="naive (reference)")
    proposal = run_tasks(run_episode, is_tasks, workers=args.workers, desc=f"proposal shift {args.shift:+g}")
    result = header("importance", argv)
    if command:
        result["command"] = command
    result.update(
        {
            "env": args.env,
            "checkpoint": env_checkpoint_identity(args.env, config.get("checkpoint")),
            "ego": IDM_EGO,
            "env_config": config,
            "shift_sigma": args.shift,
            "defensive_share": args.defensive,
            "shift_pilot": pilot,
            "tilted_vehicles": tilted,
            "seeds": {
                "reference": [args.seed, args.seed + args.reference_episodes - 1],
                "importance": [IS_SEED_BASE + args.seed, IS_SEED_BASE + args.seed + args.episodes - 1],
                "pilot": [PILOT_SEED_BASE + args.seed, PILOT_SEED_BASE + args.seed + args.pilot_episodes - 1]
                if pilot
                else None,
            },
            "wall_s": time.perf_counter() - t0,
            "estimates": estimate(reference, proposal, args.episodes, seed=args.seed),
            "episodes": {"reference": reference, "importance": proposal},
        }
    )
    print(markdown(result))
    publish({k: v for k, v in result.items() if k != "episodes"}, None)
    if args.json:
        atomic_write_json(Path(args.json), {**result, "provenance": provenance(result)})
    return result


def _bound(value: float | str | None) -> str:
    """An interval bound as the table prints it: a number, "inf", or "n/a" where the bootstrap had none (NaN, which
    a written result holds as None)."""
    if value is None or (isinstance(value, float) and value != value):
        return "n/a"
    return f"{float(value):.2f}"


def markdown(result: dict) -> str:
    """A markdown table of the estimates (of a run, or of a result file read back)."""
    lines = [
        "| event | reference (naive, N) | naive (n) | importance sampled (n) | covers reference | variance ratio "
        "[joint bootstrap 95 %] | IS hits (ESS, largest share) |",
        "|---|---|---|---|---|---|---|",
    ]
    for ev in EVENTS:
        e = result["estimates"][ev]
        r, nv, im = e["reference"], e["naive"], e["importance"]
        ratio, ci, hits = (
            e["variance_ratio_naive_over_importance"],
            e["variance_ratio_ci95_joint_bootstrap"],
            e["importance_hits"],
        )
        ratio_text = "n/a" if ratio is None else f"{ratio:.2f}x [{_bound(ci[0])}, {_bound(ci[1])}]"
        share = "n/a" if hits["max_share"] is None else f"{hits['max_share']:.0%}"
        lines.append(
            f"| {ev} | {r['rate']:.2%} [{r['ci95'][0]:.2%}, {r['ci95'][1]:.2%}] ({r['episodes']}) | "
            f"{nv['rate']:.2%} [{nv['ci95'][0]:.2%}, {nv['ci95'][1]:.2%}] ({nv['episodes']}) | "
            f"{im['rate']:.2%} [{im['ci95'][0]:.2%}, {im['ci95'][1]:.2%}] ({im['episodes']}) | "
            f"{'yes' if e['importance_covers_reference'] else 'no'} | "
            f"{ratio_text} | {hits['hits']} ({hits['effective_sample_size']:.1f}, {share}) |"
        )
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="TAE-Stress-Merge-v1", help="TAE-Stress env id (default: %(default)s)")
    p.add_argument("--shift", type=float, default=0.6, help="proposal tilt, sigma toward aggressive (%(default)s)")
    p.add_argument(
        "--tilted",
        default="3",
        help="background vehicles whose draws are tilted: k nearest the ego's spawn place, or 'all' (%(default)s)",
    )
    p.add_argument(
        "--defensive", type=float, default=0.0, help="share of untilted draws in a defensive mixture (%(default)s)"
    )
    p.add_argument("--pilot-shifts", type=float, nargs="+", help="choose the shift among these on pilot seeds")
    p.add_argument("--pilot-episodes", type=int, default=100, help="pilot episodes per candidate (%(default)s)")
    p.add_argument("--pilot-event", choices=EVENTS, default="conflict", help="the pilot's event (%(default)s)")
    p.add_argument("--env-config", help="extra env config as JSON")
    p.add_argument("--episodes", type=int, default=400, help="episodes of the IS run and the naive estimate")
    p.add_argument("--reference-episodes", type=int, default=4000, help="episodes of the long naive run")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--workers", type=int, default=2, help="worker processes")
    p.add_argument("--json", help="write the result (with the per-episode records) here")


def main(argv: list[str] | None = None) -> None:
    command_main(__doc__, add_arguments, run, argv)


if __name__ == "__main__":
    main()
