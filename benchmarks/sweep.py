"""Benchmark: the aggressiveness sweep. One ego policy against TAE traffic made more or less aggressive, on the same
seeds at every setting, with the ego's collision, at-fault and risky rates and the change relative to offset 0.

Settings: the ``sweep`` behavior program at each aggressiveness offset (prior-sigma units, + = shorter headways;
offset 0 is always run, it is the reference), plus an intention switch toward lane changes: offset 0 with the
intention "left" forced on every TAE vehicle (``--switch-intention``, ``--switch-affected``; vehicles without a lane
on that side keep theirs). Every setting runs the seeds ``seed`` ... ``seed + episodes - 1`` (common random
numbers), so differences between settings are paired per seed.

Per setting: collision, at-fault and risky (minimum distance < 0.5 m) rates with Wilson 95% intervals; the 10% and
50% quantiles of the episodes' minimum time-to-collision; against offset 0 (as Table II of the TAE paper) the
absolute difference p - p0 and the relative change (p - p0) / p0 ("n/a" when p0 = 0) of the risky and collision
rates; quantiles, differences and relative changes with 95% percentile intervals of a paired bootstrap over seeds
(scipy.stats.bootstrap, seeded); the TAE vehicles' mean realized headway and the share of episodes with a
background-vs-background collision. Prints a markdown table and writes, under ``--out``, ``sweep.jsonl`` (the
results file), ``sweep.json`` (summary and every episode), ``sweep.csv`` (one row per setting) and ``sweep.png``
(risky and collision rate against the offset).

The results file is resumable: its first line records the config, the seeds, the package version, the TAE
checkpoint's sha256 and the machine; each finished episode is appended as one line (one ``os.write`` on an
``O_APPEND`` descriptor, then fsync). Rerunning the same command skips the finished episodes, drops a torn last
line, and refuses a file written for another config. The final outputs are computed from the file, sorted by
setting and seed, so an interrupted and resumed sweep gives the same results as an uninterrupted one.

    tae-stress sweep --out sweep-results
    tae-stress sweep --policy behavior-aware --episodes 200 --workers 2 --out sweep-ba
    tae-stress sweep --backend ray --address auto --episodes 1000 --out sweep-ray
    python -m benchmarks.sweep --out sweep-results
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import math
import os
import sys
import time
import warnings
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from generators.atomic_io import atomic_path, atomic_write_bytes
from tae_env.config import json_dict_arg

FORMAT = "tae-stress-sweep/1"
DEFAULT_OFFSETS = (-3.0, -2.0, -1.0, 0.0, 0.5, 1.0, 1.5)
#: Episodes per setting of the default run (8 settings x 50 episodes fit in 10 minutes on 2 shared CPU cores).
DEFAULT_EPISODES = 50
DEFAULT_OUT = "sweep-results"
RATE_KEYS = ("collision", "at_fault", "risky")
#: Rates whose change against offset 0 is reported (Table II of the paper).
CHANGE_KEYS = ("risky", "collision")
TTC_QUANTILES = (0.1, 0.5)
BOOTSTRAP_RESAMPLES = 9999
BOOTSTRAP_SEED = 20240
SWITCH_NAME = "intention switch"
#: Header fields that must match for a results file to be resumed (the machine may differ).
IDENTITY_KEYS = ("format", "config", "settings", "seeds", "package_version", "checkpoint", "policy_sha256")


def _offset_name(offset: float) -> str:
    return "offset 0" if offset == 0 else f"offset {offset:+g}"


@dataclass(frozen=True)
class Setting:
    """One column of the sweep: a ``sweep`` behavior program."""

    name: str
    offset: float
    intention: str | None = None
    affected: Any = "all"

    def behavior(self) -> dict[str, Any]:
        """The env's behavior program of this setting."""
        spec: dict[str, Any] = {"program": "sweep", "offset": self.offset, "affected": self.affected}
        if self.intention is not None:
            spec["intention"] = self.intention
        return spec

    @property
    def is_reference(self) -> bool:
        return self.offset == 0 and self.intention is None


@dataclass(frozen=True)
class SweepConfig:
    """What to run (everything that determines the results; workers and backend do not).

    Attributes:
        policy: ``idm``, ``keep-lane``, ``behavior-aware`` or the path of an SB3 ``.zip``.
        env: ``TAE-Stress-v0`` or ``TAE-Stress-Merge-v0``.
        env_config: extra env config (not ``behavior``: the sweep sets it per setting).
        episodes: episodes per setting, seeds ``seed`` ... ``seed + episodes - 1``.
        offsets: aggressiveness offsets (sigma); 0 is added if missing; sorted.
        intention_switch: also run the intention-switch setting.
        switch_intention: the lane change it forces, ``left`` or ``right``.
        switch_affected: ``"all"`` TAE vehicles or the k nearest the ego.
    """

    policy: str = "idm"
    env: str = "TAE-Stress-v0"
    env_config: dict = field(default_factory=dict)
    episodes: int = DEFAULT_EPISODES
    seed: int = 0
    offsets: tuple[float, ...] = DEFAULT_OFFSETS
    intention_switch: bool = True
    switch_intention: str = "left"
    switch_affected: Any = "all"

    def __post_init__(self) -> None:
        from agents.policies import POLICY_NAMES
        from tae_env import ENV_IDS

        if self.policy not in POLICY_NAMES and not Path(self.policy).is_file():
            raise ValueError(
                f"unknown policy {self.policy!r}; use one of {', '.join(POLICY_NAMES)} or the path of an existing "
                "SB3 .zip model"
            )
        if self.env not in ENV_IDS:
            raise ValueError(f"the sweep needs a TAE-Stress env ({', '.join(ENV_IDS)}), not {self.env!r}")
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int) or self.episodes < 1:
            raise ValueError(f"episodes must be an integer >= 1, got {self.episodes!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")
        if not isinstance(self.env_config, dict):
            raise ValueError(f"env_config must be a dict of env config keys, got {type(self.env_config).__name__}")
        if "behavior" in self.env_config:
            raise ValueError("the sweep sets the behavior program per setting: drop 'behavior' from the env config")
        from tae_env.config import validate_config

        validate_config(self.env_config, "merge" if "Merge" in self.env else "highway")
        offsets = tuple(self.offsets) if self.offsets is not None else ()
        if not offsets:
            raise ValueError("offsets is empty: give at least one aggressiveness offset, e.g. --offsets -1 0 1")
        clean = []
        for x in offsets:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x) or abs(x) > 6:
                raise ValueError(f"offsets must be numbers in [-6, 6] (prior sigma), got {x!r}")
            clean.append(float(x) + 0.0)  # + 0.0 turns -0.0 into 0.0
        if len(set(clean)) != len(clean):
            raise ValueError(f"offsets must be distinct, got {list(offsets)}")
        object.__setattr__(self, "offsets", tuple(sorted({*clean, 0.0})))
        if self.switch_intention not in ("left", "right"):
            raise ValueError(f"switch_intention must be 'left' or 'right', got {self.switch_intention!r}")
        k = self.switch_affected
        if k != "all" and (isinstance(k, bool) or not isinstance(k, int) or k < 1):
            raise ValueError(f"switch_affected must be 'all' or an integer k >= 1, got {k!r}")

    def settings(self) -> list[Setting]:
        """The settings in table order: the offsets ascending, then the intention switch."""
        out = [Setting(_offset_name(x), x) for x in self.offsets]
        if self.intention_switch:
            out.append(Setting(SWITCH_NAME, 0.0, self.switch_intention, self.switch_affected))
        return out

    def seeds(self) -> list[int]:
        return list(range(self.seed, self.seed + self.episodes))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["offsets"] = list(self.offsets)
        return d


# --- episodes ---------------------------------------------------------------------------------------------------
def _episode(task: tuple[str, Any, int]) -> tuple[str, int, dict, float]:
    """Run one (setting, seed) episode; returns (setting name, seed, record, wall seconds)."""
    from agents.evaluation import run_episode

    name, eval_config, seed = task
    t0 = time.perf_counter()
    record = run_episode((eval_config, seed))
    return name, seed, record, time.perf_counter() - t0


def _ray_episode(task: tuple[str, Any, int]) -> tuple[str, int, dict, float]:
    from agents.evaluation import _init_worker

    _init_worker()
    return _episode(task)


def _tasks(config: SweepConfig, todo: list[tuple[Setting, int]]) -> list[tuple[str, Any, int]]:
    from agents.evaluation import AgentEvalConfig

    evals = {
        s.name: AgentEvalConfig(
            policy=config.policy,
            env=config.env,
            behavior=s.behavior(),
            episodes=config.episodes,
            seed=config.seed,
            config=dict(config.env_config),
        )
        for s, _ in todo
    }
    return [(s.name, evals[s.name], seed) for s, seed in todo]


def _run_local(tasks: list, workers: int, sink) -> None:
    from agents.evaluation import _init_worker

    if workers <= 1 or len(tasks) <= 1:
        _init_worker()
        for t in tasks:
            sink(_episode(t))
        return
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), initializer=_init_worker)
    try:
        pending = {pool.submit(_episode, t) for t in tasks}
        while pending:
            finished, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in finished:
                sink(f.result())
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _import_ray():
    try:
        import ray
    except ImportError as exc:
        raise ValueError("--backend ray needs Ray: pip install ray (or pip install 'tae-stress[ray]')") from exc
    return ray


def _run_ray(tasks: list, workers: int, address: str | None, sink) -> None:
    ray = _import_ray()
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False)
        started = True
    remote = ray.remote(num_cpus=1)(_ray_episode)
    refs = [remote.remote(t) for t in tasks]
    try:
        while refs:
            ready, refs = ray.wait(refs, num_returns=1)
            for ref in ready:
                sink(ray.get(ref))
    finally:
        for ref in refs:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()


# --- the results file -------------------------------------------------------------------------------------------
def _package_version() -> str:
    from importlib import metadata

    try:
        return metadata.version("tae-stress")
    except metadata.PackageNotFoundError:
        from tae_env import __version__

        return __version__


def make_header(config: SweepConfig) -> dict[str, Any]:
    """The first line of the results file."""
    import platform

    from generators.dataset import file_sha256
    from generators.model_store import checkpoint_identity

    checkpoint = checkpoint_identity(config.env_config.get("checkpoint"))
    return {
        "format": FORMAT,
        "config": config.to_dict(),
        "settings": [{**asdict(s), "behavior": s.behavior()} for s in config.settings()],
        "seeds": config.seeds(),
        "package_version": _package_version(),
        "checkpoint": checkpoint,
        "policy_sha256": file_sha256(Path(config.policy)) if Path(config.policy).is_file() else None,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
    }


def _jsonable(obj: Any) -> Any:
    """JSON-safe copy: infinite floats become the strings "inf" / "-inf", NaN becomes null, numpy scalars plain."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if math.isnan(v):
            return None
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return v
    return obj


def _dumps(obj: Any) -> bytes:
    return (json.dumps(_jsonable(obj), sort_keys=True, allow_nan=False) + "\n").encode()


def read_results(path: str | os.PathLike) -> tuple[dict, list[dict], int | None]:
    """Parse a results file: (header, episode lines, byte length of the complete lines if the last one is torn).

    The third item is None when the file ends with a complete line.
    """
    data = Path(path).read_bytes()
    end = data.rfind(b"\n") + 1
    torn = end if end < len(data) else None
    lines = data[:end].split(b"\n")[:-1]
    if not lines:
        raise ValueError(f"{path} has no header line: it is not a sweep results file; pass --overwrite to replace it")
    try:
        header = json.loads(lines[0])["header"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a sweep results file; pass another --out / --results or --overwrite") from exc
    episodes = []
    for i, line in enumerate(lines[1:], start=2):
        try:
            episodes.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path} line {i} is corrupt; pass --overwrite to start the sweep again") from exc
    return header, episodes, torn


def _header_diff(old: dict, new: dict) -> list[str]:
    diff = []
    for key in IDENTITY_KEYS:
        a, b = old.get(key), new.get(key)
        if key == "checkpoint":  # the file's content counts, not where it lies
            a, b = (a or {}).get("sha256"), (b or {}).get("sha256")
        if key == "config" and isinstance(a, dict) and isinstance(b, dict):
            diff += [f"config.{k}" for k in sorted(set(a) | set(b)) if _jsonable(a.get(k)) != _jsonable(b.get(k))]
        elif _jsonable(a) != _jsonable(b):
            diff.append(key)
    return diff


def open_results(path: Path, header: dict, overwrite: bool = False) -> dict[tuple[str, int], dict]:
    """Create the results file, or check and repair an existing one; returns its finished episodes by key."""
    if overwrite and path.exists():
        path.unlink()
    if not path.exists():
        atomic_write_bytes(path, _dumps({"header": header}))
        return {}
    old, episodes, torn = read_results(path)
    diff = _header_diff(old, header)
    if diff:
        raise ValueError(
            f"{path} holds a sweep with another config (differs in: {', '.join(diff)}); pass a different --out "
            "(or --results) path, or --overwrite to discard it"
        )
    if torn is not None:
        print(f"sweep: dropped a torn last line of {path} (an interrupted write)", file=sys.stderr)
        os.truncate(path, torn)
    done: dict[tuple[str, int], dict] = {}
    for e in episodes:
        done.setdefault((e["setting"], int(e["seed"])), e)
    return done


class _Appender:
    """Appends one JSON line per call with a single write on an O_APPEND descriptor, then fsync."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    def append(self, obj: dict) -> None:
        data = _dumps(obj)
        written = os.write(self.fd, data)
        while written < len(data):  # a short write (a full disk, a signal): finish the line
            written += os.write(self.fd, data[written:])
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


# --- statistics -------------------------------------------------------------------------------------------------
def _bootstrap(data: tuple[np.ndarray, ...], statistic, rng_key: tuple[int, ...]) -> list[float]:
    """95% percentile interval of a (paired) bootstrap over seeds."""
    from scipy import stats

    if len(data[0]) < 2:
        return [float("nan"), float("nan")]
    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        res = stats.bootstrap(
            data,
            statistic,
            paired=True,
            vectorized=True,
            method="percentile",
            n_resamples=BOOTSTRAP_RESAMPLES,
            random_state=np.random.default_rng([BOOTSTRAP_SEED, *rng_key]),
        )
    return [float(res.confidence_interval.low), float(res.confidence_interval.high)]


def _quantile(q: float):
    def stat(x, axis=-1):
        return np.quantile(x, q, axis=axis, method="inverted_cdf")

    return stat


def _diff(x, x0, axis=-1):
    return np.mean(x, axis=axis) - np.mean(x0, axis=axis)


def _relative(x, x0, axis=-1):
    p, p0 = np.mean(x, axis=axis), np.mean(x0, axis=axis)
    # a resample with p0 = 0: +inf if p > 0, no change if p = 0 too
    safe = np.where(p0 > 0, p0, 1.0)
    return np.where(p0 > 0, (p - p0) / safe, np.where(p > 0, np.inf, 0.0))


def _quantile_diff(q: float):
    def stat(x, x0, axis=-1):
        a, b = _quantile(q)(x, axis), _quantile(q)(x0, axis)
        with np.errstate(invalid="ignore"):
            return np.where(a == b, 0.0, a - b)  # inf - inf: both never closed in, no change

    return stat


def _as_float(v: Any) -> float:
    return float("nan") if v is None else float(v)


def _mean_or_none(values: list) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def summarize(config: SweepConfig, records: dict[str, list[dict]]) -> list[dict]:
    """Per-setting statistics of the records (each setting's list sorted by seed, the same seeds everywhere)."""
    from agents.evaluation import wilson

    settings = config.settings()
    ref = next(s for s in settings if s.is_reference)
    arrays = {}
    for s in settings:
        recs = records[s.name]
        arrays[s.name] = {
            **{k: np.asarray([bool(r[k]) for r in recs], dtype=float) for k in RATE_KEYS},
            "min_ttc": np.asarray([_as_float(r["min_ttc"]) for r in recs]),
        }
    base = arrays[ref.name]
    out = []
    for i, s in enumerate(settings):
        recs, a = records[s.name], arrays[s.name]
        n = len(recs)
        row: dict[str, Any] = {
            "setting": s.name,
            "offset": s.offset,
            "intention": s.intention,
            "affected": s.affected,
            "behavior": s.behavior(),
            "episodes": n,
            "reference": s.is_reference,
        }
        for k in RATE_KEYS:
            hits = int(a[k].sum())
            row[f"{k}_episodes"] = hits
            row[f"{k}_rate"] = hits / n
            row[f"{k}_rate_ci95"] = wilson(hits, n)
        for j, q in enumerate(TTC_QUANTILES):
            key = f"min_ttc_q{round(q * 100):02d}_s"
            row[key] = float(_quantile(q)(a["min_ttc"]))
            row[f"{key}_ci95"] = _bootstrap((a["min_ttc"],), _quantile(q), (i, 10 + j))
            row[f"{key}_change"] = float(_quantile_diff(q)(a["min_ttc"], base["min_ttc"]))
            if s.is_reference:
                row[f"{key}_change_ci95"] = [0.0, 0.0]
            else:
                row[f"{key}_change_ci95"] = _bootstrap((a["min_ttc"], base["min_ttc"]), _quantile_diff(q), (i, 20 + j))
        for j, k in enumerate(CHANGE_KEYS):
            p, p0 = float(a[k].mean()), float(base[k].mean())
            row[f"{k}_abs_change"] = p - p0
            row[f"{k}_rel_change"] = (p - p0) / p0 if p0 > 0 else None
            if s.is_reference:
                row[f"{k}_abs_change_ci95"] = [0.0, 0.0]
                row[f"{k}_rel_change_ci95"] = [0.0, 0.0] if p0 > 0 else None
            else:
                row[f"{k}_abs_change_ci95"] = _bootstrap((a[k], base[k]), _diff, (i, 30 + j))
                row[f"{k}_rel_change_ci95"] = _bootstrap((a[k], base[k]), _relative, (i, 40 + j)) if p0 > 0 else None
        row["ego_mean_speed_mps_mean"] = _mean_or_none([r["ego_mean_speed_mps"] for r in recs])
        row["mean_time_headway_s"] = _mean_or_none([r.get("mean_time_headway") for r in recs])
        row["mean_aggressiveness"] = _mean_or_none([r.get("mean_aggressiveness") for r in recs])
        row["forced_lane_changes_mean"] = _mean_or_none([r.get("forced_lane_changes") for r in recs])
        bg = [r.get("background_collisions") for r in recs if r.get("background_collisions") is not None]
        row["background_collision_episode_rate"] = sum(v > 0 for v in bg) / len(bg) if bg else None
        out.append(row)
    return out


# --- reports ----------------------------------------------------------------------------------------------------
def _fmt(v: float, spec: str, unit: str = "") -> str:
    if math.isinf(v):
        return ("+" if "+" in spec else "") + "inf" if v > 0 else "-inf"
    return format(v, spec) + unit


def _interval(v: float | None, ci: list | None, spec: str, scale: float = 1.0, unit: str = "") -> str:
    """``v [lo, hi]`` (``n/a`` for None; the interval left off when it is undefined)."""
    if v is None or math.isnan(v):
        return "n/a"
    text = _fmt(v * scale, spec, unit)
    if ci is None or any(c is None or math.isnan(c) for c in ci):
        return text
    lo, hi = (_fmt(c * scale, spec) for c in ci)
    return f"{text} [{lo}, {hi}]"


def markdown_table(rows: list[dict]) -> str:
    """The per-setting table (rates with Wilson 95% intervals, the rest with paired-bootstrap 95% intervals)."""
    lines = [
        "| setting | episodes | collision | at fault | risky | min TTC q10 (s) | min TTC q50 (s) | risky p - p0 | "
        "risky (p - p0) / p0 | collision p - p0 | collision (p - p0) / p0 | mean headway (s) | "
        "background collisions |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        cells = [
            r["setting"],
            str(r["episodes"]),
            *(_interval(r[f"{k}_rate"], r[f"{k}_rate_ci95"], ".1f", 100, "%") for k in RATE_KEYS),
            *(_interval(r[f"min_ttc_q{round(q * 100):02d}_s"], r[f"min_ttc_q{round(q * 100):02d}_s_ci95"], ".1f")
              for q in TTC_QUANTILES),
        ]  # fmt: skip
        for k in CHANGE_KEYS:
            if r["reference"]:
                cells += ["reference", "reference"]
                continue
            cells.append(_interval(r[f"{k}_abs_change"], r[f"{k}_abs_change_ci95"], "+.1f", 100, " pp"))
            cells.append(_interval(r[f"{k}_rel_change"], r[f"{k}_rel_change_ci95"], "+.0f", 100, "%"))
        cells.append(_interval(r["mean_time_headway_s"], None, ".2f"))
        cells.append(_interval(r["background_collision_episode_rate"], None, ".0f", 100, "%"))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


CSV_FIELDS = (
    "setting",
    "offset",
    "intention",
    "affected",
    "episodes",
    *(f"{k}_{x}" for k in RATE_KEYS for x in ("rate", "rate_lo", "rate_hi")),
    *(f"min_ttc_q{round(q * 100):02d}_s{x}" for q in TTC_QUANTILES for x in ("", "_lo", "_hi")),
    *(f"{k}_{c}{x}" for k in CHANGE_KEYS for c in ("abs_change", "rel_change") for x in ("", "_lo", "_hi")),
    "ego_mean_speed_mps_mean",
    "mean_time_headway_s",
    "mean_aggressiveness",
    "forced_lane_changes_mean",
    "background_collision_episode_rate",
)


def _csv_value(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else repr(v)
    return str(v)


def csv_text(rows: list[dict]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_FIELDS)
    for r in rows:
        flat = dict(r)
        for key, ci in r.items():
            if key.endswith("_ci95"):
                stem = key[: -len("_ci95")]
                flat[stem + "_lo"], flat[stem + "_hi"] = ci if ci is not None else (None, None)
        w.writerow([_csv_value(flat.get(k)) for k in CSV_FIELDS])
    return buf.getvalue()


def plot(rows: list[dict], path: Path, title: str) -> None:
    """Dose-response PNG: risky and collision rate (Wilson 95% bands) against the offset; the switch as markers."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import PercentFormatter

    sweep = [r for r in rows if r["intention"] is None]
    switch = [r for r in rows if r["intention"] is not None]
    x = np.asarray([r["offset"] for r in sweep])
    fig, ax = plt.subplots(figsize=(7, 4.2), dpi=120)
    for k, colour, label in (("risky", "tab:orange", "risky (< 0.5 m)"), ("collision", "tab:red", "collision")):
        y = np.asarray([r[f"{k}_rate"] for r in sweep])
        lo = np.asarray([r[f"{k}_rate_ci95"][0] for r in sweep])
        hi = np.asarray([r[f"{k}_rate_ci95"][1] for r in sweep])
        ax.plot(x, y, "o-", color=colour, label=label)
        ax.fill_between(x, lo, hi, color=colour, alpha=0.2, linewidth=0)
        for j, r in enumerate(switch):
            lo_s, hi_s = r[f"{k}_rate_ci95"]
            ax.errorbar(
                [r["offset"] + 0.08 * (1 if k == "risky" else -1)],
                [r[f"{k}_rate"]],
                yerr=[[r[f"{k}_rate"] - lo_s], [hi_s - r[f"{k}_rate"]]],
                fmt="*",
                markersize=11,
                color=colour,
                capsize=3,
                label=f"{label}, {r['setting']} ({r['intention']}, {r['affected']})" if j == 0 else None,
            )
    ax.set_xlabel("aggressiveness offset (prior sigma, + = shorter headways)")
    ax.set_ylabel("episode rate (95% Wilson band)")
    ax.set_ylim(bottom=0)
    ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def _write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(_jsonable(obj), indent=2, sort_keys=True, allow_nan=False) + "\n").encode())


# --- the run ----------------------------------------------------------------------------------------------------
def run_sweep(
    config: SweepConfig,
    out: str | os.PathLike = DEFAULT_OUT,
    results: str | os.PathLike | None = None,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    overwrite: bool = False,
    progress: bool = True,
    command: str | None = None,
) -> dict[str, Any]:
    """Run (or resume) the sweep and write sweep.json, sweep.csv and sweep.png under ``out``; returns the result.

    The result's ``run`` field (command, paths, wall times, episodes run and resumed) is the only part that differs
    between an interrupted-and-resumed run and an uninterrupted one.
    """
    from tqdm import tqdm

    if backend not in ("local", "ray"):
        raise ValueError(f"backend must be 'local' or 'ray', got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be an integer >= 1, got {workers!r}")
    if address and backend != "ray":
        raise ValueError("--address is for --backend ray")
    if backend == "ray":
        _import_ray()
    t0 = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = Path(results) if results else out / "sweep.jsonl"
    header = make_header(config)
    settings = config.settings()
    seeds = config.seeds()
    done = open_results(path, header, overwrite)
    # seed-major order: an interrupted sweep holds paired episodes of every setting
    todo = [(s, seed) for seed in seeds for s in settings if (s.name, seed) not in done]
    total = len(settings) * len(seeds)
    appender = _Appender(path)
    bar = tqdm(total=total, initial=total - len(todo), desc="sweep", unit="ep", disable=not progress, smoothing=0.1)
    episode_s = []

    def sink(item: tuple[str, int, dict, float]) -> None:
        name, seed, record, wall = item
        appender.append({"setting": name, "seed": seed, "record": record, "wall_s": wall})
        episode_s.append(wall)
        bar.update()

    try:
        tasks = _tasks(config, todo)
        if backend == "ray":
            _run_ray(tasks, workers, address, sink)
        else:
            _run_local(tasks, workers, sink)
    finally:
        bar.close()
        appender.close()

    _, lines, _ = read_results(path)
    by_key: dict[tuple[str, int], dict] = {}
    for e in lines:
        by_key.setdefault((e["setting"], int(e["seed"])), e["record"])
    missing = [(s.name, seed) for s in settings for seed in seeds if (s.name, seed) not in by_key]
    if missing:
        raise ValueError(f"{path} lacks {len(missing)} episodes after the run (first: {missing[0]})")
    records = {s.name: [by_key[(s.name, seed)] for seed in seeds] for s in settings}
    rows = summarize(config, records)
    episodes = [{"setting": s.name, **records[s.name][i]} for s in settings for i in range(len(seeds))]
    table = markdown_table(rows)
    result = {
        "benchmark": "sweep",
        "header": header,
        "seeds": [seeds[0], seeds[-1]],
        "settings": rows,
        "table_markdown": table,
        "notes": [
            "Rates: Wilson 95% intervals. Quantiles, changes against offset 0 and relative changes: 95% percentile "
            f"intervals of a paired bootstrap over seeds ({BOOTSTRAP_RESAMPLES} resamples, seeded).",
            "Relative change (p - p0) / p0 is null (n/a) when p0 = 0; a bootstrap upper bound of 'inf' means some "
            "resamples had p0 = 0.",
            "min_ttc 'inf': no vehicle closed in on the ego in the episode.",
            f"The {SWITCH_NAME} setting is offset 0 with the intention {config.switch_intention!r} forced on "
            f"{config.switch_affected!r} TAE vehicles (affected: all, or the k nearest the ego).",
        ],
        "episodes": episodes,
    }
    json_path, csv_path, png_path = out / "sweep.json", out / "sweep.csv", out / "sweep.png"
    result["run"] = {
        "command": command if command is not None else "python -m benchmarks.sweep " + " ".join(sys.argv[1:]),
        "results_file": str(path),
        "outputs": [str(json_path), str(csv_path), str(png_path)],
        "backend": backend,
        "workers": workers,
        "episodes_run": len(todo),
        "episodes_resumed": total - len(todo),
        "episodes_wall_s_sum": float(sum(episode_s)),
        "wall_s": None,
    }
    atomic_write_bytes(csv_path, csv_text(rows).encode())
    title = f"{config.policy} ego, {config.env}, {config.episodes} episodes per setting (seeds {seeds[0]}-{seeds[-1]})"
    plot(rows, png_path, title)
    result["run"]["wall_s"] = time.perf_counter() - t0
    _write_json(json_path, result)
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options (shared by ``python -m benchmarks.sweep`` and ``tae-stress sweep``)."""
    parser.add_argument(
        "--policy", default="idm", help="ego: idm, keep-lane, behavior-aware, or the path of an SB3 .zip (default idm)"
    )
    parser.add_argument("--env", default="TAE-Stress-v0", help="TAE-Stress-v0 or TAE-Stress-Merge-v0")
    parser.add_argument("--env-config", default=None, help="extra env config as JSON, e.g. '{\"vehicles_count\": 30}'")
    parser.add_argument(
        "--episodes",
        type=int,
        default=DEFAULT_EPISODES,
        help=f"episodes per setting, the same seeds for every setting (default {DEFAULT_EPISODES})",
    )
    parser.add_argument("--seed", type=int, default=0, help="first seed (default 0)")
    parser.add_argument(
        "--offsets",
        type=float,
        nargs="*",
        default=list(DEFAULT_OFFSETS),
        help="aggressiveness offsets in prior sigma, + = bolder (default -3 -2 -1 0 0.5 1 1.5; 0 is always run)",
    )
    parser.add_argument(
        "--no-intention-switch", action="store_true", help="drop the intention-switch setting (forced lane changes)"
    )
    parser.add_argument(
        "--switch-intention",
        choices=["left", "right"],
        default="left",
        help="lane change forced by the intention switch (default left)",
    )
    parser.add_argument(
        "--switch-affected",
        default="all",
        help="'all' TAE vehicles or K: the K nearest the ego get the forced lane change (default all)",
    )
    parser.add_argument("--out", default=DEFAULT_OUT, help=f"output directory (default {DEFAULT_OUT})")
    parser.add_argument("--results", default=None, help="results file (default OUT/sweep.jsonl)")
    parser.add_argument("--overwrite", action="store_true", help="discard an existing results file and start again")
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="local worker processes, or CPUs of a local Ray instance (default: min(2, CPUs))",
    )
    parser.add_argument(
        "--backend",
        choices=["local", "ray"],
        default="local",
        help="local processes, or Ray tasks (same results for the same seeds)",
    )
    parser.add_argument("--address", default=None, help="ray only: cluster address (default: start a local instance)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> SweepConfig:
    env_config = json_dict_arg(args.env_config)
    affected: Any = args.switch_affected
    if affected != "all":
        try:
            affected = int(affected)
        except ValueError:
            raise ValueError(f"--switch-affected must be 'all' or an integer K >= 1, got {affected!r}") from None
    return SweepConfig(
        policy=args.policy,
        env=args.env,
        env_config=env_config,
        episodes=args.episodes,
        seed=args.seed,
        offsets=tuple(args.offsets),
        intention_switch=not args.no_intention_switch,
        switch_intention=args.switch_intention,
        switch_affected=affected,
    )


def run(args: argparse.Namespace, command: str | None = None) -> dict[str, Any]:
    """Run with parsed ``args``, print the table and the output paths; returns the result."""
    config = config_from_args(args)
    result = run_sweep(
        config,
        out=args.out,
        results=args.results,
        workers=args.workers,
        backend=args.backend,
        address=args.address,
        overwrite=args.overwrite,
        progress=not args.quiet,
        command=command,
    )
    r = result["run"]
    print(result["table_markdown"])
    print(
        f"\n{r['episodes_run']} episodes run, {r['episodes_resumed']} resumed, {r['wall_s']:.1f} s; wrote "
        f"{', '.join(r['outputs'])} (episodes in {r['results_file']})"
    )
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0].replace("\n", " "))
    add_arguments(parser)
    args = parser.parse_args(argv)
    try:
        run(args)
    except ValueError as exc:
        print(f"sweep: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("sweep: interrupted; finished episodes are kept, rerun the same command to continue", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
