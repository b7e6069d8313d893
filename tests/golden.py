"""Golden cases: digests of what the package produces today, so that a change of structure can prove it changes no
behavior.

Each case returns a JSON-able dict: a list of per-step (or per-item) digests and a few readable figures. The stored
values live in ``tests/golden/golden.json``; :mod:`tests.test_golden` recomputes every case and compares. After an
intended change of behavior, regenerate them on purpose and say why in the commit::

    python -m tests.golden --write            # every case
    python -m tests.golden --write --only env # the cases whose name starts with "env"

Floats are hashed exactly (``float.hex``), arrays by dtype, shape and bytes. Exact float digests hold only on the
platform they were written on (another CPU instruction set or numeric package version moves the last bits of
float32 inference), so ``tests/golden/platform.json`` records it (:func:`platform_fingerprint`) and the float cases
are skipped, saying so, elsewhere: on a new machine, write every case on the commit before a change, then compare.
The ``cpu`` backend's numba kernels give the same bits compiled in the running process (a fresh clone's first run,
as in CI) and loaded from numba's cache (``generators.cpu_kernels`` inlines the decoder's callees for that).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import json
import os
import sys
import tempfile
from contextlib import redirect_stdout
from pathlib import Path
from typing import Any

import numpy as np

GOLDEN_PATH = Path(__file__).parent / "golden" / "golden.json"
PLATFORM_PATH = GOLDEN_PATH.with_name("platform.json")
#: Packages whose version can move the last bits of a float case.
NUMERIC_PACKAGES = ("numpy", "scipy", "torch", "numba", "llvmlite", "highway-env", "gymnasium")
#: CPU features that change which kernels numba, torch and numpy run.
CPU_FLAGS = ("avx2", "avx512f", "fma")
#: Cases without floats: they hold on every platform.
PLATFORM_FREE_CASES = ("help",)
ENV_STEPS = 200
#: Behavior programs cycled through the episodes of an env case (one per reset).
ENV_BEHAVIORS = (
    None,
    {"program": "sweep", "offset": 1.5},
    {"program": "sweep", "offset": 0.0, "intention": "left"},
    {
        "program": "fixed",
        "values": [{"aggressiveness": 2.0, "intention": "right"}, {"headway_s": 1.0, "intention": "keep"}],
    },
    {"program": "sample", "shift": 1.0, "shift_vehicles": 3},
    {"program": "encode"},
)
ENV_CONFIG = {"vehicles_count": 20, "duration": 30.0, "idm_share": 0.2}
BACKENDS = ("cpu", "torchscript", "eager")
SEEDS = (0, 1)


def canonical(obj: Any) -> Any:
    """A JSON-able form in which every float is exact and every array is a digest."""
    if isinstance(obj, dict):
        return {str(k): canonical(v) for k, v in sorted(obj.items(), key=lambda kv: str(kv[0]))}
    if isinstance(obj, (list, tuple)):
        return [canonical(v) for v in obj]
    if isinstance(obj, set):
        return sorted(canonical(v) for v in obj)
    if isinstance(obj, np.ndarray):
        return {"array": str(obj.dtype), "shape": list(obj.shape), "sha256": hashlib.sha256(obj.tobytes()).hexdigest()}
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj).hex()
    return obj


def digest(obj: Any) -> str:
    """16 hex digits of the sha256 of ``canonical(obj)``."""
    text = json.dumps(canonical(obj), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def env_case(env_id: str, seed: int, backend: str) -> dict[str, Any]:
    """``ENV_STEPS`` steps of ``env_id`` with seeded random actions, resetting (with the next behavior program) at
    every episode end: one digest per step of (observation, reward, terminated, truncated, info)."""
    import gymnasium as gym

    import tae_env  # noqa: F401  (registers the ids)

    env = gym.make(env_id, config={**ENV_CONFIG, "inference_backend": backend}).unwrapped
    rng = np.random.default_rng(seed)
    episode = 0

    def reset(k: int):
        behavior = ENV_BEHAVIORS[k % len(ENV_BEHAVIORS)]
        options = {"behavior": behavior} if behavior is not None else None
        return env.reset(seed=seed * 1000 + k, options=options)

    obs, info = reset(episode)
    steps = [digest({"obs": obs, "info": info})]
    total_reward = 0.0
    for _ in range(ENV_STEPS):
        obs, reward, terminated, truncated, info = env.step(int(rng.integers(5)))
        total_reward += float(reward)
        steps.append(digest({"obs": obs, "r": reward, "term": terminated, "trunc": truncated, "info": info}))
        if terminated or truncated:
            episode += 1
            obs, info = reset(episode)
            steps.append(digest({"obs": obs, "info": info}))
    env.close()
    return {"steps": steps, "episodes": episode, "total_reward": total_reward}


def sweep_case() -> dict[str, Any]:
    """A small sweep (IDM ego, 2 seeds, offsets 0 and +1.5, the intention switch): ``sweep.json`` without its
    ``run`` block, the machine and the checkpoint's path, and ``sweep.csv``."""
    from benchmarks.sweep import SweepConfig, run_sweep

    config = SweepConfig(
        policy="idm",
        env="TAE-Stress-v0",
        env_config={"vehicles_count": 15, "duration": 15.0},
        episodes=2,
        seed=0,
        offsets=(0.0, 1.5),
    )
    with tempfile.TemporaryDirectory() as tmp:
        run_sweep(config, out=tmp, workers=1, progress=False, command="golden")
        result = json.loads((Path(tmp) / "sweep.json").read_text())
        csv_text = (Path(tmp) / "sweep.csv").read_text()
    result.pop("run")
    result["header"].pop("machine")
    result["header"]["checkpoint"].pop("path", None)  # where the checkout lies; the sha256 pins the checkpoint
    parts = {k: digest(v) for k, v in result.items()}
    return {
        "parts": parts,
        "csv": hashlib.sha256(csv_text.encode()).hexdigest()[:16],
        "table": result["table_markdown"],
    }


#: JSON keys that hold wall-clock times or dates, which no golden value can pin.
WALL_TIME_KEYS = ("seconds", "wall_s", "created", "elapsed_s", "date")


def _without_wall_times(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _without_wall_times(v) for k, v in obj.items() if k not in WALL_TIME_KEYS}
    if isinstance(obj, list):
        return [_without_wall_times(v) for v in obj]
    return obj


def _file_digest(path: Path) -> str:
    """Digest of a file; JSON files without their wall times."""
    if path.suffix == ".json":
        return digest(_without_wall_times(json.loads(path.read_text())))
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def generator_case() -> dict[str, Any]:
    """A tiny synthetic dataset, a tiny TAE trained on it through the command line, and ``eval-generator`` on it:
    digests of the dataset files, of the trained tensors and of the evaluation JSON (without its paths)."""
    from safetensors.numpy import load_file

    from generators.synth import SynthConfig, synthesize
    from tae_env.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        synthesize(root, SynthConfig(scenes=3, seed=0, scenario="mixed", duration_s=8.0, warmup_s=1.0), progress=False)
        files = {str(p.relative_to(root)): _file_digest(p) for p in sorted(root.rglob("*")) if p.is_file()}
        ckpt = Path(tmp) / "tae.safetensors"
        train = ["train-generator", "--data", str(root), "--out", str(ckpt), "--epochs", "2", "--diversity-epochs"]
        train += ["1", "--max-train-windows", "64", "--threads", "1", "--quiet", "--braking-urgency", "1"]
        train += ["--decoder-headway-input", "--desired-speed-margin", "5", "--teacher-forcing", "0.5"]
        with redirect_stdout(io.StringIO()):
            if main(train) != 0:
                raise RuntimeError("train-generator failed")
        tensors = load_file(str(ckpt))
        out = Path(tmp) / "eval.json"
        ev = ["eval-generator", "--data", str(root), "--ckpt", str(ckpt), "--max-windows", "100"]
        ev += ["--dpgmm-repeats", "1", "--json", str(out)]
        with redirect_stdout(io.StringIO()):
            if main(ev) != 0:
                raise RuntimeError("eval-generator failed")
        result = json.loads(out.read_text())
    for key in ("command", "checkpoint", "data"):
        result.pop(key, None)
    result = _without_wall_times(result)
    return {
        "dataset_files": files,
        "tensors": {k: digest(v) for k, v in sorted(tensors.items())},
        "eval": {k: digest(v) for k, v in sorted(result.items())},
        "tae_ade_m": result["tae"]["ade_m"],
    }


def help_case() -> dict[str, Any]:
    """The ``--help`` text of ``tae-stress`` and of every subcommand, at 100 columns."""
    from tae_env.cli import all_parsers

    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = "100"
    try:
        parsers = all_parsers()
        return {name: p.format_help() for name, p in sorted(parsers.items())}
    finally:
        if old is None:
            os.environ.pop("COLUMNS")
        else:
            os.environ["COLUMNS"] = old


def cases() -> dict[str, Any]:
    """Name -> zero-argument function of every golden case."""
    import tae_env

    out: dict[str, Any] = {}
    for env_id in sorted(tae_env.ENV_IDS):
        for seed in SEEDS:
            for backend in BACKENDS:
                out[f"env {env_id} seed {seed} {backend}"] = lambda e=env_id, s=seed, b=backend: env_case(e, s, b)
    out["sweep"] = sweep_case
    out["generator"] = generator_case
    out["help"] = help_case
    return out


def load() -> dict[str, Any]:
    return json.loads(GOLDEN_PATH.read_text()) if GOLDEN_PATH.is_file() else {}


def platform_fingerprint() -> dict[str, Any]:
    """The platform the float cases depend on: machine, CPU model and features, Python and numeric packages."""
    import platform
    from importlib.metadata import PackageNotFoundError, version

    model, flags = "", set()
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        for line in cpuinfo.read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not model:
                model = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    versions = {}
    for name in NUMERIC_PACKAGES:
        try:
            versions[name] = version(name)
        except PackageNotFoundError:
            versions[name] = None
    return {
        "machine": platform.machine(),
        "cpu": model or platform.processor(),
        "cpu_flags": [f for f in CPU_FLAGS if f in flags],
        "python": ".".join(platform.python_version_tuple()[:2]),
        "packages": versions,
    }


def stored_platform() -> dict[str, Any] | None:
    return json.loads(PLATFORM_PATH.read_text()) if PLATFORM_PATH.is_file() else None


def platform_difference(stored: dict[str, Any] | None, current: dict[str, Any]) -> str | None:
    """What differs between the platform the goldens were written on and this one (None: the same)."""
    if stored is None:
        return "no platform is recorded beside the goldens"
    keys = sorted(k for k in set(stored) | set(current) if stored.get(k) != current.get(k))
    return None if not keys else "; ".join(f"{k}: {stored.get(k)} there, {current.get(k)} here" for k in keys)


def first_difference(expected: Any, actual: Any, path: str = "") -> str | None:
    """Where two case results first differ (a readable path), or None."""
    if isinstance(expected, dict) and isinstance(actual, dict):
        for k in sorted(set(expected) | set(actual)):
            if k not in expected or k not in actual:
                return f"{path}/{k}: only in {'actual' if k in actual else 'expected'}"
            diff = first_difference(expected[k], actual[k], f"{path}/{k}")
            if diff:
                return diff
        return None
    if isinstance(expected, list) and isinstance(actual, list):
        for i, (a, b) in enumerate(zip(expected, actual, strict=False)):
            diff = first_difference(a, b, f"{path}[{i}]")
            if diff:
                return diff
        if len(expected) != len(actual):
            return f"{path}: length {len(expected)} != {len(actual)}"
        return None
    return None if expected == actual else f"{path}: expected {expected!r:.200}, got {actual!r:.200}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Regenerate the golden values (only after an intended change).")
    parser.add_argument("--write", action="store_true", help="write tests/golden/golden.json")
    parser.add_argument("--only", default="", help="only the cases whose name starts with this")
    args = parser.parse_args(argv)
    stored = load()
    moved = platform_difference(stored_platform(), platform_fingerprint())
    if args.write and args.only and moved:
        parser.error(f"the goldens were written on another platform ({moved}); write every case here (no --only)")
    for name, fn in cases().items():
        if not name.startswith(args.only):
            continue
        value = json.loads(json.dumps(fn()))
        diff = first_difference(stored.get(name), value) if name in stored else "new"
        print(f"{name}: {'same' if diff is None else diff}", file=sys.stderr)
        stored[name] = value
    if args.write:
        GOLDEN_PATH.parent.mkdir(exist_ok=True)
        tmp = GOLDEN_PATH.with_suffix(".tmp")
        tmp.write_text(json.dumps(stored, indent=1, sort_keys=True) + "\n")
        tmp.replace(GOLDEN_PATH)
        tmp = PLATFORM_PATH.with_suffix(".tmp")
        tmp.write_text(json.dumps(platform_fingerprint(), indent=1, sort_keys=True) + "\n")
        tmp.replace(PLATFORM_PATH)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
