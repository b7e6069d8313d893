"""One demo episode of a TAE-Stress env: episode metrics as markdown tables and, optionally, a GIF or MP4 video.

    tae-stress demo --behavior sweep --offset 2 --intention left --affected 3 --vehicles 20 --video demo.gif

The background behaviors come from a behavior program (``sample``, ``encode``, ``sweep`` with an aggressiveness
offset in prior-sigma units and an optional forced intention, or ``fixed`` with explicit per-vehicle values given as
JSON). The ego is highway-env's IDM vehicle driving itself (``idm``), keeps its lane at its speed (``keep``, the IDLE
meta action every step) or takes seeded random meta actions (``random``).
"""

from __future__ import annotations

import json
import math
import os
import statistics
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from generators.atomic_io import atomic_path
from generators.errors import BadInput

#: Behavior programs the demo offers (see the env docstring).
DEMO_PROGRAMS = ("sample", "encode", "sweep", "fixed")
#: Ego drivers: highway-env's IDM vehicle, the IDLE meta action every step, or seeded random meta actions.
EGO_MODES = ("idm", "keep", "random")
VIDEO_SUFFIXES = (".gif", ".mp4")
IDM_EGO_CLASS = "highway_env.vehicle.behavior.IDMVehicle"
#: DiscreteMetaAction index of IDLE (keep lane and speed).
IDLE_ACTION = 1
#: ``episode_metrics`` entries left out of the metrics table (long lists; the behaviors get their own summary).
SKIPPED_METRICS = ("behaviors", "time_headway_hist", "time_headway_hist_after_warm_up", "tae_mean_speed_by_second")
#: Units appended to metric names in the table.
METRIC_UNITS = {
    "collision_time_s": "s",
    "min_distance": "m, ego outline to nearest outline",
    "min_ttc": "s",
    "mean_time_headway": "s, TAE vehicles steady following",
}


def parse_affected(value: str | int) -> str | int:
    """``"all"`` or a count k >= 0 of TAE vehicles nearest the ego that the behavior program applies to."""
    if isinstance(value, int) and not isinstance(value, bool):
        count = value
    elif isinstance(value, str) and value.strip().lower() == "all":
        return "all"
    else:
        try:
            count = int(str(value).strip())
        except ValueError:
            raise BadInput(f"--affected {value!r}: expected 'all' or an integer k >= 0") from None
    if count < 0:
        raise BadInput(f"--affected {value!r}: expected 'all' or an integer k >= 0")
    return count


def parse_values(text: str | None) -> list[dict] | None:
    """Per-vehicle values of the ``fixed`` program from JSON text or a ``.json`` file (nearest to the ego first).

    Example: ``[{"aggressiveness": 2.0, "intention": "left"}, {"headway_s": 1.5, "intention": "keep"}]``.
    """
    if text is None:
        return None
    source = "--values"
    if not text.lstrip().startswith(("[", "{")):
        path = Path(text)
        if not path.is_file():
            raise BadInput(f"--values {text!r} is neither JSON text nor an existing .json file")
        text, source = path.read_text(), f"--values file {path}"
    try:
        values = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BadInput(f"{source} is not valid JSON: {exc}") from None
    if isinstance(values, Mapping):
        values = [values]
    if not isinstance(values, list):
        raise BadInput(f"{source} must be a JSON list of per-vehicle dicts")
    return values


def behavior_spec(
    program: str = "sample",
    offset: float | None = None,
    intention: str | None = None,
    affected: str | int = "all",
    values: Sequence[Mapping[str, Any]] | None = None,
) -> dict[str, Any]:
    """The env's ``behavior`` config dict; ``offset`` (sigma) and ``intention`` apply to ``sweep`` only."""
    if program not in DEMO_PROGRAMS:
        raise BadInput(f"behavior {program!r} is not known; use one of {list(DEMO_PROGRAMS)}")
    spec: dict[str, Any] = {"program": program, "affected": parse_affected(affected)}
    if program == "sweep":
        spec["offset"] = 0.0 if offset is None else float(offset)
        spec["intention"] = intention
    elif offset is not None or intention is not None:
        raise BadInput(f"--offset and --intention apply to --behavior sweep only (got --behavior {program})")
    if program == "fixed":
        if not values:
            raise BadInput('--behavior fixed needs --values, e.g. \'[{"aggressiveness": 2, "intention": "left"}]\'')
        spec["values"] = [dict(v) for v in values]
    elif values is not None:
        raise BadInput(f"--values applies to --behavior fixed only (got --behavior {program})")
    return spec


def demo_config(
    behavior: Mapping[str, Any],
    ego: str = "idm",
    vehicles: int | None = None,
    duration: float | None = None,
    show_plans: bool = False,
) -> dict[str, Any]:
    """The env config of a demo run; ``None`` leaves the env's default vehicles count and duration (s)."""
    if ego not in EGO_MODES:
        raise BadInput(f"ego {ego!r} is not known; use one of {list(EGO_MODES)}")
    config: dict[str, Any] = {"behavior": dict(behavior), "show_plans": bool(show_plans)}
    if vehicles is not None:
        if isinstance(vehicles, bool) or not isinstance(vehicles, int) or vehicles < 0:
            raise BadInput(f"--vehicles {vehicles!r}: expected an integer >= 0 (background vehicles)")
        config["vehicles_count"] = vehicles
    if duration is not None:
        if not (isinstance(duration, (int, float)) and math.isfinite(duration) and duration > 0):
            raise BadInput(f"--duration {duration!r}: expected a number of seconds > 0")
        config["duration"] = float(duration)
    if ego == "idm":
        config["ego_vehicle_type"] = IDM_EGO_CLASS
    return config


def check_video_path(video: str | os.PathLike | None) -> Path | None:
    """Check the video file name before the episode runs: ``.gif`` (Pillow) or ``.mp4`` (needs imageio)."""
    if video is None:
        return None
    path = Path(video)
    suffix = path.suffix.lower()
    if suffix not in VIDEO_SUFFIXES:
        raise BadInput(f"--video {str(video)!r}: unsupported extension {suffix or '(none)'!r}; use .gif or .mp4")
    if suffix == ".mp4":
        try:
            import imageio  # noqa: F401
        except ImportError:
            raise BadInput(
                "--video .mp4 needs imageio with ffmpeg: `pip install imageio[ffmpeg]`, or write a .gif"
            ) from None
    if path.exists() and path.is_dir():
        raise BadInput(f"--video {str(video)!r} is a directory; give a file name ending in .gif or .mp4")
    return path


def write_video(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: float) -> Path:
    """Write RGB frames [H, W, 3] uint8 as a GIF or MP4 at ``fps`` frames per second, atomically.

    The file is written to a temporary name in the same folder and renamed onto ``path``, so a reader never sees a
    partial video.
    """
    path = check_video_path(path)
    if not frames:
        raise ValueError("no frames to write")
    if not (math.isfinite(fps) and fps > 0):
        raise BadInput(f"--fps {fps!r}: expected frames per second > 0")
    with atomic_path(path, suffix=path.suffix) as tmp:
        if path.suffix.lower() == ".gif":
            from PIL import Image

            images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
            images[0].save(
                tmp,
                format="GIF",
                save_all=True,
                append_images=images[1:],
                duration=max(int(round(1000.0 / fps)), 20),
                loop=0,
            )
        else:
            import imageio.v2 as imageio

            imageio.mimwrite(tmp, [np.asarray(f, dtype=np.uint8) for f in frames], fps=fps, macro_block_size=1)
    return path


def summarize_behaviors(behaviors: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Counts per controller, intention and program, and min / median / max aggressiveness (sigma) and desired time
    headway (s) of the TAE vehicles (``behaviors`` as in the reset info or ``episode_metrics``)."""
    controllers = Counter(str(b.get("controller")) for b in behaviors)
    intentions = Counter(str(b["intention"]) for b in behaviors if b.get("controller") == "tae")
    programs = Counter(str(b["program"]) for b in behaviors if b.get("controller") == "tae")
    scores = [float(b["aggressiveness"]) for b in behaviors if b.get("aggressiveness") is not None]
    scores = [s for s in scores if math.isfinite(s)]
    headways = [float(b["headway_s"]) for b in behaviors if b.get("headway_s") is not None]
    headways = [h for h in headways if math.isfinite(h)]
    out: dict[str, Any] = {
        "vehicles": len(behaviors),
        "controllers": dict(sorted(controllers.items())),
        "intentions": dict(sorted(intentions.items())),
        "programs": dict(sorted(programs.items())),
        "aggressiveness": None,
        "headway_s": None,
    }
    if scores:
        out["aggressiveness"] = {"min": min(scores), "median": statistics.median(scores), "max": max(scores)}
    if headways:
        out["headway_s"] = {"min": min(headways), "median": statistics.median(headways), "max": max(headways)}
    return out


def _format_value(value: Any) -> str:
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "n/a"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return f"{value:.3f}" if abs(value) < 1000 else f"{value:.1f}"
    if isinstance(value, Mapping):
        return ", ".join(f"{k}: {_format_value(v)}" for k, v in value.items()) if value else "none"
    return str(value)


def metrics_table(metrics: Mapping[str, Any]) -> str:
    """``episode_metrics`` as a two-column markdown table, without the behaviors list and the headway histogram."""
    lines = ["| metric | value |", "|---|---|"]
    for key, value in metrics.items():
        if key in SKIPPED_METRICS:
            continue
        name = f"{key} ({METRIC_UNITS[key]})" if key in METRIC_UNITS else key
        lines.append(f"| {name} | {_format_value(value)} |")
    return "\n".join(lines)


def behaviors_table(summary: Mapping[str, Any]) -> str:
    """The behavior summary of :func:`summarize_behaviors` as a markdown table."""
    lines = ["| background vehicles | value |", "|---|---|", f"| spawned | {summary['vehicles']} |"]
    lines.append(f"| per controller | {_format_value(summary['controllers'])} |")
    note = " (tae = TAE's own, encoded at every replan)" if "tae" in summary["intentions"] else ""
    lines.append(f"| TAE intentions{note} | {_format_value(summary['intentions'])} |")
    lines.append(f"| TAE behavior programs | {_format_value(summary['programs'])} |")
    for key, label in (("aggressiveness", "aggressiveness (sigma)"), ("headway_s", "desired time headway (s)")):
        stats = summary[key]
        text = "n/a" if stats is None else f"{stats['min']:.2f} / {stats['median']:.2f} / {stats['max']:.2f}"
        lines.append(f"| {label}, min / median / max | {text} |")
    return "\n".join(lines)


def run_demo(
    env_id: str = "TAE-Stress-v1",
    behavior: Mapping[str, Any] | None = None,
    ego: str = "idm",
    vehicles: int | None = None,
    duration: float | None = None,
    seed: int = 0,
    show_plans: bool = False,
    video: str | os.PathLike | None = None,
    fps: float | None = None,
) -> dict[str, Any]:
    """Run one episode and return its metrics, behavior summary, step count and video path.

    ``behavior`` is the env's behavior dict (see :func:`behavior_spec`; default: ``sample``), ``duration`` in s
    (default: the env's), ``fps`` of the video in frames per second (default: the policy frequency, real time; one
    frame per env step plus the reset frame). Inputs are checked before the env is built.
    """
    import gymnasium as gym

    import tae_env

    if env_id not in tae_env.ENV_IDS:
        raise BadInput(f"unknown env id {env_id!r}; use one of {sorted(tae_env.ENV_IDS)}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise BadInput(f"--seed {seed!r}: expected an integer >= 0")
    if fps is not None and not (math.isfinite(fps) and fps > 0):
        raise BadInput(f"--fps {fps!r}: expected frames per second > 0")
    video_path = check_video_path(video)
    config = demo_config(behavior or behavior_spec(), ego, vehicles, duration, show_plans)
    env = gym.make(env_id, config=config, render_mode="rgb_array" if video_path else None)
    try:
        rng = np.random.default_rng(seed)
        n_actions = int(env.action_space.n) if hasattr(env.action_space, "n") else None
        if ego == "random" and n_actions is None:
            raise BadInput("--ego random needs a discrete action space (DiscreteMetaAction)")
        _, reset_info = env.reset(seed=seed)
        behaviors = reset_info.get("behaviors", [])
        frames = [env.render()] if video_path else []
        steps, total_reward, done, info = 0, 0.0, False, {}
        while not done:
            action = int(rng.integers(n_actions)) if ego == "random" else IDLE_ACTION
            _, reward, terminated, truncated, info = env.step(action)
            steps += 1
            total_reward += float(reward)
            done = bool(terminated or truncated)
            if video_path:
                frames.append(env.render())
        metrics = dict(info["episode_metrics"])
        policy_hz = float(env.unwrapped.config["policy_frequency"])
        ended_by = "terminated" if terminated else "truncated"
    finally:
        env.close()
    written = write_video(frames, video_path, fps or policy_hz) if video_path else None
    return {
        "env_id": env_id,
        "config": config,
        "seed": seed,
        "ego": ego,
        "steps": steps,
        "ended_by": ended_by,
        "episode_return": total_reward,
        "metrics": metrics,
        "behavior_summary": summarize_behaviors(metrics.get("behaviors", behaviors)),
        "video": None if written is None else str(written),
        "frames": len(frames),
    }


def demo_report(result: Mapping[str, Any]) -> str:
    """The printed report of :func:`run_demo`: a header line, the metrics table and the behavior summary."""
    behavior = result["config"]["behavior"]
    knobs = ", ".join(f"{k} {v}" for k, v in behavior.items() if k != "program" and k != "values")
    head = (
        f"{result['env_id']}, behavior {behavior['program']} ({knobs}), ego {result['ego']}, seed {result['seed']}: "
        f"{result['steps']} steps, {result['ended_by']}, return {result['episode_return']:.2f}"
    )
    parts = [head, "", metrics_table(result["metrics"]), "", behaviors_table(result["behavior_summary"])]
    if result["video"]:
        parts += ["", f"wrote {result['video']} ({result['frames']} frames)"]
    return "\n".join(parts)
