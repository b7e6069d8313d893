"""The ``tae-stress demo`` episode with its video, and the throughput benchmark at tiny settings."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from tae_env.cli import main
from tae_env.demo import behavior_spec, metrics_table, run_demo, summarize_behaviors


def test_demo_writes_gif_with_visible_first_frame(tmp_path, capsys):
    from PIL import Image

    video = tmp_path / "clips" / "demo.gif"
    argv = ["demo", "--vehicles", "5", "--duration", "2", "--seed", "1", "--show-plans", "--video", str(video)]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "| metric | value |" in out and "| collision |" in out and "per controller" in out
    assert "time_headway_hist" not in out and "'behaviors'" not in out
    assert video.stat().st_size > 0
    assert not [p for p in video.parent.iterdir() if p != video]  # no temporary file left
    with Image.open(video) as gif:
        assert gif.n_frames == 3  # the reset frame and one per step (1 Hz policy, 2 s)
        gif.seek(0)
        first = np.asarray(gif.convert("RGB"))
    assert first.ndim == 3 and first.max() > 0 and first.std() > 0


def test_demo_sweep_with_keep_ego_returns_metrics():
    spec = behavior_spec("sweep", offset=1.0, intention="keep", affected="2")
    result = run_demo(behavior=spec, ego="keep", vehicles=5, duration=2.0, seed=0)
    assert result["steps"] == 2 and result["video"] is None
    assert result["metrics"]["vehicles_spawned"] == 5
    summary = result["behavior_summary"]
    assert sum(summary["controllers"].values()) == 5
    assert summary["programs"].get("sweep", 0) <= 2
    assert "behaviors" not in metrics_table(result["metrics"])


def test_demo_random_ego_on_merge_road():
    result = run_demo(env_id="TAE-Stress-Merge-v0", ego="random", vehicles=3, duration=2.0, seed=3)
    assert 1 <= result["steps"] <= 2 and "collision" in result["metrics"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["demo", "--video", "out.avi"], "unsupported extension '.avi'; use .gif or .mp4"),
        (["demo", "--env", "highway-v9"], "unknown env id 'highway-v9'"),
        (["demo", "--vehicles", "-1"], "--vehicles -1: expected an integer >= 0"),
        (["demo", "--offset", "1"], "--offset and --intention apply to --behavior sweep only"),
        (["demo", "--affected", "-2"], "expected 'all' or an integer k >= 0"),
        (["demo", "--behavior", "fixed"], "--behavior fixed needs --values"),
    ],
)
def test_demo_bad_input_is_a_clear_error(argv, message, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("tae-stress: error: ") and message in err
    assert not list(tmp_path.iterdir())


@pytest.mark.skipif(importlib.util.find_spec("imageio") is not None, reason="imageio is installed")
def test_mp4_without_imageio_says_what_to_install(tmp_path, capsys):
    assert main(["demo", "--video", str(tmp_path / "out.mp4")]) == 2
    assert "pip install imageio[ffmpeg]" in capsys.readouterr().err


def test_demo_fixed_values_from_json(tmp_path):
    values = tmp_path / "values.json"
    values.write_text('[{"aggressiveness": 2.0, "intention": "keep"}, {"headway_s": 3.0, "intention": "keep"}]')
    assert main(["demo", "--behavior", "fixed", "--values", str(values), "--vehicles", "3", "--duration", "1"]) == 0


def test_summarize_behaviors_counts_and_range():
    behaviors = [
        {
            "id": 1,
            "controller": "tae",
            "program": "sample",
            "aggressiveness": -1.0,
            "headway_s": 3.0,
            "intention": "keep",
        },
        {
            "id": 2,
            "controller": "tae",
            "program": "sample",
            "aggressiveness": 2.0,
            "headway_s": 1.0,
            "intention": "left",
        },
        {
            "id": 3,
            "controller": "tae",
            "program": "sample",
            "aggressiveness": 0.5,
            "headway_s": 2.0,
            "intention": "keep",
        },
        {"id": 4, "controller": "idm"},
    ]
    summary = summarize_behaviors(behaviors)
    assert summary["controllers"] == {"idm": 1, "tae": 3}
    assert summary["intentions"] == {"keep": 2, "left": 1}
    assert summary["aggressiveness"] == {"min": -1.0, "median": 0.5, "max": 2.0}


def test_throughput_benchmark_tiny_run():
    from benchmarks.throughput import markdown_table, measure_throughput

    result = measure_throughput(seconds=0.5, rounds=1, counts=[5], seed=0, log=None)
    assert set(result) >= {"settings", "notes", "runs", "targets"}
    envs = {(r["env"], r["vehicles"]) for r in result["runs"]}
    assert envs == {("TAE-Stress-v1", 5), ("highway-v0", 5), ("highway-fast-v0", 20)}
    for run in result["runs"]:
        assert len(run["steps_per_s_rounds"]) == 1 and run["steps_per_s_median"] > 0 and run["steps"] > 0
    tae = next(r for r in result["runs"] if r["env"] == "TAE-Stress-v1")
    assert tae["ratio_to_highway_v0"] > 0 and tae["ratio_to_highway_fast_v0"] is None
    assert all(t["pass"] is None for t in result["targets"])  # 20 and 50 vehicles were not measured
    table = markdown_table(result)
    assert "| TAE-Stress-v1 | 5 |" in table and "every vehicle pair" in table


def test_throughput_rejects_bad_settings():
    from benchmarks.throughput import measure_throughput

    with pytest.raises(ValueError, match="--rounds"):
        measure_throughput(seconds=0.5, rounds=0, counts=[5], log=None)
    with pytest.raises(ValueError, match="--counts"):
        measure_throughput(seconds=0.5, rounds=1, counts=[-3], log=None)


def test_bench_throughput_cli_writes_json_with_its_command(tmp_path, capsys):
    import json

    out = tmp_path / "throughput.json"
    argv = ["bench", "throughput", "--seconds", "0.3", "--rounds", "1", "--counts", "3", "--json", str(out)]
    assert main(argv) == 0
    result = json.loads(out.read_text())
    assert result["benchmark"] == "throughput" and result["command"].startswith("tae-stress bench throughput ")
    assert result["settings"]["counts"] == [3] and all(r["steps_per_s_median"] > 0 for r in result["runs"])
    assert "| highway-fast-v0 | 20 |" in capsys.readouterr().out


def test_closed_loop_benchmark_drives_traffic_with_the_given_checkpoint(tmp_path):
    import json

    from agents.rollouts import cached_envs
    from benchmarks import closed_loop
    from generators.checkpoint import load_checkpoint, save_checkpoint
    from generators.dataset import file_sha256
    from generators.model_store import default_checkpoint_path

    model, meta = load_checkpoint(default_checkpoint_path())
    older = save_checkpoint(model, tmp_path / "relabelled.safetensors", {**meta, "package_version": "0.0.1"})
    out = tmp_path / "realism.json"
    argv = ["realism", "--episodes", "1", "--workers", "1", "--checkpoint", str(older), "--json", str(out)]
    argv += ["--env-config", '{"vehicles_count": 12}']
    assert closed_loop.main(argv) == 0
    result = json.loads(out.read_text())
    assert result["checkpoint"] == {"path": str(older), "sha256": file_sha256(older)}
    env = cached_envs()[-1]
    assert env.model_metadata["package_version"] == "0.0.1"  # the env really loaded that file
    assert env.config["vehicles_count"] == 12  # and the --env-config
    assert result["episodes"] == 1 and 0.0 < result["tae_control_share"] <= 1.0
    rates = result["lane_change_rates"]
    assert rates["tae_vehicle_km"] > 0 and rates["done_per_vehicle_km"] >= 0
    # a checkpoint given in --env-config is the one the result names too
    argv = ["realism", "--episodes", "1", "--workers", "1", "--json", str(out)]
    argv += ["--env-config", json.dumps({"vehicles_count": 12, "checkpoint": str(older)})]
    assert closed_loop.main(argv) == 0
    assert json.loads(out.read_text())["checkpoint"] == {"path": str(older), "sha256": file_sha256(older)}
    with pytest.raises(SystemExit):
        closed_loop.main([*argv, "--checkpoint", str(default_checkpoint_path())])


def test_closed_loop_lane_change_rates_count_the_decisions_overrides():
    from benchmarks.closed_loop import lane_change_rates

    def episode(done, started, rejected, aborts):
        return {
            "tae_vehicle_km": 10.0,
            "tae_designated_steps": 600,  # 60 s at 10 Hz
            "simulation_hz": 10,
            "lane_changes_done": done,
            "decision_lane_changes": started,
            "decision_safety_rejections": rejected,
            "decision_aborts": aborts,
        }

    rates = lane_change_rates([episode(2, 3, 1, 0), episode(1, 3, 3, 1)])
    assert rates["done_per_vehicle_km"] == pytest.approx(3 / 20) and rates["tae_vehicle_minutes"] == pytest.approx(2)
    assert rates["decision_started_per_vehicle_km"] == pytest.approx(6 / 20)
    assert rates["decision_safety_rejections"] == 4 and rates["decision_aborts"] == 1
    assert rates["decision_safety_rejected_share"] == pytest.approx(4 / 10)
    assert lane_change_rates([episode(0, 0, 0, 0)])["decision_safety_rejected_share"] is None


def test_closed_loop_summaries_of_speed_headway_and_ngsim(tmp_path):
    """The stability, warm-up headway and NGSIM summaries of ``benchmarks.closed_loop`` on hand-made episodes."""
    import numpy as np

    from benchmarks import closed_loop

    bins = np.linspace(0.0, 6.0, 61)
    counts = np.zeros(60, dtype=int)
    counts[[14, 15]] = [30, 10]  # realized headways in [1.4, 1.5) and [1.5, 1.6) s
    speeds = [[20.0] * 11 + [19.0] * 29, [22.0] * 11 + [21.0] * 29]  # 40 s, mean per second
    eps = [
        {
            "tae_designated_steps": 1000,
            "tae_slow_share": share,
            "tae_mean_speed_by_second": sp,
            "headway_counts_after_warm_up": counts.tolist(),
            "headway_bins_s": bins.tolist(),
            "commanded_headways_s": [1.4, 1.5, 1.6],
        }
        for share, sp in zip((0.01, 0.03), speeds, strict=True)
    ]
    stab = closed_loop.speed_stability(eps)
    assert stab["slow_vehicle_step_share"] == pytest.approx(0.02)
    assert stab["mean_speed_at_warm_up_mps"] == pytest.approx(21.0) and stab["end_s"] == 40
    assert stab["end_over_warm_up"] == pytest.approx(20.0 / 21.0)
    hw = closed_loop.warm_headway_medians(eps)
    assert hw["commanded_median_headway_s"] == pytest.approx(1.5)
    assert hw["realized_median_headway_after_warm_up_s"] == pytest.approx(1.45)  # the bin holding the median
    assert hw["realized_over_commanded_median"] == pytest.approx(1.45 / 1.5)
    ngsim = tmp_path / "df.csv"
    ngsim.write_text("time_headway\n" + "\n".join(["1.45"] * 30 + ["1.55"] * 10 + ["9.0"]) + "\n")
    same = closed_loop.ngsim_comparison(str(ngsim), bins, counts.astype(float))
    assert same["kl_realized_vs_ngsim"] == pytest.approx(0.0, abs=1e-9) and same["ngsim"]["headways_in_bins"] == 40
    shifted = np.roll(counts, 10).astype(float)
    assert closed_loop.ngsim_comparison(str(ngsim), bins, shifted)["kl_realized_vs_ngsim"] > 1.0
    # the label binning: NGSIM's 0.5-99.5 % range, a realized tail beyond it counted in the end bin
    wide = np.linspace(1.0, 3.0, 2001)
    ngsim.write_text("time_headway\n" + "\n".join(f"{h:.4f}" for h in wide) + "\n")
    fine = np.arange(0.0, 6.05, 0.1)
    base = np.histogram(wide, fine)[0].astype(float)
    tailed = base.copy()
    tailed[50] = 0.05 * base.sum()  # 5 % of the samples at 5.0-5.1 s, where NGSIM has none
    match = closed_loop.ngsim_comparison(str(ngsim), fine, base)
    assert match["kl_realized_vs_ngsim_label_range"] < 0.01 and match["label_range_s"] == pytest.approx([1.0, 3.0])
    tail = closed_loop.ngsim_comparison(str(ngsim), fine, tailed)
    assert tail["share_above_ngsim_q995"]["realized"] == pytest.approx(0.05 / 1.05, rel=1e-2)
    assert 0.0 < tail["kl_realized_vs_ngsim_label_range"] < tail["kl_realized_vs_ngsim"]


def test_results_written_by_benchmarks_carry_their_provenance():
    from benchmarks.report import header, provenance

    result = {**header("closed_loop", ["realism"]), "checkpoint": {"path": "x", "sha256": "ab"}}
    block = provenance(result)
    assert block["command"] == "python -m benchmarks.closed_loop realism" and block["checkpoint_sha256"] == "ab"
    assert block["package_version"] and block["date"] and set(block["basis"]) == set(block) - {"basis"}
    assert provenance({"command": "c"}) is None


def test_closed_loop_benchmark_names_a_missing_checkpoint(tmp_path, capsys):
    from benchmarks import closed_loop

    with pytest.raises(SystemExit):
        closed_loop.main(["sweep", "--episodes", "1", "--checkpoint", str(tmp_path / "none.safetensors")])
    assert "none.safetensors: no such file" in capsys.readouterr().err


def test_closed_loop_accepted_gaps_pool_the_episodes_and_skip_empty_sides():
    from benchmarks.closed_loop import decision_accepted_gaps

    eps = [
        {"decision_accepted_gaps_m": {"front": [1.0, None, 3.0], "rear": []}},
        {"decision_accepted_gaps_m": {"front": [2.0], "rear": [5.0]}},
    ]
    gaps = decision_accepted_gaps(eps)
    assert gaps["front"] == pytest.approx({"count": 3, "q10": 1.2, "q50": 2.0, "q90": 2.8})
    assert gaps["rear"] == {"count": 1, "q10": 5.0, "q50": 5.0, "q90": 5.0}
    assert decision_accepted_gaps(eps[:1])["rear"] == {"count": 0, "q10": None, "q50": None, "q90": None}
