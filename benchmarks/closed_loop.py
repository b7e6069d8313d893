r"""Closed-loop realism and controllability of TAE-Stress traffic with highway-env's IDM+MOBIL vehicle as the ego.

``realism``: N episodes with ``sample`` behaviors: TAE control share of vehicle-steps, episodes with
background-vs-background collisions, off-road vehicle-steps, and the KL divergence between the histogram of the TAE
vehicles' realized time headways (steady following, 0-6 s) and TAE's log-normal prior over the same bins.

``sweep``: the aggressiveness offsets -3 ... +1.5 over the same seeds: controllability fidelity (the commanded
mean time headway of the TAE vehicles against the realized one; with ``--intention``, the commanded lane changes
against those done), and the ego's risky (minimum distance < 0.5 m) and collision rates with Wilson 95% intervals.

Both report the TAE traffic's speed stability (the share of TAE vehicle-frames below 15 m/s, and the mean TAE
speed in the last second against the one at 10 s; give ``--env-config '{"duration": 120}'`` for long episodes)
and the TAE control share with every override counted by kind; under the lane-change decision, its lane changes
per vehicle-km and per vehicle-minute, the changes the safety test stopped, and the 10 / 50 / 90 % quantiles of the
bumper gaps to the new leader and follower of the changes it started (the open-loop counterpart is
``eval-generator``'s knob authority).

    python -m benchmarks.closed_loop realism --episodes 200 --json benchmarks/results/closed_loop_realism.json
    python -m benchmarks.closed_loop sweep --episodes 100 --json benchmarks/results/closed_loop_sweep.json
    python -m benchmarks.closed_loop sweep --episodes 50 --intention left \
        --json benchmarks/results/closed_loop_sweep_left.json
    python -m benchmarks.closed_loop realism --checkpoint my_tae.safetensors   # traffic of another TAE checkpoint
    python -m benchmarks.closed_loop realism \
        --env-config '{"lane_change_model": "decision"}' --checkpoint tae.safetensors
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
from scipy import stats

from agents.evaluation import rate_text
from agents.rollouts import IDM_EGO, idm_ego_env, play_episode, run_tasks
from agents.statistics import wilson_interval
from benchmarks.report import header, publish
from generators.knob_authority import gap_quantiles
from generators.labels import INTENTIONS
from tae_env.config import env_checkpoint_identity, env_version, json_dict_arg
from tae_env.metrics import HEADWAY_WARM_UP_S, SLOW_SPEED_MPS

OFFSETS = (-3.0, -2.0, -1.0, 0.0, 0.5, 1.0, 1.5)
SUMMARY_KEYS = (
    "collision",
    "at_fault",
    "collision_type",
    "risky",
    "min_distance",
    "min_ttc",
    "background_collisions",
    "offroad_steps",
    "offroad_share",
    "tae_control_share",
    "fallbacks",
    "overrides",
    "lane_changes_done",
    "decision_lane_changes",
    "decision_aborts",
    "decision_safety_rejections",
    "decision_accepted_gaps_m",
    "tae_vehicle_km",
    "tae_slow_share",
    "tae_mean_speed_by_second",
    "mean_time_headway",
    "time_headway_samples",
    "frames",
)


def run_episode(task: tuple[str, dict, int, dict]) -> dict:
    """One episode of ``env_id`` with ``behavior`` and ``seed``; returns the episode metrics (no per-vehicle list),
    plus the vehicle-step counts behind the shares."""
    env_id, behavior, seed, config = task
    env = idm_ego_env(env_id, config)
    info = play_episode(env, seed, options={"behavior": behavior}).info
    m = info["episode_metrics"]
    out = {k: m[k] for k in SUMMARY_KEYS}
    out["seed"] = seed
    out["headway_counts"] = m["time_headway_hist"]["counts"]
    out["headway_bins_s"] = m["time_headway_hist"]["bins_s"]
    out["headway_counts_after_warm_up"] = m["time_headway_hist_after_warm_up"]["counts"]
    out["tae_steps"] = env.metrics.tae_steps
    out["tae_designated_steps"] = env.metrics.tae_designated_steps
    out["simulation_hz"] = env.config["simulation_frequency"]
    out["background_steps"] = env.metrics.background_steps
    out["headway_sum"] = env.metrics.headway_sum
    tae = [b for b in env.behaviors if b["controller"] == "tae"]
    out["commanded_headway_s"] = float(np.mean([b["headway_s"] for b in tae])) if tae else float("nan")
    out["commanded_headways_s"] = [b["headway_s"] for b in tae]
    out["commanded_lane_changes"] = sum(b["intention"] in ("left", "right") for b in tae)
    return out


def prior_histogram(bins_s: np.ndarray, mu: float, sigma: float) -> np.ndarray:
    """Probabilities of the log-normal prior LN(mu, sigma) in the bins, renormalized to the bins' range."""
    cdf = stats.lognorm.cdf(bins_s, s=sigma, scale=np.exp(mu))
    p = np.diff(cdf)
    return p / p.sum()


def _env_config(args: argparse.Namespace) -> dict:
    """Env config of every episode: ``--env-config``, and the TAE checkpoint if one was given (else the bundled
    one)."""
    config = json_dict_arg(args.env_config)
    return {**config, "checkpoint": args.checkpoint} if args.checkpoint else config


def decision_accepted_gaps(eps: list[dict]) -> dict:
    """Quantiles of the bumper gaps (m) to the new leader (front) and follower (rear) of the lane changes the
    decision started over episodes ``eps``, with their counts (sides without a neighbour left out), as the open-loop
    knob authority reports them (:func:`generators.knob_authority.gap_quantiles`)."""
    return {
        side: gap_quantiles([np.nan if g is None else g for e in eps for g in e["decision_accepted_gaps_m"][side]])
        for side in ("front", "rear")
    }


def lane_change_rates(eps: list[dict]) -> dict:
    """Lane changes of the TAE vehicles per vehicle-km and per vehicle-minute over episodes ``eps``: done (the
    lane under the vehicle changed) and, under ``lane_change_model`` "decision", started by the decision; and the
    decision's overrides: the changes it wanted that ``lane_change_safety`` stopped (also as a share of all it
    wanted) and those given up on the way when a gap closed."""
    km = sum(e["tae_vehicle_km"] for e in eps)
    minutes = sum(e["tae_designated_steps"] / e["simulation_hz"] for e in eps) / 60.0
    done = sum(e["lane_changes_done"] for e in eps)
    started = sum(e["decision_lane_changes"] for e in eps)
    rejected = sum(e["decision_safety_rejections"] for e in eps)
    return {
        "decision_safety_rejections": rejected,
        "decision_safety_rejected_share": rejected / (started + rejected) if started + rejected else None,
        "decision_aborts": sum(e["decision_aborts"] for e in eps),
        "tae_vehicle_km": km,
        "tae_vehicle_minutes": minutes,
        "done_per_vehicle_km": done / km if km else None,
        "done_per_vehicle_minute": done / minutes if minutes else None,
        "decision_started_per_vehicle_km": started / km if km else None,
        "decision_started_per_vehicle_minute": started / minutes if minutes else None,
    }


def warm_headway_medians(eps: list[dict]) -> dict:
    """The median commanded time headway of the TAE vehicles of episodes ``eps`` and the median realized
    steady-following one after the warm-up (``HEADWAY_WARM_UP_S``; from the pooled histogram, to its 0.1 s bins),
    and their ratio."""
    counts = np.sum([e["headway_counts_after_warm_up"] for e in eps], axis=0).astype(float)
    bins = np.asarray(eps[0]["headway_bins_s"])
    commanded = float(np.median([h for e in eps for h in e["commanded_headways_s"]]))
    if counts.sum() == 0:
        return {"commanded_median_headway_s": commanded, "realized_median_headway_after_warm_up_s": None}
    k = int(np.searchsorted(np.cumsum(counts) / counts.sum(), 0.5))
    realized = float(0.5 * (bins[k] + bins[k + 1]))
    return {
        "commanded_median_headway_s": commanded,
        "realized_median_headway_after_warm_up_s": realized,
        "realized_over_commanded_median": realized / commanded,
        "headway_samples_after_warm_up": int(counts.sum()),
        "warm_up_s": HEADWAY_WARM_UP_S,
    }


def speed_stability(eps: list[dict], warm_up_s: int = 10) -> dict:
    """Whether the TAE traffic of episodes ``eps`` holds its speed: the share of TAE vehicle-frames below
    ``SLOW_SPEED_MPS``, and the mean TAE speed (m/s, over episodes) in the episodes' last second against the one in
    second ``warm_up_s``."""
    frames = sum(e["tae_designated_steps"] for e in eps)
    slow = sum(e["tae_slow_share"] * e["tae_designated_steps"] for e in eps)
    last = min(len(e["tae_mean_speed_by_second"]) for e in eps) - 1
    early = float(np.nanmean([e["tae_mean_speed_by_second"][warm_up_s] for e in eps]))
    late = float(np.nanmean([e["tae_mean_speed_by_second"][last] for e in eps]))
    return {
        "slow_speed_mps": SLOW_SPEED_MPS,
        "slow_vehicle_step_share": slow / max(frames, 1),
        "mean_speed_at_warm_up_mps": early,
        "warm_up_s": warm_up_s,
        "mean_speed_at_end_mps": late,
        "end_s": last + 1,
        "end_over_warm_up": late / early,
    }


def ngsim_comparison(path: str, bins_s: np.ndarray, counts: np.ndarray) -> dict:
    """KL(realized || NGSIM) of the realized steady-following headways' histogram (``counts`` on ``bins_s``, s)
    against the NGSIM tidy set's ``time_headway`` column at ``path`` (:func:`generators.maneuvers.histogram_kl`):
    on the same bins (NGSIM's headways within them), and as the dataset's label KL bins them
    (``generators.maneuvers.headway_edges``: NGSIM's 0.5-99.5 % range, values outside it in the end bins), here
    on the bins of ``bins_s`` that cover that range. Also the share of each above NGSIM's 99.5 % quantile."""
    from generators.headway_fit import read_headway_column
    from generators.maneuvers import headway_edges, headway_histogram, histogram_kl

    all_ref = read_headway_column(path)
    ref = all_ref[(all_ref >= bins_s[0]) & (all_ref < bins_s[-1])]
    realized = counts / max(counts.sum(), 1)
    edges = headway_edges(all_ref)
    lo = int(np.clip(np.searchsorted(bins_s, edges[0], side="right") - 1, 0, len(bins_s) - 2))
    hi = int(np.clip(np.searchsorted(bins_s, edges[-1], side="left"), lo + 1, len(bins_s) - 1))
    clipped = realized[lo:hi].copy()
    clipped[0] += realized[:lo].sum()
    clipped[-1] += realized[hi:].sum()
    return {
        "ngsim": {"path": path, "headways_in_bins": int(len(ref)), "median_s": float(np.median(ref))},
        "kl_realized_vs_ngsim": histogram_kl(realized, headway_histogram(ref, bins_s)),
        "kl_realized_vs_ngsim_label_range": histogram_kl(clipped, headway_histogram(all_ref, bins_s[lo : hi + 1])),
        "label_range_s": [float(bins_s[lo]), float(bins_s[hi])],
        "share_above_ngsim_q995": {
            "realized": float(realized[hi:].sum()),
            "ngsim": float(np.mean(all_ref >= bins_s[hi])),
        },
    }


def realism(args: argparse.Namespace) -> dict:
    from tae_env.tae_policy import load_model

    tasks = [(args.env, {"program": "sample"}, args.seed + i, _env_config(args)) for i in range(args.episodes)]
    t0 = time.perf_counter()
    eps = run_tasks(run_episode, tasks, workers=args.workers, desc="sample episodes")
    wall = time.perf_counter() - t0
    model, _ = load_model(args.checkpoint, env_version(args.env))
    bins = np.asarray(eps[0]["headway_bins_s"])
    counts = np.sum([e["headway_counts"] for e in eps], axis=0).astype(float)
    realized = counts / counts.sum()
    prior = prior_histogram(bins, model.cfg.agg_mu, model.cfg.agg_sigma)
    eps_ = 1e-9
    kl = float(np.sum(realized * np.log((realized + eps_) / (prior + eps_))))
    designated = max(sum(e["tae_designated_steps"] for e in eps), 1)
    share = sum(e["tae_steps"] for e in eps) / designated
    bg_eps = sum(e["background_collisions"] > 0 for e in eps)
    offroad = sum(e["offroad_steps"] for e in eps) / max(sum(e["background_steps"] for e in eps), 1)
    fallbacks: dict[str, int] = {}
    overrides: dict[str, int] = {}
    for e in eps:
        for k, v in e["fallbacks"].items():
            fallbacks[k] = fallbacks.get(k, 0) + v
        for k, v in e["overrides"].items():
            overrides[k] = overrides.get(k, 0) + v
    result = {
        **header("closed_loop", None),
        "mode": "realism",
        "env": args.env,
        "checkpoint": env_checkpoint_identity(args.env, args.checkpoint),
        "ego": IDM_EGO,
        "episodes": len(eps),
        "seeds": [args.seed, args.seed + args.episodes - 1],
        "wall_s": wall,
        "tae_control_share": share,
        "fallback_vehicle_steps": fallbacks,
        "override_vehicle_steps": overrides,
        "override_vehicle_step_shares": {k: v / designated for k, v in overrides.items()},
        "background_collision_episodes": bg_eps,
        "background_collision_episode_rate": bg_eps / len(eps),
        "background_collision_episode_rate_ci95": wilson_interval(bg_eps, len(eps)),
        "background_collision_seeds": [e["seed"] for e in eps if e["background_collisions"] > 0],
        "offroad_vehicle_step_share": offroad,
        "lane_changes_per_episode": float(np.mean([e["lane_changes_done"] for e in eps])),
        "lane_change_rates": lane_change_rates(eps),
        "decision_accepted_gaps_m": decision_accepted_gaps(eps),
        "speed_stability": speed_stability(eps),
        "ego_collision_rate": float(np.mean([e["collision"] for e in eps])),
        "ego_risky_rate": float(np.mean([e["risky"] for e in eps])),
        "headway": {
            "samples": int(counts.sum()),
            "bins_s": bins.tolist(),
            "realized": realized.tolist(),
            "prior": prior.tolist(),
            "kl_realized_vs_prior": kl,
            "realized_median_s": float(bins[np.searchsorted(np.cumsum(realized), 0.5)]),
            "prior_lognormal": {"mu": model.cfg.agg_mu, "sigma": model.cfg.agg_sigma},
            **(ngsim_comparison(args.ngsim, bins, counts) if args.ngsim else {}),
        },
        "acceptance": {
            "tae_control_share>=0.99": share >= 0.99,
            "background_collision_episodes<=2%": bg_eps / len(eps) <= 0.02,
            "offroad_vehicle_steps<=0.1%": offroad <= 0.001,
            "headway_kl<=0.1": kl <= 0.1,
        },
    }
    print("\n| metric | value | target |\n|---|---|---|")
    print(f"| TAE control share of vehicle-steps | {share:.4%} | >= 99% |")
    print(f"| episodes with background collisions | {bg_eps}/{len(eps)} ({bg_eps / len(eps):.1%}) | <= 2% |")
    print(f"| off-road vehicle-steps | {offroad:.4%} | <= 0.1% |")
    print(f"| KL(realized headways, prior) | {kl:.4f} | <= 0.1 |")
    rates = result["lane_change_rates"]
    if rates["done_per_vehicle_km"] is not None:
        print(f"| lane changes done per vehicle-km | {rates['done_per_vehicle_km']:.3f} | 0.153-0.345 (0.23) |")
    return result


def sweep(args: argparse.Namespace) -> dict:
    offsets = args.offsets
    seeds = range(args.seed, args.seed + args.episodes)
    spec = {"program": "sweep"}
    if args.intention:
        spec["intention"] = args.intention
    tasks = [(args.env, {**spec, "offset": off}, seed, _env_config(args)) for off in offsets for seed in seeds]
    t0 = time.perf_counter()
    eps = run_tasks(run_episode, tasks, workers=args.workers, desc="sweep episodes")
    wall = time.perf_counter() - t0
    rows = []
    for k, off in enumerate(offsets):
        group = eps[k * args.episodes : (k + 1) * args.episodes]
        n = len(group)
        samples = sum(e["time_headway_samples"] for e in group)
        mean_hw = sum(e["headway_sum"] for e in group) / max(samples, 1)
        risky = sum(e["risky"] for e in group)
        col = sum(e["collision"] for e in group)
        fault = sum(e["at_fault"] for e in group)
        bg = sum(e["background_collisions"] > 0 for e in group)
        rows.append(
            {
                "offset": off,
                "episodes": n,
                "mean_time_headway_s": mean_hw,
                "commanded_mean_headway_s": float(np.nanmean([e["commanded_headway_s"] for e in group])),
                "commanded_lane_changes_per_episode": float(np.mean([e["commanded_lane_changes"] for e in group])),
                "headway_samples": samples,
                **warm_headway_medians(group),
                "risky_rate": risky / n,
                "risky_rate_ci95": wilson_interval(risky, n),
                "collision_rate": col / n,
                "collision_rate_ci95": wilson_interval(col, n),
                "at_fault_rate": fault / n,
                "background_collision_episode_rate": bg / n,
                "min_ttc_median_s": float(np.median([e["min_ttc"] for e in group])),
                "lane_changes_per_episode": float(np.mean([e["lane_changes_done"] for e in group])),
                "lane_change_rates": lane_change_rates(group),
                "decision_accepted_gaps_m": decision_accepted_gaps(group),
                "speed_stability": speed_stability(group),
            }
        )
    hw = [r["mean_time_headway_s"] for r in rows]
    risky = [r["risky_rate"] for r in rows]
    rises = risky[-1] > risky[0] and all(b >= a for a, b in zip(risky, risky[1:], strict=False))
    result = {
        **header("closed_loop", None),
        "mode": "sweep",
        "intention": args.intention,
        "env": args.env,
        "checkpoint": env_checkpoint_identity(args.env, args.checkpoint),
        "ego": IDM_EGO,
        "seeds": [args.seed, args.seed + args.episodes - 1],
        "wall_s": wall,
        "rows": rows,
        "acceptance": {
            "headway_falls_strictly": bool(all(a > b for a, b in zip(hw, hw[1:], strict=False))),
            "risky_rate_rises": bool(rises),
        },
    }
    print(
        "\n| offset (sigma) | commanded headway (s) | realized headway (s) | commanded / done lane changes | "
        "risky rate [95% CI] | collision [95% CI] | at fault | bg coll |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['offset']:+.1f} | {r['commanded_mean_headway_s']:.2f} | {r['mean_time_headway_s']:.3f} | "
            f"{r['commanded_lane_changes_per_episode']:.1f} / {r['lane_changes_per_episode']:.1f} | "
            f"{rate_text(r, 'risky')} | {rate_text(r, 'collision')} | {r['at_fault_rate']:.1%} | "
            f"{r['background_collision_episode_rate']:.1%} |"
        )
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    for name in ("realism", "sweep"):
        p = sub.add_parser(name)
        p.add_argument("--env", default="TAE-Stress-v1")
        p.add_argument("--episodes", type=int, default=200 if name == "realism" else 100, help="episodes per setting")
        p.add_argument("--seed", type=int, default=0, help="first seed")
        p.add_argument("--workers", type=int, default=2, help="worker processes")
        p.add_argument("--json", help="write the result here")
        p.add_argument("--checkpoint", help="TAE checkpoint that drives the traffic (default: the bundled one)")
        p.add_argument(
            "--env-config",
            help='JSON dict of env config changes for every episode, e.g. \'{"lane_change_model": "decision"}\'',
        )
        if name == "realism":
            p.add_argument("--ngsim", help="NGSIM tidy set (df.csv.gz): also the headway KL against its histogram")
        if name == "sweep":
            p.add_argument("--offsets", type=float, nargs="+", default=list(OFFSETS))
            p.add_argument(
                "--intention",
                choices=list(INTENTIONS),
                help="also force this intention on every TAE vehicle (commanded versus done lane changes)",
            )
    args = parser.parse_args(argv)
    given = json_dict_arg(args.env_config).get("checkpoint")
    if given is not None:  # one checkpoint for the episodes, the prior and the result's provenance
        if args.checkpoint and args.checkpoint != given:
            parser.error(f"--checkpoint {args.checkpoint} and --env-config's checkpoint {given} differ; give one")
        args.checkpoint = given
    if args.checkpoint and not Path(args.checkpoint).is_file():
        parser.error(f"--checkpoint {args.checkpoint}: no such file (give a TAE .safetensors checkpoint)")
    result = realism(args) if args.mode == "realism" else sweep(args)
    publish(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
