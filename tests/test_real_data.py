"""Tests of the real-data importers on tiny fixtures written from the documented layouts (and the real samples)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from generators.dataset import load_manifest, load_split
from generators.labels import leaders_and_headways
from generators.real_data import (
    DEFAULT_FOLLOWER_LENGTH_M,
    FT_TO_M,
    NGSIM_COLUMNS,
    PERIOD_ID_OFFSET,
    headway_reproduction_error,
    import_dataset,
    read_cf_pairs,
    read_highd,
    read_ngsim,
)

NGSIM_SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "ngsim"
SOCRATA_HEADER = (
    "Vehicle_ID,Frame_ID,Total_Frames,Global_Time,Local_X,Local_Y,Global_X,Global_Y,v_length,v_Width,v_Class,v_Vel,"
    "v_Acc,Lane_ID,O_Zone,D_Zone,Int_ID,Section_ID,Direction,Movement,Preceding,Following,Space_Headway,"
    "Time_Headway,Location"
)
T0_MS = 1113433135300


# ---------------------------------------------------------------------------------------------------------------
# fixture writers


def ngsim_rows(seconds: float = 10.0) -> pd.DataFrame:
    """Native NGSIM rows (feet, 10 Hz): vehicles 1 (leader) and 2 (follower, 60 ft behind) in lane 2 at 40 ft/s,
    vehicle 3 ahead of them moving from lane 2 (x = 18 ft) to lane 1 (x = 6 ft) between 4 s and 6 s."""
    t = np.arange(int(seconds * 10)) / 10.0
    lateral3 = 18.0 - 12.0 * np.clip((t - 4.0) / 2.0, 0.0, 1.0)
    rows = []
    for vid, y0, lat in ((1, 100.0, np.full_like(t, 18.0)), (2, 40.0, np.full_like(t, 18.0)), (3, 300.0, lateral3)):
        rows.append(
            pd.DataFrame(
                {
                    "Vehicle_ID": vid,
                    "Frame_ID": np.arange(len(t)) + 1,
                    "Total_Frames": len(t),
                    "Global_Time": T0_MS + np.arange(len(t)) * 100,
                    "Local_X": lat,
                    "Local_Y": y0 + 40.0 * t,
                    "Global_X": 6042841.0,
                    "Global_Y": 2133123.0,
                    "v_Length": 15.0,
                    "v_Width": 6.0,
                    "v_Class": 2,
                    "v_Vel": 40.0,
                    "v_Acc": 0.0,
                    "Lane_ID": np.where(lat > 12.0, 2, 1),
                    "Preceding": 0,
                    "Following": 0,
                    "Space_Headway": 0.0,
                    "Time_Headway": 0.0,
                }
            )
        )
    return pd.concat(rows, ignore_index=True)[list(NGSIM_COLUMNS)]


def write_native(df: pd.DataFrame, path: Path) -> Path:
    """Whitespace-separated, headerless, right-aligned like the native trajectories-*.txt files."""
    lines = ["".join(f"{v:>15d}" if isinstance(v, int) else f"{v:>12.3f}" for v in row) for row in df.itertuples(False)]
    path.write_text("\n".join(lines) + "\n")
    return path


def write_highd(root: Path) -> Path:
    """Recording 01 (25 Hz, 6 s): vehicles 1 and 3 drive toward -x in the upper half (lanes 3 and 2), vehicle 2
    toward +x in the lower half (lane 5)."""
    root.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(
        [
            {
                "id": 1,
                "frameRate": 25,
                "locationId": 1,
                "speedLimit": -1,
                "month": 1,
                "weekDay": "Mon",
                "startTime": "08:00",
                "duration": 6.0,
                "totalDrivenDistance": 0,
                "totalDrivenTime": 0,
                "numVehicles": 3,
                "numCars": 3,
                "numTrucks": 0,
                "upperLaneMarkings": "2.0;5.5;9.0",
                "lowerLaneMarkings": "13.0;16.5;20.0",
            }
        ]
    ).to_csv(root / "01_recordingMeta.csv", index=False)
    frames = np.arange(1, 151)
    t = frames / 25.0
    tracks, meta = [], []
    for vid, direction, x0, y_top, lane in ((1, 1, 400.0, 6.0, 3), (2, 2, 10.0, 13.75, 5), (3, 1, 380.0, 2.75, 2)):
        vx = -30.0 if direction == 1 else 30.0
        tracks.append(
            pd.DataFrame(
                {
                    "frame": frames,
                    "id": vid,
                    "x": x0 + vx * t,
                    "y": y_top,
                    "width": 4.5,
                    "height": 2.0,
                    "xVelocity": vx,
                    "yVelocity": 0.0,
                    "xAcceleration": 0.0,
                    "yAcceleration": 0.0,
                    "frontSightDistance": 0,
                    "backSightDistance": 0,
                    "dhw": 0,
                    "thw": 0,
                    "ttc": 0,
                    "precedingXVelocity": 0,
                    "precedingId": 0,
                    "followingId": 0,
                    "leftPrecedingId": 0,
                    "leftAlongsideId": 0,
                    "leftFollowingId": 0,
                    "rightPrecedingId": 0,
                    "rightAlongsideId": 0,
                    "rightFollowingId": 0,
                    "laneId": lane,
                }
            )
        )
        meta.append(
            {
                "id": vid,
                "width": 4.5,
                "height": 2.0,
                "initialFrame": 1,
                "finalFrame": 150,
                "numFrames": 150,
                "class": "Car",
                "drivingDirection": direction,
                "traveledDistance": 180.0,
                "minXVelocity": 30.0,
                "maxXVelocity": 30.0,
                "meanXVelocity": 30.0,
                "minDHW": -1,
                "minTHW": -1,
                "minTTC": -1,
                "numLaneChanges": 0,
            }
        )
    pd.concat(tracks).to_csv(root / "01_tracks.csv", index=False)
    pd.DataFrame(meta).to_csv(root / "01_tracksMeta.csv", index=False)
    return root


def pair_frame(seconds: float = 8.0, t0: float = 100.0) -> pd.DataFrame:
    """One per-pair CSV (feet): follower 60 ft behind the leader's front, both at 30 ft/s; leader 15 ft long."""
    t = t0 + np.arange(int(seconds * 10)) / 10.0
    xf, xl = 50.0 + 30.0 * (t - t0), 110.0 + 30.0 * (t - t0)
    return pd.DataFrame(
        {
            "t": t,
            "x_follower": xf,
            "v_follower": 30.0,
            "a_follower": 0.0,
            "x_leader": xl,
            "v_leader": 30.0,
            "a_leader": 0.0,
            "leader_length": 15.0,
            "spacing": xl - xf - 15.0,
            "dv": 0.0,
        }
    )


def write_pairs(root: Path, n_train: int = 4, n_test: int = 2) -> Path:
    rows = []
    for i in range(n_train + n_test):
        split = "train" if i < n_train else "test"
        rel = f"{split}/ngsim_run_f{10 + i}_l{50 + i}_{i:05d}.csv"
        (root / split).mkdir(parents=True, exist_ok=True)
        pair_frame().to_csv(root / rel, index=False)
        rows.append({"src": "final_I80", "follower": 10 + i, "leader": 50 + i, "lane": 3, "split": split, "path": rel})
    pd.DataFrame(rows).to_csv(root / "manifest.csv", index=False)
    return root


def tidy_frame(n_pairs: int = 3, seconds: float = 8.0) -> pd.DataFrame:
    """The tidy pair table (metres, front positions) with a consistent time_headway column."""
    parts = []
    for p in range(n_pairs):
        t = np.arange(int(seconds * 10)) / 10.0
        v = 8.0 + p
        local_y = 20.0 + v * t
        lead_y = local_y + 15.0 + 2.0 * np.sin(t)
        parts.append(
            pd.DataFrame(
                {
                    "pair_id": f"{100 + p}-{200 + p}",
                    "time": t,
                    "duration": seconds,
                    "vehicle_id": 100 + p,
                    "frame_id": 500.0 + np.arange(len(t)),
                    "local_x": 1.8 + 3.7 * (p % 3),
                    "local_y": local_y,
                    "v_length": 4.5,
                    "v_width": 1.8,
                    "v_class": 2,
                    "v_vel": v,
                    "v_acc": 0.0,
                    "lane_id": 1 + p % 3,
                    "preceding": 200 + p,
                    "space_headway": lead_y - local_y,
                    "time_headway": (lead_y - local_y) / v,
                    "preceding_local_y": lead_y,
                    "preceding_length": 4.8,
                    "preceding_width": 1.9,
                    "preceding_class": 2,
                    "preceding_vel": v + 2.0 * np.cos(t),
                    "preceding_acc": 0.0,
                }
            )
        )
    return pd.concat(parts, ignore_index=True)


# ---------------------------------------------------------------------------------------------------------------
# NGSIM


def test_ngsim_native_headerless_metres_windows_and_labels(tmp_path):
    path = write_native(ngsim_rows(), tmp_path / "trajectories-0400-0415.txt")
    scenes = read_ngsim(path)
    assert len(scenes) == 1
    s = scenes[0]
    assert s.vehicle_ids.tolist() == [1, 2, 3] and s.vehicle_ids.dtype == np.int64
    assert s.n_frames == 100 and s.valid.all()
    np.testing.assert_allclose(s.length, 15.0 * FT_TO_M)
    np.testing.assert_allclose(s.width, 6.0 * FT_TO_M)
    np.testing.assert_allclose(s.speed[:2], 40.0 * FT_TO_M, atol=1e-6)
    # centre = front - length / 2 along +x
    np.testing.assert_allclose(s.x[1, 0], 40.0 * FT_TO_M - 0.5 * 15.0 * FT_TO_M, atol=1e-6)
    np.testing.assert_allclose(s.y[1], 18.0 * FT_TO_M, atol=1e-6)
    # lanes ordered left to right; the lane changer goes from the right lane (1) to the left lane (0)
    assert s.lane_graph.n_lanes == 2
    centres = s.lane_graph.nodes[s.lane_graph.node_lane == 1][0, 1]
    np.testing.assert_allclose(centres, 18.0 * FT_TO_M)
    assert (s.lane[:2] == 1).all() and s.lane[2, 0] == 1 and s.lane[2, -1] == 0
    assert s.vy[2, 45] < -0.5 and abs(s.heading[2, 45]) > 0.05  # moving left = decreasing y
    _, headway = leaders_and_headways(s)
    np.testing.assert_allclose(headway[1], 60.0 / 40.0, rtol=1e-6)  # front-to-front 60 ft at 40 ft/s

    out = tmp_path / "ds"
    manifest = import_dataset("ngsim", path, out, progress=False)
    assert manifest["source"] == "real:ngsim" and len(manifest["shards"]) == 1
    # 100 frames: presents 20, 25, ..., 65 (multiples of 5 with 19 frames before and 30 after)
    assert load_manifest(out)["stats"]["windows"] == manifest["stats"]["windows"] == 3 * 10
    data = load_split(out, "train")
    follower = data["vehicle_id"] == 2
    np.testing.assert_allclose(data["headway_label"][follower], 1.5, rtol=1e-4)
    changer = data["intention_label"][data["vehicle_id"] == 3]
    assert (changer == 1).sum() >= 3 and not (changer == 2).any()
    assert (data["intention_label"][follower] == 0).all()


def test_ngsim_2hz_csv_with_header_is_upsampled(tmp_path):
    df = ngsim_rows()
    df = df[(df["Global_Time"] - T0_MS) % 500 == 0]  # 2 Hz
    path = tmp_path / "scene_with_header.csv"
    df.to_csv(path, index=False)
    (s,) = read_ngsim(path)
    assert s.n_frames == 96 and s.valid.all()  # 0 .. 9.5 s on the 10 Hz grid
    np.testing.assert_allclose(s.x[1, :90] + 0.5 * s.length[1], (40.0 + 40.0 * np.arange(90) / 10) * FT_TO_M, atol=1e-6)


def test_ngsim_gap_over_1s_is_not_interpolated(tmp_path):
    df = ngsim_rows()
    gap = (df["Vehicle_ID"] == 1) & df["Frame_ID"].between(31, 45)  # 1.5 s without vehicle 1
    path = tmp_path / "gap.csv"
    df[~gap].to_csv(path, index=False)
    (s,) = read_ngsim(path)
    assert not s.valid[0, 30:45].any() and s.valid[0, :30].all() and s.valid[0, 45:].all()


@pytest.mark.parametrize("lower", [False, True])
def test_socrata_locations_and_periods_are_different_vehicles(tmp_path, lower):
    base = ngsim_rows(6.0)
    base = base[base["Vehicle_ID"] == 1].assign(Vehicle_ID=7).rename(columns={"v_Length": "v_length"})
    freeway = dict(O_Zone="", D_Zone="", Int_ID="", Section_ID="", Direction="", Movement="")
    a = base.assign(Location="us-101", **freeway)
    b = base.assign(Location="i-80", Local_Y=base["Local_Y"] + 900.0, **freeway)
    c = base.assign(Location="i-80", Global_Time=base["Global_Time"] + 100_000, **freeway)  # a later period
    df = pd.concat([a, b, c]).sample(frac=1.0, random_state=0)  # Socrata rows are unordered
    columns = SOCRATA_HEADER.split(",")
    df = df[columns]
    if lower:
        df.columns = [col.lower() for col in columns]
    path = tmp_path / "socrata.csv"
    df.to_csv(path, index=False)
    scenes = read_ngsim(path)
    assert len(scenes) == 3
    by_name = {s.scene_name.split(":")[1] + s.scene_name.split(":")[2]: s for s in scenes}
    us = [s for name, s in by_name.items() if name.startswith("us-101")]
    i80 = sorted((s for name, s in by_name.items() if name.startswith("i-80")), key=lambda s: s.scene_name)
    assert len(us) == 1 and len(i80) == 2
    for s in scenes:
        assert s.n_vehicles == 1 and s.valid.all()
        assert np.all(np.diff(s.x[0]) > 0.5)  # one smooth track, no mixing of the two locations
    np.testing.assert_allclose(i80[0].x[0] - us[0].x[0], 900.0 * FT_TO_M, atol=1e-6)
    assert us[0].vehicle_ids.tolist() == [7]
    assert sorted(s.vehicle_ids[0] for s in i80) == [7, 7 + PERIOD_ID_OFFSET]


# ---------------------------------------------------------------------------------------------------------------
# highD


def test_highd_both_directions_travel_plus_x(tmp_path):
    root = write_highd(tmp_path / "highd")
    scenes = read_highd(root)
    assert len(scenes) == 2
    dir1 = next(s for s in scenes if ":dir1:" in s.scene_name)
    dir2 = next(s for s in scenes if ":dir2:" in s.scene_name)
    for s in scenes:
        assert s.n_frames == 60
        assert np.all(s.vx[s.valid] > 29.9) and np.all(np.abs(s.heading[s.valid]) < 1e-9)
        assert np.all(np.diff(s.x, axis=1) > 0)
        np.testing.assert_allclose(s.length, 4.5)
        np.testing.assert_allclose(s.width, 2.0)
        assert s.lane_graph.n_lanes == 2
    assert dir1.vehicle_ids.tolist() == [1, 3]
    # direction 1 is mirrored: the lane next to the median (laneId 3) is the left lane 0, laneId 2 the right lane 1
    assert (dir1.lane[0] == 0).all() and (dir1.lane[1] == 1).all()
    np.testing.assert_allclose(dir1.y[0], -7.0)  # centre y 6 + 1 = 7, mirrored
    np.testing.assert_allclose(dir1.lane_offset[0], 0.25)  # above the lane centre 7.25 in the image = right of travel
    assert dir2.vehicle_ids.tolist() == [2] and (dir2.lane == 0).all()
    np.testing.assert_allclose(dir2.x[0, 0], 10.0 + 30.0 * 0.1 + 2.25)  # 10 Hz frame 1 = 0.1 s, centre = x + w/2

    manifest = import_dataset("highd", root, tmp_path / "ds", progress=False)
    assert manifest["stats"]["windows"] == 3 * 2  # 60 frames: presents 20 and 25 (within [19, 29])
    assert {s["driving_direction"] for s in manifest["shards"]} == {1, 2}


def test_highd_missing_meta_file(tmp_path):
    root = write_highd(tmp_path / "highd")
    (root / "01_tracksMeta.csv").unlink()
    with pytest.raises(ValueError, match="01_tracksMeta.csv is missing"):
        read_highd(root)


# ---------------------------------------------------------------------------------------------------------------
# car-following pairs


def test_cf_pairs_per_pair_csvs_keep_the_held_out_test_split(tmp_path):
    root = write_pairs(tmp_path / "pairs")
    scenes = read_cf_pairs(root)
    assert len(scenes) == 6
    s = next(s for s in scenes if s.scene_name.endswith("_f10_l50_00000"))
    assert s.vehicle_ids.tolist() == [10, 50] and s.n_frames == 80
    np.testing.assert_allclose(s.length, [DEFAULT_FOLLOWER_LENGTH_M, 15.0 * FT_TO_M])
    assert np.all(s.y == 0.0) and np.all(s.lane == 0)
    np.testing.assert_allclose(s.speed, 30.0 * FT_TO_M, atol=1e-6)
    np.testing.assert_allclose(s.x[1, 0] + 0.5 * s.length[1], 110.0 * FT_TO_M, atol=1e-6)
    _, headway = leaders_and_headways(s)
    np.testing.assert_allclose(headway[0], 2.0, rtol=1e-6)

    manifest = import_dataset("cf-pairs", root, tmp_path / "ds", seed=3, progress=False)
    for shard in manifest["shards"]:
        assert (shard["split"] == "test") == (shard["source_split"] == "test")
    assert manifest["stats"]["per_split_windows"]["test"] == 2 * manifest["shards"][0]["windows"]
    assert json.loads((tmp_path / "ds" / "manifest.json").read_text())["shards"] == manifest["shards"]
    assert np.all(load_split(tmp_path / "ds", "test")["vehicle_id"] >= 14)  # only followers 14 and 15


def test_cf_pairs_tidy_table_csv_gz_and_parquet(tmp_path):
    df = tidy_frame()
    gz = tmp_path / "tidy" / "df.csv.gz"
    gz.parent.mkdir()
    df.to_csv(gz, index=False)
    scenes = read_cf_pairs(gz.parent)
    assert len(scenes) == 3
    s = scenes[1]
    assert s.vehicle_ids.tolist() == [101, 201] and s.lane_graph.n_lanes == 3
    assert (s.lane == 1).all() and np.allclose(s.y, 1.8 + 3.7)  # leader takes the follower's lateral position
    err = headway_reproduction_error(gz)
    assert err["count"] == len(df) and err["median_rel_error"] < 1e-3
    pytest.importorskip("pyarrow")
    pq = tmp_path / "df.parquet"
    df.to_parquet(pq)
    assert headway_reproduction_error(pq)["median_rel_error"] == pytest.approx(err["median_rel_error"])
    manifest = import_dataset("cf-pairs", pq, tmp_path / "ds", progress=False)
    assert len(manifest["shards"]) == 3 and manifest["shards"][0]["pair_id"] == "100-200"


# ---------------------------------------------------------------------------------------------------------------
# bad input


def test_malformed_value_names_file_and_line(tmp_path):
    path = write_native(ngsim_rows(), tmp_path / "bad_value.txt")
    lines = path.read_text().splitlines()
    fields = lines[16].split()
    fields[5] = "12.3abc"
    lines[16] = " ".join(fields)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"bad_value\.txt.*line 17.*Local_Y.*'12\.3abc'"):
        read_ngsim(path)


def test_wrong_column_count_names_file_and_line(tmp_path):
    path = tmp_path / "extra.csv"
    ngsim_rows().to_csv(path, index=False)
    lines = path.read_text().splitlines()
    lines[16] += ",99"  # data row 16 = line 17
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"extra\.csv.*line 17.*expected 18 fields, saw 19"):
        read_ngsim(path)
    lines[16] = ",".join(lines[16].split(",")[:10])  # too few fields
    path.write_text("\n".join(lines[:-1] + [lines[-1]]) + "\n")
    with pytest.raises(ValueError, match=r"extra\.csv.*line 17.*missing value"):
        read_ngsim(path)


def test_missing_columns_are_listed(tmp_path):
    path = tmp_path / "socrata.csv"
    ngsim_rows().drop(columns=["Lane_ID", "v_Vel"]).to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"socrata\.csv: missing required column\(s\) v_Vel, Lane_ID"):
        read_ngsim(path)
    pair = tmp_path / "pair.csv"
    pair_frame().drop(columns=["leader_length"]).to_csv(pair, index=False)
    with pytest.raises(ValueError, match=r"pair\.csv: missing required column\(s\) leader_length"):
        read_cf_pairs(pair)


def test_impossible_units_are_reported(tmp_path):
    df = ngsim_rows()
    df.loc[20, "v_Vel"] = 400.0  # ft/s = 122 m/s
    path = tmp_path / "fast.csv"
    df.to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"fast\.csv: line 22: speed exceeds 100 m/s.*units"):
        read_ngsim(path)
    df = ngsim_rows()
    df["Local_Y"] *= 1000.0  # positions in the wrong unit
    df.to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"fast\.csv: positions imply a median speed .* m/s"):
        read_ngsim(path)
    df = ngsim_rows()
    df.loc[5, "v_Length"] = -15.0
    df.to_csv(path, index=False)
    with pytest.raises(ValueError, match=r"fast\.csv: line 7: vehicle length/width must be positive"):
        read_ngsim(path)
    pairs = pair_frame().assign(v_follower=400.0)
    pairs.to_csv(tmp_path / "pair.csv", index=False)
    with pytest.raises(ValueError, match=r"pair\.csv: line 2: speed exceeds 100 m/s"):
        read_cf_pairs(tmp_path / "pair.csv")


def test_missing_empty_and_unknown_inputs(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        import_dataset("ngsim", tmp_path / "nope.txt", tmp_path / "ds", progress=False)
    (tmp_path / "empty.txt").write_text("")
    with pytest.raises(ValueError, match=r"empty\.txt: file is empty"):
        read_ngsim(tmp_path / "empty.txt")
    (tmp_path / "header_only.csv").write_text(",".join(NGSIM_COLUMNS) + "\n")
    with pytest.raises(ValueError, match=r"header_only\.csv: no data rows"):
        read_ngsim(tmp_path / "header_only.csv")
    (tmp_path / "dir").mkdir()
    with pytest.raises(ValueError, match="no NGSIM"):
        read_ngsim(tmp_path / "dir")
    with pytest.raises(ValueError, match="unknown format"):
        import_dataset("argoverse", tmp_path, tmp_path / "ds", progress=False)
    short = write_native(ngsim_rows(3.0), tmp_path / "short.txt")
    with pytest.raises(ValueError, match="no scene has a vehicle observed for 5 s"):
        import_dataset("ngsim", short, tmp_path / "ds", progress=False)


# ---------------------------------------------------------------------------------------------------------------
# the real samples (skipped where /work/shared is absent)


def _shared(name: str) -> Path:
    path = NGSIM_SHARED / name
    if not path.exists():
        pytest.skip(f"real NGSIM sample {path} is not available")
    return path


def test_real_ngsim_scene_2hz(tmp_path):
    folder = _shared("ngsim_i80_scene_2hz")
    with pytest.warns(UserWarning, match="same trajectories"):  # the headerless file and the one with a header
        manifest = import_dataset("ngsim", folder, tmp_path / "ds", progress=False)
    assert len(manifest["shards"]) == 1
    shard = manifest["shards"][0]
    assert shard["vehicles"] == 77 and shard["frames"] == 601 and shard["windows"] > 1000
    stats = manifest["stats"]
    assert stats["headway_label_rate"] > 0.1 and stats["intention_counts"]["left"] > 0
    assert stats["intention_counts"]["right"] > 0 and 1.0 < stats["headway_s"]["median"] < 5.0


def test_real_tidy_headway_reproduction(tmp_path):
    folder = _shared("ngsim_i80_emd_cf_pairs_tidy")
    pytest.importorskip("pyarrow")
    err = headway_reproduction_error(folder / "df.parquet")
    assert err["median_rel_error"] < 0.05 and err["pairs"] == 142 and err["count"] > 60_000
    sub = pd.read_parquet(folder / "df.parquet")
    sub = sub[sub["pair_id"].isin(sorted(sub["pair_id"].unique())[:6])]
    sub.to_parquet(tmp_path / "df.parquet")
    manifest = import_dataset("cf-pairs", tmp_path / "df.parquet", tmp_path / "ds", progress=False)
    assert len(manifest["shards"]) == 6 and manifest["stats"]["headway_label_rate"] > 0.1


def test_real_cf_pairs_10hz(tmp_path):
    folder = _shared("ngsim_i80_cf_pairs_10hz")
    scenes = read_cf_pairs(folder)
    assert len(scenes) == 120
    assert all(s.n_vehicles == 2 and s.n_frames >= 500 for s in scenes)
    # a small copy with the real manifest: train/ and test/ files keep their source split
    table = pd.read_csv(folder / "manifest.csv")
    pick = pd.concat([table[table["split"] == "train"].head(3), table[table["split"] == "test"].head(2)])
    root = tmp_path / "pairs"
    for rel in pick["path"]:
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(folder / rel, root / rel)
    pick.to_csv(root / "manifest.csv", index=False)
    manifest = import_dataset("cf-pairs", root, tmp_path / "ds", progress=False)
    assert len(manifest["shards"]) == 5
    assert sorted(s["split"] for s in manifest["shards"] if s["source_split"] == "test") == ["test", "test"]
    assert all(s["split"] != "test" for s in manifest["shards"] if s["source_split"] == "train")
