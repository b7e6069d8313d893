"""Window cutting and a tiny end-to-end run of benchmarks/diversity.py."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from benchmarks.diversity import add_arguments, displacement_stats, run, trajectory_windows


def _tracks(n_frames: int = 70) -> tuple[np.ndarray, np.ndarray]:
    """Three vehicles at 20 / 25 / 30 m/s along x from different starts; vehicle 2 changes lane (+4 m in y)."""
    t = np.arange(n_frames) * 0.1
    pos = np.zeros((3, n_frames, 2))
    for v, (speed, x0, y0) in enumerate(((20.0, 100.0, 0.0), (25.0, 50.0, 4.0), (30.0, 0.0, 8.0))):
        pos[v, :, 0] = x0 + speed * t
        pos[v, :, 1] = y0
    pos[2, 35:, 1] += np.minimum((np.arange(n_frames - 35) + 1) * 0.2, 4.0)
    return pos, np.ones((3, n_frames), dtype=bool)


def test_windows_count_and_relative_to_start():
    pos, valid = _tracks(70)
    windows, index = trajectory_windows(pos, valid)
    # starts 0 and 30 (a window needs frames t0 ... t0 + 30; 60 + 30 > 69)
    assert windows.shape == (6, 30, 2) and windows.dtype == np.float32
    assert sorted(map(tuple, index.tolist())) == [(v, t0) for v in range(3) for t0 in (0, 30)]
    for w, (v, t0) in zip(windows, index, strict=True):
        np.testing.assert_allclose(w, pos[v, t0 + 1 : t0 + 31] - pos[v, t0], atol=1e-4)
    # relative to the start: at 3 s the longitudinal displacement is speed * 3 s whatever the start position
    ends = {(int(v), int(t0)): w[-1] for w, (v, t0) in zip(windows, index, strict=True)}
    np.testing.assert_allclose(ends[(0, 0)], [60.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(ends[(1, 30)], [75.0, 0.0], atol=1e-4)
    np.testing.assert_allclose(ends[(2, 30)], [90.0, 4.0], atol=1e-4)
    stats = displacement_stats(windows)
    assert stats["lane_change_share"] == pytest.approx(1 / 6)
    assert stats["mean_speed_mps"] == pytest.approx(25.0, abs=0.2)
    assert stats["longitudinal_disp_std_m"] == pytest.approx(np.std([60, 60, 75, 75, 90, 90]), abs=1e-3)


def test_windows_start_stride_and_inactive_vehicles():
    pos, valid = _tracks(70)
    valid[1, 45] = False  # vehicle 1 leaves for a frame mid-window: its windows over frame 45 are dropped
    valid[2, 30] = False  # and vehicle 2's over frame 30
    valid[0, 65] = False  # the last frame of a window counts: vehicle 0's window starting at 35 is dropped
    windows, index = trajectory_windows(pos, valid, start=5, stride=10)
    # starts 5, 15, 25, 35 (35 + 30 = 65 <= 69)
    got = set(map(tuple, index.tolist()))
    assert got == {(0, 5), (0, 15), (0, 25), (1, 5), (2, 35)}
    assert len(windows) == len(got)
    empty, idx = trajectory_windows(pos[:, :20], valid[:, :20])
    assert empty.shape == (0, 30, 2) and idx.shape == (0, 2)
    with pytest.raises(ValueError):
        trajectory_windows(pos, valid[:, :10])


def test_tiny_end_to_end(tmp_path):
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    out = tmp_path / "diversity.json"
    argv = [
        "--episodes", "2",
        "--env-config", json.dumps({"duration": 5, "vehicles_count": 10}),
        "--warmup-s", "0", "--stride-steps", "10", "--windows", "20", "--dpgmm-repeats", "2",
        "--open-loop", "", "--json", str(out),
    ]  # fmt: skip
    result = run(parser.parse_args(argv), argv)
    saved = json.loads(out.read_text())
    assert saved == json.loads(json.dumps(result))
    for key in ("benchmark", "command", "machine", "seeds", "env_config", "window", "kinds", "wall_s"):
        assert key in saved, key
    assert saved["seeds"]["episodes"] == [0, 1]
    assert saved["command"].startswith("python -m benchmarks.diversity --episodes 2")
    assert set(saved["kinds"]) == {"tae", "idm", "tae-sweep+1.5"}
    assert saved["kinds"]["idm"]["idm_share"] == 1.0 and saved["kinds"]["tae"]["idm_share"] == 0.0
    for r in saved["kinds"].values():
        assert r["episodes"] == 2 and r["frames"] == 2 * 51 and r["windows"] >= 20
        assert r["dpgmm_windows"] == 20 and len(r["dpgmm_clusters_per_seed"]) == 2
        assert set(r["dpgmm_clusters"]) == {"0.05", "0.03", "0.01"}
        assert r["dpgmm_clusters"]["0.05"] <= r["dpgmm_clusters"]["0.01"]
        for key in ("longitudinal_disp_std_m", "lane_change_share", "mean_speed_mps"):
            assert r[key] is not None and np.isfinite(r[key])
