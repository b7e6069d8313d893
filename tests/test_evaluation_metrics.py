"""Intention metrics and baselines on hand-made inputs, the knob-authority geometry, and their place in
``eval-generator``."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from generators import dataset as ds
from generators.checkpoint import save_checkpoint
from generators.evaluation import evaluate, markdown_table
from generators.intention_metrics import (
    classification_report,
    fit_lateral_threshold,
    intention_baselines,
    lateral_prediction,
    leftward_velocity,
)
from generators.knob_authority import SWEEP_OFFSETS, accepted_gaps, knob_authority, required_acceleration
from generators.tae import TAE, TAEConfig
from generators.training import TAETrainer, TrainConfig, _to_tensors, prior_from_labels
from generators.windows import cut_windows
from tae_env.cli import main

SMALL = dict(feature_dim=32, actor_channels=16, lane_dim=16, decoder_hidden=32)


def test_classification_report_on_known_counts():
    label = np.array([0, 0, 0, 0, 1, 1, 2, 2, -1])
    pred = np.array([0, 0, 0, 1, 1, 0, 2, 0, 2])  # the last window is unlabelled and left out
    r = classification_report(pred, label)
    assert r["windows"] == 8
    assert r["accuracy"] == pytest.approx(5 / 8)
    assert r["recall"] == pytest.approx({"keep": 0.75, "left": 0.5, "right": 0.5})
    assert r["balanced_accuracy"] == pytest.approx((0.75 + 0.5 + 0.5) / 3)
    assert r["precision"] == pytest.approx({"keep": 3 / 5, "left": 1 / 2, "right": 1.0})
    assert r["confusion_matrix"] == [[3, 1, 0], [1, 1, 0], [1, 0, 1]]
    assert r["support"] == {"keep": 4, "left": 2, "right": 2}


def test_majority_class_has_a_third_balanced_accuracy_and_absent_classes_are_none():
    label = np.array([0] * 90 + [1] * 6 + [2] * 4)
    r = classification_report(np.zeros_like(label), label)
    assert r["accuracy"] == pytest.approx(0.9) and r["balanced_accuracy"] == pytest.approx(1 / 3)
    assert r["recall"] == {"keep": 1.0, "left": 0.0, "right": 0.0}
    assert r["precision"] == {"keep": pytest.approx(0.9), "left": None, "right": None}
    only_keep = classification_report(np.array([0, 1]), np.array([0, 0]))
    assert only_keep["recall"]["left"] is None and only_keep["balanced_accuracy"] == pytest.approx(0.5)
    empty = classification_report(np.array([0]), np.array([-1]))
    assert empty["windows"] == 0 and empty["balanced_accuracy"] is None


def _straight_windows(v_left: list[float], direction=(1.0, 0.0)) -> dict[str, torch.Tensor]:
    """Windows on one straight lane with ``direction``, each target moving along it at 20 m/s and to its left at
    v_left (m/s) over the whole history."""
    d = torch.tensor(direction)
    left = torch.tensor([d[1], -d[0]])  # y grows to the right of travel
    t = (torch.arange(20, dtype=torch.float32) - 19) * 0.1
    n = len(v_left)
    pos = 20.0 * t.view(1, -1, 1) * d + torch.tensor(v_left).view(-1, 1, 1) * t.view(1, -1, 1) * left
    hist = torch.zeros(n, 20, 5)
    hist[..., :2] = pos
    nodes = torch.zeros(n, 64, 5)
    nodes[:, :, :2] = torch.arange(64, dtype=torch.float32).view(1, -1, 1) * 10.0 * d
    nodes[:, :, 2:4] = d
    nodes[:, :, 4] = 4.0
    return {
        "target_hist": hist,
        "lane_nodes": nodes,
        "lane_mask": torch.ones(n, 64, dtype=torch.bool),
        "lane_rel": torch.full((n, 64, 4), -1, dtype=torch.int16),
    }


@pytest.mark.parametrize("direction", [(1.0, 0.0), (0.0, 1.0), (0.6, -0.8)])
def test_lateral_velocity_baseline_reads_left_as_the_lane_normal_to_the_left(direction):
    data = _straight_windows([0.5, -0.5, 0.05, 0.0], direction)
    v = leftward_velocity(data)
    np.testing.assert_allclose(v, [0.5, -0.5, 0.05, 0.0], atol=1e-4)
    assert lateral_prediction(v, 0.3).tolist() == [1, 2, 0, 0]
    # the smallest threshold that keeps the slowly wandering window "keep" while catching both lane changes
    assert fit_lateral_threshold(v, np.array([1, 2, 0, 0])) == pytest.approx(0.06)


def test_left_labels_of_the_window_cutter_move_left_for_the_baseline(scene):
    w = cut_windows(scene, 0)
    data = {k: torch.from_numpy(v) for k, v in w.items()}
    left = np.flatnonzero(w["intention_label"] == 1)
    assert left.size  # vehicle 2 changes to lane 0 (left) in the constructed scene
    v = leftward_velocity(data)
    moving = left[w["present_frame"][left] > 40]  # its lateral ramp starts at frame 40
    assert moving.size and bool((v[moving] > 0.5).all())
    assert bool((lateral_prediction(v[moving], 0.3) == 1).all())


def test_baselines_fit_the_threshold_on_the_fit_split_only():
    fit = {**_straight_windows([0.5, -0.5, 0.05]), "intention_label": torch.tensor([1, 2, 0])}
    rep = {**_straight_windows([0.04, 0.2, -0.5]), "intention_label": torch.tensor([0, 1, 2])}
    out = intention_baselines(rep, fit, "train")
    lat = out["lateral_velocity"]
    assert lat["threshold_mps"] == pytest.approx(0.06) and lat["threshold_fitted_on_split"] == "train"
    assert lat["recall"] == {"keep": 1.0, "left": 1.0, "right": 1.0}
    assert out["majority_class"]["balanced_accuracy"] == pytest.approx(1 / 3)
    assert "lateral_velocity" not in intention_baselines(rep, None, None)


def test_required_acceleration_reaches_the_headway():
    gap, lead, v, tau, t = (
        torch.tensor([30.0, 40.0, 10.0]),
        torch.tensor([20.0, 20.0, 15.0]),
        torch.tensor([20.0, 20.0, 20.0]),
        torch.tensor([1.5, 1.5, 1.0]),
        3.0,
    )
    a = required_acceleration(gap, lead, v, tau, t)
    assert float(a[0]) == pytest.approx(0.0) and float(a[1]) == pytest.approx(10 / 9)
    end_gap = gap + lead * t - (v * t + 0.5 * a * t * t)
    torch.testing.assert_close(end_gap, tau * (v + a * t))


def test_accepted_gaps_take_the_nearest_neighbours_of_the_target_lane():
    # neighbours relative to the target: left lane ahead / behind, same lane ahead, right lane ahead, absent
    pos = torch.tensor([[20.0, -4.0], [-12.0, -4.5], [10.0, 0.0], [8.0, 4.0], [3.0, -4.0]])
    hist = torch.zeros(2, 5, 20, 5)
    hist[:, :, -1, :2] = pos
    mask = torch.ones(2, 5, 20, dtype=torch.bool)
    mask[:, 4] = False
    batch = {
        "nbr_hist": hist,
        "nbr_mask": mask,
        "nbr_size": torch.full((2, 5, 2), 5.0),
        "target_size": torch.full((2, 2), 5.0),
    }
    frame = {
        "centre": torch.zeros(2, 2),
        "direction": torch.tensor([[1.0, 0.0]] * 2),
        "left": torch.tensor([[0.0, -1.0]] * 2),
        "width": torch.full((2,), 4.0),
    }
    gaps = accepted_gaps(batch, frame, torch.tensor([1.0, -1.0]))
    assert gaps["front"].tolist() == [15.0, 3.0]
    assert float(gaps["rear"][0]) == 7.0 and math.isnan(float(gaps["rear"][1]))


@pytest.fixture(scope="module")
def tiny_models(tiny_dataset):
    root, _ = tiny_dataset
    arrays = ds.load_split(root, "train")
    prior = prior_from_labels(arrays["headway_label"], arrays["intention_label"])
    models = {}
    for name, variant in (("tae", "tae"), ("vanilla_aae", "vanilla")):
        model = TAE(TAEConfig(variant=variant, **SMALL, **prior))
        trainer = TAETrainer(model, TrainConfig(seed=0, batch_size=16))
        batch = {k: torch.from_numpy(v[:16]) for k, v in arrays.items()}
        for _ in range(2):
            trainer.step(batch)
        models[name] = model.eval()
    return models


def test_knob_authority_shape_and_commanded_headway(tiny_dataset, tiny_models):
    root, _ = tiny_dataset
    data = _to_tensors(ds.load_split(root, "val"))
    knob = knob_authority(tiny_models["tae"], data, seed=1, max_windows=150)
    assert knob["offsets_sigma"] == list(SWEEP_OFFSETS) and knob["windows"] == min(150, len(data["target_fut"]))
    rows = knob["per_offset"]
    assert [r["offset_sigma"] for r in rows] == list(SWEEP_OFFSETS)
    for r in rows:
        h = r["headway"]
        assert set(h) >= {"median_commanded_s", "median_realized_s", "share_within_tolerance", "reachable_windows"}
        assert h["reachable_windows"] <= h["windows_with_leader"]
        assert 0.0 <= r["p_lane_change"] <= 1.0 and 0.0 <= r["decoded_lane_change_share"] <= 1.0
        assert r["p_lane_change"] == pytest.approx(r["p_left"] + r["p_right"])
        assert r["decoded_lane_change_share"] == pytest.approx(r["decoded_left_share"] + r["decoded_right_share"])
        for side in ("accepted_gap_front_m", "accepted_gap_rear_m"):
            assert set(r[side]) == {"count", "q10", "q50", "q90"} and r[side]["count"] <= r["decoded_lane_changes"]
    if rows[0]["headway"]["windows_with_leader"]:
        commanded = [r["headway"]["median_commanded_all_leaders_s"] for r in rows]
        assert all(a > b for a, b in zip(commanded, commanded[1:], strict=False))  # more aggressive = shorter
    again = knob_authority(tiny_models["tae"], data, seed=1, max_windows=150)
    assert json.dumps(again, sort_keys=True) == json.dumps(knob, sort_keys=True)  # seeded


def test_knob_authority_reports_the_lane_change_decision_and_the_comparison_reads_it(tiny_dataset, tiny_models):
    from generators.knob_authority import population_comparison
    from generators.lane_change_decision import LaneChangeDecision

    decision = LaneChangeDecision(
        b_left=-1.0, b_right=-1.5, b_u=-0.8, b_dv=0.3, c_f0=3.0, c_f1=0.4, ln_s_f=-0.7, c_r0=2.5, c_r1=0.3,
        c_r2=0.1, ln_s_r=-0.7,
    )  # fmt: skip
    root, _ = tiny_dataset
    data = _to_tensors(ds.load_split(root, "val"))
    knob = knob_authority(tiny_models["tae"], data, max_windows=150, decision=decision)
    rows = knob["per_offset"]
    p = [r["decision"]["p_lane_change"] for r in rows]
    assert len(p) == len(SWEEP_OFFSETS) and all(b > a for a, b in zip(p, p[1:], strict=False))

    def gaps(median: float) -> dict:
        return {"gap_front_m_q10_50_90": [5, median, 80], "gap_rear_m_q10_50_90": [5, median, 80]}

    maneuvers = {
        "by_scenario": {
            "highway": {
                "bands": {
                    "(-1,0]": {"lane_changes_per_vkm": 0.1, "lane_changes": 20, **gaps(40.0)},
                    "(0,1]": {"lane_changes_per_vkm": 0.2, "lane_changes": 20, **gaps(30.0)},
                }
            }
        }
    }
    cmp = population_comparison(knob, maneuvers)
    assert cmp["source"] == "decision"
    at = {e["offset_sigma"]: e for e in cmp["per_offset"]}
    base = next(r for r in rows if r["offset_sigma"] == 1.0)["decision"]["p_lane_change"] / p[SWEEP_OFFSETS.index(0.0)]
    assert at[1.0]["model_lane_change_ratio"] == pytest.approx(base)
    assert at[1.0]["population_lane_change_ratio"] == pytest.approx(2.0)


def test_evaluate_reports_intention_baselines_and_knob_authority(tmp_path, tiny_dataset, tiny_models, capsys):
    root, _ = tiny_dataset
    result = evaluate(
        tiny_models,
        ds.load_split(root, "val"),
        max_windows=120,
        diversity_windows=20,
        baseline_fit=ds.load_split(root, "train"),
        baseline_fit_split="train",
        knob_windows=60,
    )
    tae = result["tae"]
    assert set(tae["intention_recall"]) == {"keep", "left", "right"}
    assert len(tae["intention_confusion_matrix"]) == 3
    assert "knob_authority" in tae and "knob_authority" not in result["vanilla_aae"]
    base = result["intention_baselines"]
    assert base["lateral_velocity"]["threshold_fitted_on_split"] == "train"
    assert base["majority_class"]["recall"]["keep"] in (1.0, None)
    table = markdown_table(result)
    assert "majority class (keep)" in table and "lateral velocity" in table and "| tae: offset (sigma) |" in table
    ckpt = save_checkpoint(tiny_models["tae"], tmp_path / "tae.safetensors")
    out = tmp_path / "eval.json"
    args = ["eval-generator", "--data", str(root), "--ckpt", str(ckpt), "--max-windows", "60", "--json", str(out)]
    assert main(args) == 0
    saved = json.loads(out.read_text())
    assert saved["split"] == "val" and saved["intention_baselines"]["lateral_velocity"]["threshold_fitted_on_split"]
    assert saved["tae"]["knob_authority"]["per_offset"][0]["offset_sigma"] == -3.0
    capsys.readouterr()
    assert main([*args[:-2], "--split", "val", "--baseline-split", "val"]) == 2
    assert "--baseline-split val is the reported split" in capsys.readouterr().err


def _band(rate: float, changes: int, front: float, rear: float) -> dict:
    return {
        "lane_changes_per_vkm": rate,
        "lane_changes": changes,
        "gap_front_m_q10_50_90": [0.0, front, 0.0],
        "gap_rear_m_q10_50_90": [0.0, rear, 0.0],
    }


def test_population_trends_recover_a_log_linear_rate_and_a_gap_slope():
    from generators.knob_authority import BAND_CENTRES, population_comparison, population_trends

    b = 0.6
    bands = {
        k: _band(0.2 * np.exp(b * a), 50, front=40.0 - 5.0 * a, rear=30.0 - 2.0 * a) for k, a in BAND_CENTRES.items()
    }
    maneuvers = {"by_scenario": {"highway": {"bands": bands}}}
    trends = population_trends(maneuvers)
    assert trends["lane_change_log_rate_per_sigma"] == pytest.approx(b)
    assert trends["gap_front_median_m_per_sigma"] == pytest.approx(-5.0)
    assert trends["gap_rear_median_m_per_sigma"] == pytest.approx(-2.0)
    gaps = {"count": 9, "q10": 1.0, "q50": 20.0, "q90": 30.0}

    def row(s: float, p: float) -> dict:
        return {"offset_sigma": s, "p_lane_change": p, "accepted_gap_front_m": gaps, "accepted_gap_rear_m": gaps}

    knob = {"per_offset": [row(0.0, 0.1), row(1.0, 0.1 * np.exp(b) * 1.1), row(1.5, 0.1 * np.exp(1.5 * b) * 1.3)]}
    rows = {r["offset_sigma"]: r for r in population_comparison(knob, maneuvers)["per_offset"]}
    assert rows[0.0]["within_tolerance"] and rows[1.0]["within_tolerance"] and not rows[1.5]["within_tolerance"]
    assert rows[1.0]["population_lane_change_ratio"] == pytest.approx(np.exp(b))
    assert rows[1.5]["population_gap_front_median_change_m"] == pytest.approx(-7.5)
    assert rows[1.5]["model_gap_front_median_change_m"] == 0.0
    assert population_trends({"by_scenario": {}}) is None
