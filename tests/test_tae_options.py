"""TAEConfig's rollout and intention options: stored in checkpoints, off for old configs, and the intention head
conditioned on the aggressiveness score in the torch model and in the CPU backend."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from generators import dataset as ds
from generators.checkpoint import load_checkpoint, save_checkpoint
from generators.cpu_inference import CpuTAE
from generators.tae import TAE, TAEConfig, encode_lane_graph, scene_context
from generators.training import TAETrainer, TrainConfig, prior_from_labels
from tests.test_cpu_inference import random_scene

SMALL = dict(feature_dim=32, actor_channels=16, lane_dim=16, decoder_hidden=32)
OPTIONS = ("velocity_difference", "intention_headway_input", "lane_kinematics_input", "refiner")


@pytest.fixture(scope="module")
def batch(tiny_dataset):
    root, _ = tiny_dataset
    arrays = ds.load_split(root, "train")
    prior = prior_from_labels(arrays["headway_label"], arrays["intention_label"])
    return {k: torch.from_numpy(v[:32]) for k, v in arrays.items()}, prior


@pytest.mark.parametrize("name", OPTIONS)
def test_options_are_stored_validated_and_off_for_old_configs(name):
    cfg = TAEConfig(**{name: True})
    assert TAEConfig.from_dict(cfg.to_dict()) == cfg and cfg.to_dict()[name] is True
    legacy = cfg.to_dict()
    del legacy[name]  # as written by 0.3.0 and before
    assert getattr(TAEConfig.from_dict(legacy), name) is False
    with pytest.raises(ValueError, match=name):
        TAEConfig(**{name: "yes"})


def test_train_generator_lists_the_options():
    import argparse

    from tae_env.generator_commands import add_train_generator_arguments

    parser = argparse.ArgumentParser()
    add_train_generator_arguments(parser)
    text = parser.format_help()
    for flag in (
        "--velocity-difference",
        "--no-velocity-difference",
        "--intention-headway-input",
        "--lane-kinematics-input",
        "--refiner",
        "--cut-in-braking",
    ):
        assert flag in text


def test_the_intention_head_sees_the_score_only_when_asked(batch):
    b, prior = batch
    torch.manual_seed(0)
    plain = TAE(TAEConfig(**SMALL, **prior))
    torch.manual_seed(0)
    conditioned = TAE(TAEConfig(**SMALL, **prior, intention_headway_input=True))
    assert conditioned.enc_int.in_features == plain.enc_int.in_features + 1
    with torch.no_grad():
        for model, sees in ((plain, False), (conditioned, True)):
            out = model(b, decode=False)
            torch.testing.assert_close(model.intention_logits(out["x"], out["u"]), out["int_logits"], rtol=0, atol=0)
            shifted = model.intention_logits(out["x"], out["u"] + 1.5)
            assert (not torch.equal(shifted, out["int_logits"])) == sees


def test_the_intention_loss_does_not_move_the_score_head(batch):
    """The score is an input of the intention head, not a target of its loss (u keeps meaning headway)."""
    b, prior = batch
    model = TAE(TAEConfig(**SMALL, **prior, intention_headway_input=True))
    out = model(b, decode=False)
    out["int_logits"].square().sum().backward()
    assert model.enc_agg.weight.grad is None or not model.enc_agg.weight.grad.any()
    assert model.enc_int.weight.grad[:, -1].abs().sum() > 0  # the head's own weight of the score learns


def test_a_model_with_both_options_trains_and_round_trips(tmp_path, batch):
    b, prior = batch
    model = TAE(TAEConfig(**SMALL, **prior, velocity_difference=True, intention_headway_input=True))
    TAETrainer(model, TrainConfig(seed=0)).step(b)
    model.eval()
    loaded, meta = load_checkpoint(save_checkpoint(model, tmp_path / "tae.safetensors"))
    assert all(meta["config"][name] is True for name in OPTIONS[:2]) and loaded.cfg == model.cfg
    with torch.no_grad():
        assert torch.equal(model(b)["traj"], loaded(b)["traj"])
        assert torch.equal(model(b)["int_logits"], loaded(b)["int_logits"])


def _encoded_random_scene(model: TAE, seed: int, skipped: int, lane_for_everyone: bool = False) -> dict:
    """A random scene (tests/test_cpu_inference.py) of 10 vehicles, all but row ``skipped`` as targets with 12
    lane segments each, encoded by the torch closed-loop path: the scene's arrays, ``x``, ``lead``, ``z`` (the
    latents) and the lane features ``feats``."""
    rng = np.random.default_rng(seed)
    states, mask, sizes, nodes, rel = random_scene(rng, 10)
    targets = np.array([i for i in range(10) if i != skipped])
    lane_idx = rng.integers(0, len(nodes), (len(targets), 12))
    lane_ok = rng.random((len(targets), 12)) < 0.8
    if lane_for_everyone:
        lane_ok[:, 0] = True
    with torch.inference_mode():
        feats = encode_lane_graph(model, torch.from_numpy(nodes), torch.from_numpy(rel))
        x, lead = scene_context(
            model, torch.from_numpy(states), torch.from_numpy(mask), torch.from_numpy(sizes),
            torch.from_numpy(nodes), None, torch.from_numpy(targets), lane_feats=feats,
            lane_select=(torch.from_numpy(lane_idx), torch.from_numpy(lane_ok)),
        )  # fmt: skip
        z = model.encode_features(x, lead)
    return {
        "states": states, "mask": mask, "sizes": sizes, "nodes": nodes, "targets": targets, "lane_idx": lane_idx,
        "lane_ok": lane_ok, "x": x, "lead": lead, "z": z, "feats": feats,
    }  # fmt: skip


@pytest.mark.parametrize("sees", [False, True])
def test_cpu_backend_intention_logits_match_torch(sees):
    torch.manual_seed(0)
    model = TAE(TAEConfig(intention_headway_input=sees)).eval()
    with torch.no_grad():
        model.enc_int.weight.mul_(5.0)  # logits that move visibly with the score
    sc = _encoded_random_scene(model, seed=4, skipped=1)
    x, z, targets = sc["x"], sc["z"], sc["targets"]
    twin = CpuTAE(model)
    keys = twin.lane_keys(sc["feats"].numpy())
    enc = twin.encode(
        sc["states"], sc["mask"], sc["sizes"], targets, sc["nodes"][:, :2], keys, sc["lane_idx"], sc["lane_ok"]
    )
    np.testing.assert_allclose(enc["int_logits"], z["int_logits"].numpy(), atol=1e-5)
    np.testing.assert_allclose(enc["z_int"], z["z_int"].numpy(), atol=1e-5)
    for offset in (-3.0, 0.0, 1.5):
        u = (enc["u"] + offset).astype(np.float32)
        with torch.inference_mode():
            ref = model.intention_logits(x, torch.from_numpy(u)[:, None]).numpy()
        got = twin.intention_logits(enc, u)
        assert got.shape == (len(targets), 3) and got.dtype == np.float32
        np.testing.assert_allclose(got, ref, atol=1e-5)
        moved = np.abs(got - enc["int_logits"]).max()
        assert (moved > 1e-3) == (sees and offset != 0.0)


def test_lane_kinematics_read_the_drift_toward_the_line():
    """A target 0.5 m left of its lane's centre line (y grows to the right) drifting left at 0.3 m/s."""
    from generators.tae_features import lane_kinematics

    t = torch.arange(-1.9, 0.01, 0.1)
    hist = torch.zeros(1, 20, 5)
    hist[0, :, 0] = 25.0 * t
    hist[0, :, 1] = -0.3 * t  # leftward = -y
    hist[0, :, 2] = 25.0
    hist[0, :, 3] = -0.3
    nodes = torch.tensor([[[3.0, 0.5, 1.0, 0.0, 3.5], [3.0, -3.0, 1.0, 0.0, 3.5]]])  # own lane, then the left one
    kin = lane_kinematics(hist, torch.ones(1, 20, dtype=torch.bool), nodes, torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(kin, torch.tensor([[0.5 / 3.5, 0.3, 0.3]]))
    unseen = torch.ones(1, 20, dtype=torch.bool)
    unseen[0, :10] = False
    hist[0, -1, 3] = -0.6  # present velocity differs: the 1 s mean falls back to it where the frame is unseen
    kin = lane_kinematics(hist, unseen, nodes, torch.ones(1, 2, dtype=torch.bool))
    torch.testing.assert_close(kin[0, 1:], torch.tensor([0.6, 0.6]))


def test_the_context_feature_reads_the_lane_kinematics_only_when_asked(batch):
    b, prior = batch
    for sees in (False, True):
        torch.manual_seed(0)
        model = TAE(TAEConfig(**SMALL, **prior, lane_kinematics_input=sees)).eval()
        moved = {k: v.clone() for k, v in b.items()}
        moved["target_hist"][:, :, 1] += torch.linspace(0.0, 0.3, 20)  # a drift to the right over the history
        with torch.no_grad():
            x0 = model(b, decode=False)["x"]
            x1 = model(moved, decode=False)["x"]
        assert model.features.fuse[0].in_features == 3 * 16 + 3 + (3 if sees else 0)
        assert (x0 - x1).abs().max() > 0  # the history CNN sees the drift either way


def test_lane_kinematics_do_not_depend_on_the_frame_origin(batch):
    """Windows (target-centred) and the closed loop (world frame) give the same lane kinematics."""
    from generators.tae_features import lane_kinematics

    b, _ = batch
    hist, nodes, ok = b["target_hist"], b["lane_nodes"], b["lane_mask"].bool()
    observed = torch.ones(hist.shape[:2], dtype=torch.bool)
    shift = torch.tensor([100.0, -7.0])
    hist_w = hist.clone()
    hist_w[..., :2] += shift
    nodes_w = nodes.clone()
    nodes_w[..., :2] += shift
    torch.testing.assert_close(
        lane_kinematics(hist_w, observed, nodes_w, ok), lane_kinematics(hist, observed, nodes, ok)
    )


def test_cpu_backend_reads_the_lane_kinematics_as_torch_does():
    torch.manual_seed(0)
    model = TAE(TAEConfig(lane_kinematics_input=True, intention_headway_input=True)).eval()
    with torch.no_grad():
        model.features.fuse[0].weight[:, -3:].mul_(50.0)  # lane kinematics that move the latents visibly
    sc = _encoded_random_scene(model, seed=5, skipped=3, lane_for_everyone=True)
    z, nodes = sc["z"], sc["nodes"]
    twin = CpuTAE(model)
    keys = twin.lane_keys(sc["feats"].numpy())
    scene = (sc["states"], sc["mask"], sc["sizes"], sc["targets"], nodes[:, :2], keys, sc["lane_idx"], sc["lane_ok"])
    with pytest.raises(ValueError, match="lane_nodes"):
        twin.encode(*scene)
    enc = twin.encode(*scene, lane_nodes=nodes)
    for name in ("int_logits", "z_gauss"):
        np.testing.assert_allclose(enc[name], z[name].numpy(), atol=2e-4)
    np.testing.assert_allclose(enc["u"], z["u"][:, 0].numpy(), atol=2e-4)
    # the parity above holds only if the lane kinematics reach the fusion layer: without them the logits differ
    blind = TAE(model.cfg).eval()
    blind.load_state_dict(model.state_dict())
    with torch.no_grad():
        blind.features.fuse[0].weight[:, -3:].zero_()
    enc_blind = CpuTAE(blind).encode(*scene, lane_nodes=nodes)
    assert np.abs(enc_blind["int_logits"] - enc["int_logits"]).max() > 1e-3
