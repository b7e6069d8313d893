"""Import real trajectory data (NGSIM, highD, car-following pairs) into the tae-stress dataset format.

Every reader turns its input into :class:`~generators.tracks.SceneTracks` on the common 10 Hz clock, in metres, in
the world frame of :mod:`generators.tracks` (x along travel, y to the right of travel, vehicle centres).
:func:`import_dataset` cuts the scenes into windows and writes one shard per scene.

Processing common to all formats:

* every vehicle track is resampled by time onto a 10 Hz grid (linear interpolation), never across a gap of more
  than ``MAX_GAP_MS`` or across an implausible jump (> ``JUMP_MPS``); frames outside the observed span are invalid;
* positions are smoothed with a Savitzky-Golay filter (``SMOOTH_WINDOW`` frames, quadratic) per continuous run and
  velocities are its derivative; heading = atan2(vy, vx), held at the last value while slower than ``SLOW_MPS``;
* front-centre positions (NGSIM, cf-pairs) become centres by going back length/2 along the heading;
* a recording is split into scenes of ``SCENE_FRAMES`` frames (60 s); a remainder under 30 s joins the last scene.
  Windows never straddle two scenes, so a few seconds of each track near a scene boundary give no windows.
"""

from __future__ import annotations

import dataclasses
import hashlib
import re
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from generators.atomic_io import atomic_write_json
from generators.dataset import MANIFEST_NAME, SPLITS, base_manifest, finalize_dataset, write_shard
from generators.labels import leaders_and_headways
from generators.lane_graph import straight_lanes
from generators.tracks import DT_S, SceneTracks
from generators.windows import WindowConfig, cut_windows

#: Maps a row position of a read table to its place in the file ("line 17").
LineOf = Callable[[int], str]

FT_TO_M = 0.3048
FORMATS = ("ngsim", "highd", "cf-pairs")
STEP_MS = 100  # 10 Hz grid
MAX_GAP_MS = 1000  # never interpolate across a longer gap
PERIOD_GAP_MS = 10_000  # a reused vehicle id after this long is another vehicle (another period)
SCENE_FRAMES = 600  # 60 s per scene
MIN_TAIL_FRAMES = 300  # a shorter remainder joins the previous scene
SMOOTH_WINDOW = 15  # Savitzky-Golay window (frames, 1.5 s), polynomial order 2
SLOW_MPS = 0.5  # below this speed the heading is held
MAX_SPEED_MPS = 100.0  # faster input speeds mean wrong units
JUMP_MPS = 90.0  # a jump between two samples faster than this is a track break (NGSIM id swaps)
#: Follower length of the per-pair cf CSVs, which do not give it (m); a typical passenger car.
DEFAULT_FOLLOWER_LENGTH_M = 4.5
#: Vehicle width where the input has none (m).
DEFAULT_WIDTH_M = 1.8
DEFAULT_LANE_WIDTH_M = 3.7
#: Offset added to a reused NGSIM Vehicle_ID per later period of the same id, to keep ids unique in a scene.
PERIOD_ID_OFFSET = 1_000_000

NGSIM_COLUMNS = (
    "Vehicle_ID",
    "Frame_ID",
    "Total_Frames",
    "Global_Time",
    "Local_X",
    "Local_Y",
    "Global_X",
    "Global_Y",
    "v_Length",
    "v_Width",
    "v_Class",
    "v_Vel",
    "v_Acc",
    "Lane_ID",
    "Preceding",
    "Following",
    "Space_Headway",
    "Time_Headway",
)
NGSIM_REQUIRED = ("Vehicle_ID", "Global_Time", "Local_X", "Local_Y", "v_Length", "v_Width", "v_Vel", "Lane_ID")
HIGHD_TRACKS_REQUIRED = ("frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "laneId")
HIGHD_META_REQUIRED = ("id", "drivingDirection")
HIGHD_RECORDING_REQUIRED = ("frameRate", "upperLaneMarkings", "lowerLaneMarkings")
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


# ----------------------------------------------------------------------------------------------------------------
# reading tables with errors that name the file and line


def _check_path(path: str | Path) -> Path:
    path = Path(path)
    if not path.exists():
        raise ValueError(f"input path {path} does not exist")
    return path


def _first_line(path: Path) -> str | None:
    """First non-blank line of a (possibly gzipped) text file, or None if there is none."""
    import gzip

    opener = gzip.open if path.suffix == ".gz" else open
    try:
        with opener(path, "rt", errors="replace") as fh:
            for line in fh:
                if line.strip():
                    return line
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from exc
    return None


def _find_bad_field_count(path: Path, sep: str, expected: int, first_line: int) -> int | None:
    """Line number of the first line (from ``first_line``) whose field count is not ``expected``; slow, error path."""
    import gzip

    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt", errors="replace") as fh:
        for i, line in enumerate(fh, start=1):
            if i < first_line or not line.strip():
                continue
            n = len(line.split()) if sep != "," else len(line.rstrip("\r\n").split(","))
            if n != expected:
                return i
    return None


def _canonical(df: pd.DataFrame, path: Path, required: Iterable[str], optional: Iterable[str] = ()) -> pd.DataFrame:
    """Rename columns case-insensitively to the given spellings; raise listing the missing required ones."""
    lower = {str(c).strip().lower(): c for c in df.columns}
    missing = [c for c in required if c.lower() not in lower]
    if missing:
        found = ", ".join(map(str, df.columns))
        raise ValueError(f"{path}: missing required column(s) {', '.join(missing)} (found: {found})")
    rename = {lower[c.lower()]: c for c in (*required, *optional) if c.lower() in lower}
    return df.rename(columns=rename)


def _check_numeric(df: pd.DataFrame, path: Path, columns: Iterable[str], line_of: LineOf) -> pd.DataFrame:
    """Make ``columns`` numeric; raise naming the line of the first non-numeric or missing value."""
    for col in columns:
        s = df[col]
        if isinstance(s.dtype, pd.CategoricalDtype):
            s = s.astype(object)
        conv = s if pd.api.types.is_numeric_dtype(s) else pd.to_numeric(s, errors="coerce")
        bad = conv.isna().to_numpy()
        if bad.any():
            i = int(np.argmax(bad))
            value = s.iloc[i]
            what = "a missing value (wrong number of fields?)" if pd.isna(value) else f"non-numeric value {value!r}"
            raise ValueError(f"{path}: malformed row at {line_of(i)}: column {col} has {what}")
        df[col] = conv.astype(np.float64)
    return df


def _read_csv(
    path: Path,
    required: Iterable[str],
    numeric: Iterable[str],
    *,
    optional: Iterable[str] = (),
    names: Iterable[str] | None = None,
    sep: str = ",",
) -> tuple[pd.DataFrame, LineOf]:
    """Read a CSV (optionally gzipped) and check it. Returns the frame and ``line_of(row position) -> str``."""
    path = _check_path(path)
    if path.is_file() and path.stat().st_size == 0:
        raise ValueError(f"{path}: file is empty")
    header_lines = 0 if names is not None else 1
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)
            df = pd.read_csv(
                path,
                sep=sep,
                header=None if names is not None else 0,
                names=list(names) if names else None,
                index_col=False,
                skip_blank_lines=False,
                low_memory=False,
            )
    except pd.errors.EmptyDataError:
        raise ValueError(f"{path}: file is empty") from None
    except pd.errors.ParserError as exc:
        m = re.search(r"Expected (\d+) fields in line (\d+), saw (\d+)", str(exc))
        if m:
            raise ValueError(
                f"{path}: malformed row at line {m.group(2)}: expected {m.group(1)} fields, saw {m.group(3)}"
            ) from None
        raise ValueError(f"{path}: cannot parse CSV ({str(exc).strip()})") from None
    except pd.errors.ParserWarning:
        head = _first_line(path) or ""
        n_expected = len(list(names)) if names is not None else len(head.split("," if sep == "," else None))
        line = _find_bad_field_count(path, sep, n_expected, header_lines + 1)
        raise ValueError(
            f"{path}: malformed row at line {line}: wrong number of fields (expected {n_expected})"
        ) from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text CSV file ({exc})") from None
    df = df.dropna(how="all")  # blank lines; the index still counts them
    if df.empty:
        raise ValueError(f"{path}: no data rows")
    index = df.index.to_numpy()

    def line_of(i: int) -> str:
        return f"line {int(index[i]) + 1 + header_lines}"

    df = _canonical(df, path, required, optional)
    df = _check_numeric(df, path, numeric, line_of)
    return df.reset_index(drop=True), line_of


def _read_parquet(path: Path) -> pd.DataFrame:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        raise ValueError(
            f"{path}: reading parquet needs pyarrow; install it (pip install pyarrow) or use the .csv.gz export"
        ) from None
    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise ValueError(f"{path}: not a readable parquet file ({exc})") from None
    if df.empty:
        raise ValueError(f"{path}: no data rows")
    return df


def _check_range(path: Path, line_of: LineOf, values: np.ndarray, bad: np.ndarray, problem: str) -> None:
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{path}: {line_of(i)}: {problem} ({values[i]:.6g})")


def _check_units(path: Path, line_of: LineOf, speed_mps: np.ndarray, lengths_m: Iterable[np.ndarray]) -> None:
    """Raise on speeds above ``MAX_SPEED_MPS`` and on non-positive lengths / widths (after conversion)."""
    _check_range(
        path,
        line_of,
        speed_mps,
        np.abs(speed_mps) > MAX_SPEED_MPS,
        f"speed exceeds {MAX_SPEED_MPS:.0f} m/s after unit conversion; check the input units (m/s)",
    )
    for arr in lengths_m:
        _check_range(path, line_of, arr, arr <= 0, "vehicle length/width must be positive (m)")


# ----------------------------------------------------------------------------------------------------------------
# tracks on the 10 Hz grid


@dataclass
class _Track:
    """One vehicle on the grid. Arrays are [n] over its valid frames ``k`` (absolute 10 Hz frame numbers)."""

    vid: int
    k: np.ndarray
    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    heading: np.ndarray
    lane: np.ndarray
    length: float
    width: float


def _resample(t_ms: np.ndarray, values: np.ndarray, breaks: np.ndarray | None = None):
    """Linear resampling of samples at sorted unique times ``t_ms`` [n] onto the 10 Hz grid.

    Args:
        values: [n, C] float samples.
        breaks: [n-1] bool, True where no interpolation between sample i and i+1 is allowed (besides long gaps).

    Returns:
        k [m] int64 grid frame numbers (time = k * 100 ms), vals [m, C], nearest sample index [m].
    """
    t = np.asarray(t_ms, dtype=np.int64)
    k = np.arange(-(-t[0] // STEP_MS), t[-1] // STEP_MS + 1, dtype=np.int64)
    if len(k) == 0:
        return k, np.zeros((0, values.shape[1])), np.zeros(0, np.int64)
    if len(t) == 1:
        return k, values[[0]], np.zeros(1, np.int64)
    tg = k * STEP_MS
    j = np.clip(np.searchsorted(t, tg, side="right") - 1, 0, len(t) - 2)
    span = t[j + 1] - t[j]
    w = (tg - t[j]) / span
    sample_brk = np.diff(t) > MAX_GAP_MS
    if breaks is not None:
        sample_brk |= breaks
    brk = sample_brk[j]
    keep = ~brk | (w == 0) | (w == 1)
    # a break between two adjacent grid frames (a jump) leaves the frame after it out, so no run spans it
    seg = np.r_[0, np.cumsum(sample_brk)][np.where(w == 1, j + 1, j)]
    keep[1:] &= ~((np.diff(seg) != 0) & (np.diff(k) == 1) & keep[:-1])
    vals = values[j] * (1 - w[:, None]) + values[j + 1] * w[:, None]
    near = np.where(w < 0.5, j, j + 1)
    return k[keep], vals[keep], near[keep]


def _runs(k: np.ndarray) -> list[np.ndarray]:
    """Index arrays of the continuous runs of frame numbers ``k``."""
    return np.split(np.arange(len(k)), np.flatnonzero(np.diff(k) > 1) + 1)


def _hold_heading(heading: np.ndarray, speed: np.ndarray) -> np.ndarray:
    """Heading with slow frames replaced by the last fast one (the first fast one before any)."""
    fast = speed >= SLOW_MPS
    if not fast.any():
        return np.zeros_like(heading)
    idx = np.maximum.accumulate(np.where(fast, np.arange(len(heading)), -1))
    idx[idx < 0] = int(np.argmax(fast))
    return heading[idx]


def _make_track(
    vid: int,
    k: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    lane: np.ndarray,
    length: float,
    width: float,
    *,
    window: int = SMOOTH_WINDOW,
    vel: tuple[np.ndarray, np.ndarray] | None = None,
    speed_hint: np.ndarray | None = None,
    front: bool = True,
) -> _Track:
    """Smooth, differentiate and (for front positions) move to the centre. Positions in m, [n] arrays."""
    if vel is not None:
        xs, ys, vx, vy = x, y, vel[0], vel[1]
    else:
        xs, ys, vx, vy = x.copy(), y.copy(), np.zeros_like(x), np.zeros_like(x)
        for r in _runs(k):
            n = len(r)
            if window >= 3 and n > 3:
                w = min(window, n if n % 2 else n - 1)
                for src, pos, v in ((x, xs, vx), (y, ys, vy)):
                    pos[r] = savgol_filter(src[r], w, 2)
                    v[r] = savgol_filter(src[r], w, 2, deriv=1, delta=DT_S)
            elif n >= 2:
                vx[r], vy[r] = np.gradient(x[r], DT_S), np.gradient(y[r], DT_S)
            elif speed_hint is not None:
                vx[r] = speed_hint[r]
    heading = _hold_heading(np.arctan2(vy, vx), np.hypot(vx, vy))
    if front:
        xs = xs - 0.5 * length * np.cos(heading)
        ys = ys - 0.5 * length * np.sin(heading)
    return _Track(int(vid), k, xs, ys, vx, vy, heading, lane.astype(np.int32), float(length), float(width))


def _scene_bounds(k_min: int, k_max: int, frames: int = SCENE_FRAMES) -> list[tuple[int, int]]:
    """[start, stop) frame ranges of the scenes of a recording covering frames k_min..k_max."""
    starts = list(range(k_min, k_max + 1, frames))
    bounds = [(s, min(s + frames, k_max + 1)) for s in starts]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < MIN_TAIL_FRAMES:
        bounds[-2:] = [(bounds[-2][0], bounds[-1][1])]
    return bounds


def _periods(tracks: list[_Track], gap_frames: int) -> list[list[_Track]]:
    """Group tracks into recording periods: time spans separated by more than ``gap_frames`` without data."""
    order = sorted(tracks, key=lambda tr: int(tr.k[0]))
    groups: list[list[_Track]] = []
    end = None
    for tr in order:
        if end is None or tr.k[0] > end + gap_frames:
            groups.append([])
            end = int(tr.k[-1])
        groups[-1].append(tr)
        end = max(end, int(tr.k[-1]))
    return groups


def _assemble(
    tracks: list[_Track], k0: int, k1: int, centres: np.ndarray, widths: np.ndarray, name: str
) -> SceneTracks | None:
    """SceneTracks of frames [k0, k1) from the tracks observed in that range; None if there are none."""
    inside = [(tr, (tr.k >= k0) & (tr.k < k1)) for tr in tracks]
    inside = sorted([(tr, m) for tr, m in inside if m.any()], key=lambda p: p[0].vid)
    if not inside:
        return None
    v, t = len(inside), k1 - k0
    arr = {n: np.zeros((v, t)) for n in ("x", "y", "vx", "vy", "heading", "lane_offset")}
    valid = np.zeros((v, t), dtype=bool)
    lane = np.full((v, t), -1, dtype=np.int32)
    for i, (tr, m) in enumerate(inside):
        f = tr.k[m] - k0
        for n in ("x", "y", "vx", "vy", "heading"):
            arr[n][i, f] = getattr(tr, n)[m]
        valid[i, f] = True
        lane[i, f] = tr.lane[m]
    known = valid & (lane >= 0)
    arr["lane_offset"][known] = arr["y"][known] - centres[lane[known]]
    xv = arr["x"][valid]
    graph = straight_lanes(centres, float(xv.min()) - 10.0, float(xv.max()) + 10.0, widths)
    return SceneTracks(
        x=arr["x"],
        y=arr["y"],
        vx=arr["vx"],
        vy=arr["vy"],
        heading=arr["heading"],
        valid=valid,
        lane=lane,
        lane_offset=arr["lane_offset"],
        length=np.array([tr.length for tr, _ in inside]),
        width=np.array([tr.width for tr, _ in inside]),
        vehicle_ids=np.array([tr.vid for tr, _ in inside], dtype=np.int64),
        lane_graph=graph,
        scene_name=name,
    )


def _lane_layout(lane_ids: np.ndarray, lateral: np.ndarray) -> tuple[dict[int, int], np.ndarray, np.ndarray]:
    """Lane numbering left to right from per-row source lane ids and lateral positions (m, right positive).

    Returns: source id -> lane index, [L] lane centres (median lateral position, strictly increasing), [L] widths.
    """
    ok = lane_ids > 0
    if not ok.any():
        return {}, np.array([0.0]), np.array([DEFAULT_LANE_WIDTH_M])
    med = pd.Series(lateral[ok]).groupby(lane_ids[ok].astype(np.int64)).median()
    med = med.sort_values(kind="stable")
    centres = med.to_numpy(dtype=np.float64).copy()
    for i in range(1, len(centres)):  # ties (overlapping lanes) still need strictly increasing centres
        centres[i] = max(centres[i], centres[i - 1] + 1e-3)
    return {int(lid): i for i, lid in enumerate(med.index)}, centres, _lane_widths(centres)


def _lane_widths(centres: np.ndarray) -> np.ndarray:
    if len(centres) < 2:
        return np.full(len(centres), DEFAULT_LANE_WIDTH_M)
    gaps = np.diff(centres)
    nearest = np.minimum(np.r_[gaps[0], gaps], np.r_[gaps, gaps[-1]])
    return np.clip(nearest, 2.5, 5.0)


def _jump_breaks(t_ms: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[n-1] True where moving between consecutive samples would need more than ``JUMP_MPS``."""
    dt = np.diff(t_ms) / 1000.0
    return np.hypot(np.diff(x), np.diff(y)) > JUMP_MPS * np.maximum(dt, 1e-3)


def _check_jumps(path: Path, t_ms: np.ndarray, x: np.ndarray, y: np.ndarray, same: np.ndarray) -> None:
    """Raise when the typical implied speed between consecutive samples of a vehicle is impossible (units)."""
    dt = np.diff(t_ms) / 1000.0
    ok = same & (dt > 0)
    if ok.sum() >= 1:
        v = np.hypot(np.diff(x), np.diff(y))[ok] / dt[ok]
        if float(np.median(v)) > MAX_SPEED_MPS:
            raise ValueError(
                f"{path}: positions imply a median speed of {float(np.median(v)):.0f} m/s (> {MAX_SPEED_MPS:.0f} m/s); "
                "check the position and time units"
            )


def _validated(scene: SceneTracks, path: Path) -> SceneTracks:
    try:
        scene.validate()
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    return scene


def _list_files(path: Path, patterns: tuple[str, ...], what: str) -> list[Path]:
    path = _check_path(path)
    if path.is_file():
        return [path]
    files = sorted({p for pat in patterns for p in path.rglob(pat) if p.is_file()})
    if not files:
        raise ValueError(f"{path}: no {what} files ({', '.join(patterns)}) found")
    return files


# ----------------------------------------------------------------------------------------------------------------
# NGSIM


def _read_ngsim_file(path: Path) -> tuple[pd.DataFrame, LineOf]:
    first = _first_line(path)
    if first is None:
        raise ValueError(f"{path}: file is empty")
    sep = "," if "," in first else r"\s+"
    tokens = [tok for tok in re.split(r"[,\s]+", first.strip()) if tok]
    has_header = any(re.fullmatch(r"[-+0-9.eE]+", tok) is None for tok in tokens)
    if not has_header and len(tokens) != len(NGSIM_COLUMNS):
        raise ValueError(
            f"{path}: line 1 has {len(tokens)} fields; a headerless NGSIM file has the {len(NGSIM_COLUMNS)} native "
            "columns (see NGSIM_FORMAT.md), other layouts need a header"
        )
    return _read_csv(
        path,
        NGSIM_REQUIRED,
        NGSIM_REQUIRED,
        optional=("Location",),
        names=None if has_header else NGSIM_COLUMNS,
        sep=sep,
    )


def _ngsim_records(path: str | Path, window: int = SMOOTH_WINDOW) -> list[tuple[SceneTracks, dict]]:
    records, seen = [], {}
    for file in _list_files(Path(path), ("*.txt", "*.csv", "*.txt.gz", "*.csv.gz"), "NGSIM .txt/.csv"):
        df, line_of = _read_ngsim_file(file)
        digest = hashlib.sha1(np.ascontiguousarray(df[list(NGSIM_REQUIRED)].to_numpy()).tobytes()).hexdigest()
        if digest in seen:
            warnings.warn(f"{file}: same trajectories as {seen[digest]}; skipped", stacklevel=2)
            continue
        seen[digest] = file
        records += _ngsim_file_scenes(df, line_of, file, window)
    return records


def _ngsim_file_scenes(df: pd.DataFrame, line_of: LineOf, file: Path, window: int) -> list[tuple[SceneTracks, dict]]:
    vid = df["Vehicle_ID"].to_numpy().astype(np.int64)
    t = np.round(df["Global_Time"].to_numpy()).astype(np.int64)
    loc_raw = df["Location"].astype(str).str.strip().str.lower() if "Location" in df else pd.Series([""] * len(df))
    loc_codes, loc_names = pd.factorize(loc_raw)
    xf, yf = df["Local_Y"].to_numpy() * FT_TO_M, df["Local_X"].to_numpy() * FT_TO_M
    length, width = df["v_Length"].to_numpy() * FT_TO_M, df["v_Width"].to_numpy() * FT_TO_M
    speed = df["v_Vel"].to_numpy() * FT_TO_M
    lane_src = np.round(df["Lane_ID"].to_numpy()).astype(np.int64)
    _check_units(file, line_of, speed, (length, width))

    order = np.lexsort((t, vid, loc_codes))
    key_change = np.r_[True, (np.diff(loc_codes[order]) != 0) | (np.diff(vid[order]) != 0)]
    dup = ~key_change & np.r_[False, np.diff(t[order]) == 0]
    order, key_change = order[~dup], key_change[~dup]  # duplicate (vehicle, time) rows: keep the first
    loc_o, vid_o, t_o = loc_codes[order], vid[order], t[order]
    _check_jumps(file, t_o, xf[order], yf[order], ~key_change[1:])
    new_seg = key_change | np.r_[True, np.diff(t_o) > PERIOD_GAP_MS]
    seg_start = np.flatnonzero(new_seg)
    seg_stop = np.r_[seg_start[1:], len(order)]
    # ordinal of each segment within its (location, vehicle id): a reused id in a later period
    seg_key_start = np.maximum.accumulate(np.where(key_change[seg_start], np.arange(len(seg_start)), 0))
    seg_ordinal = np.arange(len(seg_start)) - seg_key_start

    records = []
    for li, loc in enumerate(loc_names):
        rows = loc_codes == li
        lane_map, centres, widths = _lane_layout(lane_src[rows], yf[rows])
        lane_idx = np.array([lane_map.get(int(v), -1) for v in range(int(lane_src.max()) + 1)] + [-1])
        tracks = []
        for s, e, ordinal in zip(seg_start, seg_stop, seg_ordinal, strict=True):
            if loc_o[s] != li:
                continue
            idx = order[s:e]
            tt = t_o[s:e]
            vals = np.stack([xf[idx], yf[idx], speed[idx]], axis=1)
            k, res, near = _resample(tt, vals, _jump_breaks(tt, xf[idx], yf[idx]))
            if len(k) == 0:
                continue
            lanes = lane_idx[np.clip(lane_src[idx][near], -1, len(lane_idx) - 2)]
            tracks.append(
                _make_track(
                    int(vid_o[s]) + PERIOD_ID_OFFSET * int(ordinal),
                    k,
                    res[:, 0],
                    res[:, 1],
                    lanes,
                    float(np.median(length[idx])),
                    float(np.median(width[idx])),
                    window=window,
                    speed_hint=res[:, 2],
                )
            )
        for period in _periods(tracks, PERIOD_GAP_MS // STEP_MS):
            k_min = min(int(tr.k[0]) for tr in period)
            k_max = max(int(tr.k[-1]) for tr in period)
            for k0, k1 in _scene_bounds(k_min, k_max):
                name = f"{file.name}:{loc or 'file'}:t{k0 * STEP_MS}"
                scene = _assemble(period, k0, k1, centres, widths, name)
                if scene is not None:
                    info = {"source_file": file.name, "location": loc or None, "t_start_ms": int(k0 * STEP_MS)}
                    records.append((_validated(scene, file), info))
    return records


def read_ngsim(path: str | Path, smooth_window: int = SMOOTH_WINDOW) -> list[SceneTracks]:
    """Scenes of an NGSIM file or directory (18-column native/CSV or 25-column Socrata layout, feet, any rate).

    Vehicles are keyed by (location or file, period, Vehicle_ID); a reused id in a later period (more than 10 s
    later) gets ``PERIOD_ID_OFFSET`` added per period. One scene per 60 s of each location's recording.
    """
    return [scene for scene, _ in _ngsim_records(path, smooth_window)]


# ----------------------------------------------------------------------------------------------------------------
# highD


def _markings(value, path: Path) -> np.ndarray:
    try:
        out = np.array([float(v) for v in str(value).split(";") if v.strip()])
    except ValueError:
        raise ValueError(f"{path}: lane markings {value!r} are not ';'-separated numbers") from None
    if len(out) < 2 or np.any(np.diff(out) <= 0):
        raise ValueError(f"{path}: lane markings {value!r} need at least two increasing y values (m)")
    return out


def _highd_records(path: str | Path) -> list[tuple[SceneTracks, dict]]:
    root = _check_path(path)
    track_files = [root] if root.is_file() else sorted(root.glob("*_tracks.csv"))
    if not track_files:
        raise ValueError(f"{root}: no highD NN_tracks.csv files found")
    records = []
    for tf in track_files:
        rec = tf.name[: -len("_tracks.csv")]
        meta_f, rec_f = tf.with_name(f"{rec}_tracksMeta.csv"), tf.with_name(f"{rec}_recordingMeta.csv")
        for f in (meta_f, rec_f):
            if not f.is_file():
                raise ValueError(f"{tf}: the matching highD file {f.name} is missing")
        rmeta, _ = _read_csv(rec_f, HIGHD_RECORDING_REQUIRED, ("frameRate",))
        meta, _ = _read_csv(meta_f, HIGHD_META_REQUIRED, HIGHD_META_REQUIRED)
        tr, line_of = _read_csv(tf, HIGHD_TRACKS_REQUIRED, HIGHD_TRACKS_REQUIRED)
        rate = float(rmeta["frameRate"].iloc[0])
        if not rate > 0:
            raise ValueError(f"{rec_f}: frameRate must be > 0 (Hz), got {rate}")
        upper = _markings(rmeta["upperLaneMarkings"].iloc[0], rec_f)
        lower = _markings(rmeta["lowerLaneMarkings"].iloc[0], rec_f)
        _check_units(
            tf,
            line_of,
            np.hypot(tr["xVelocity"].to_numpy(), tr["yVelocity"].to_numpy()),
            (tr["width"].to_numpy(), tr["height"].to_numpy()),
        )
        direction = dict(zip(meta["id"].astype(np.int64), meta["drivingDirection"].astype(np.int64), strict=True))
        ids = tr["id"].to_numpy().astype(np.int64)
        unknown = np.setdiff1d(np.unique(ids), np.array(list(direction)))
        if unknown.size:
            raise ValueError(f"{tf}: track ids {unknown[:5].tolist()} have no row in {meta_f.name}")
        tr = tr.assign(dir=pd.Series(ids).map(direction).to_numpy())
        for d in (1, 2):
            sub = tr[tr["dir"] == d]
            if sub.empty:
                continue
            sign = -1.0 if d == 1 else 1.0
            marks = np.sort(sign * (upper if d == 1 else lower))
            centres, widths = 0.5 * (marks[:-1] + marks[1:]), np.diff(marks)
            # highD laneId: 2.. for the upper half from the top, then (number of upper markings) + 2.. for the lower
            first_id = 2 if d == 1 else len(upper) + 2
            img_c = 0.5 * ((upper if d == 1 else lower)[:-1] + (upper if d == 1 else lower)[1:])
            lane_of_id = {first_id + j: int(np.argmin(np.abs(centres - sign * c))) for j, c in enumerate(img_c)}
            tracks = []
            for vid, g in sub.sort_values(["id", "frame"]).groupby("id", sort=True):
                g = g.drop_duplicates("frame")
                t_ms = np.round(g["frame"].to_numpy() * 1000.0 / rate).astype(np.int64)
                x = sign * (g["x"].to_numpy() + 0.5 * g["width"].to_numpy())
                y = sign * (g["y"].to_numpy() + 0.5 * g["height"].to_numpy())
                vals = np.stack([x, y, sign * g["xVelocity"].to_numpy(), sign * g["yVelocity"].to_numpy()], axis=1)
                k, res, near = _resample(t_ms, vals)
                if len(k) == 0:
                    continue
                lane_ids = g["laneId"].to_numpy().astype(np.int64)[near]
                geo = np.searchsorted(marks, res[:, 1]) - 1
                geo = np.where((geo >= 0) & (geo < len(centres)), geo, -1)
                lanes = np.array([lane_of_id.get(int(v), -1) for v in lane_ids])
                lanes = np.where(lanes >= 0, lanes, geo)
                tracks.append(
                    _make_track(
                        int(vid),
                        k,
                        res[:, 0],
                        res[:, 1],
                        lanes,
                        float(g["width"].median()),
                        float(g["height"].median()),
                        vel=(res[:, 2], res[:, 3]),
                        front=False,
                    )
                )
            if not tracks:
                continue
            k_min, k_max = min(int(t.k[0]) for t in tracks), max(int(t.k[-1]) for t in tracks)
            for k0, k1 in _scene_bounds(k_min, k_max):
                scene = _assemble(tracks, k0, k1, centres, widths, f"highd:{rec}:dir{d}:t{k0 * STEP_MS}")
                if scene is not None:
                    info = {
                        "source_file": tf.name,
                        "recording": rec,
                        "driving_direction": d,
                        "t_start_ms": int(k0 * STEP_MS),
                    }
                    records.append((_validated(scene, tf), info))
    return records


def read_highd(path: str | Path) -> list[SceneTracks]:
    """Scenes of a highD directory (NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv; m, 25 Hz).

    One scene per (recording, driving direction, 60 s). Direction 1 (moving toward -x in the image) is mirrored in
    x and y, so every vehicle travels toward +x and +y is right of travel; lane 0 is the left-most lane.
    """
    return [scene for scene, _ in _highd_records(path)]


# ----------------------------------------------------------------------------------------------------------------
# car-following pairs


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
        raise ValueError(f"{path}: cannot read the pair manifest ({exc})") from None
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
        df, line_of = _read_csv(f, PAIR_REQUIRED, PAIR_REQUIRED)
        t_ms = np.round(df["t"].to_numpy() * 1000.0).astype(np.int64)
        xf, xl = df["x_follower"].to_numpy() * FT_TO_M, df["x_leader"].to_numpy() * FT_TO_M
        vf, vl = df["v_follower"].to_numpy() * FT_TO_M, df["v_leader"].to_numpy() * FT_TO_M
        ll = df["leader_length"].to_numpy() * FT_TO_M
        _check_units(f, line_of, np.maximum(np.abs(vf), np.abs(vl)), (ll,))
        order = np.argsort(t_ms, kind="stable")
        order = order[np.r_[True, np.diff(t_ms[order]) > 0]]
        t_ms = t_ms[order]
        _check_jumps(f, t_ms, xf[order], np.zeros(len(order)), np.ones(len(order) - 1, bool))
        row = _pair_manifest(f)
        m = re.search(r"_f(\d+)_l(\d+)", f.stem)
        fid = _int_or(row.get("follower"), int(m.group(1)) if m else 1)
        lid = _int_or(row.get("leader"), int(m.group(2)) if m else 2)
        tracks = []
        for vid, x, v, length in ((fid, xf, vf, DEFAULT_FOLLOWER_LENGTH_M), (lid, xl, vl, float(np.median(ll)))):
            vals = np.stack([x[order], v[order]], axis=1)
            k, res, _ = _resample(t_ms, vals, _jump_breaks(t_ms, x[order], np.zeros(len(order))))
            tracks.append(
                _make_track(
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
        scene = _assemble(tracks, k0, k1, np.array([0.0]), np.array([DEFAULT_LANE_WIDTH_M]), f"cf-pair:{f.stem}")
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
        records.append((_validated(scene, f), info))
    return records


def _read_tidy_table(path: Path) -> tuple[pd.DataFrame, LineOf]:
    if path.suffix == ".parquet":
        df = _canonical(_read_parquet(path).reset_index(drop=True), path, TIDY_REQUIRED, TIDY_OPTIONAL)

        def line_of(i: int) -> str:
            return f"row {i + 1}"

        df = _check_numeric(df, path, [c for c in TIDY_REQUIRED if c != "pair_id"], line_of)
        return df, line_of
    return _read_csv(path, TIDY_REQUIRED, [c for c in TIDY_REQUIRED if c != "pair_id"], optional=TIDY_OPTIONAL)


def _tidy_records(path: Path) -> list[tuple[SceneTracks, dict, np.ndarray, np.ndarray]]:
    """Scenes of the tidy pair table plus, per scene, the table rows' frame index [n] and time_headway [n]."""
    df, line_of = _read_tidy_table(path)
    df = _check_numeric(df, path, [c for c in ("preceding_width", "frame_id") if c in df], line_of)
    _check_units(path, line_of, df["v_vel"].to_numpy(), (df["v_length"].to_numpy(), df["preceding_length"].to_numpy()))
    lane_src = np.round(df["lane_id"].to_numpy()).astype(np.int64)
    lane_map, centres, widths = _lane_layout(lane_src, df["local_x"].to_numpy())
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
            k, res, near = _resample(t_ms, vals, _jump_breaks(t_ms, x, y))
            tracks.append(
                _make_track(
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
        scene = _assemble(tracks, k0, k1, centres, widths, f"cf-tidy:{pair}")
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
                _validated(scene, path),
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
        first = _first_line(path)
        if first is None:
            raise ValueError(f"{path}: file is empty")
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


def _cf_records(path: str | Path, window: int = SMOOTH_WINDOW) -> list[tuple[SceneTracks, dict]]:
    path = _check_path(path)
    tidy = _tidy_file(path)
    if tidy is not None:
        return [(scene, info) for scene, info, _, _ in _tidy_records(tidy)]
    files = [f for f in _list_files(path, ("*.csv",), "car-following pair CSV") if f.name != "manifest.csv"]
    if not files:
        raise ValueError(f"{path}: no car-following pair CSV files found")
    return _pair_records(files, window)


def read_cf_pairs(path: str | Path, smooth_window: int = SMOOTH_WINDOW) -> list[SceneTracks]:
    """Scenes of car-following pairs, one per pair (follower and leader); the layout is detected automatically.

    * per-pair CSVs (``t, x_follower, v_follower, ..., leader_length``; feet, front positions; a file or a folder,
      with an optional ``manifest.csv``): longitudinal only, both vehicles in one lane at y = 0, follower length
      ``DEFAULT_FOLLOWER_LENGTH_M`` (4.5 m, not given by the data), widths ``DEFAULT_WIDTH_M``;
    * the tidy pair table (``df.parquet`` / ``df.csv.gz``; metres, front positions): the leader comes from the
      ``preceding_*`` columns and takes the follower's lateral position; not smoothed again (already smoothed).
    """
    return [scene for scene, _ in _cf_records(path, smooth_window)]


def headway_reproduction_error(path: str | Path) -> dict:
    """Compare the follower's time headway from :func:`leaders_and_headways` with the table's ``time_headway``.

    Args:
        path: the tidy pair table (``df.parquet`` / ``df.csv.gz``) or its folder.

    Returns:
        ``median_rel_error``, ``mean_rel_error``, ``p90_rel_error`` (|computed - table| / table), ``count`` of
        compared rows, ``missing`` rows where no headway was computed, and ``pairs``.
    """
    path = _check_path(path)
    tidy = _tidy_file(path)
    if tidy is None:
        raise ValueError(f"{path}: not a tidy car-following pair table (needs a pair_id column)")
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
        raise ValueError(f"{tidy}: no rows with both a table time_headway and a computed headway")
    return {
        "median_rel_error": float(np.median(err)),
        "mean_rel_error": float(err.mean()),
        "p90_rel_error": float(np.quantile(err, 0.9)),
        "count": int(err.size),
        "missing": missing,
        "pairs": len(records),
    }


# ----------------------------------------------------------------------------------------------------------------
# import


def _records(fmt: str, path: str | Path) -> list[tuple[SceneTracks, dict]]:
    if fmt == "ngsim":
        return _ngsim_records(path)
    if fmt == "highd":
        return _highd_records(path)
    if fmt == "cf-pairs":
        return _cf_records(path)
    raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")


def import_dataset(fmt: str, path: str | Path, out: str | Path, seed: int = 0, progress: bool = True) -> dict:
    """Import real data into a dataset directory ``out`` (one shard per scene) and return its manifest.

    Args:
        fmt: ``"ngsim"``, ``"highd"`` or ``"cf-pairs"``.
        path: input file or folder (see the readers).
        out: dataset directory to write.
        seed: seed of the scene-to-split assignment.
        progress: show a tqdm progress bar over scenes.

    Scenes without any full 5 s window are left out (listed in ``skipped_scenes``). Where the source has its own
    held-out split (``source_split == "test"``, e.g. the ``test/`` folder of per-pair CSVs), those scenes form the
    test split and the other scenes are divided into train and val only.
    """
    from tqdm.auto import tqdm

    if fmt not in FORMATS:
        raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    records = _records(fmt, path)
    if not records:
        raise ValueError(f"{path}: no scenes found in the input")
    root = Path(out)
    if root.exists() and any(root.iterdir()):
        raise ValueError(
            f"{root} is not empty; choose an empty --out directory (an import is never mixed with other files)"
        )
    root.mkdir(parents=True, exist_ok=True)
    config = WindowConfig()
    scenes, skipped = [], []
    for scene, info in tqdm(records, desc=f"import {fmt}", unit="scene", disable=not progress):
        arrays = cut_windows(scene, len(scenes), config)
        n = int(arrays["scene_id"].shape[0])
        if n == 0:
            skipped.append(scene.scene_name)
            continue
        rel, sha = write_shard(root, len(scenes), arrays)
        scenes.append(
            {
                "file": rel,
                "sha256": sha,
                "windows": n,
                "scene_name": scene.scene_name,
                "vehicles": scene.n_vehicles,
                "frames": scene.n_frames,
                **info,
            }
        )
    if not scenes:
        raise ValueError(
            f"{path}: no scene has a vehicle observed for 5 s without a gap (20 history + 30 future frames at 10 Hz); "
            "nothing to import"
        )
    generator = {
        "importer": "generators.real_data",
        "format": fmt,
        "input": str(Path(path).resolve()),
        "window_config": dataclasses.asdict(config),
        "feet_to_m": FT_TO_M,
        "frequency_hz": 10,
        "resampling": "linear by time",
        "max_gap_s": MAX_GAP_MS / 1000,
        "period_gap_s": PERIOD_GAP_MS / 1000,
        "scene_s": SCENE_FRAMES * DT_S,
        "smoothing": f"savgol window {SMOOTH_WINDOW} order 2 (not for the tidy table)",
        "follower_length_m": DEFAULT_FOLLOWER_LENGTH_M,
        "default_width_m": DEFAULT_WIDTH_M,
    }
    manifest = base_manifest(source=f"real:{fmt}", generator=generator, seed=seed)
    manifest["skipped_scenes"] = skipped
    out_manifest = finalize_dataset(root, manifest, scenes, split_seed=seed)
    if any(s.get("source_split") == "test" for s in out_manifest["shards"]):
        for s in out_manifest["shards"]:
            if s.get("source_split") == "test":
                s["split"] = "test"
            elif s["split"] == "test":
                s["split"] = "val"
        out_manifest["stats"]["per_split_windows"] = {
            sp: sum(s["windows"] for s in out_manifest["shards"] if s["split"] == sp) for sp in SPLITS
        }
        out_manifest["split_policy"] = "source test split held out; other scenes split into train/val by seed"
        atomic_write_json(root / MANIFEST_NAME, out_manifest)
    return out_manifest
