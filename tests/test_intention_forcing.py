"""Cue-free decoding and the intention authority (generators.intention_forcing), and the two training options that
use them: ``intention_cue_dropout`` and ``lane_change_pred_weight``."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from torch.nn import functional as fnn

from generators import dataset as ds
from generators.errors import BadInput
from generators.intention_forcing import cue_free_decoding, intention_authority, lateral_cue_free
from generators.lane_change_decision import future_crossing
from generators.tae import TAE, TAEConfig
from generators.training import TAETrainer, TrainConfig, _to_tensors, model_inputs, prior_from_labels

SMALL = dict(feature_dim=32, actor_channels=16, lane_dim=16, decoder_hidden=32)
#: Only the prediction loss moves the weights (the adversarial and semi-supervised phases frozen).
PRED_ONLY = dict(seed=0, teacher_forcing=1.0, lr_adv=1e-12, lr_disc=1e-12, lr_semi=1e-12)


@pytest.fixture(scope="module")
def data(tiny_dataset):
    root, _ = tiny_dataset
    arrays = ds.load_split(root, "train")
    return _to_tensors(arrays), prior_from_labels(arrays["headway_label"], arrays["intention_label"])


def _labelled_batch(data, n: int = 16) -> dict[str, torch.Tensor]:
    """``n`` intention-labelled windows, the first two relabelled left and right (so both classes occur)."""
    tensors, _ = data
    rows = (tensors["intention_label"] >= 0).nonzero()[:n, 0]
    batch = {k: v[rows].clone() for k, v in tensors.items()}
    batch["intention_label"][:2] = torch.tensor([1, 2], dtype=batch["intention_label"].dtype)
    return batch


def test_cue_free_history_keeps_the_longitudinal_motion_and_drops_the_lateral_one():
    # one window on a lane along +x (leftward normal -y), drifting 0.3 m/s to the left with a yaw
    t = torch.arange(-19, 1, dtype=torch.float32) * 0.1
    hist = torch.stack(
        [25.0 * t, -0.3 * t, torch.full_like(t, 25.0), torch.full_like(t, -0.3), torch.full_like(t, -0.012)], -1
    )
    lane = torch.tensor([[[0.5, 0.4, 1.0, 0.0, 4.0], [0.5, 4.4, 1.0, 0.0, 4.0]]])
    inputs = {"target_hist": hist.unsqueeze(0), "lane_nodes": lane, "lane_mask": torch.tensor([[True, True]])}
    inputs["lane_rel"] = torch.full((1, 2, 4), -1.0)
    out = lateral_cue_free(inputs)["target_hist"][0]
    torch.testing.assert_close(out[:, 0], hist[:, 0])  # along the lane: unchanged
    torch.testing.assert_close(out[:, 2], hist[:, 2])
    torch.testing.assert_close(out[:, 1], torch.zeros(20))  # on the line through the present position
    torch.testing.assert_close(out[:, 3], torch.zeros(20))
    torch.testing.assert_close(out[:, 4], torch.zeros(20))  # the lane's heading
    assert lateral_cue_free(inputs)["lane_nodes"] is lane  # everything else is the same window


def test_cue_dropout_decodes_every_labelled_window_cue_free_with_its_label(data):
    _, prior = data
    batch = _labelled_batch(data)
    model = TAE(TAEConfig(**SMALL, **prior))
    trainer = TAETrainer(model, TrainConfig(**PRED_ONLY, intention_cue_dropout=1.0))
    before = copy.deepcopy(model)  # the weights the step's losses are computed with
    losses = trainer.step(batch)
    inputs = model_inputs(batch)
    hw = batch["headway_label"]
    u = (torch.log(torch.nan_to_num(hw, nan=1.0).clamp(min=1e-3)) - before.cfg.agg_mu) / before.cfg.agg_sigma
    before.train()
    with torch.no_grad():
        expected = cue_free_decoding(before, inputs, batch["intention_label"].long(), u, torch.isfinite(hw))
    assert losses["pred"] == pytest.approx(float(fnn.smooth_l1_loss(expected, batch["target_fut"])), rel=1e-5)
    # the label is what the decoder reads (once trained off its zero residual): another intention, another future
    with torch.no_grad():
        label, has = batch["intention_label"].long(), torch.isfinite(hw)
        other = cue_free_decoding(model, inputs, (label + 1) % 3, u, has)
        assert not torch.allclose(other, cue_free_decoding(model, inputs, label, u, has))


def test_options_off_leave_the_training_step_as_it_was(data):
    _, prior = data
    batch = _labelled_batch(data)
    model = TAE(TAEConfig(**SMALL, **prior))
    plain = TAETrainer(model, TrainConfig(**PRED_ONLY))
    off = TAETrainer(copy.deepcopy(model), TrainConfig(**PRED_ONLY, intention_cue_dropout=0.0))
    on = TAETrainer(copy.deepcopy(model), TrainConfig(**PRED_ONLY, intention_cue_dropout=0.5))
    a, b, c = plain.step(batch), off.step(batch), on.step(batch)
    assert a == b
    assert torch.equal(plain.generator.get_state(), off.generator.get_state())
    assert not torch.equal(plain.generator.get_state(), on.generator.get_state())  # the option draws its rows
    assert c["pred"] != a["pred"]


@pytest.mark.parametrize("weight", [1.0, 4.0])
def test_lane_change_windows_weigh_as_set_in_the_prediction_loss(data, weight):
    _, prior = data
    batch = _labelled_batch(data)
    model = TAE(TAEConfig(**SMALL, **prior))
    trainer = TAETrainer(model, TrainConfig(**PRED_ONLY, lane_change_pred_weight=weight))
    before = copy.deepcopy(model)
    losses = trainer.step(batch)
    label = batch["intention_label"].long()
    hw = batch["headway_label"]
    u = (torch.log(torch.nan_to_num(hw, nan=1.0).clamp(min=1e-3)) - before.cfg.agg_mu) / before.cfg.agg_sigma
    before.train()
    with torch.no_grad():
        out = before(model_inputs(batch), decode=False)
        z = {
            "z_int": fnn.one_hot(label, 3).float(),
            "u": torch.where(torch.isfinite(hw).unsqueeze(-1), u.unsqueeze(-1), out["u"]),
            "z_gauss": out["z_gauss"],
        }
        per_window = fnn.smooth_l1_loss(before.decode(z, out["x"], out["lead"]), batch["target_fut"], reduction="none")
    w = torch.where(label > 0, weight, 1.0)
    expected = float((per_window.mean((1, 2)) * w).sum() / w.sum())
    assert losses["pred"] == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize(("field", "bad"), [("intention_cue_dropout", -0.1), ("intention_cue_dropout", 1.5)])
def test_bad_option_values_raise(field, bad):
    with pytest.raises(BadInput, match=field):
        TrainConfig(**{field: bad})
    with pytest.raises(BadInput, match="lane_change_pred_weight"):
        TrainConfig(lane_change_pred_weight=0.0)


def test_authority_reports_every_class_and_forced_intention(data):
    tensors, prior = data
    model = TAE(TAEConfig(**SMALL, **prior))
    report = intention_authority(model, tensors, max_windows=200, batch_size=64)
    crossing = future_crossing({k: v[:200] for k, v in tensors.items()})
    assert report["crossing_left"]["windows"] == int((crossing == 1).sum())
    assert report["crossing_right"]["windows"] == int((crossing == 2).sum())
    assert 0 < report["still_keep"]["windows"] <= int((tensors["intention_label"][:200] == 0).sum())
    entry = report["still_keep"]
    for name in ("keep", "left", "right"):
        shares = entry[f"forced_{name}"]
        assert 0.0 <= shares["share_crossing_left"] + shares["share_crossing_right"] <= 1.0
        assert math.isfinite(shares["mean_leftward_m"])
