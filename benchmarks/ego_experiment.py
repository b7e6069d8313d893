"""Evaluate ego policies on IDM traffic and on the aggressiveness sweep over the same seeds, as one table.

The IDM traffic is TAE-Stress-v1 with ``idm_share`` 1: the same road, density and frequencies, with every
background vehicle driven by highway-env's IDM+MOBIL model (array implementation).

    tae-stress train-agent --algo ppo --env TAE-Stress-v1 --env-config '{"idm_share": 1.0}' --timesteps 80000 \\
        --seed 0 --eval-freq 20000 --eval-episodes 5 --out runs/ppo-idm
    tae-stress train-agent --algo ppo --env TAE-Stress-v1 --behavior sample --curriculum --timesteps 80000 \\
        --seed 0 --eval-freq 20000 --eval-episodes 5 --out runs/ppo-tae
    python -m benchmarks.ego_experiment --policies runs/ppo-idm/model.zip runs/ppo-tae/model.zip idm \\
        --episodes 50 --json benchmarks/results/ego_experiment_80k.json

Then the same two train-agent commands with ``--timesteps 200000 --resume`` continue both runs, and
``--policies runs/ppo-idm/model.zip runs/ppo-tae/model.zip --json benchmarks/results/ego_experiment_200k.json``
evaluates them again.
"""

from __future__ import annotations

import argparse

from agents.evaluation import AgentEvalConfig, evaluate, rate_text
from benchmarks.report import header, publish

OFFSETS = (-3.0, -1.0, 0.0, 1.0, 1.5)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--policies", nargs="+", required=True, help="policy names or SB3 .zip paths")
    parser.add_argument("--episodes", type=int, default=50, help="episodes per setting (same seeds everywhere)")
    parser.add_argument("--offsets", type=float, nargs="+", default=list(OFFSETS))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", help="write the result here")
    args = parser.parse_args(argv)
    settings = [("IDM traffic", None, {"idm_share": 1.0})]
    settings += [(f"sweep {o:+.1f}", {"program": "sweep", "offset": o}, {}) for o in args.offsets]
    rows = []
    for policy in args.policies:
        for label, behavior, config in settings:
            cfg = AgentEvalConfig(
                policy=policy, behavior=behavior, episodes=args.episodes, seed=args.seed, config=config
            )
            res = evaluate(cfg, workers=args.workers, progress=False)
            s = res["summary"]
            rows.append({"policy": policy, "setting": label, **s})
            print(
                f"{policy:>28} | {label:<12} | collision {s['collision_rate']:.1%} "
                f"[{s['collision_rate_ci95'][0]:.1%}, {s['collision_rate_ci95'][1]:.1%}] | at fault "
                f"{s['at_fault_rate']:.1%} | risky {s['risky_rate']:.1%} | speed {s['ego_mean_speed_mps_mean']:.1f}",
                flush=True,
            )
    lines = [
        "| policy | setting | collision [95% CI] | at fault [95% CI] | risky [95% CI] | mean speed (m/s) |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['policy']} | {r['setting']} | {rate_text(r, 'collision')} | {rate_text(r, 'at_fault')} | "
            f"{rate_text(r, 'risky')} | "
            f"{r['ego_mean_speed_mps_mean']:.2f} |"
        )
    table = "\n".join(lines)
    print("\n" + table)
    result = {**header("ego_experiment", argv), "settings": vars(args), "rows": rows, "table_markdown": table}
    publish(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
