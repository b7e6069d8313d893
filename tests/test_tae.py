"""TAE model, training phases and checkpoints on a small model and tiny data (seconds)."""

from __future__ import annotations

import math
import pickle

import pytest
import torch

from generators import dataset as ds
from generators.checkpoint import load_checkpoint, read_metadata, save_checkpoint
from generators.latent_sets import candidate_latents, decode_latent_sets, diversity_loss
from generators.tae import TAE, TAEConfig
from generators.training import (
    TAETrainer,
    TrainConfig,
    prior_from_labels,
    train_generator,
    train_path_state,
)

SMALL = dict(feature_dim=32, actor_channels=16, lane_dim=16, decoder_hidden=32)


@pytest.fixture(scope="module")
def batch(tiny_dataset):
    root, _ = tiny_dataset
    arrays = ds.load_split(root, "train")
    prior = prior_from_labels(arrays["headway_label"], arrays["intention_label"])
    return {k: torch.from_numpy(v[:32]) for k, v in arrays.items()}, prior


def _model(prior, **kw) -> TAE:
    return TAE(TAEConfig(**SMALL, **prior, **kw))


def test_shapes_and_dtypes(batch):
    b, prior = batch
    model = _model(prior)
    out = model(b)
    assert out["x"].shape == (32, 32)
    assert out["z_int"].shape == (32, 3) and torch.allclose(out["z_int"].sum(-1), torch.ones(32))
    assert out["u"].shape == (32, 1) and out["tau"].shape == (32, 1) and bool((out["tau"] > 0).all())
    assert out["z_gauss"].shape == (32, 6)
    assert out["traj"].shape == (32, 30, 2) and out["traj"].dtype == torch.float32
    cands = decode_latent_sets(model, out, candidate_latents(model, out))
    assert cands.shape == (32, 6, 30, 2)


def test_desired_speed_margin_shifts_the_decoded_desired_speed_and_old_configs_keep_zero(batch):
    b, prior = batch
    model = _model(prior, desired_speed_margin=3.0)
    assert TAEConfig.from_dict(model.cfg.to_dict()) == model.cfg
    legacy = model.cfg.to_dict()
    del legacy["desired_speed_margin"]  # as written by 0.2.0 and before
    assert TAEConfig.from_dict(legacy).desired_speed_margin == 0.0
    plain = _model(prior)
    plain.load_state_dict(model.state_dict())  # same weights, no margin
    with torch.no_grad():
        out = model(b, decode=False)
        args = (out["z_int"], out["u"], out["z_gauss"], out["x"], out["lead"]["v0"])
        shifted = model.decoder_terms(*args)[2]
        base = plain.decoder_terms(*args)[2]
    torch.testing.assert_close(shifted - base, torch.full_like(base, 3.0))
    with pytest.raises(ValueError, match="desired_speed_margin"):
        TAEConfig(desired_speed_margin=-1.0)


@pytest.mark.parametrize(
    ("field", "kept", "bad"),
    [("braking_relax_s", 0.8, v) for v in (0.1, -1.0, 6.0, "1")]
    + [("braking_urgency_power", 2, v) for v in (-0.5, 4.5, "2")],
)
def test_braking_options_are_validated_and_old_configs_keep_them_off(field, kept, bad):
    legacy = TAEConfig(**{field: kept}).to_dict()
    assert TAEConfig.from_dict(legacy).to_dict()[field] == float(kept)
    del legacy[field]  # as written by 0.2.0 and before
    assert TAEConfig.from_dict(legacy).to_dict()[field] == 0.0
    with pytest.raises(ValueError, match=field):
        TAEConfig(**{field: bad})


def test_decoder_can_see_the_aggressiveness_score_and_old_configs_keep_their_decoder(batch):
    b, prior = batch
    model = _model(prior, decoder_headway_input=True)
    assert TAEConfig.from_dict(model.cfg.to_dict()) == model.cfg
    legacy = model.cfg.to_dict()
    del legacy["decoder_headway_input"]  # as written by 0.2.0 and before: the decoder without the score
    assert not TAEConfig.from_dict(legacy).decoder_headway_input
    old = _model(prior)
    assert old.decoder[0].in_features == model.decoder[0].in_features - 1
    # the score changes the decoder's desired speed directly, not only the rollout's headway
    with torch.no_grad():
        out = model(b, decode=False)
        args = (out["z_int"], out["z_gauss"], out["x"], out["lead"]["v0"])
        slow = model.decoder_terms(args[0], out["u"] + 1.0, *args[1:])
        fast = model.decoder_terms(args[0], out["u"] - 1.0, *args[1:])
        same = (
            old.decoder_terms(args[0], out["u"] + 1.0, *args[1:]),
            old.decoder_terms(args[0], out["u"] - 1.0, *args[1:]),
        )
    assert not torch.allclose(slow[2], fast[2])  # desired speed
    torch.testing.assert_close(same[0][2], same[1][2])


@pytest.mark.parametrize("variant", ["tae", "vanilla"])
def test_the_refiner_corrects_the_plan_and_keeps_the_knob(batch, variant):
    b, prior = batch
    model = _model(prior, refiner=True, variant=variant, decoder_headway_input=variant == "tae")
    plain = _model(prior, variant=variant, decoder_headway_input=variant == "tae")
    legacy = model.cfg.to_dict()
    del legacy["refiner"]  # as written by 0.3.0 and before: no refiner
    assert TAEConfig.from_dict(legacy) == plain.cfg and plain.refiner is None
    # the refiner trains with the prediction loss, from a zero correction (init_weights); the other weights are
    # drawn as without it
    trainer = TAETrainer(model, TrainConfig(seed=0, lr_pred=1e-3))
    TAETrainer(plain, TrainConfig(seed=0))
    with torch.no_grad():
        torch.testing.assert_close(model(b)["traj"], plain(b)["traj"])
    first = trainer.step(b)["pred"]
    for _ in range(30):
        last = trainer.step(b)["pred"]
    assert last < first and model.refiner[-1].weight.abs().sum() > 0
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if not k.startswith("refiner.")})
    with torch.no_grad():
        out, ref = model(b), plain(b)
        assert not torch.allclose(out["traj"], ref["traj"])
        if variant == "tae":  # a commanded score moves the plan exactly as it moves the first stage's plan
            shifted = {**out, "u": out["u"] - 1.5}
            moved = model.decode(shifted, out["x"], out["lead"]) - out["traj"]
            torch.testing.assert_close(moved, plain.decode(shifted, out["x"], out["lead"]) - ref["traj"])
            assert moved.abs().max() > 0.1


def test_every_loss_decreases_on_a_fixed_batch(batch):
    b, prior = batch
    model = _model(prior)
    # the supervised phases, with the adversarial game frozen (it is tested on its own below)
    settings = TrainConfig(seed=0, lr_pred=1e-3, lr_semi=1e-3, lr_adv=1e-12, lr_disc=1e-12)
    trainer = TAETrainer(model, settings)
    first = trainer.step(b)
    for _ in range(40):
        last = trainer.step(b)
    assert last["pred"] < first["pred"]
    assert last["semi"] < first["semi"]
    # the diversity stage: the diversity loss is minimized (trajectories pushed apart) and the mode classifier
    # learns; on one fixed batch the diversity term may cost prediction, so that is checked above
    # (the classifier's targets, the candidate nearest the truth, move as the diversity loss spreads the candidates,
    # so its loss is read over the run, not only at its end)
    trainer = TAETrainer(_model(prior), settings)
    first = trainer.step(b, diversity=True)
    steps = [trainer.step(b, diversity=True) for _ in range(40)]
    last = steps[-1]
    assert min(s["cls"] for s in steps) < 0.9 * first["cls"]
    assert last["div"] < first["div"]
    # adversarial game: the discriminator gets better at first when trained alone
    disc_only = TAETrainer(_model(prior), TrainConfig(seed=1, lr_disc=1e-2, lr_adv=1e-12))
    d0 = disc_only.step(b)["disc"]
    for _ in range(30):
        d1 = disc_only.step(b)["disc"]
    assert d1 < d0
    # and the encoder, trained against a fixed discriminator, lowers its adversarial loss
    adv_only = TAETrainer(_model(prior), TrainConfig(seed=2, lr_adv=1e-2, lr_disc=1e-12))
    a0 = adv_only.step(b)["adv"]
    for _ in range(30):
        a1 = adv_only.step(b)["adv"]
    assert a1 < a0


def test_same_seed_same_weights(batch):
    b, prior = batch
    weights = []
    for seed in (0, 0, 1):
        model = _model(prior)
        trainer = TAETrainer(model, TrainConfig(seed=seed))
        for _ in range(3):
            trainer.step(b, diversity=True)
        weights.append(torch.cat([p.detach().flatten() for p in model.parameters()]))
    assert torch.equal(weights[0], weights[1])
    assert not torch.equal(weights[0], weights[2])


def test_diversity_stage_is_last_unless_polish_epochs_follow_it():
    assert [TrainConfig(epochs=4, diversity_epochs=2).in_diversity_stage(e) for e in range(4)] == [0, 0, 1, 1]
    polished = TrainConfig(epochs=5, diversity_epochs=2, polish_epochs=1)
    assert [polished.in_diversity_stage(e) for e in range(5)] == [0, 0, 1, 1, 0]
    assert not any(TrainConfig(epochs=3, diversity_epochs=0).in_diversity_stage(e) for e in range(3))


def test_learning_rates_decay_on_a_cosine_over_the_last_epochs():
    cfg = TrainConfig(epochs=4, diversity_epochs=2, lr_decay_epochs=2)
    assert [cfg.lr_factor(e, 0, 10) for e in (0, 1)] == [1.0, 1.0]
    assert cfg.lr_factor(2, 0, 10) == pytest.approx(1.0)
    assert cfg.lr_factor(3, 0, 10) == pytest.approx(0.5)
    assert cfg.lr_factor(3, 9, 10) == pytest.approx(0.5 * (1 + math.cos(math.pi * 0.95)))
    factors = [cfg.lr_factor(e, i, 10) for e in (2, 3) for i in range(10)]
    assert all(a > b for a, b in zip(factors, factors[1:], strict=False))
    assert TrainConfig(epochs=4, diversity_epochs=2).lr_factor(3, 9, 10) == 1.0


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"lr_decay_epochs": 5}, "lr_decay_epochs"),
        ({"lr_decay_epochs": -1}, "lr_decay_epochs"),
        ({"diversity_remaining": "sampled"}, "diversity_remaining"),
        ({"diversity_agents": "followers"}, "diversity_agents"),
        ({"polish_epochs": 3}, "polish_epochs"),  # 2 diversity + 3 polish > 4 epochs
        ({"polish_epochs": -1}, "polish_epochs"),
    ],
)
def test_bad_schedule_settings_raise(kw, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(epochs=4, diversity_epochs=2, **kw)


def test_diversity_loss_with_a_detached_anchor_moves_only_the_others():
    trajs = torch.randn(4, 6, 30, 2, requires_grad=True)
    diversity_loss(trajs, 100.0, detach_anchor=True).backward()
    assert torch.count_nonzero(trajs.grad[:, 0]) == 0
    assert bool((trajs.grad[:, 1:].abs().sum((-1, -2)) > 0).all())
    free = trajs.detach().clone().requires_grad_(True)
    diversity_loss(free, 100.0).backward()
    assert bool((free.grad[:, 0].abs().sum((-1, -2)) > 0).all())
    assert float(diversity_loss(trajs, 100.0, True)) == pytest.approx(float(diversity_loss(trajs, 100.0)))


def test_diversity_loss_spreads_only_the_kept_agents():
    trajs = torch.randn(4, 6, 30, 2, requires_grad=True)
    kept = torch.tensor([True, False, True, False])
    diversity_loss(trajs, 100.0, agents=kept).backward()
    assert torch.count_nonzero(trajs.grad[~kept]) == 0
    assert bool((trajs.grad[kept].abs().sum((-1, -2)) > 0).all())
    subset = float(diversity_loss(trajs[kept], 100.0))
    assert float(diversity_loss(trajs, 100.0, agents=kept)) == pytest.approx(subset)
    assert float(diversity_loss(trajs, 100.0, agents=torch.zeros(4, dtype=torch.bool))) == 0.0


@pytest.mark.parametrize("decoder_only", [False, True])
def test_decoder_only_diversity_moves_only_the_decoder(batch, decoder_only):
    """One diversity-stage step with a huge against a zero diversity weight: the decoder always ends elsewhere;
    the feature extractor and encoder only when the diversity loss may move them."""
    b, prior = batch
    ends = []
    for weight in (0.0, 1000.0):
        model = _model(prior)
        cfg = TrainConfig(seed=0, diversity_weight=weight, diversity_decoder_only=decoder_only)
        TAETrainer(model, cfg).step(b, diversity=True)
        ends.append(model.state_dict())
    moved = {k for k in ends[0] if not torch.equal(ends[0][k], ends[1][k])}
    assert any(k.startswith("decoder.") for k in moved)
    encoding = {k for k in moved if k.startswith(("features.", "enc_"))}
    assert (not encoding) if decoder_only else encoding


def test_checkpoint_round_trip_is_exact(tmp_path, batch):
    b, prior = batch
    model = _model(prior)
    TAETrainer(model, TrainConfig(seed=0)).step(b)
    model.eval()
    path = save_checkpoint(model, tmp_path / "tae.safetensors", {"metrics": {"ade_m": 1.0}})
    loaded, meta = load_checkpoint(path)
    assert meta["metrics"] == {"ade_m": 1.0} and meta["config"]["agg_mu"] == pytest.approx(prior["agg_mu"])
    for (k1, v1), (k2, v2) in zip(model.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert k1 == k2 and torch.equal(v1, v2)
    with torch.no_grad():
        assert torch.equal(model(b)["traj"], loaded(b)["traj"])


def test_a_checkpoint_whose_header_length_starts_with_0x80_loads(tmp_path, batch):
    # the first byte of a safetensors file is the low byte of its header length, so it is 0x80 for some metadata
    b, prior = batch
    model = _model(prior)
    path = tmp_path / "tae.safetensors"
    for pad in range(0, 400, 4):
        save_checkpoint(model, path, {"note": "x" * pad})
        if path.read_bytes()[:1] == b"\x80":
            break
    else:
        pytest.fail("no padding gave a header length with low byte 0x80")
    loaded, _ = load_checkpoint(path)
    with torch.no_grad():
        assert torch.equal(model(b)["traj"], loaded(b)["traj"])


def test_bad_checkpoints_fail_clearly(tmp_path, batch):
    _, prior = batch
    model = _model(prior)
    with pytest.raises(ValueError, match="does not exist"):
        read_metadata(tmp_path / "none.safetensors")
    pkl = tmp_path / "model.pt"
    pkl.write_bytes(pickle.dumps({"weights": [1, 2, 3]}))
    with pytest.raises(ValueError, match="pickle"):
        load_checkpoint(pkl)
    torch.save(model.state_dict(), tmp_path / "torch.pt")
    with pytest.raises(ValueError, match="pickle"):
        load_checkpoint(tmp_path / "torch.pt")
    good = save_checkpoint(model, tmp_path / "good.safetensors")
    trunc = tmp_path / "trunc.safetensors"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ValueError, match="truncated"):
        load_checkpoint(trunc)
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(ValueError, match="not a TAE checkpoint"):
        load_checkpoint(tmp_path / "foreign.safetensors")


def test_train_generator_resumes_to_identical_weights(tmp_path, tiny_dataset, monkeypatch):
    root, _ = tiny_dataset
    cfg = TrainConfig(epochs=2, batch_size=16, diversity_epochs=1, lr_decay_epochs=1, diversity_remaining="prior")
    full = tmp_path / "full.safetensors"
    train_generator(root, full, cfg, SMALL, progress=False, max_train_windows=64)
    # kill a second run in the middle of epoch 2 (4 steps per epoch)
    resumed = tmp_path / "resumed.safetensors"
    original = TAETrainer.step
    calls = {"n": 0}

    def dying_step(self, batch, diversity=False):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return original(self, batch, diversity)

    monkeypatch.setattr(TAETrainer, "step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        train_generator(root, resumed, cfg, SMALL, progress=False, max_train_windows=64)
    monkeypatch.setattr(TAETrainer, "step", original)
    assert train_path_state(resumed).is_file() and not resumed.exists()
    with pytest.raises(ValueError, match="--resume"):
        train_generator(root, resumed, cfg, SMALL, progress=False, max_train_windows=64)
    with pytest.raises(ValueError, match="other settings"):
        train_generator(
            root,
            resumed,
            TrainConfig(epochs=3, batch_size=16, diversity_epochs=1, seed=0),
            SMALL,
            resume=True,
            progress=False,
            max_train_windows=64,
        )
    meta = train_generator(root, resumed, cfg, SMALL, resume=True, progress=False, max_train_windows=64)
    assert [e["epoch"] for e in meta["log"]] == [1, 2]
    a, meta_a = load_checkpoint(full)
    b, meta_b = load_checkpoint(resumed)
    assert meta_a["log"] == meta_b["log"]
    for v1, v2 in zip(a.state_dict().values(), b.state_dict().values(), strict=True):
        assert torch.equal(v1, v2)


def test_bundled_checkpoint_loads_offline_and_predicts(batch):
    import generators
    from generators.api import TAEModel
    from generators.model_store import default_checkpoint_path

    path = default_checkpoint_path()
    assert path.is_file() and path.stat().st_size <= 5 * 1024 * 1024
    model, meta = generators.load()
    assert meta["format"] == "tae-stress-tae" and meta["dataset_manifest_sha256"]
    assert 0.0 < meta["prior"]["agg_sigma"] < 1.0
    b, _ = batch
    tae = TAEModel(model, meta)
    modes, probs = tae.predict(b, k=6)
    assert bool(torch.isfinite(modes).all()) and torch.allclose(probs.sum(-1), torch.ones(len(probs)), atol=1e-5)
    assert bool((tae.encode(b)["headway_s"] > 0).all())
