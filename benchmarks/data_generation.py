"""Benchmark: synthetic dataset generation speed (windows per second) and the time to make a large dataset.

Runs ``tae-stress data synth`` in-process on a fresh directory and reports windows, wall time, windows/s and, for
the target size, the measured or projected time. Also times a single-worker run of the first scenes in the same
process as the baseline of the parallel speed-up.

    python -m benchmarks.data_generation --scenes 40 --scenario mixed --workers 2 \
        --json benchmarks/results/data_generation.json
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

from benchmarks.report import header, publish
from generators.synth import SynthConfig, synthesize


def _run(root: Path, config: SynthConfig, workers: int) -> dict:
    t0 = time.perf_counter()
    manifest = synthesize(root, config, workers=workers, progress=True)
    seconds = time.perf_counter() - t0
    windows = manifest["stats"]["windows"]
    return {
        "scenes": config.scenes,
        "workers": workers,
        "windows": windows,
        "seconds": seconds,
        "windows_per_s": windows / seconds,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=40, help="scenes of the main run (default 40)")
    parser.add_argument("--scenario", default="mixed", choices=["highway", "merge", "mixed"])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--baseline-scenes", type=int, default=4, help="scenes of the 1-worker baseline")
    parser.add_argument("--target-windows", type=int, default=100_000)
    parser.add_argument("--keep", help="keep the main run's dataset in this directory")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="tae-bench-"))
    try:
        base = _run(tmp / "baseline", SynthConfig(scenes=args.baseline_scenes, seed=0, scenario=args.scenario), 1)
        main_root = Path(args.keep) if args.keep else tmp / "main"
        run = _run(main_root, SynthConfig(scenes=args.scenes, seed=0, scenario=args.scenario), args.workers)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    target = args.target_windows
    result = {
        **header("data_generation", argv),
        "baseline_1_worker": base,
        "main": run,
        "parallel_speedup": run["windows_per_s"] / base["windows_per_s"],
        "target_windows": target,
        "seconds_for_target": run["seconds"] if run["windows"] >= target else target / run["windows_per_s"],
        "target_measured": run["windows"] >= target,
    }
    publish(result, args.json)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
