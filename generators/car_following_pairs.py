"""Readers of car-following pair files (per-pair CSVs with an optional manifest, or one tidy table of NGSIM
pairs) into :class:`~generators.tracks.SceneTracks`, and how well the windows' headway labels reproduce the
pairs' own time headways.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from generators.dataset import SPLITS
from generators.errors import BadInput
from generators.input_tables import (
    LineOf,
    canonical_columns,
    check_numeric,
    check_path,
    check_units,
    first_line,
    list_files,
    read_csv_table,
    read_parquet_table,
)
from generators.labels import leaders_and_headways
from generators.track_grid import (
    DEFAULT_LANE_WIDTH_M,
    DEFAULT_WIDTH_M,
    FT_TO_M,
    SMOOTH_WINDOW,
    STEP_MS,
    assemble_scenes,
    check_jumps,
    jump_breaks,
    lane_layout,
    make_track,
    resample,
    validated_scene,
)
from generators.tracks import SceneTracks

#: Follower length of the per-pair cf CSVs, which do not give it (m); a typical passenger car.
DEFAULT_FOLLOWER_LENGTH_M = 4.5

PAIR_REQUIRED = ("t", "x_follower", "v_follower", "x_leader", "v_leader", "leader_length")
TIDY_OPTIONAL = ("preceding_width", "time_headway", "frame_id")
TIDY_REQUIRED = (
    "pair_id",
    "time",
    "vehicle_id",
    "local_x",
    "local_y",
    "v_length",
    "v_width",
    "v_vel",
    "lane_id",
    "preceding",
    "preceding_local_y",
    "preceding_length",
)


def _pair_manifest(csv: Path) -> dict:
    """Row of the ``manifest.csv`` beside ``csv`` (same folder or its parent) that lists it; {} if none does."""
    for folder in (csv.parent, csv.parent.parent):
        rows = _manifest_rows(folder / "manifest.csv")
        rel = csv.relative_to(folder).as_posix()
        if rel in rows or csv.name in rows:
            return rows.get(rel, rows.get(csv.name))
    return {}


@lru_cache(maxsize=16)
def _manifest_rows(path: Path) -> dict[str, dict]:
    """Rows of a pair ``manifest.csv`` keyed by their ``path`` and by file name; empty if there is none."""
    if not path.is_file():
        return {}
    try:
        table = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise BadInput(f"{path}: cannot read the pair manifest ({exc})") from None
    if "path" not in table.columns:
        return {}
    rows = {}
    for row in table.to_dict("records"):
        rows[str(row["path"])] = row
        rows[Path(str(row["path"])).name] = row
    return rows


def _int_or(value, default: int) -> int:
    try:
        return int(value)
    except (TypeError, ValueError):
        return default


def _pair_records(files: list[Path], window: int) -> list[tuple[SceneTracks, dict]]:
    records = []
    for f in files:
        df, line_of = read_csv_table(f, PAIR_REQUIRED, PAIR_REQUIRED)
        t_ms = np.round(df["t"].to_numpy() * 1000.0).astype(np.int64)
        xf, xl = df["x_follower"].to_numpy() * FT_TO_M, df["x_leader"].to_numpy() * FT_TO_M
        vf, vl = df["v_follower"].to_numpy() * FT_TO_M, df["v_leader"].to_numpy() * FT_TO_M
        ll = df["leader_length"].to_numpy() * FT_TO_M
        check_units(f, line_of, np.maximum(np.abs(vf), np.abs(vl)), (ll,))
        order = np.argsort(t_ms, kind="stable")
        order = order[np.r_[True, np.diff(t_ms[order]) > 0]]
        t_ms = t_ms[order]
        check_jumps(f, t_ms, xf[order], np.zeros(len(order)), np.ones(len(order) - 1, bool))
        row = _pair_manifest(f)
        m = re.search(r"_f(\d+)_l(\d+)", f.stem)
        fid = _int_or(row.get("follower"), int(m.group(1)) if m else 1)
        lid = _int_or(row.get("leader"), int(m.group(2)) if m else 2)
        tracks = []
        for vid, x, v, length in ((fid, xf, vf, DEFAULT_FOLLOWER_LENGTH_M), (lid, xl, vl, float(np.median(ll)))):
            vals = np.stack([x[order], v[order]], axis=1)
            k, res, _ = resample(t_ms, vals, jump_breaks(t_ms, x[order], np.zeros(len(order))))
            tracks.append(
                make_track(
                    vid,
                    k,
                    res[:, 0],
                    np.zeros(len(k)),
                    np.zeros(len(k), np.int32),
                    length,
                    DEFAULT_WIDTH_M,
                    window=window,
                    speed_hint=res[:, 1],
                )
            )
        k0 = min(int(tr.k[0]) for tr in tracks)
        k1 = max(int(tr.k[-1]) for tr in tracks) + 1
        scene = assemble_scenes(tracks, k0, k1, np.array([0.0]), np.array([DEFAULT_LANE_WIDTH_M]), f"cf-pair:{f.stem}")
        split = str(row["split"]) if pd.notna(row.get("split")) else None
        if split is None and f.parent.name in SPLITS:
            split = f.parent.name
        info = {
            "source_file": f.name,
            "follower_id": fid,
            "leader_id": lid,
            "layout": "per-pair",
            "follower_length_m": DEFAULT_FOLLOWER_LENGTH_M,
        }
        if pd.notna(row.get("src")):
            info["period"] = str(row["src"])
        if split is not None:
            info["source_split"] = split
        records.append((validated_scene(scene, f), info))
    return records


def _read_tidy_table(path: Path) -> tuple[pd.DataFrame, LineOf]:
    if path.suffix == ".parquet":
        df = canonical_columns(read_parquet_table(path).reset_index(drop=True), path, TIDY_REQUIRED, TIDY_OPTIONAL)

        def line_of(i: int) -> str:
            return f"row {i + 1}"

        df = check_numeric(df, path, [c for c in TIDY_REQUIRED if c != "pair_id"], line_of)
        return df, line_of
    return read_csv_table(path, TIDY_REQUIRED, [c for c in TIDY_REQUIRED if c != "pair_id"], optional=TIDY_OPTIONAL)


def _tidy_records(path: Path) -> list[tuple[SceneTracks, dict, np.ndarray, np.ndarray]]:
    """Scenes of the tidy pair table plus, per scene, the table rows' frame index [n] and time_headway [n]."""
    df, line_of = _read_tidy_table(path)
    df = check_numeric(df, path, [c for c in ("preceding_width", "frame_id") if c in df], line_of)
    check_units(path, line_of, df["v_vel"].to_numpy(), (df["v_length"].to_numpy(), df["preceding_length"].to_numpy()))
    lane_src = np.round(df["lane_id"].to_numpy()).astype(np.int64)
    lane_map, centres, widths = lane_layout(lane_src, df["local_x"].to_numpy())
    thw = pd.to_numeric(df["time_headway"], errors="coerce").to_numpy() if "time_headway" in df else None
    records = []
    for pair, g in df.groupby(df["pair_id"].astype(str), sort=True):
        g = g.sort_values("time", kind="stable")
        # NGSIM frame_id is the clock where present: `time` runs on across gaps in a few pairs of the real table
        clock = g["frame_id"].to_numpy() * STEP_MS if "frame_id" in g else g["time"].to_numpy() * 1000.0
        t_ms = np.round(clock).astype(np.int64)
        keep = np.r_[True, np.diff(t_ms) > 0]
        g, t_ms = g[keep], t_ms[keep]
        y = g["local_x"].to_numpy()
        lanes_src = np.array([lane_map.get(int(v), -1) for v in np.round(g["lane_id"].to_numpy()).astype(np.int64)])
        pw = g["preceding_width"].to_numpy() if "preceding_width" in g else np.full(len(g), DEFAULT_WIDTH_M)
        tracks = []
        for vid, x, length, width in (
            (g["vehicle_id"].iloc[0], g["local_y"].to_numpy(), g["v_length"].median(), g["v_width"].median()),
            (g["preceding"].iloc[0], g["preceding_local_y"].to_numpy(), g["preceding_length"].median(), np.median(pw)),
        ):
            vals = np.stack([x, y, g["v_vel"].to_numpy()], axis=1)
            k, res, near = resample(t_ms, vals, jump_breaks(t_ms, x, y))
            tracks.append(
                make_track(
                    int(vid),
                    k,
                    res[:, 0],
                    res[:, 1],
                    lanes_src[near],
                    float(length),
                    float(width),
                    window=0,
                    speed_hint=res[:, 2],
                )
            )
        k0 = min(int(tr.k[0]) for tr in tracks)
        k1 = max(int(tr.k[-1]) for tr in tracks) + 1
        scene = assemble_scenes(tracks, k0, k1, centres, widths, f"cf-tidy:{pair}")
        info = {
            "source_file": path.name,
            "pair_id": str(pair),
            "layout": "tidy",
            "follower_id": int(tracks[0].vid),
            "leader_id": int(tracks[1].vid),
        }
        frames = (t_ms // STEP_MS) - k0
        records.append(
            (
                validated_scene(scene, path),
                info,
                frames,
                thw[g.index.to_numpy()] if thw is not None else np.full(len(g), np.nan),
            )
        )
    return records


def _tidy_file(path: Path) -> Path | None:
    """The tidy pair table in ``path`` (a file or a folder), or None if it holds per-pair CSVs."""
    if path.is_file():
        if path.suffix == ".parquet":
            return path
        first = first_line(path)
        if first is None:
            raise BadInput(f"{path}: file is empty")
        return path if "pair_id" in first.lower() else None
    for name in ("df.parquet", "df.csv.gz", "df.csv"):
        if (path / name).is_file():
            if name.endswith(".parquet") and (path / "df.csv.gz").is_file():
                try:
                    import pyarrow  # noqa: F401
                except ImportError:
                    return path / "df.csv.gz"
            return path / name
    tables = sorted(path.glob("*.parquet"))
    return tables[0] if tables else None


def cf_pair_records(path: str | Path, window: int = SMOOTH_WINDOW) -> list[tuple[SceneTracks, dict]]:
    path = check_path(path)
    tidy = _tidy_file(path)
    if tidy is not None:
        return [(scene, info) for scene, info, _, _ in _tidy_records(tidy)]
    files = [f for f in list_files(path, ("*.csv",), "car-following pair CSV") if f.name != "manifest.csv"]
    if not files:
        raise BadInput(f"{path}: no car-following pair CSV files found")
    return _pair_records(files, window)


def read_cf_pairs(path: str | Path, smooth_window: int = SMOOTH_WINDOW) -> list[SceneTracks]:
    """Scenes of car-following pairs, one per pair (follower and leader); the layout is detected automatically.

    * per-pair CSVs (``t, x_follower, v_follower, ..., leader_length``; feet, front positions; a file or a folder,
      with an optional ``manifest.csv``): longitudinal only, both vehicles in one lane at y = 0, follower length
      ``DEFAULT_FOLLOWER_LENGTH_M`` (4.5 m, not given by the data), widths ``DEFAULT_WIDTH_M``;
    * the tidy pair table (``df.parquet`` / ``df.csv.gz``; metres, front positions): the leader comes from the
      ``preceding_*`` columns and takes the follower's lateral position; not smoothed again (already smoothed).
    """
    return [scene for scene, _ in cf_pair_records(path, smooth_window)]


def headway_reproduction_error(path: str | Path) -> dict:
    """Compare the follower's time headway from :func:`leaders_and_headways` with the table's ``time_headway``.

    Args:
        path: the tidy pair table (``df.parquet`` / ``df.csv.gz``) or its folder.

    Returns:
        ``median_rel_error``, ``mean_rel_error``, ``p90_rel_error`` (|computed - table| / table), ``count`` of
        compared rows, ``missing`` rows where no headway was computed, and ``pairs``.
    """
    path = check_path(path)
    tidy = _tidy_file(path)
    if tidy is None:
        raise BadInput(f"{path}: not a tidy car-following pair table (needs a pair_id column)")
    errors, missing = [], 0
    records = _tidy_records(tidy)
    for scene, info, frames, thw in records:
        _, headway = leaders_and_headways(scene)
        f_idx = int(np.flatnonzero(scene.vehicle_ids == info["follower_id"])[0])
        ok = np.isfinite(thw) & (thw > 0)
        hw = headway[f_idx, frames[ok]]
        missing += int((~np.isfinite(hw)).sum())
        good = np.isfinite(hw)
        errors.append(np.abs(hw[good] - thw[ok][good]) / thw[ok][good])
    err = np.concatenate(errors) if errors else np.zeros(0)
    if err.size == 0:
        raise BadInput(f"{tidy}: no rows with both a table time_headway and a computed headway")
    return {
        "median_rel_error": float(np.median(err)),
        "mean_rel_error": float(err.mean()),
        "p90_rel_error": float(np.quantile(err, 0.9)),
        "count": int(err.size),
        "missing": missing,
        "pairs": len(records),
    }
