"""The aggressiveness-sweep benchmark: outputs, resume after a kill, Ray backend, config checks, bad input."""

from __future__ import annotations

import copy
import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from benchmarks.sweep import SweepConfig, run_sweep
from tae_env.cli import main

SHORT = {"duration": 5, "vehicles_count": 10}
SHORT_JSON = json.dumps(SHORT)
#: The config shared by the resume and Ray checks: 4 settings x 3 seeds.
ARGS = ["--env-config", SHORT_JSON, "--episodes", "3", "--seed", "5", "--offsets", "-1", "0", "1"]
CONFIG = SweepConfig(env_config=SHORT, episodes=3, seed=5, offsets=(-1.0, 0.0, 1.0))


def _comparable(result: dict) -> dict:
    """The result without the fields of the run itself (command, paths, wall times)."""
    out = copy.deepcopy(result)
    out.pop("run")
    return out


def assert_same_records(actual, expected, path: str = "") -> None:
    """Equal structure, strings, booleans and integers; floats equal to 1e-6 relative, so that episodes run in
    other processes (a resumed run, Ray workers) are compared by what they mean, not by their last bits."""
    if isinstance(expected, dict):
        assert isinstance(actual, dict) and set(actual) == set(expected), f"{path}: keys differ"
        for k in expected:
            assert_same_records(actual[k], expected[k], f"{path}/{k}")
    elif isinstance(expected, list):
        assert isinstance(actual, list) and len(actual) == len(expected), f"{path}: lengths differ"
        for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
            assert_same_records(a, e, f"{path}[{i}]")
    elif isinstance(expected, float) and not isinstance(expected, bool):
        assert isinstance(actual, (float, int)), f"{path}: {actual!r} is not a number"
        assert actual == pytest.approx(expected, rel=1e-6, abs=1e-9, nan_ok=True), f"{path}: {actual} != {expected}"
    else:
        assert actual == expected, f"{path}: {actual!r} != {expected!r}"


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> tuple[Path, dict]:
    """An uninterrupted local run of CONFIG in this process."""
    out = tmp_path_factory.mktemp("reference")
    return out, run_sweep(CONFIG, out=out, workers=1, progress=False)


def test_default_sweep_writes_table_json_csv_png(tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(["sweep", "--env-config", SHORT_JSON, "--episodes", "2", "--seed", "3", "--out", str(out), "--quiet"])
    assert code == 0
    text = capsys.readouterr().out
    names = ["offset -3", "offset -2", "offset -1", "offset 0", "offset +0.5", "offset +1", "offset +1.5"]
    names.append("intention switch")
    for name in names:
        assert f"| {name} | 2 |" in text
    assert "| offset 0 | 2 |" in text and "reference" in text
    assert sorted(p.name for p in out.iterdir()) == ["sweep.csv", "sweep.json", "sweep.jsonl", "sweep.png"]
    result = json.loads((out / "sweep.json").read_text())
    assert [r["setting"] for r in result["settings"]] == names
    assert [r["offset"] for r in result["settings"]] == [-3.0, -2.0, -1.0, 0.0, 0.5, 1.0, 1.5, 0.0]
    switch = result["settings"][-1]
    assert switch["behavior"] == {"program": "sweep", "offset": 0.0, "intention": "left", "affected": "all"}
    assert result["seeds"] == [3, 4] and result["header"]["seeds"] == [3, 4]
    assert [(e["setting"], e["seed"]) for e in result["episodes"]] == [(n, s) for n in names for s in (3, 4)]
    assert all(e["forced_lane_changes"] > 0 for e in result["episodes"] if e["setting"] == "intention switch")
    assert all(e["forced_lane_changes"] == 0 for e in result["episodes"] if e["setting"] != "intention switch")
    head = result["header"]
    assert len(head["checkpoint"]["sha256"]) == 64 and head["package_version"] and head["machine"]["cpus"]
    for row in result["settings"]:
        for key in ("collision_rate_ci95", "at_fault_rate_ci95", "risky_rate_ci95", "min_ttc_q10_s_ci95"):
            assert len(row[key]) == 2
        assert "risky_rel_change" in row and "collision_abs_change_ci95" in row
    with open(out / "sweep.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["setting"] for r in rows] == names
    assert {"risky_rate_lo", "collision_rel_change", "min_ttc_q50_s_hi"} <= set(rows[0])
    ssm_fields = {"conflict_rate", "conflict_rate_lo", "conflict_abs_change_hi", "min_time_headway_q50_s"}
    ssm_fields |= {"max_drac_q50_mps2", "hard_braking_rate", "pet_q10_s", "pet_q50_s", "pet_samples"}
    assert ssm_fields <= set(rows[0])
    assert all(r["conflict_rate"] not in ("", "n/a") and r["min_time_headway_q50_s"] != "n/a" for r in rows)
    for row in result["settings"]:
        assert len(row["conflict_rate_ci95"]) == 2 and len(row["hard_braking_rate_ci95"]) == 2
        assert row["conflict_episodes"] == sum(
            e["conflict"] for e in result["episodes"] if e["setting"] == row["setting"]
        )
    assert all({"conflict", "max_drac", "pet_s", "min_time_headway"} <= set(e) for e in result["episodes"])
    assert "| conflict | conflict p - p0 | min headway q50 (s) |" in text
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    lines = (out / "sweep.jsonl").read_text().splitlines()
    assert "header" in json.loads(lines[0]) and len(lines) == 1 + 16


def test_kill_and_resume_equals_uninterrupted_run(tmp_path, reference):
    ref_dir, ref = reference
    out = tmp_path / "killed"
    results = out / "sweep.jsonl"
    cmd = [sys.executable, "-m", "tae_env.cli", "sweep", *ARGS, "--out", str(out), "--workers", "2", "--quiet"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and proc.poll() is None:
            if results.exists() and len(results.read_bytes().splitlines()) >= 4:  # header + 3 episodes
                break
            time.sleep(0.02)
        assert proc.poll() is None, "the sweep ended before it could be killed"
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    done = len(results.read_bytes().splitlines()) - 1
    assert 3 <= done < 12
    with open(results, "ab") as fh:  # a torn last line, as a kill in the middle of a write would leave
        fh.write(b'{"record": {"at_fault": false, "coll')
    rerun = run_sweep(CONFIG, out=out, workers=1, progress=False)
    assert (
        rerun["run"]["episodes_resumed"] >= 3 and rerun["run"]["episodes_run"] == 12 - rerun["run"]["episodes_resumed"]
    )
    assert_same_records(rerun["episodes"], ref["episodes"])
    assert_same_records(_comparable(rerun), _comparable(ref))
    assert_same_records(
        json.loads((out / "sweep.json").read_text())["settings"],
        json.loads((ref_dir / "sweep.json").read_text())["settings"],
    )
    assert results.read_bytes().endswith(b"\n") and len(results.read_bytes().splitlines()) == 13


def test_ray_backend_gives_the_same_records(tmp_path, reference):
    ray = pytest.importorskip("ray")
    _, ref = reference
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        result = run_sweep(CONFIG, out=tmp_path / "ray", workers=2, backend="ray", progress=False)
    finally:
        ray.shutdown()
    assert result["run"]["backend"] == "ray" and result["run"]["episodes_run"] == 12
    assert_same_records(result["episodes"], ref["episodes"])
    assert_same_records(_comparable(result), _comparable(ref))


def test_ray_backend_without_ray_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(ValueError, match="needs Ray: pip install ray"):
        run_sweep(CONFIG, out=tmp_path / "r", backend="ray", progress=False)
    assert not (tmp_path / "r" / "sweep.jsonl").exists()


def test_rerun_with_another_config_is_refused(tmp_path, reference, capsys):
    ref_dir, _ = reference
    out = tmp_path / "other"
    out.mkdir()
    shutil.copy(ref_dir / "sweep.jsonl", out / "sweep.jsonl")
    before = (out / "sweep.jsonl").read_bytes()
    args = ["sweep", "--env-config", SHORT_JSON, "--episodes", "4", "--seed", "5", "--offsets", "-1", "0", "1"]
    assert main([*args, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "another config" in err and "config.episodes" in err and "seeds" in err and "--overwrite" in err
    assert (out / "sweep.jsonl").read_bytes() == before
    tiny = ["sweep", "--env-config", SHORT_JSON, "--episodes", "1", "--offsets", "0", "--no-intention-switch"]
    assert main([*tiny, "--out", str(out), "--quiet", "--overwrite"]) == 0
    result = json.loads((out / "sweep.json").read_text())
    assert [r["setting"] for r in result["settings"]] == ["offset 0"] and len(result["episodes"]) == 1


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--policy", "nope"], "unknown policy 'nope'"),
        (["--policy", "missing.zip"], "unknown policy 'missing.zip'"),
        (["--offsets"], "offsets is empty"),
        (["--offsets", "0", "0"], "distinct"),
        (["--offsets", "9"], "in [-6, 6]"),
        (["--episodes", "0"], "episodes must be an integer >= 1"),
        (["--env", "highway-v0"], "needs a TAE-Stress env"),
        (["--env-config", "{bad"], "not valid JSON"),
        (["--env-config", '{"no_such_key": 1}'], "no_such_key"),
        (["--switch-affected", "x"], "--switch-affected"),
        (["--workers", "0"], "workers must be an integer >= 1"),
        (["--address", "auto"], "--address is for --backend ray"),
    ],
)
def test_bad_input_is_a_clear_error(tmp_path, capsys, args, message):
    assert main(["sweep", *args, "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "x" / "sweep.jsonl").exists()


def test_surrogate_safety_columns_of_known_records():
    from benchmarks.sweep_report import csv_text, markdown_table
    from benchmarks.sweep_statistics import summarize

    config = SweepConfig(env_config=SHORT, episodes=10, offsets=(0.0, 1.0), intention_switch=False)

    def recs(conflicts: int, hard: int, pets: list) -> list[dict]:
        return [
            {
                "collision": False,
                "at_fault": False,
                "risky": False,
                "min_ttc": "inf",
                "ego_mean_speed_mps": 20.0,
                "mean_time_headway": None,
                "background_collisions": 0,
                "conflict": i < conflicts,
                "min_time_headway": "inf" if i == 9 else 0.2 * (i + 1),
                "max_drac": 0.5 * i,
                "hard_braking_events": 2 if i < hard else 0,
                "pet_s": pets if i == 0 else [],
                "cut_ins": len(pets) + 1 if i == 0 else 0,
            }
            for i in range(10)
        ]

    records = {"offset 0": recs(2, 0, []), "offset +1": recs(7, 3, [0.5, 1.0, 2.0, 4.0])}
    rows = {r["setting"]: r for r in summarize(config, records)}
    bold, base = rows["offset +1"], rows["offset 0"]
    assert bold["conflict_rate"] == 0.7 and bold["conflict_episodes"] == 7
    lo, hi = bold["conflict_rate_ci95"]
    assert lo < 0.7 < hi
    assert bold["conflict_abs_change"] == pytest.approx(0.5)
    lo, hi = bold["conflict_abs_change_ci95"]
    assert 0.0 < lo <= 0.5 <= hi  # paired: offset 0's conflicts are among +1's
    assert base["conflict_abs_change_ci95"] == [0.0, 0.0]
    assert bold["min_time_headway_q50_s"] == pytest.approx(1.0)  # the 5th of 0.2 .. 1.8, inf
    assert bold["max_drac_q50_mps2"] == pytest.approx(2.0)  # the 5th of 0, 0.5 .. 4.5
    assert bold["hard_braking_rate"] == 0.3 and bold["hard_braking_events_mean"] == 0.6
    assert bold["pet_samples"] == 4 and bold["pet_q10_s"] == 0.5 and bold["pet_q50_s"] == 1.0
    assert bold["cut_ins_mean"] == 0.5
    assert base["pet_samples"] == 0 and base["pet_q50_s"] is None
    table = markdown_table(list(rows.values()))
    assert "| 70.0% [" in table and "| 0.50 / 1.00 (4) |" in table and "| n/a (0) |" in table
    assert "pet_q50_s" in csv_text(list(rows.values())).splitlines()[0]
    old = {k: [{f: v for f, v in r.items() if f != "conflict"} for r in rs] for k, rs in records.items()}
    assert all(r["conflict_rate"] is None for r in summarize(config, old))  # records written before the measures


def test_changes_against_offset_0_and_their_intervals():
    from benchmarks.sweep_report import csv_text, markdown_table
    from benchmarks.sweep_statistics import summarize

    config = SweepConfig(env_config=SHORT, episodes=20, offsets=(-1.0, 0.0, 1.0))

    def recs(collisions: int, risky: int) -> list[dict]:
        return [
            {
                "collision": i < collisions,
                "at_fault": i < collisions // 2,
                "risky": i < risky,
                "min_ttc": float("inf") if i % 4 == 0 else "inf" if i % 4 == 1 else 1.0 + i,
                "ego_mean_speed_mps": 20.0,
                "mean_time_headway": None,
                "background_collisions": 0,
            }
            for i in range(20)
        ]

    records = {"offset -1": recs(0, 0), "offset 0": recs(4, 0), "offset +1": recs(8, 6), "intention switch": recs(2, 3)}
    rows = {r["setting"]: r for r in summarize(config, records)}
    bold = rows["offset +1"]
    assert bold["collision_rate"] == 0.4 and bold["collision_abs_change"] == pytest.approx(0.2)
    assert bold["collision_rel_change"] == pytest.approx(1.0)
    lo, hi = bold["collision_rel_change_ci95"]
    assert 0.0 <= lo <= 1.0 <= hi  # paired: the +1 collisions include offset 0's, so the change is never negative
    assert bold["risky_rel_change"] is None and bold["risky_rel_change_ci95"] is None  # p0 = 0
    assert bold["risky_abs_change"] == pytest.approx(0.3)
    assert rows["offset -1"]["collision_rel_change"] == pytest.approx(-1.0)
    assert rows["offset 0"]["collision_abs_change_ci95"] == [0.0, 0.0]
    assert rows["offset 0"]["min_ttc_q50_s"] == 20.0  # half the episodes never closed in: the 10th of 20 is 20 s
    assert rows["offset 0"]["min_ttc_q50_s_ci95"][1] == float("inf")
    text = json.dumps(list(rows.values()))
    assert json.dumps(summarize(config, records)) == text and "NaN" not in text  # seeded bootstrap
    table = markdown_table(list(rows.values()))
    assert "| offset +1 | 20 | 40.0% [" in table and "+100% [" in table and "| n/a |" in table and "inf" in table
    lines = table.splitlines()
    assert lines[0].endswith("| background collisions |")
    assert {line.count("|") for line in lines} == {lines[0].count("|")}  # every row has every column
    assert "n/a" in csv_text(list(rows.values()))
