"""Parity of the car-following rollout's implementations on random weights and scenes, for every TAEConfig option
that the decoder or the rollout reads: the torch rollout (training), the numba kernel under the torch decoder
(``rollout="numba"``: the eager and torchscript backends, eval-generator) and the CPU backend's decoder, which runs
the same kernel after its own decoder layers.

Tolerances: float32 torch against the float64 kernel (rounded to float32) differ by float32 rounding of positions
up to about 100 m over 30 substep updates, so ``ATOL_F32_M`` = 2e-4 m (the largest difference seen is 3e-5 m);
the float64 torch rollout against the kernel differ only by the order of a few float64 operations and by tanh's
implementation, so ``ATOL_F64_M`` = 1e-9 m.
"""

from __future__ import annotations

import dataclasses
import inspect

import numpy as np
import pytest
import torch

from generators.car_following import STRING_MARGIN, car_following_rollout
from generators.cpu_inference import CpuTAE
from generators.knob_authority import REACHABLE_ACCEL_MPS2, required_acceleration
from generators.tae import TAE, TAEConfig, encode_lane_graph, scene_context
from generators.tae_features import NO_LEADER_GAP_M
from tests.test_cpu_inference import random_scene

ATOL_F32_M = 2e-4
ATOL_F64_M = 1e-9
#: Each option the decoder or the rollout reads, with a second value that must change the plans.
OPTION_CHANGES = {
    "desired_speed_margin": 4.0,
    "braking_relax_s": 0.6,
    "braking_urgency_power": 2.0,
    "velocity_difference": True,
    "relax_headway_ratio": 0.5,
    "approach_speed_mps": 6.0,
    "kinematic_sampling": True,
    "agg_mu": 0.6,
    "agg_sigma": 0.6,
    "decoder_headway_input": True,
    "decoder_context_dim": 0,
    "future_steps": 21,
    "gauss_dim": 4,
    "decoder_hidden": 64,
    "refiner": True,
    "cut_in_braking_mps2": 2.0,
}
#: The options only the encoder (or the variant choice) reads (the intention head's input: tests/test_cpu_inference.py).
ENCODER_OPTIONS = {
    "variant",
    "intention_headway_input",
    "lane_kinematics_input",  # the context feature's input (tests/test_tae_options.py, with the cpu backend)
    "feature_dim",
    "actor_channels",
    "lane_dim",
    "lane_layers",
    "history_steps",
    "intention_prior",
}


def test_every_decoder_option_is_covered():
    assert set(TAEConfig.__dataclass_fields__) == ENCODER_OPTIONS | set(OPTION_CHANGES)


def _model(cfg: TAEConfig, like: TAE | None = None) -> TAE:
    """A TAE of random weights (the decoder's output layer scaled up, so that the decoded desired speeds and
    relaxation times spread), or of ``like``'s weights where the shapes agree."""
    torch.manual_seed(0)
    model = TAE(cfg).eval()
    with torch.no_grad():
        model.decoder[4].weight.mul_(20.0)
        model.decoder[4].bias.normal_(0.0, 1.5)
        if like is not None:
            own = model.state_dict()
            for name, value in like.state_dict().items():
                if name in own and own[name].shape == value.shape:
                    own[name].copy_(value)
                elif name in own:  # same rows, one more or fewer input or output column
                    rows = min(own[name].shape[0], value.shape[0])
                    cols = min(own[name].shape[-1], value.shape[-1]) if own[name].dim() > 1 else None
                    if cols is None:
                        own[name][:rows].copy_(value[:rows])
                    else:
                        own[name][:rows, :cols].copy_(value[:rows, :cols])
    return model


def _plans(model: TAE, seed: int = 1) -> dict[str, np.ndarray]:
    """Plans [B, F, 2] (m) of one random scene by each implementation: ``torch``, ``numba`` (the kernel under the
    torch decoder), ``cpu`` (the CPU backend), ``torch64`` and ``numba64`` (the torch decoder in float64)."""
    rng = np.random.default_rng(seed)
    states, mask, sizes, nodes, rel = random_scene(rng, 16)
    targets = np.array([i for i in range(16) if i != 1])
    b = len(targets)
    lane_idx = rng.integers(0, len(nodes), (b, 12))
    lane_ok = rng.random((b, 12)) < 0.8
    select = (torch.from_numpy(lane_idx), torch.from_numpy(lane_ok))
    with torch.inference_mode():
        feats = encode_lane_graph(model, torch.from_numpy(nodes), torch.from_numpy(rel))
        x, lead = scene_context(
            model, torch.from_numpy(states), torch.from_numpy(mask), torch.from_numpy(sizes),
            torch.from_numpy(nodes), None, torch.from_numpy(targets), lane_feats=feats, lane_select=select,
        )  # fmt: skip
        z = model.encode_features(x, lead)
    # encoded and forced intentions, encoded and shifted scores
    intention = np.arange(b) % 4 - 1
    u_fixed = np.where(np.arange(b) % 3 == 0, np.nan, rng.normal(0.0, 1.5, b))
    z_int = np.where((intention >= 0)[:, None], np.eye(3, dtype=np.float32)[np.maximum(intention, 0)], z["z_int"])
    u = torch.from_numpy(np.where(np.isnan(u_fixed), z["u"][:, 0].numpy(), u_fixed).astype(np.float32))[:, None]
    latents = {"z_int": torch.from_numpy(z_int), "u": u, "z_gauss": z["z_gauss"]}
    out = {}
    with torch.inference_mode():
        for rollout in ("torch", "numba"):
            out[rollout] = model.decode(latents, x, lead, rollout=rollout).numpy()
    model64 = _double(model)
    with torch.inference_mode():
        lat64 = {k: v.double() for k, v in latents.items()}
        lead64 = {k: v.double() if v.is_floating_point() else v for k, v in lead.items()}
        for rollout in ("torch", "numba"):
            out[f"{rollout}64"] = model64.decode(lat64, x.double(), lead64, rollout=rollout).numpy()
    cpu = CpuTAE(model)
    enc = cpu.encode(states, mask, sizes, targets, nodes[:, :2], cpu.lane_keys(feats.numpy()), lane_idx, lane_ok)
    out["cpu"] = cpu.decode(enc, u_fixed, intention)[0]
    out["has_leader"] = lead["has"].numpy()
    return out


def _double(model: TAE) -> TAE:
    copy = TAE(model.cfg).eval()
    copy.load_state_dict(model.state_dict())
    return copy.double()


@pytest.mark.parametrize(
    "cfg",
    [
        TAEConfig(),
        *(dataclasses.replace(TAEConfig(), **{name: value}) for name, value in OPTION_CHANGES.items()),
        TAEConfig(desired_speed_margin=2.0, braking_relax_s=0.9, braking_urgency_power=0.7, decoder_headway_input=True),
        TAEConfig(
            desired_speed_margin=2.0,
            braking_relax_s=0.9,
            braking_urgency_power=0.7,
            decoder_headway_input=True,
            velocity_difference=True,
        ),
        TAEConfig(
            braking_urgency_power=1.0,
            decoder_headway_input=True,
            velocity_difference=True,
            relax_headway_ratio=0.5,
            approach_speed_mps=6.0,
        ),
    ],
    ids=["default", *OPTION_CHANGES, "combined", "combined_velocity_difference", "combined_headway_options"],
)
def test_rollout_implementations_agree(cfg):
    plans = _plans(_model(cfg))
    assert plans["has_leader"].any() and not plans["has_leader"].all()
    np.testing.assert_allclose(plans["numba"], plans["torch"], rtol=0, atol=ATOL_F32_M)
    np.testing.assert_allclose(plans["cpu"], plans["torch"], rtol=0, atol=ATOL_F32_M)
    np.testing.assert_allclose(plans["numba64"], plans["torch64"], rtol=0, atol=ATOL_F64_M)


@pytest.mark.parametrize("name", list(OPTION_CHANGES))
def test_every_option_changes_every_implementation(name):
    base = _model(TAEConfig())
    changed = _model(dataclasses.replace(TAEConfig(), **{name: OPTION_CHANGES[name]}), like=base)
    before, after = _plans(base), _plans(changed)
    steps = min(before["torch"].shape[1], after["torch"].shape[1])
    for impl in ("torch", "numba", "cpu", "torch64", "numba64"):
        moved = np.abs(after[impl][:, :steps] - before[impl][:, :steps]).max()
        assert moved > 100 * ATOL_F32_M, f"{impl} plans ignore {name} (max change {moved:.2e} m)"
    if name == "future_steps":
        assert {p.shape[1] for p in after.values() if p.ndim == 3} == {OPTION_CHANGES[name]}


def test_numba_rollout_reads_every_rollout_option():
    """Each keyword of the rollout changes the kernel's positions as it changes torch's (scalar inputs, float64)."""
    rng = np.random.default_rng(2)
    n = 400
    v = torch.tensor(rng.uniform(0.0, 35.0, n))
    gap = torch.tensor(np.where(rng.random(n) < 0.2, NO_LEADER_GAP_M, rng.uniform(1.0, 150.0, n)))
    lead = torch.tensor(rng.uniform(0.0, 35.0, n))
    tau = torch.tensor(rng.uniform(0.5, 4.0, n))
    vd = v + torch.tensor(rng.uniform(-5.0, 10.0, n))
    relax = torch.tensor(rng.uniform(0.1, 5.0, n))
    base = {
        "min_gap_m": 7.0,
        "substep_s": 0.3,
        "braking_relax_s": 0.0,
        "braking_urgency_power": 0.0,
        "velocity_difference": False,
        "relax_headway_ratio": 0.0,
        "approach_speed_mps": 0.0,
        "kinematic_sampling": False,
        "cut_in_braking_mps2": 0.0,
    }
    changes = {
        "min_gap_m": 12.0,
        "substep_s": 0.1,
        "braking_relax_s": 0.6,
        "braking_urgency_power": 1.5,
        "velocity_difference": True,
        "relax_headway_ratio": 0.5,
        "approach_speed_mps": 6.0,
        "kinematic_sampling": True,
        "cut_in_braking_mps2": 2.0,
    }
    #: m, the least change each keyword must make (the sampling moves positions within a substep only)
    least = {"kinematic_sampling": 1e-3}
    signature = inspect.signature(car_following_rollout).parameters
    assert set(changes) == {k for k, p in signature.items() if p.default is not p.empty and k != "rollout"}
    for name, value in [(None, None), *changes.items()]:
        kwargs = base if name is None else {**base, name: value}
        torch_x = car_following_rollout(v, gap, lead, tau, vd, relax, 30, **kwargs, rollout="torch")
        numba_x = car_following_rollout(v, gap, lead, tau, vd, relax, 30, **kwargs, rollout="numba")
        torch.testing.assert_close(numba_x, torch_x, rtol=0, atol=ATOL_F64_M)
        if name is not None:
            reference = car_following_rollout(v, gap, lead, tau, vd, relax, 30, **base, rollout="numba")
            assert float((numba_x - reference).abs().max()) > least.get(name, 0.1), f"the kernel ignores {name}"


def _both(*args, **kwargs) -> dict[str, torch.Tensor]:
    """Positions by the torch rollout and by the kernel (float64 inputs), checked to agree."""
    out = {impl: car_following_rollout(*args, **kwargs, rollout=impl) for impl in ("torch", "numba")}
    torch.testing.assert_close(out["numba"], out["torch"], rtol=0, atol=ATOL_F64_M)
    return out


@pytest.mark.parametrize("braking", [{}, {"braking_relax_s": 0.6, "braking_urgency_power": 2.0}])
def test_velocity_difference_keeps_free_flow_no_leader_and_steady_following(braking):
    """The velocity-difference term leaves alone a follower without a leader (gap ``NO_LEADER_GAP_M``, leader
    speed 0), one in free flow (``gap / tau`` above its desired speed throughout) and one in steady following (at
    speed ``gap / tau`` behind a leader of that speed), and changes the plans of one closing in on a slower leader."""
    n = 200
    rng = np.random.default_rng(3)
    tau = torch.tensor(rng.uniform(0.5, 9.0, n))
    relax = torch.tensor(rng.uniform(0.5, 5.0, n))
    v = torch.tensor(rng.uniform(5.0, 35.0, n))
    vd = v + torch.tensor(rng.uniform(-3.0, 5.0, n))
    cases = {
        "no leader": (torch.full((n,), NO_LEADER_GAP_M), torch.zeros(n)),
        # a leader so far ahead and fast that gap / tau stays above the desired speed for the 3 s
        "free flow": (tau * (vd + 5.0) + 3.0 * 40.0, v + 10.0),
        "steady": (v.clamp(min=15.0) * tau, v.clamp(min=15.0)),  # gaps above MIN_GAP_M
    }
    for name, (gap, lead) in cases.items():
        speed = lead if name == "steady" else v
        desired = speed + 3.0 if name == "steady" else vd
        plain = _both(speed, gap, lead, tau, desired, relax, 30, **braking)
        term = _both(speed, gap, lead, tau, desired, relax, 30, **braking, velocity_difference=True)
        torch.testing.assert_close(term["torch"], plain["torch"], rtol=0, atol=ATOL_F64_M, msg=name)
        if name == "steady":  # time headway exactly tau: constant speed
            t = torch.arange(1, 31, dtype=torch.float64) * 0.1
            torch.testing.assert_close(term["torch"], lead[:, None] * t, rtol=0, atol=1e-9)
    speed = v.clamp(min=15.0)
    closing = (speed * tau, speed - 4.0)
    plain = _both(speed, *closing, tau, speed + 3.0, relax, 30, **braking)
    term = _both(speed, *closing, tau, speed + 3.0, relax, 30, **braking, velocity_difference=True)
    moved = (term["torch"] - plain["torch"]).abs().amax(dim=1)
    if braking:  # the gain follows the (shorter) braking relaxation time: 0 where that is stable with room
        assert int((moved > 0.01).sum()) > 20
        return
    # the gain is 0 where the plain law is stable with room: relax <= tau / (2 STRING_MARGIN)
    unstable = relax > tau / (2 * STRING_MARGIN)
    assert 20 < int(unstable.sum()) < n
    assert bool((moved[unstable] > 0.01).all()), f"the term ignored {int((moved[unstable] <= 0.01).sum())} followers"
    early = term["torch"][unstable, 9] < plain["torch"][unstable, 9]  # at 1 s: it brakes sooner for the slower leader
    assert bool(early.all())
    assert float(moved[~unstable].max()) <= ATOL_F64_M


def _closing_in(n: int = 300, seed: int = 4) -> tuple[torch.Tensor, ...]:
    """Followers at their leader's speed with gaps of 1.2 to 2 times the headway tau (float64 [n] each): speed,
    gap, leader speed, tau, a desired speed just above the present speed, and slow relaxation times (2 to 5 s)."""
    rng = np.random.default_rng(seed)
    tau = torch.tensor(rng.uniform(0.8, 2.5, n))
    v = torch.tensor(rng.uniform(15.0, 30.0, n))
    gap = v * tau * torch.tensor(rng.uniform(1.2, 2.0, n))
    return v, gap, v.clone(), tau, v + 1.0, torch.tensor(rng.uniform(2.0, 5.0, n))


def _headway_at_3s(x: torch.Tensor, gap: torch.Tensor, lead: torch.Tensor) -> torch.Tensor:
    """Time headway (s) [n] after 3 s of positions x [n, 30] (m) behind a leader at constant speed."""
    return (gap + 3.0 * lead - x[:, -1]) / ((x[:, -1] - x[:, -2]) / 0.1)


@pytest.mark.parametrize("velocity_difference", [False, True])
def test_the_headway_options_close_up_to_a_shorter_headway(velocity_difference):
    """A follower kept further back than tau by a desired speed just above its own (how the decoder learns it)
    and a slow relaxation: the approach speed lets it close up, the relaxation cap makes it get there within 3 s;
    neither changes a follower without a leader, nor the plans when off (0)."""
    v, gap, lead, tau, vd, relax = _closing_in()
    run = {
        name: _both(v, gap, lead, tau, vd, relax, 30, velocity_difference=velocity_difference, **kw)["torch"]
        for name, kw in {
            "off": {},
            "zeros": {"relax_headway_ratio": 0.0, "approach_speed_mps": 0.0},
            "approach": {"approach_speed_mps": 6.0},
            "both": {"approach_speed_mps": 6.0, "relax_headway_ratio": 0.5},
        }.items()
    }
    assert torch.equal(run["zeros"], run["off"])
    lo, hi = REACHABLE_ACCEL_MPS2  # followers that can reach tau in 3 s, as the knob's authority counts them
    accel = required_acceleration(gap, lead, v, tau, 3.0)
    reach = (accel >= lo) & (accel <= hi)
    assert 50 < int(reach.sum()) < len(v)
    error = {k: (_headway_at_3s(x, gap, lead) / tau - 1.0).abs()[reach] for k, x in run.items()}
    assert float((error["off"] <= 0.15).float().mean()) < 0.1  # the desired speed holds it back
    assert float(error["approach"].median()) < float(error["off"].median())
    assert float((error["both"] <= 0.15).float().mean()) > 0.95
    # the relaxation cap alone shortens the relaxation times above c tau: a follower at headway tau behind a leader
    # 3 m/s slower responds differently (under the plain law: brakes sooner; the velocity-difference term's gain
    # falls as the relaxation rate rises, so there it first brakes less) and the others keep their plans
    steady, slower = v * tau, lead - 3.0
    options = {"velocity_difference": velocity_difference}
    capped = _both(v, steady, slower, tau, vd, relax, 30, **options, relax_headway_ratio=0.5)["torch"]
    plain = _both(v, steady, slower, tau, vd, relax, 30, **options)["torch"]
    slow = relax > 0.5 * tau
    assert 50 < int(slow.sum()) <= len(v)
    assert bool(((capped - plain).abs().amax(dim=1)[slow] > 1e-3).all())
    if not velocity_difference:
        assert bool((capped[slow, 9] < plain[slow, 9] - 1e-3).all())
    keep = _closing_in(seed=5)
    fast_relax = 0.4 * keep[3]  # below c tau throughout
    torch.testing.assert_close(
        _both(*keep[:5], fast_relax, 30, **options, relax_headway_ratio=0.5)["torch"],
        _both(*keep[:5], fast_relax, 30, **options)["torch"],
        rtol=0,
        atol=0,
    )
    # no leader: the approach speed does not apply
    none = torch.full_like(gap, NO_LEADER_GAP_M), torch.zeros_like(lead)
    alone = _both(v, *none, tau, vd, relax, 30, velocity_difference=velocity_difference, approach_speed_mps=6.0)
    plain = _both(v, *none, tau, vd, relax, 30, velocity_difference=velocity_difference)
    torch.testing.assert_close(alone["torch"], plain["torch"], rtol=0, atol=0)


def test_unknown_rollout_is_refused_with_the_choices():
    one = torch.ones(1)
    with pytest.raises(ValueError, match="'torch' to train, 'numba' to infer"):
        car_following_rollout(one, one, one, one, one, one, 30, rollout="numpy")


def test_numba_rollout_refuses_inputs_that_need_gradients():
    one = torch.ones(1)
    with pytest.raises(ValueError, match="use rollout='torch'"):
        car_following_rollout(one, one, one, one, one, one.requires_grad_(True), 30, rollout="numba")
    with torch.no_grad():  # the same inputs without gradients are fine
        assert car_following_rollout(one, one, one, one, one, one, 30, rollout="numba").shape == (1, 30)


def test_kinematic_sampling_keeps_the_plans_speed_continuous():
    """Sampled on the substeps' constant-acceleration motion, a plan's 0.1 s accelerations stay within the
    rollout's soft limits (3 m/s^2 up, 8 down); linear interpolation between 0.3 s substeps makes the speed jump
    at each substep boundary, so the same rollout shows accelerations far beyond them."""
    rng = np.random.default_rng(5)
    n = 300
    v = torch.tensor(rng.uniform(5.0, 30.0, n))
    gap = torch.tensor(rng.uniform(5.0, 120.0, n))
    lead = torch.tensor(rng.uniform(0.0, 30.0, n))
    tau = torch.tensor(rng.uniform(0.8, 3.0, n))
    vd = v + torch.tensor(rng.uniform(-5.0, 8.0, n))
    relax = torch.tensor(rng.uniform(0.3, 3.0, n))
    peak = {}
    for kinematic in (False, True):
        x = _both(v, gap, lead, tau, vd, relax, 30, kinematic_sampling=kinematic)["numba"]
        x = torch.cat([torch.zeros(n, 1, dtype=x.dtype), x], dim=1)
        speed = torch.diff(x, dim=1) / 0.1
        accel = torch.diff(torch.cat([v.unsqueeze(1), speed], dim=1), dim=1)[:, 1:] / 0.1
        peak[kinematic] = (float(accel.max()), float(accel.min()))
    assert peak[True][0] <= 3.0 + 1e-6 and peak[True][1] >= -8.0 - 1e-6, peak
    assert peak[False][0] > 4.0 or peak[False][1] < -10.0, peak


def test_a_follower_cut_in_on_at_its_own_speed_brakes_gently_with_the_cut_in_option():
    """A car at the follower's speed 12 m ahead (time headway 0.5 s against a commanded 2 s): the optimal-velocity
    law slows it to 14 m/s within 3 s; with ``cut_in_braking_mps2`` the braking stays about that limit."""
    one = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    args = (one(24.0), one(12.0), one(24.0), one(2.0), one(26.0), one(2.0), 30)
    for rollout in ("torch", "numba"):
        plain = car_following_rollout(*args, rollout=rollout)[0].numpy()
        gentle = car_following_rollout(*args, rollout=rollout, cut_in_braking_mps2=2.0)[0].numpy()
        speed = lambda x: np.diff(np.concatenate([[0.0], x])) / 0.1  # noqa: E731
        assert speed(plain).min() < 15.0  # the plain law drops the follower's speed by 10 m/s
        assert speed(gentle).min() > 24.0 - 2.0 * 3.0 - 0.5 and gentle[-1] > plain[-1] + 10.0
        # a slower leader still gets the full braking
        slow = car_following_rollout(*args[:2], one(18.0), *args[3:], rollout=rollout, cut_in_braking_mps2=2.0)
        assert speed(slow[0].numpy()).min() < 15.0
