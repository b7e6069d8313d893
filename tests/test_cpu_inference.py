"""The compiled CPU twin of TAE's closed-loop path against the torch module, on random scenes and weights."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from generators.cpu_inference import CpuTAE
from generators.tae import TAE, TAEConfig, encode_lane_graph, scene_context


def random_scene(rng: np.random.Generator, vehicles: int, lanes: int = 40, hist: int = 20):
    x0 = rng.uniform(0.0, 150.0, vehicles)
    y0 = rng.choice([0.0, 4.0, 8.0], vehicles) + rng.normal(0.0, 0.3, vehicles)
    v = rng.uniform(15.0, 30.0, vehicles)
    t = (np.arange(hist) - hist + 1) * 0.1
    states = np.zeros((vehicles, hist, 5), dtype=np.float32)
    states[..., 0] = x0[:, None] + v[:, None] * t
    states[..., 1] = y0[:, None] + rng.normal(0.0, 0.05, (vehicles, hist))
    states[..., 2] = v[:, None]
    states[..., 3] = rng.normal(0.0, 0.3, (vehicles, hist))
    states[..., 4] = rng.normal(0.0, 0.03, (vehicles, hist))
    mask = np.ones((vehicles, hist), dtype=bool)
    mask[0, :8] = False  # a vehicle that entered recently
    mask[1, -1] = False  # one absent now (not a neighbour of anybody)
    nodes = np.zeros((lanes, 5), dtype=np.float32)
    nodes[:, 0] = np.tile(np.arange(lanes // 2) * 10.0, 2)
    nodes[:, 1] = np.repeat([0.0, 4.0], lanes // 2)
    nodes[:, 2], nodes[:, 4] = 1.0, 4.0
    rel = -np.ones((lanes, 4), dtype=np.int64)
    half = lanes // 2
    for i in range(lanes):
        if i % half:
            rel[i, 0] = i - 1
        if (i + 1) % half:
            rel[i, 1] = i + 1
        rel[i, 2 if i >= half else 3] = (i + half) % lanes
    sizes = np.stack([rng.uniform(4.0, 6.0, vehicles), np.full(vehicles, 2.0)], 1).astype(np.float32)
    return states, mask, sizes, nodes, rel


@pytest.mark.parametrize(
    ("config", "vehicles"),
    [
        (TAEConfig(), 14),
        (TAEConfig(actor_channels=16, lane_dim=8, feature_dim=64, decoder_hidden=48, decoder_context_dim=0), 6),
        (TAEConfig(decoder_headway_input=True), 9),  # the decoder that also sees the aggressiveness score
        (TAEConfig(decoder_headway_input=True, decoder_context_dim=0), 5),
        (TAEConfig(desired_speed_margin=3.0), 7),  # desired speeds centred above the present speed
        (TAEConfig(braking_relax_s=0.6), 8),  # prompt braking in the rollout
        (TAEConfig(braking_urgency_power=2.0), 8),  # braking that grows with how far too fast a driver is
        (TAEConfig(velocity_difference=True), 8),  # the string-stable rollout
        (TAEConfig(intention_headway_input=True), 8),  # the intention head that sees the aggressiveness score
        (TAEConfig(refiner=True, decoder_headway_input=True), 9),  # the second decoder stage
        (TAEConfig(refiner=True, decoder_context_dim=0), 6),
    ],
)
def test_cpu_twin_matches_torch(config, vehicles):
    torch.manual_seed(0)
    model = TAE(config).eval()
    rng = np.random.default_rng(1)
    states, mask, sizes, nodes, rel = random_scene(rng, vehicles)
    targets = np.array([i for i in range(vehicles) if i != 1])
    b = len(targets)
    m = 12
    lane_idx = rng.integers(0, len(nodes), (b, m))
    lane_ok = rng.random((b, m)) < 0.8
    lane_ok[0] = False  # a target without lane segments: the null key alone
    st = torch.from_numpy(states)
    with torch.inference_mode():
        feats = encode_lane_graph(model, torch.from_numpy(nodes), torch.from_numpy(rel))
        x, lead = scene_context(
            model, st, torch.from_numpy(mask), torch.from_numpy(sizes), torch.from_numpy(nodes), None,
            torch.from_numpy(targets), lane_feats=feats,
            lane_select=(torch.from_numpy(lane_idx), torch.from_numpy(lane_ok)),
        )  # fmt: skip
        z = model.encode_features(x, lead)
    twin = CpuTAE(model)
    enc = twin.encode(states, mask, sizes, targets, nodes[:, :2], twin.lane_keys(feats.numpy()), lane_idx, lane_ok)
    np.testing.assert_array_equal(enc["has"], lead["has"].numpy())
    assert enc["has"].any() and not enc["has"].all()
    np.testing.assert_allclose(enc["gap"], lead["gap"].numpy(), atol=1e-4)
    np.testing.assert_allclose(enc["speed"], lead["speed"].numpy(), atol=1e-5)
    np.testing.assert_allclose(enc["int_logits"], z["int_logits"].numpy(), atol=1e-5)
    np.testing.assert_allclose(enc["z_int"], z["z_int"].numpy(), atol=1e-5)
    np.testing.assert_allclose(enc["u"], z["u"][:, 0].numpy(), atol=1e-5)
    np.testing.assert_allclose(enc["z_gauss"], z["z_gauss"].numpy(), atol=1e-5)
    # decode with encoded and forced intentions, encoded and shifted scores, decoded and given desired speeds
    intention = np.arange(b) % 4 - 1
    z_int = np.where((intention >= 0)[:, None], np.eye(3, dtype=np.float32)[np.maximum(intention, 0)], enc["z_int"])
    u_fixed = np.where(np.arange(b) % 3 == 0, np.nan, enc["u"] + 0.7)
    u = np.where(np.isnan(u_fixed), enc["u"], u_fixed).astype(np.float32)
    given = np.where(np.arange(b) % 2 == 0, np.nan, 27.0)
    with torch.inference_mode():
        latents = {"z_int": torch.from_numpy(z_int), "u": torch.from_numpy(u)[:, None], "z_gauss": z["z_gauss"]}
        ref, ref_vd = model.decode_with_speed(latents, x, lead, torch.tensor(given, dtype=torch.float32))
    origin = states[targets, -1, :2].astype(np.float64)
    plan, vd, finite = twin.decode(enc, u_fixed, intention, given, origin=origin)
    assert plan.shape == (b, config.future_steps, 2) and plan.dtype == np.float64 and finite.all()
    np.testing.assert_allclose(plan, ref.numpy() + origin[:, None, :], atol=1e-3)
    np.testing.assert_allclose(twin.decode(enc, u_fixed, intention, given)[0], ref.numpy(), atol=1e-4)
    np.testing.assert_allclose(vd, ref_vd.numpy(), atol=1e-5)
    enc["u"][0] = np.nan  # a non-finite encoding is reported as such
    assert not twin.decode(enc, u_fixed, intention, given)[2][0]


def test_lane_windows_cover_the_nodes_within_reach():
    from generators.cpu_inference import lane_windows

    lane_x = np.repeat(np.arange(30) * 10.0, 2)
    lane_y = np.tile([0.0, 4.0], 30)
    pos = np.array([[100.0, 0.0], [5.0, 4.0]])
    idx, ok, overflow = lane_windows(lane_x, lane_y, pos, 4, 60, 25.0, 16)
    assert not overflow
    for b in range(2):
        got = sorted(4 + idx[b][ok[b]])
        want = [i for i in range(4, 60) if np.hypot(lane_x[i] - pos[b, 0], lane_y[i] - pos[b, 1]) <= 25.0]
        assert got == want
    assert lane_windows(lane_x, lane_y, pos, 0, 60, 25.0, 4)[2]  # more nodes in reach than taken


def test_cpu_twin_refuses_the_vanilla_variant():
    with pytest.raises(ValueError, match="vanilla"):
        CpuTAE(TAE(TAEConfig(variant="vanilla")))
