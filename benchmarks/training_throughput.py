"""SB3 PPO training timesteps/s on TAE-Stress-v1 (20 vehicles) against highway-fast-v0, interleaved in one process.

Each round trains each model for ``--steps`` more timesteps (``learn(..., reset_num_timesteps=False)``) and times
it; the median over rounds is reported. Same PPO settings for all (MlpPolicy, n_steps 256, batch 64, one env).
TAE-Stress-v1 runs at its default inference backend (``cpu``) and, as a second entry, with the torch module traced
(``inference_backend="torchscript"``), so the backend's share of the speed shows in the same run.

    python -m benchmarks.training_throughput --json benchmarks/results/training_throughput.json
"""

from __future__ import annotations

import argparse
import statistics
import time

from benchmarks.report import header, publish


def _model(env_id: str, config: dict, seed: int):
    import gymnasium as gym
    import highway_env  # noqa: F401
    from stable_baselines3 import PPO

    import tae_env  # noqa: F401

    env = gym.make(env_id, config=config)
    return PPO("MlpPolicy", env, n_steps=256, batch_size=64, seed=seed, verbose=0, device="cpu")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds (default 4)")
    parser.add_argument("--steps", type=int, default=512, help="timesteps per model and round (default 512)")
    parser.add_argument("--vehicles", type=int, default=20, help="TAE-Stress-v1 vehicles (default 20)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", help="write the result here")
    args = parser.parse_args(argv)
    from tae_env.tae_policy import set_threads

    set_threads(1)
    models = {
        "TAE-Stress-v1": _model("TAE-Stress-v1", {"vehicles_count": args.vehicles}, args.seed),
        "TAE-Stress-v1 (torchscript)": _model(
            "TAE-Stress-v1", {"vehicles_count": args.vehicles, "inference_backend": "torchscript"}, args.seed
        ),
        "highway-fast-v0": _model("highway-fast-v0", {}, args.seed),
    }
    rates: dict[str, list[float]] = {k: [] for k in models}
    for r in range(args.rounds):
        for name, model in models.items():
            t0 = time.perf_counter()
            model.learn(total_timesteps=args.steps, reset_num_timesteps=False)
            rates[name].append(args.steps / (time.perf_counter() - t0))
            print(f"round {r + 1}/{args.rounds} {name}: {rates[name][-1]:.1f} timesteps/s", flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    ratio = med["TAE-Stress-v1"] / med["highway-fast-v0"]
    ratio_torchscript = med["TAE-Stress-v1 (torchscript)"] / med["highway-fast-v0"]
    result = {
        **header("training_throughput", argv),
        "settings": vars(args),
        "timesteps_per_s_rounds": rates,
        "timesteps_per_s_median": med,
        "ratio": ratio,
        "ratio_torchscript_backend": ratio_torchscript,
        "round_ratios": [t / f for t, f in zip(rates["TAE-Stress-v1"], rates["highway-fast-v0"], strict=True)],
        "target": {"ratio>=3": ratio >= 3.0},
        "notes": "highway-fast-v0 at its defaults (20 vehicles, 5 Hz simulation, background collisions unchecked); "
        "TAE-Stress-v1 at its defaults (10 Hz simulation, 1 Hz policy, all collisions checked, cpu inference "
        "backend) with the given vehicles, and with the torchscript backend; one env each, one torch and BLAS thread.",
    }
    print(f"\nPPO timesteps/s (median of {args.rounds} rounds): TAE-Stress-v1 {med['TAE-Stress-v1']:.1f}, "
          f"highway-fast-v0 {med['highway-fast-v0']:.1f}, ratio {ratio:.2f}x (target >= 3x); torchscript backend "
          f"{med['TAE-Stress-v1 (torchscript)']:.1f} ({ratio_torchscript:.2f}x)")  # fmt: skip
    publish(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
