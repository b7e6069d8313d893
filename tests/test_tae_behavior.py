"""Physical meaning of TAE's knobs, the closed-loop scene path, and the evaluation on tiny data."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from generators import dataset as ds
from generators.car_following import car_following_rollout
from generators.checkpoint import save_checkpoint
from generators.evaluation import evaluate, markdown_table
from generators.tae import TAE, TAEConfig, scene_context
from generators.tae_features import leader_state
from generators.training import TAETrainer, TrainConfig, prior_from_labels
from generators.windows import WindowConfig, cut_windows
from tae_env.cli import main
from tests.conftest import make_scene

SMALL = dict(feature_dim=32, actor_channels=16, lane_dim=16, decoder_hidden=32)


def test_car_following_steady_state_has_the_latent_headway():
    v = torch.full((3,), 20.0)
    tau = torch.tensor([1.0, 2.0, 3.0])
    x = car_following_rollout(v, v * tau, v, tau, torch.full((3,), 30.0), torch.full((3,), 2.0), steps=30)
    torch.testing.assert_close(x[:, -1], torch.full((3,), 60.0), rtol=1e-4, atol=1e-3)


def test_shorter_headway_never_gives_less_progress():
    rng = np.random.default_rng(0)
    n = 200
    v = torch.tensor(rng.uniform(5, 30, n), dtype=torch.float32)
    gap = torch.tensor(rng.uniform(8, 120, n), dtype=torch.float32)
    lead = torch.tensor(rng.uniform(0, 30, n), dtype=torch.float32)
    vd = v + torch.tensor(rng.uniform(-3, 5, n), dtype=torch.float32)
    relax = torch.tensor(rng.uniform(0.5, 5, n), dtype=torch.float32)
    ends = [car_following_rollout(v, gap, lead, torch.full((n,), t), vd, relax, 30)[:, -1] for t in (0.8, 1.5, 3, 5)]
    for a, b in zip(ends, ends[1:], strict=False):
        assert bool((a >= b - 1e-4).all())


def test_braking_relaxation_caps_only_slowing_down_and_both_rollout_paths_agree():
    rng = np.random.default_rng(3)
    n = 300
    v = torch.tensor(rng.uniform(5, 30, n))
    gap = torch.tensor(rng.uniform(8, 120, n))
    lead = torch.tensor(rng.uniform(0, 30, n))
    tau = torch.tensor(rng.uniform(0.6, 4, n))
    vd = v + torch.tensor(rng.uniform(-3, 5, n))
    relax = torch.tensor(rng.uniform(0.5, 5, n))
    ends = {}
    for brake in (0.0, 0.6):
        fast = car_following_rollout(v, gap, lead, tau, vd, relax, 30, braking_relax_s=brake, rollout="numba")
        trained = relax.clone().requires_grad_(True)  # the torch rollout, with gradients
        slow = car_following_rollout(v, gap, lead, tau, vd, trained, 30, braking_relax_s=brake)
        torch.testing.assert_close(fast, slow.detach(), rtol=1e-6, atol=1e-6)
        ends[brake] = fast[:, -1]
    speeding_up = torch.minimum(vd, gap.clamp(min=7.0) / tau) > v + 1.0  # and the leader is far: never brakes
    far = gap > 3 * tau * v
    same = speeding_up & far
    assert bool(same.any()) and torch.equal(ends[0.0][same], ends[0.6][same])
    slowing = (torch.minimum(vd, gap.clamp(min=7.0) / tau) < v - 1.0) & (relax > 1.0)
    assert bool(slowing.any()) and bool((ends[0.6][slowing] < ends[0.0][slowing] - 0.05).all())


def test_braking_urgency_brakes_harder_only_when_far_too_fast_and_both_rollout_paths_agree():
    n = 4
    v = torch.full((n,), 25.0, dtype=torch.float64)
    tau = torch.full((n,), 1.5, dtype=torch.float64)
    lead = torch.full((n,), 20.0, dtype=torch.float64)
    gap = torch.tensor([36.0, 30.0, 20.0, 200.0], dtype=torch.float64)  # a little, far, very far too close; free
    vd = torch.tensor([30.0, 30.0, 30.0, 30.0], dtype=torch.float64)
    relax = torch.full((n,), 3.0, dtype=torch.float64)
    ends = {}
    for power in (0.0, 2.0):
        fast = car_following_rollout(v, gap, lead, tau, vd, relax, 30, braking_urgency_power=power, rollout="numba")
        slow = car_following_rollout(v, gap, lead, tau, vd, relax, 30, braking_urgency_power=power)
        torch.testing.assert_close(fast, slow, rtol=1e-6, atol=1e-6)
        ends[power] = fast[:, -1]
    gain = ends[0.0] - ends[2.0]  # how much less the urgent driver travels in 3 s (m)
    assert gain[3] == 0.0  # speeding up: unchanged
    assert 0.0 < gain[0] < gain[1] < gain[2]  # the further inside its gap, the harder it brakes
    assert gain[2] > 3.0


def test_leader_state_finds_the_leader(scene):
    w = cut_windows(scene, 0)
    b = {k: torch.from_numpy(v) for k, v in w.items()}
    lead = leader_state(b)
    follower = torch.from_numpy(w["vehicle_id"] == 10)
    assert bool(lead["has"][follower].all())
    torch.testing.assert_close(lead["gap"][follower], torch.full((int(follower.sum()),), 29.5))
    torch.testing.assert_close(lead["speed"][follower], torch.full((int(follower.sum()),), 20.0))


def test_scene_path_matches_window_path():
    scene = make_scene(n_frames=60)
    w = cut_windows(scene, 0, WindowConfig(stride_steps=1))
    t = 29
    pick = np.flatnonzero(w["present_frame"] == t)
    model = TAE(TAEConfig(**SMALL)).eval()
    b = {k: torch.from_numpy(v[pick]) for k, v in w.items()}
    sl = slice(t - 19, t + 1)
    states = np.stack([scene.x[:, sl], scene.y[:, sl], scene.vx[:, sl], scene.vy[:, sl], scene.heading[:, sl]], -1)
    g = scene.lane_graph
    with torch.no_grad():
        xw = model.features(b, leader_state(b))
        xs, lead = scene_context(
            model,
            torch.tensor(states, dtype=torch.float32),
            torch.ones(3, 20, dtype=torch.bool),
            torch.tensor(np.stack([scene.length, scene.width], 1), dtype=torch.float32),
            torch.tensor(g.nodes, dtype=torch.float32),
            torch.tensor(g.node_rel),
            torch.from_numpy(np.searchsorted(scene.vehicle_ids, w["vehicle_id"][pick])),
        )
    assert float((xs - xw).norm() / xw.norm()) < 0.1
    assert torch.equal(lead["has"], leader_state(b)["has"])


def test_evaluation_report_and_cli(tmp_path, tiny_dataset, capsys):
    root, _ = tiny_dataset
    arrays = ds.load_split(root, "train")
    prior = prior_from_labels(arrays["headway_label"], arrays["intention_label"])
    models = {}
    for name, variant in (("tae", "tae"), ("vanilla_aae", "vanilla")):
        model = TAE(TAEConfig(variant=variant, **SMALL, **prior))
        trainer = TAETrainer(model, TrainConfig(seed=0, batch_size=16))
        batch = {k: torch.from_numpy(v[:16]) for k, v in arrays.items()}
        for _ in range(3):
            trainer.step(batch, diversity=True)
        models[name] = model.eval()
    result = evaluate(models, ds.load_split(root, "test"), max_windows=200, diversity_windows=30, dpgmm_repeats=2)
    for name in ("tae", "vanilla_aae"):
        entry = result[name]
        assert entry["ade_m"] > 0 and entry["min_ade_m"] <= entry["most_likely_mode_ade_m"] + 1e-6
        assert set(entry["dpgmm_clusters"]) == {"0.05", "0.03", "0.01"}
        assert (
            len(entry["dpgmm_clusters_per_seed"]) == 2
            and entry["dpgmm_clusters_per_seed"][0] == entry["dpgmm_clusters"]
        )
    # the vanilla AAE's most-likely mode is its encoded latent; TAE's reconstruction decodes the encoded
    # intention probabilities, its most-likely mode the most probable intention
    vanilla = result["vanilla_aae"]
    assert vanilla["ade_m"] == pytest.approx(vanilla["most_likely_mode_ade_m"], abs=1e-6)
    tae = result["tae"]
    assert tae["ade_m"] != tae["most_likely_mode_ade_m"]
    assert set(tae["dpgmm_clusters_encoded_remaining"]) == {"0.05", "0.03", "0.01"}
    assert "dpgmm_clusters_encoded_remaining" not in result["vanilla_aae"]
    assert 0.0 <= tae["intention_accuracy"] <= 1.0
    ctrl = tae["controllability"]
    assert len(ctrl["offsets_sigma"]) == 7
    # the car-following layer makes more aggressiveness close the gap, even untrained
    if ctrl["spearman_offset_vs_gap"] is not None:
        assert ctrl["spearman_offset_vs_gap"] < 0
    table = markdown_table(result)
    assert "| tae |" in table and "| vanilla_aae |" in table and "logged futures" in table
    ckpt = save_checkpoint(models["tae"], tmp_path / "tae.safetensors")
    out = tmp_path / "eval.json"
    code = main(
        ["eval-generator", "--data", str(root), "--ckpt", str(ckpt), "--max-windows", "100", "--json", str(out)]
    )
    assert code == 0
    assert "| tae |" in capsys.readouterr().out
    saved = json.loads(out.read_text())
    assert saved["tae"]["ade_m"] > 0 and saved["constant_velocity"]["ade_m"] > 0


def test_public_api_knobs(tiny_dataset, tmp_path):
    from generators.api import BEHAVIOR_NAMES, TAEModel

    root, _ = tiny_dataset
    arrays = ds.load_split(root, "train")
    prior = prior_from_labels(arrays["headway_label"], arrays["intention_label"])
    model = TAE(TAEConfig(**SMALL, **prior))
    trainer = TAETrainer(model, TrainConfig(seed=0, batch_size=16))
    batch = {k: torch.from_numpy(v[:16]) for k, v in arrays.items()}
    for _ in range(3):
        trainer.step(batch, diversity=True)
    tae = TAEModel.from_checkpoint(save_checkpoint(model, tmp_path / "m.safetensors"))
    enc = tae.encode(batch)
    assert enc["intention_probs"].shape == (16, 3) and enc["headway_s"].shape == (16,)
    torch.testing.assert_close(tae.score_from_headway(enc["headway_s"]), enc["aggressiveness"], rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(tae.headway_from_score(enc["aggressiveness"]), enc["headway_s"], rtol=1e-4, atol=1e-4)
    modes, probs = tae.predict(batch, k=3)
    assert modes.shape == (16, 3, 30, 2) and probs.shape == (16, 3)
    assert bool((probs[:, :-1] >= probs[:, 1:]).all())
    six = tae.six_behaviors(batch)
    assert list(six) == list(BEHAVIOR_NAMES)
    # +offset = more aggressive = never less progress behind a leader (the car-following layer)
    base = tae.generate(batch)
    bold = tae.generate(batch, aggressiveness_offset=1.5)
    has = enc["lead"]["has"]
    assert bool((bold[has, -1, 0] >= base[has, -1, 0] - 1e-4).all())
    torch.testing.assert_close(tae.generate(batch, headway_s=enc["headway_s"]), base, rtol=1e-4, atol=1e-3)
    left = tae.generate(batch, intention="left")
    assert left.shape == (16, 30, 2)
    with pytest.raises(ValueError, match="intention must be one of"):
        tae.generate(batch, intention="up")


def test_projected_attention_equals_attention():
    """Projecting shared keys once (the closed-loop path) gives the same attention as projecting per pair."""
    from generators.tae_features import Attention

    torch.manual_seed(0)
    att = Attention(16, 12, 16)
    q, keys, rel = torch.randn(5, 16), torch.randn(5, 7, 12), torch.randn(5, 7, 2) * 20
    mask = torch.rand(5, 7) > 0.3
    k_part, v_part = att.project_keys(keys)
    torch.testing.assert_close(att.forward_projected(q, k_part, v_part, rel, mask), att(q, keys, rel, mask))
