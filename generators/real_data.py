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
from pathlib import Path

import numpy as np
import pandas as pd

from generators.atomic_io import atomic_write_json
from generators.car_following_pairs import (
    DEFAULT_FOLLOWER_LENGTH_M,
    cf_pair_records,
    headway_reproduction_error,
    read_cf_pairs,
)
from generators.dataset import MANIFEST_NAME, SPLITS, base_manifest, finalize_dataset, write_shard
from generators.errors import BadInput
from generators.input_tables import LineOf, check_path, check_units, first_line, list_files, read_csv_table
from generators.track_grid import (
    DEFAULT_WIDTH_M,
    FT_TO_M,
    MAX_GAP_MS,
    PERIOD_GAP_MS,
    SCENE_FRAMES,
    SMOOTH_WINDOW,
    STEP_MS,
    assemble_scenes,
    check_jumps,
    jump_breaks,
    lane_layout,
    make_track,
    resample,
    scene_bounds,
    split_periods,
    validated_scene,
)
from generators.tracks import DT_S, SceneTracks
from generators.windows import WindowConfig, cut_windows

#: The readers of :mod:`generators.car_following_pairs`, :mod:`generators.track_grid` and
#: :mod:`generators.input_tables` are importable from here as before.
__all__ = [
    "DEFAULT_FOLLOWER_LENGTH_M",
    "FORMATS",
    "FT_TO_M",
    "NGSIM_COLUMNS",
    "PERIOD_ID_OFFSET",
    "headway_reproduction_error",
    "import_dataset",
    "read_cf_pairs",
    "read_highd",
    "read_ngsim",
]

FORMATS = ("ngsim", "highd", "cf-pairs")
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

# ----------------------------------------------------------------------------------------------------------------
# NGSIM


def _read_ngsim_file(path: Path) -> tuple[pd.DataFrame, LineOf]:
    first = first_line(path)
    if first is None:
        raise BadInput(f"{path}: file is empty")
    sep = "," if "," in first else r"\s+"
    tokens = [tok for tok in re.split(r"[,\s]+", first.strip()) if tok]
    has_header = any(re.fullmatch(r"[-+0-9.eE]+", tok) is None for tok in tokens)
    if not has_header and len(tokens) != len(NGSIM_COLUMNS):
        raise BadInput(
            f"{path}: line 1 has {len(tokens)} fields; a headerless NGSIM file has the {len(NGSIM_COLUMNS)} native "
            "columns (see NGSIM_FORMAT.md), other layouts need a header"
        )
    return read_csv_table(
        path,
        NGSIM_REQUIRED,
        NGSIM_REQUIRED,
        optional=("Location",),
        names=None if has_header else NGSIM_COLUMNS,
        sep=sep,
    )


def _ngsim_records(path: str | Path, window: int = SMOOTH_WINDOW) -> list[tuple[SceneTracks, dict]]:
    records, seen = [], {}
    for file in list_files(Path(path), ("*.txt", "*.csv", "*.txt.gz", "*.csv.gz"), "NGSIM .txt/.csv"):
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
    check_units(file, line_of, speed, (length, width))

    order = np.lexsort((t, vid, loc_codes))
    key_change = np.r_[True, (np.diff(loc_codes[order]) != 0) | (np.diff(vid[order]) != 0)]
    dup = ~key_change & np.r_[False, np.diff(t[order]) == 0]
    order, key_change = order[~dup], key_change[~dup]  # duplicate (vehicle, time) rows: keep the first
    loc_o, vid_o, t_o = loc_codes[order], vid[order], t[order]
    check_jumps(file, t_o, xf[order], yf[order], ~key_change[1:])
    new_seg = key_change | np.r_[True, np.diff(t_o) > PERIOD_GAP_MS]
    seg_start = np.flatnonzero(new_seg)
    seg_stop = np.r_[seg_start[1:], len(order)]
    # ordinal of each segment within its (location, vehicle id): a reused id in a later period
    seg_key_start = np.maximum.accumulate(np.where(key_change[seg_start], np.arange(len(seg_start)), 0))
    seg_ordinal = np.arange(len(seg_start)) - seg_key_start

    records = []
    for li, loc in enumerate(loc_names):
        rows = loc_codes == li
        lane_map, centres, widths = lane_layout(lane_src[rows], yf[rows])
        lane_idx = np.array([lane_map.get(int(v), -1) for v in range(int(lane_src.max()) + 1)] + [-1])
        tracks = []
        for s, e, ordinal in zip(seg_start, seg_stop, seg_ordinal, strict=True):
            if loc_o[s] != li:
                continue
            idx = order[s:e]
            tt = t_o[s:e]
            vals = np.stack([xf[idx], yf[idx], speed[idx]], axis=1)
            k, res, near = resample(tt, vals, jump_breaks(tt, xf[idx], yf[idx]))
            if len(k) == 0:
                continue
            lanes = lane_idx[np.clip(lane_src[idx][near], -1, len(lane_idx) - 2)]
            tracks.append(
                make_track(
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
        for period in split_periods(tracks, PERIOD_GAP_MS // STEP_MS):
            k_min = min(int(tr.k[0]) for tr in period)
            k_max = max(int(tr.k[-1]) for tr in period)
            for k0, k1 in scene_bounds(k_min, k_max):
                name = f"{file.name}:{loc or 'file'}:t{k0 * STEP_MS}"
                scene = assemble_scenes(period, k0, k1, centres, widths, name)
                if scene is not None:
                    info = {"source_file": file.name, "location": loc or None, "t_start_ms": int(k0 * STEP_MS)}
                    records.append((validated_scene(scene, file), info))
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
        raise BadInput(f"{path}: lane markings {value!r} are not ';'-separated numbers") from None
    if len(out) < 2 or np.any(np.diff(out) <= 0):
        raise BadInput(f"{path}: lane markings {value!r} need at least two increasing y values (m)")
    return out


def _highd_records(path: str | Path) -> list[tuple[SceneTracks, dict]]:
    root = check_path(path)
    track_files = [root] if root.is_file() else sorted(root.glob("*_tracks.csv"))
    if not track_files:
        raise BadInput(f"{root}: no highD NN_tracks.csv files found")
    records = []
    for tf in track_files:
        rec = tf.name[: -len("_tracks.csv")]
        meta_f, rec_f = tf.with_name(f"{rec}_tracksMeta.csv"), tf.with_name(f"{rec}_recordingMeta.csv")
        for f in (meta_f, rec_f):
            if not f.is_file():
                raise BadInput(f"{tf}: the matching highD file {f.name} is missing")
        rmeta, _ = read_csv_table(rec_f, HIGHD_RECORDING_REQUIRED, ("frameRate",))
        meta, _ = read_csv_table(meta_f, HIGHD_META_REQUIRED, HIGHD_META_REQUIRED)
        tr, line_of = read_csv_table(tf, HIGHD_TRACKS_REQUIRED, HIGHD_TRACKS_REQUIRED)
        rate = float(rmeta["frameRate"].iloc[0])
        if not rate > 0:
            raise BadInput(f"{rec_f}: frameRate must be > 0 (Hz), got {rate}")
        upper = _markings(rmeta["upperLaneMarkings"].iloc[0], rec_f)
        lower = _markings(rmeta["lowerLaneMarkings"].iloc[0], rec_f)
        check_units(
            tf,
            line_of,
            np.hypot(tr["xVelocity"].to_numpy(), tr["yVelocity"].to_numpy()),
            (tr["width"].to_numpy(), tr["height"].to_numpy()),
        )
        direction = dict(zip(meta["id"].astype(np.int64), meta["drivingDirection"].astype(np.int64), strict=True))
        ids = tr["id"].to_numpy().astype(np.int64)
        unknown = np.setdiff1d(np.unique(ids), np.array(list(direction)))
        if unknown.size:
            raise BadInput(f"{tf}: track ids {unknown[:5].tolist()} have no row in {meta_f.name}")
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
                k, res, near = resample(t_ms, vals)
                if len(k) == 0:
                    continue
                lane_ids = g["laneId"].to_numpy().astype(np.int64)[near]
                geo = np.searchsorted(marks, res[:, 1]) - 1
                geo = np.where((geo >= 0) & (geo < len(centres)), geo, -1)
                lanes = np.array([lane_of_id.get(int(v), -1) for v in lane_ids])
                lanes = np.where(lanes >= 0, lanes, geo)
                tracks.append(
                    make_track(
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
            for k0, k1 in scene_bounds(k_min, k_max):
                scene = assemble_scenes(tracks, k0, k1, centres, widths, f"highd:{rec}:dir{d}:t{k0 * STEP_MS}")
                if scene is not None:
                    info = {
                        "source_file": tf.name,
                        "recording": rec,
                        "driving_direction": d,
                        "t_start_ms": int(k0 * STEP_MS),
                    }
                    records.append((validated_scene(scene, tf), info))
    return records


def read_highd(path: str | Path) -> list[SceneTracks]:
    """Scenes of a highD directory (NN_tracks.csv, NN_tracksMeta.csv, NN_recordingMeta.csv; m, 25 Hz).

    One scene per (recording, driving direction, 60 s). Direction 1 (moving toward -x in the image) is mirrored in
    x and y, so every vehicle travels toward +x and +y is right of travel; lane 0 is the left-most lane.
    """
    return [scene for scene, _ in _highd_records(path)]


# ----------------------------------------------------------------------------------------------------------------
# import


def _records(fmt: str, path: str | Path) -> list[tuple[SceneTracks, dict]]:
    if fmt == "ngsim":
        return _ngsim_records(path)
    if fmt == "highd":
        return _highd_records(path)
    if fmt == "cf-pairs":
        return cf_pair_records(path)
    raise BadInput(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")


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
        raise BadInput(f"unknown format {fmt!r}; expected one of {', '.join(FORMATS)}")
    records = _records(fmt, path)
    if not records:
        raise BadInput(f"{path}: no scenes found in the input")
    root = Path(out)
    if root.exists() and any(root.iterdir()):
        raise BadInput(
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
        raise BadInput(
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
