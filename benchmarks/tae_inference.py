"""Benchmark: TAE inference for all agents of a scene, one batched pass versus one call per agent.

Times on ONE thread (torch and BLAS), all in one process:

- the environment's replan: :meth:`tae_env.tae_policy.TAEPolicy.plan` (encode + decode of every TAE vehicle, with
  the lane graph's static encoding cached per road, as the env runs it) in a TAE-Stress-v1 scene of N vehicles, for
  each inference backend (``cpu``, ``torchscript``, ``eager``), in rounds of 20 consecutive calls per backend; the
  acceptance figure is the ``cpu`` backend's median, and the first call of each burst (after the other backends'
  work, with colder caches) is reported apart;
- on one frame of a synthetic highway scene with N vehicles: (a) the torch closed-loop path
  (:func:`generators.tae.scene_context` + encode + decode, all agents at once), with the lane-graph encoding computed
  in the call and cached, (b) the per-window batched path over the same agents' dataset windows, (c) N batch-1
  per-window calls (the per-vehicle baseline). Medians over repeats.

    python -m benchmarks.tae_inference --agents 50 --json benchmarks/results/tae_inference.json
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from benchmarks.report import header, publish
from generators.model_store import default_checkpoint_path, load
from generators.synth import SynthConfig, simulate_scene
from generators.tae import TAE, TAEConfig, encode_lane_graph, scene_context
from generators.training import model_inputs
from generators.windows import HISTORY_STEPS, WindowConfig, cut_windows


def scene_tensors(agents: int, seed: int = 0) -> dict:
    """A synthetic highway frame with at least ``agents`` fully observed vehicles, as scene tensors and windows."""
    for attempt in range(20):
        config = SynthConfig(scenes=1, seed=seed + attempt, scenario="highway", duration_s=12.0)
        tracks, _ = simulate_scene(config, 0, vehicles=agents + 5)
        t = 59
        sl = slice(t - HISTORY_STEPS + 1, t + 1)
        idx = np.flatnonzero(tracks.valid[:, sl].all(1) & tracks.valid[:, t + 30])
        if len(idx) >= agents:
            break
    else:
        raise RuntimeError(f"no synthetic scene with {agents} vehicles found")
    idx = idx[np.argsort(tracks.x[idx, t])][:agents]
    states = np.stack(
        [tracks.x[idx, sl], tracks.y[idx, sl], tracks.vx[idx, sl], tracks.vy[idx, sl], tracks.heading[idx, sl]], -1
    )
    g = tracks.lane_graph
    near = (g.nodes[:, 0] > tracks.x[idx, t].min() - 60) & (g.nodes[:, 0] < tracks.x[idx, t].max() + 60)
    sel = np.flatnonzero(near)
    local = -np.ones(len(g.nodes) + 1, dtype=np.int64)
    local[sel] = np.arange(len(sel))
    windows = cut_windows(tracks, 0, WindowConfig(stride_steps=1))
    pick = np.flatnonzero(windows["present_frame"] == t)
    pick = pick[np.isin(windows["vehicle_id"][pick], tracks.vehicle_ids[idx])]
    return {
        "states": torch.tensor(states, dtype=torch.float32),
        "mask": torch.ones(len(idx), HISTORY_STEPS, dtype=torch.bool),
        "sizes": torch.tensor(np.stack([tracks.length[idx], tracks.width[idx]], 1), dtype=torch.float32),
        "lane_nodes": torch.tensor(g.nodes[sel], dtype=torch.float32),
        "lane_rel": torch.tensor(local[g.node_rel[sel]]),
        "windows": {k: torch.from_numpy(np.ascontiguousarray(v[pick])) for k, v in windows.items()},
    }


def env_scene(agents: int, seed: int = 0, steps: int = 3) -> dict:
    """A TAE-Stress-v1 scene with ``agents`` vehicles after ``steps`` env steps: the arrays a replan sees."""
    import gymnasium as gym

    import tae_env  # noqa: F401
    from tae_env.traffic import TAE as TAE_KIND

    env = gym.make("TAE-Stress-v1", config={"vehicles_count": agents}).unwrapped
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(1)
    s = env.traffic
    states, mask = env.history.ordered()
    rows = np.flatnonzero((s.kind == TAE_KIND) & s.active)
    return {
        "network": env.road.network,
        "states": states,
        "mask": mask,
        "sizes": np.stack([s.length, s.width], 1),
        "rows": rows,
        "vehicles": int(s.active.sum()),
    }


def replan_ms(model: TAE, agents: int, rounds: int, burst: int = 20, backends=("cpu", "torchscript", "eager")) -> dict:
    """The env's replan per backend: in each round every backend makes ``burst`` consecutive calls, each timed
    (the backends' order rotates between rounds), so noise on the host hits all alike. Returns the median and 10 %
    quantile (ms) over all those calls; the same after other work (``cold``: the first call of each burst, which
    follows the other backends' calls, as a replan in the env follows five simulation frames); and the largest plan
    difference (m) of each backend from ``eager``."""
    from tae_env.tae_policy import TAEPolicy

    sc = env_scene(agents)
    n = len(sc["rows"])
    policies = {b: TAEPolicy(model, sc["network"], backend=b) for b in backends}
    nan, keep = np.full(n, np.nan), np.full(n, -1)

    def call(policy):
        return policy.plan(sc["states"], sc["mask"], sc["sizes"], sc["rows"], nan, keep)

    plans = {b: call(p)["plan"] for b, p in policies.items()}  # warm-up (compiles, traces)
    for _ in range(5):
        for p in policies.values():
            call(p)
    times: dict[str, list[float]] = {b: [] for b in backends}
    cold: dict[str, list[float]] = {b: [] for b in backends}
    order = list(backends)
    for r in range(rounds):
        for b in order[r % len(order) :] + order[: r % len(order)]:
            for i in range(burst):
                t0 = time.perf_counter()
                call(policies[b])
                dt = time.perf_counter() - t0
                times[b].append(dt)
                if i == 0:
                    cold[b].append(dt)
    ref = plans.get("eager")
    return {
        "targets": n,
        "vehicles": sc["vehicles"],
        "rounds": rounds,
        "burst": burst,
        "median_ms": {b: 1000.0 * float(np.median(t)) for b, t in times.items()},
        "p10_ms": {b: 1000.0 * float(np.quantile(t, 0.1)) for b, t in times.items()},
        "cold_median_ms": {b: 1000.0 * float(np.median(t)) for b, t in cold.items()},
        "max_plan_difference_from_eager_m": {
            b: float(np.abs(plans[b] - ref).max()) for b in backends if ref is not None and b != "eager"
        },
    }


def _median_ms(fn, repeats: int) -> float:
    for _ in range(5):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=50)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--ckpt", help="checkpoint (default: the bundled one, or an untrained default-size model)")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    from tae_env.tae_policy import set_threads

    set_threads(1)
    if args.ckpt or default_checkpoint_path().is_file():
        model, _ = load(args.ckpt)
    else:
        model = TAE(TAEConfig()).eval()
    s = scene_tensors(args.agents)
    n = s["states"].shape[0]
    targets = torch.arange(n)
    win = model_inputs(s["windows"])

    def closed_loop(lane_feats=None):
        x, lead = scene_context(
            model, s["states"], s["mask"], s["sizes"], s["lane_nodes"], s["lane_rel"], targets, lane_feats=lane_feats
        )
        z = model.encode_features(x, lead)
        return model.decode(z, x, lead, rollout="numba")

    with torch.inference_mode():
        cached = encode_lane_graph(model, s["lane_nodes"], s["lane_rel"])

    def per_window():
        return model(win, rollout="numba")

    singles = [{k: v[i : i + 1] for k, v in win.items()} for i in range(win["target_hist"].shape[0])]

    def per_agent():
        for b in singles:
            model(b, rollout="numba")

    replan = replan_ms(model, args.agents, rounds=max(args.repeats // 10, 20))
    with torch.inference_mode():
        scene_ms = _median_ms(closed_loop, args.repeats)
        scene_cached_ms = _median_ms(lambda: closed_loop(cached), args.repeats)
        lane_ms = _median_ms(lambda: encode_lane_graph(model, s["lane_nodes"], s["lane_rel"]), args.repeats)
        window_ms = _median_ms(per_window, max(20, args.repeats // 5))
        single_ms = _median_ms(per_agent, max(10, args.repeats // 20))
    result = {
        **header("tae_inference", argv),
        "threads": 1,
        "env_replan": replan,
        "env_replan_cpu_median_ms": replan["median_ms"]["cpu"],
        "env_replan_torchscript_over_cpu": replan["median_ms"]["torchscript"] / replan["median_ms"]["cpu"],
        "target": {"env_replan_cpu_median_ms<=1": replan["median_ms"]["cpu"] <= 1.0},
        "agents": n,
        "lane_nodes": int(s["lane_nodes"].shape[0]),
        "parameters": int(sum(p.numel() for p in model.parameters())),
        "scene_batched_encode_decode_ms": scene_ms,
        "scene_batched_encode_decode_cached_lanes_ms": scene_cached_ms,
        "lane_graph_encoding_ms": lane_ms,
        "window_batched_encode_decode_ms": window_ms,
        "per_agent_calls_ms": single_ms,
        "per_agent_over_scene_batched": single_ms / scene_ms,
    }
    med, cold = replan["median_ms"], replan["cold_median_ms"]
    print(
        f"env replan of {replan['targets']} TAE vehicles, median ms: "
        + ", ".join(f"{b} {v:.3f} (after other work {cold[b]:.3f})" for b, v in med.items())
        + f"; target cpu <= 1 ms: {'met' if med['cpu'] <= 1.0 else 'not met'}",
        flush=True,
    )
    publish(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
