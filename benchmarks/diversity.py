"""Closed-loop generation diversity (the TAE paper's Table I, in closed loop): the number of DPGMM clusters of the
realized 3 s trajectories of the background vehicles in TAE traffic against IDM+MOBIL traffic.

Each traffic kind runs the same N episodes (same seeds, so the same spawn scenes) with highway-env's IDM+MOBIL
vehicle as the ego: ``tae`` (``sample`` behaviors, ``idm_share`` 0), ``idm`` (``idm_share`` 1) and, per
``--sweep-offsets`` value s, ``tae-sweep+s`` (``{"program": "sweep", "offset": s}``: every vehicle s sigma more
aggressive than its encoded aggressiveness). The env steps at 10 Hz (``policy_frequency`` 10; the IDM ego ignores
the actions) and every background vehicle's position is recorded each 0.1 s frame. After a warm-up (``--warmup-s``,
the 2 s TAE history starts as a constant-velocity extrapolation), 3 s windows are cut every ``--stride-steps``
frames (30 = back to back) per vehicle that stays active and uncrashed over the window's 31 frames. A window is the
30 positions after its start frame minus the start position, in m, on the road's x / y axes (no rotation): the
representation of ``target_fut`` that generators/evaluation.py clusters for the open-loop figures.

Per kind, ``--windows`` windows (6000 by default, the number of logged futures the open-loop evaluation clusters)
are drawn without replacement (seeded; all kinds at the smallest available count if one has fewer) and passed to
``generators.evaluation.dpgmm_cluster_counts`` (standardized, PCA to 6 dimensions, scikit-learn's Dirichlet-process
``BayesianGaussianMixture`` with 30 components; counts of components with weight above 0.05 / 0.03 / 0.01). It is
repeated ``--dpgmm-repeats`` times with other subsample and fit seeds to show the spread. Beside the counts, over
all windows of the kind: std of the 3 s longitudinal displacement, share of windows whose lateral displacement at
3 s exceeds 2 m (lane changes), mean speed (path length / 3 s) and, for TAE kinds, the share of TAE vehicle-steps
that followed a TAE plan (the rest fell back to IDM).

The open-loop figures of ``benchmarks/results/tae_eval.json`` (if present) are printed beside: the logged futures of
the synthetic dataset (one realized future per window, the like-for-like comparison for closed-loop windows) and
the six generated modes per window of TAE and of the vanilla AAE. The paper's third closed-loop column, vanilla-AAE
traffic, is not available: the env drives only TAE checkpoints (a vanilla AAE has no behavior latents for the
behavior programs to set).

    python -m benchmarks.diversity --episodes 20 --json benchmarks/results/diversity.json
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path

import numpy as np

from agents.rollouts import IDM_EGO, idm_ego_env, play_episode, run_tasks
from benchmarks.report import command_main, header
from generators.atomic_io import atomic_write_json
from generators.errors import BadInput
from generators.evaluation import DPGMM_THRESHOLDS, dpgmm_cluster_counts
from tae_env.config import json_dict_arg

WINDOW_STEPS = 30  # 3 s at 10 Hz, as generators.windows.FUTURE_STEPS
FRAME_S = 0.1
LANE_CHANGE_M = 2.0
MIN_DPGMM_WINDOWS = 10
ROOT = Path(__file__).resolve().parents[1]
OPEN_LOOP_RESULT = "benchmarks/results/tae_eval.json"  # relative to the working directory, else the repository
OPEN_LOOP_ROWS = (
    ("logged_dpgmm_clusters", "open loop: logged futures (dataset)"),
    ("tae", "open loop: TAE, 6 modes per window"),
    ("vanilla_aae", "open loop: vanilla AAE, 6 modes per window"),
)


def traffic_kinds(sweep_offsets: list[float]) -> dict[str, dict]:
    """Name -> ``{"behavior": ..., "idm_share": ...}`` of every traffic kind compared."""
    kinds = {
        "tae": {"behavior": {"program": "sample"}, "idm_share": 0.0},
        "idm": {"behavior": {"program": "sample"}, "idm_share": 1.0},
    }
    for s in sweep_offsets:
        kinds[f"tae-sweep{s:+g}"] = {"behavior": {"program": "sweep", "offset": float(s)}, "idm_share": 0.0}
    return kinds


def trajectory_windows(
    positions: np.ndarray, valid: np.ndarray, start: int = 0, stride: int = WINDOW_STEPS, steps: int = WINDOW_STEPS
) -> tuple[np.ndarray, np.ndarray]:
    """Cut 3 s windows out of per-vehicle tracks.

    Args:
        positions: [V, T, 2] x, y per vehicle and frame (m).
        valid: [V, T] bool, the vehicle is active (and uncrashed) at that frame.
        start: first start frame; windows start every ``stride`` frames from it.
        steps: frames of a window after its start frame.

    Returns:
        windows [W, steps, 2] float32, the positions of frames t0 + 1 ... t0 + steps minus that of t0, and
        index [W, 2] int64 (vehicle, start frame t0); only windows whose steps + 1 frames are all valid.
    """
    positions = np.asarray(positions, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    if positions.ndim != 3 or positions.shape[2] != 2 or valid.shape != positions.shape[:2]:
        raise ValueError(f"need positions [V, T, 2] and valid [V, T], got {positions.shape} and {valid.shape}")
    if stride < 1 or steps < 1 or start < 0:
        raise ValueError(f"need stride >= 1, steps >= 1 and start >= 0, got {stride}, {steps} and {start}")
    n_frames = positions.shape[1]
    starts = np.arange(start, n_frames - steps, stride)
    if not len(starts) or not positions.shape[0]:
        return np.zeros((0, steps, 2), np.float32), np.zeros((0, 2), np.int64)
    csum = np.concatenate([np.zeros((valid.shape[0], 1), np.int64), np.cumsum(valid, axis=1)], axis=1)
    full = (csum[:, starts + steps + 1] - csum[:, starts]) == steps + 1  # [V, S]
    veh, s_idx = np.nonzero(full)
    t0 = starts[s_idx]
    offsets = np.arange(1, steps + 1)
    windows = positions[veh[:, None], t0[:, None] + offsets[None, :]] - positions[veh, t0][:, None, :]
    return windows.astype(np.float32), np.stack([veh, t0], axis=1).astype(np.int64)


def run_episode(task: tuple[str, dict, dict, int, int, int]) -> dict:
    """One episode of ``env_id`` with ``config`` (10 Hz steps, IDM ego), ``behavior`` and ``seed``; returns the 3 s
    windows of its background vehicles and the episode's TAE control share."""
    env_id, config, behavior, seed, warmup, stride = task
    env = idm_ego_env(env_id, {**config, "ego_vehicle_type": IDM_EGO, "policy_frequency": 10})
    pos, ok = [], []

    def record(env) -> None:
        s, rows = env.traffic, env.bg_rows
        pos.append(np.stack([s.x[rows], s.y[rows]], -1))
        ok.append(s.active[rows] & ~s.crashed[rows])

    info = play_episode(env, seed, options={"behavior": behavior}, on_step=record).info
    windows, _ = trajectory_windows(np.stack(pos, 1), np.stack(ok, 1), start=warmup, stride=stride)
    m = info["episode_metrics"]
    return {"seed": seed, "windows": windows, "tae_control_share": float(m["tae_control_share"]), "frames": len(pos)}


def displacement_stats(windows: np.ndarray) -> dict:
    """Simple diversity figures of windows [W, F, 2] (m, relative to the start)."""
    keys = ("longitudinal_disp_mean_m", "longitudinal_disp_std_m", "lateral_disp_std_m", "lane_change_share")
    if not len(windows):
        return dict.fromkeys((*keys, "mean_speed_mps", "speed_std_mps"))
    end = windows[:, -1].astype(np.float64)
    path = np.concatenate([windows[:, :1], np.diff(windows, axis=1)], axis=1)
    speed = np.linalg.norm(path, axis=-1).sum(1) / (windows.shape[1] * FRAME_S)
    return {
        "longitudinal_disp_mean_m": float(end[:, 0].mean()),
        "longitudinal_disp_std_m": float(end[:, 0].std()),
        "lateral_disp_std_m": float(end[:, 1].std()),
        "lane_change_share": float((np.abs(end[:, 1]) > LANE_CHANGE_M).mean()),
        "mean_speed_mps": float(speed.mean()),
        "speed_std_mps": float(speed.std()),
    }


def cluster_counts(windows: np.ndarray, n: int, seed: int) -> tuple[dict | None, int]:
    """DPGMM cluster counts of ``n`` windows drawn (seeded) from ``windows``, and the convergence warnings raised."""
    if n < MIN_DPGMM_WINDOWS:
        return None, 0
    from sklearn.exceptions import ConvergenceWarning

    pick = np.random.default_rng(seed).choice(len(windows), n, replace=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ConvergenceWarning)
        counts = dpgmm_cluster_counts(windows[pick], seed=seed, max_components=min(30, n), max_points=n)
    return counts, sum(issubclass(w.category, ConvergenceWarning) for w in caught)


def _open_loop(name: str) -> dict | None:
    """The open-loop DPGMM counts of an eval-generator result, or None where there is no such file."""
    path = Path(name)
    if not path.is_file() and not path.is_absolute():
        path = ROOT / name
    if not path.is_file():
        return None
    data = json.loads(path.read_text())
    full = path.resolve()
    out: dict = {"source": str(full.relative_to(ROOT)) if full.is_relative_to(ROOT) else str(full)}
    for key, _ in OPEN_LOOP_ROWS:
        entry = data.get(key)
        counts = entry.get("dpgmm_clusters") if key != "logged_dpgmm_clusters" and isinstance(entry, dict) else entry
        if isinstance(counts, dict):
            out[key] = counts
    return out


def run(args: argparse.Namespace, argv: list[str] | None = None, command: str | None = None) -> dict:
    if args.episodes < 1:
        raise BadInput(f"--episodes must be >= 1, got {args.episodes}")
    if args.windows < MIN_DPGMM_WINDOWS or args.dpgmm_repeats < 1:
        raise BadInput(f"need --windows >= {MIN_DPGMM_WINDOWS} and --dpgmm-repeats >= 1")
    if args.stride_steps < 1 or args.warmup_s < 0:
        raise BadInput(f"need --stride-steps >= 1 and --warmup-s >= 0, got {args.stride_steps}, {args.warmup_s}")
    config = json_dict_arg(args.env_config)
    for key in ("idm_share", "policy_frequency", "ego_vehicle_type"):
        if key in config:
            raise BadInput(f"--env-config may not set {key!r}: the benchmark sets it per traffic kind")
    kinds = traffic_kinds(args.sweep_offsets)
    seeds = [args.seed + i for i in range(args.episodes)]
    warmup = int(round(args.warmup_s / FRAME_S))
    t0 = time.perf_counter()
    windows: dict[str, np.ndarray] = {}
    results: dict[str, dict] = {}
    for name, spec in kinds.items():
        t_kind = time.perf_counter()
        cfg = {**config, "idm_share": spec["idm_share"]}
        tasks = [(args.env, cfg, spec["behavior"], sd, warmup, args.stride_steps) for sd in seeds]
        eps = run_tasks(run_episode, tasks, workers=args.workers, desc=name)
        windows[name] = np.concatenate([e["windows"] for e in eps])
        share = float(np.mean([e["tae_control_share"] for e in eps])) if spec["idm_share"] < 1 else None
        results[name] = {
            **spec,
            "episodes": len(eps),
            "frames": int(sum(e["frames"] for e in eps)),
            "windows": len(windows[name]),
            "simulation_wall_s": time.perf_counter() - t_kind,
            "tae_control_share": share,
            **displacement_stats(windows[name]),
        }
    n = min(args.windows, *(len(w) for w in windows.values()))
    for name, w in windows.items():
        t_fit = time.perf_counter()
        runs = [cluster_counts(w, n, args.seed + k) for k in range(args.dpgmm_repeats)]
        results[name].update(
            {
                "dpgmm_windows": n,
                "dpgmm_clusters": runs[0][0],
                "dpgmm_clusters_per_seed": [r[0] for r in runs],
                "dpgmm_convergence_warnings": int(sum(r[1] for r in runs)),
                "dpgmm_wall_s": time.perf_counter() - t_fit,
            }
        )
    result = header("diversity", argv)
    if command:
        result["command"] = command
    result.update(
        {
            "env": args.env,
            "ego": IDM_EGO,
            "env_config": {**config, "policy_frequency": 10},
            "seeds": {"episodes": [seeds[0], seeds[-1]], "dpgmm": [args.seed + k for k in range(args.dpgmm_repeats)]},
            "window": {
                "steps": WINDOW_STEPS,
                "frame_s": FRAME_S,
                "stride_steps": args.stride_steps,
                "warmup_s": args.warmup_s,
                "lane_change_threshold_m": LANE_CHANGE_M,
            },
            "dpgmm_thresholds": list(DPGMM_THRESHOLDS),
            "wall_s": time.perf_counter() - t0,
            "kinds": results,
            "open_loop_reference": _open_loop(args.open_loop) if args.open_loop else None,
            "notes": [
                "vanilla-AAE traffic is not available in closed loop: the env drives only TAE checkpoints "
                "(a vanilla AAE has no behavior latents).",
                "Open-loop TAE / vanilla AAE rows cluster six generated modes per window; the logged-futures row "
                "clusters one realized future per window, like the closed-loop windows.",
            ],
        }
    )
    print(markdown(result))
    if args.json:
        atomic_write_json(Path(args.json), result)
        print(f"wrote {args.json}")
    return result


def _counts(c: dict | None) -> str:
    return "/".join(str(c[f"{t:.2f}"]) for t in DPGMM_THRESHOLDS) if c else "-"


def markdown(result: dict) -> str:
    """A markdown table of the cluster counts and the displacement figures per traffic kind."""
    lines = [
        "| traffic | windows (DPGMM) | DPGMM 0.05/0.03/0.01 | other seeds | long. disp. std (m) | lane changes "
        "| mean speed (m/s) | TAE control |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def f(v, spec):
        return "-" if v is None else format(v, spec)

    for name, r in result["kinds"].items():
        others = ", ".join(_counts(c) for c in r["dpgmm_clusters_per_seed"][1:]) or "-"
        lines.append(
            f"| {name} | {r['windows']} ({r['dpgmm_windows']}) | {_counts(r['dpgmm_clusters'])} | {others} | "
            f"{f(r.get('longitudinal_disp_std_m'), '.2f')} | {f(r.get('lane_change_share'), '.1%')} | "
            f"{f(r.get('mean_speed_mps'), '.2f')} | {f(r['tae_control_share'], '.1%')} |"
        )
    ref = result.get("open_loop_reference") or {}
    for key, label in OPEN_LOOP_ROWS:
        if key in ref:
            lines.append(f"| {label} | | {_counts(ref[key])} | | | | | |")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--env", default="TAE-Stress-v1", help="TAE-Stress env id (default: %(default)s)")
    p.add_argument("--env-config", help="extra env config as JSON (not idm_share / policy_frequency / ego)")
    p.add_argument("--episodes", type=int, default=20, help="episodes per traffic kind, same seeds (%(default)s)")
    p.add_argument("--seed", type=int, default=0, help="first episode seed, and the first DPGMM seed (%(default)s)")
    p.add_argument(
        "--sweep-offsets",
        type=float,
        nargs="*",
        default=[1.5],
        help="aggressiveness offsets (sigma) of extra tae-sweep kinds; none to leave them out (%(default)s)",
    )
    p.add_argument("--warmup-s", type=float, default=2.0, help="seconds before the first window starts (%(default)s)")
    p.add_argument("--stride-steps", type=int, default=WINDOW_STEPS, help="frames between window starts (%(default)s)")
    p.add_argument("--windows", type=int, default=6000, help="windows per kind clustered by the DPGMM (%(default)s)")
    p.add_argument("--dpgmm-repeats", type=int, default=3, help="DPGMM fits with other seeds (%(default)s)")
    p.add_argument(
        "--open-loop",
        default=str(OPEN_LOOP_RESULT),
        help="an eval-generator result JSON whose counts are printed beside; '' for none (default: %(default)s)",
    )
    p.add_argument("--workers", type=int, default=1, help="worker processes (%(default)s)")
    p.add_argument("--json", help="write the result here")


def main(argv: list[str] | None = None) -> None:
    command_main(__doc__, add_arguments, run, argv)


if __name__ == "__main__":
    main()
