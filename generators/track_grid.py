"""Vehicle tracks of real recordings on the common 10 Hz grid: resampling by time (never across a gap or an
implausible jump), Savitzky-Golay smoothing, held headings, scenes of 60 s and lane layouts.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.signal import savgol_filter

from generators.errors import BadInput
from generators.input_tables import MAX_SPEED_MPS
from generators.lane_graph import straight_lanes
from generators.tracks import DT_S, SceneTracks

FT_TO_M = 0.3048
STEP_MS = 100  # 10 Hz grid
MAX_GAP_MS = 1000  # never interpolate across a longer gap
PERIOD_GAP_MS = 10_000  # a reused vehicle id after this long is another vehicle (another period)
SCENE_FRAMES = 600  # 60 s per scene
MIN_TAIL_FRAMES = 300  # a shorter remainder joins the previous scene
SMOOTH_WINDOW = 15  # Savitzky-Golay window (frames, 1.5 s), polynomial order 2
SLOW_MPS = 0.5  # below this speed the heading is held
JUMP_MPS = 90.0  # a jump between two samples faster than this is a track break (NGSIM id swaps)
#: Vehicle width where the input has none (m).
DEFAULT_WIDTH_M = 1.8
DEFAULT_LANE_WIDTH_M = 3.7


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


def resample(t_ms: np.ndarray, values: np.ndarray, breaks: np.ndarray | None = None):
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


def make_track(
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


def scene_bounds(k_min: int, k_max: int, frames: int = SCENE_FRAMES) -> list[tuple[int, int]]:
    """[start, stop) frame ranges of the scenes of a recording covering frames k_min..k_max."""
    starts = list(range(k_min, k_max + 1, frames))
    bounds = [(s, min(s + frames, k_max + 1)) for s in starts]
    if len(bounds) > 1 and bounds[-1][1] - bounds[-1][0] < MIN_TAIL_FRAMES:
        bounds[-2:] = [(bounds[-2][0], bounds[-1][1])]
    return bounds


def split_periods(tracks: list[_Track], gap_frames: int) -> list[list[_Track]]:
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


def assemble_scenes(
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


def lane_layout(lane_ids: np.ndarray, lateral: np.ndarray) -> tuple[dict[int, int], np.ndarray, np.ndarray]:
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


def jump_breaks(t_ms: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """[n-1] True where moving between consecutive samples would need more than ``JUMP_MPS``."""
    dt = np.diff(t_ms) / 1000.0
    return np.hypot(np.diff(x), np.diff(y)) > JUMP_MPS * np.maximum(dt, 1e-3)


def check_jumps(path: Path, t_ms: np.ndarray, x: np.ndarray, y: np.ndarray, same: np.ndarray) -> None:
    """Raise when the typical implied speed between consecutive samples of a vehicle is impossible (units)."""
    dt = np.diff(t_ms) / 1000.0
    ok = same & (dt > 0)
    if ok.sum() >= 1:
        v = np.hypot(np.diff(x), np.diff(y))[ok] / dt[ok]
        if float(np.median(v)) > MAX_SPEED_MPS:
            raise BadInput(
                f"{path}: positions imply a median speed of {float(np.median(v)):.0f} m/s (> {MAX_SPEED_MPS:.0f} m/s); "
                "check the position and time units"
            )


def validated_scene(scene: SceneTracks, path: Path) -> SceneTracks:
    try:
        scene.validate()
    except ValueError as exc:
        raise BadInput(f"{path}: {exc}") from None
    return scene
