"""String stability of the car-following rollout: a speed dip of a platoon's leader must not grow along it.

A platoon of ``PLATOON`` followers starts in steady following at ``V_EQ_MPS`` with time headway tau; the leader's
speed drops by ``DROP_MPS`` for ``DROP_S`` seconds, then comes back. Each follower's dip is ``V_EQ_MPS`` minus its
least speed. Every follower is driven by :func:`generators.car_following.car_following_rollout` itself (the numba
kernel; the parity tests in test_car_following.py tie it to the torch rollout), all followers in one batched call
per step, in two ways:

- ``"replan"`` (receding horizon, how a plan is used): every 0.1 s each follower plans with its present speed, gap
  and its leader's present speed, and advances along the first 0.1 s of the plan, leaving at the plan's speed
  there (the slope of the plan's positions between 0.1 and 0.2 s); the plans are 0.3 s long, whose first 0.1 s
  is that of a 3 s plan (the same first substep);
- ``"substep"`` (the law stepped directly): every 0.3 s each follower takes one substep of the law (a 0.3 s
  rollout: one substep, with its end speed recovered from the trapezoidal position) behind its leader's present
  speed, the leader's speed changing between substeps. This is the discrete system whose linear condition the
  module docstring of generators.car_following states, and the stricter of the two (the plain law's dips grow
  more in it).

Scores are in prior-sigma units (tau = exp(mu - sigma * score)); the priors span the range a checkpoint has:
``mu`` in [0.6, 1.3] and ``sigma`` in [0.2, 0.4] (tau from 0.55 s to 12 s), with the retrained model's
``mu = ln 2.18``, ``sigma = 0.3``, and the bundled checkpoint's. Relaxation times at both ends and the middle of
the decoder's [0.5, 5] s.

``python -m tests.test_string_stability`` prints the last / first dip ratios of both laws.
"""

from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import pytest
import torch

from generators.car_following import DT_S, SUBSTEP_S, car_following_rollout

PLATOON = 20  # followers behind the leader
V_EQ_MPS = 25.0  # steady speed
V_DESIRED_MPS = 30.0  # every follower's desired speed: above V_EQ_MPS, so following binds
DROP_MPS = 3.0  # the leader's speed drop
DROP_S = 2.0  # and how long it lasts
#: Largest growth of the dip from one follower to the next that counts as none (m/s): float64 rounding.
TOLERANCE_MPS = 1e-6
#: Aggressiveness priors (mu, sigma of ln tau): the retrained model's, the bundled checkpoint's of 0.3.0 and the
#: corners of the range with the shortest and the longest headways.
PRIORS = {"retrained": (math.log(2.18), 0.3), "bundled": (1.22, 0.29), "short": (0.6, 0.4), "long": (1.3, 0.4)}
SCORES = (-3.0, 0.0, 1.5, 3.0)
RELAX_S = (0.5, 2.75, 5.0)
MODES = ("replan", "substep")
#: Braking options of the rollout: none, the bundled checkpoint's urgency, prompt and urgent braking.
BRAKING = {
    "none": {},
    "urgency_1": {"braking_urgency_power": 1.0},
    "brake_0.6_urgency_2": {"braking_relax_s": 0.6, "braking_urgency_power": 2.0},
}
#: The headway options of the rollout (with the bundled recipe's braking urgency), each run with the desired
#: speed above the platoon's and with one just above it (how the decoder learns it, where the approach speed binds).
HEADWAY_OPTIONS = {
    "relax_ratio_0.5": {"relax_headway_ratio": 0.5, "braking_urgency_power": 1.0},
    "approach_6": {"approach_speed_mps": 6.0, "braking_urgency_power": 1.0},
    "both": {"relax_headway_ratio": 0.5, "approach_speed_mps": 6.0, "braking_urgency_power": 1.0},
    "both_ratio_1": {"relax_headway_ratio": 1.0, "approach_speed_mps": 6.0, "braking_urgency_power": 1.0},
    "both_cut_in_2": {
        "relax_headway_ratio": 0.5,
        "approach_speed_mps": 6.0,
        "braking_urgency_power": 1.0,
        "cut_in_braking_mps2": 2.0,
    },
}
DESIRED_MPS = (V_DESIRED_MPS, V_EQ_MPS + 1.0)
CASES = list(itertools.product(PRIORS, SCORES, RELAX_S))


def headway(prior: str, score: float) -> float:
    """Time headway tau (s) at an aggressiveness score under one of the ``PRIORS``."""
    mu, sigma = PRIORS[prior]
    return math.exp(mu - sigma * score)


def leader(t: float, drop_mps: float = DROP_MPS) -> tuple[float, float]:
    """The leader's position (m, 0 at t = 0) and speed (m/s) at time t (s): ``drop_mps`` slower for t < DROP_S."""
    slow = t < DROP_S - 1e-9
    return V_EQ_MPS * t - drop_mps * min(t, DROP_S), V_EQ_MPS - (drop_mps if slow else 0.0)


def platoon_dips(
    tau: np.ndarray,
    relax: np.ndarray,
    mode: str,
    velocity_difference: bool,
    braking: dict | None = None,
    drop_mps: float = DROP_MPS,
    desired_mps: float = V_DESIRED_MPS,
) -> np.ndarray:
    """Speed dips [P, PLATOON] (m/s) of P platoons at once (tau [P] s, relax [P] s), followers in order;
    ``braking``: further keywords of the rollout."""
    p = len(tau)
    dt = DT_S if mode == "replan" else SUBSTEP_S
    steps = 3  # a 0.3 s plan: one substep, the same as the first of a 3 s plan's
    t_end = 20.0 + PLATOON * (1.5 * float(np.max(tau)) + float(np.max(relax)))  # the last dip is over by then
    taus = torch.tensor(np.repeat(tau, PLATOON))
    relaxes = torch.tensor(np.repeat(relax, PLATOON))
    desired = torch.full((p * PLATOON,), desired_mps, dtype=torch.float64)
    x = -np.arange(PLATOON + 1)[None, :] * V_EQ_MPS * tau[:, None]  # [P, 1 + PLATOON]; column 0 is the leader
    v = np.full_like(x, V_EQ_MPS)
    v_min = v[:, 1:].copy()
    for k in range(int(round(t_end / dt))):
        x[:, 0], v[:, 0] = leader(k * dt, drop_mps)
        plan = car_following_rollout(
            torch.tensor(v[:, 1:].ravel()), torch.tensor((x[:, :-1] - x[:, 1:]).ravel()),
            torch.tensor(v[:, :-1].ravel()), taus, desired, relaxes, steps, **(braking or {}),
            velocity_difference=velocity_difference, rollout="numba",
        ).numpy()  # fmt: skip
        if mode == "replan":  # the first 0.1 s of the plan, and the plan's speed there
            advance = plan[:, 0].reshape(p, PLATOON)
            v[:, 1:] = advance / dt
        else:  # one substep; its trapezoidal position gives its end speed
            advance = plan[:, 2].reshape(p, PLATOON)
            v[:, 1:] = 2.0 * advance / dt - v[:, 1:]
        x[:, 1:] += advance
        np.minimum(v_min, v[:, 1:], out=v_min)
    return V_EQ_MPS - v_min


@functools.cache
def _all_dips(
    mode: str, velocity_difference: bool, braking: str, desired_mps: float = V_DESIRED_MPS
) -> dict[tuple, np.ndarray]:
    """The dips of every case of ``CASES``, from one batched simulation; ``braking`` names an entry of
    ``BRAKING`` or ``HEADWAY_OPTIONS``."""
    tau = np.array([headway(prior, score) for prior, score, _ in CASES])
    relax = np.array([r for *_, r in CASES])
    options = {**BRAKING, **HEADWAY_OPTIONS}[braking]
    dips = platoon_dips(tau, relax, mode, velocity_difference, options, desired_mps=desired_mps)
    return dict(zip(CASES, dips, strict=True))


def growth(dips: np.ndarray) -> str | None:
    """Why a platoon's dips [PLATOON] amplify, or None where they do not."""
    if dips[0] <= 0.0:
        return f"the first follower did not slow down (dip {dips[0]:.3g} m/s)"
    step = np.diff(dips)
    if step.max() > TOLERANCE_MPS:
        i = int(step.argmax())
        return f"follower {i + 2}'s dip {dips[i + 1]:.4f} m/s exceeds follower {i + 1}'s {dips[i]:.4f} m/s"
    if dips[-1] > dips[0]:
        return f"the last dip {dips[-1]:.4f} m/s exceeds the first's {dips[0]:.4f} m/s"
    return None


@pytest.mark.parametrize("relax", RELAX_S)
@pytest.mark.parametrize("score", SCORES)
@pytest.mark.parametrize("prior", list(PRIORS))
@pytest.mark.parametrize("mode", MODES)
def test_the_velocity_difference_term_does_not_amplify_a_dip(mode, prior, score, relax):
    dips = _all_dips(mode, True, "none")[(prior, score, relax)]
    reason = growth(dips)
    assert reason is None, f"tau {headway(prior, score):.2f} s, relax {relax} s: {reason}"
    assert dips[0] <= DROP_MPS + TOLERANCE_MPS


@pytest.mark.parametrize("braking", [b for b in BRAKING if b != "none"])
@pytest.mark.parametrize("mode", MODES)
def test_the_braking_options_keep_it_stable(mode, braking):
    dips = _all_dips(mode, True, braking)
    failures = {case: growth(d) for case, d in dips.items() if growth(d) is not None}
    assert not failures, f"{len(failures)} of {len(dips)} platoons amplify, e.g. {next(iter(failures.items()))}"


@pytest.mark.parametrize("desired", DESIRED_MPS)
@pytest.mark.parametrize("option", list(HEADWAY_OPTIONS))
@pytest.mark.parametrize("mode", MODES)
def test_the_headway_options_keep_it_stable(mode, option, desired):
    """The relaxation cap and the approach speed keep every platoon of ``CASES`` (scores -3, 0, +1.5, +3) from
    amplifying the dip, with the velocity-difference term."""
    dips = _all_dips(mode, True, option, desired)
    failures = {case: growth(d) for case, d in dips.items() if growth(d) is not None}
    assert not failures, f"{len(failures)} of {len(dips)} platoons amplify, e.g. {next(iter(failures.items()))}"
    assert max(float(d[0]) for d in dips.values()) <= DROP_MPS + TOLERANCE_MPS


@pytest.mark.parametrize("mode", MODES)
def test_the_plain_law_amplifies_where_relax_exceeds_half_tau(mode):
    """The optimal-velocity law alone fails the same test where its relaxation time is well above tau / 2 (so the
    test can fail), and passes it where the relaxation time is below tau / 2 (so it fails for that reason)."""
    dips = _all_dips(mode, False, "none")
    for (prior, score, relax), d in dips.items():
        tau = headway(prior, score)
        if relax >= 1.25 * tau:
            assert growth(d) is not None, f"tau {tau:.2f} s, relax {relax} s: the plain law's dips do not grow"
        elif relax < tau / 2:
            assert growth(d) is None, f"tau {tau:.2f} s, relax {relax} s: {growth(d)}"


def test_steady_following_stays_steady():
    """Without a speed drop every platoon keeps speed V_EQ_MPS and headway tau: the term adds no drift."""
    tau = np.array([headway(prior, score) for prior, score in itertools.product(PRIORS, SCORES)])
    for mode, options in itertools.product(MODES, [{}, *HEADWAY_OPTIONS.values()]):
        dips = platoon_dips(tau, np.full_like(tau, 5.0), mode, True, options, drop_mps=0.0)
        assert np.abs(dips).max() < 1e-9, options


def main() -> None:
    """Print the last / first dip ratio of the plain law and of the velocity-difference term, per case."""
    for mode in MODES:
        new, old = _all_dips(mode, True, "none"), _all_dips(mode, False, "none")
        print(f"mode {mode}: dip ratio last / first follower (* = a dip grows along the platoon)")
        for prior, score in itertools.product(PRIORS, SCORES):
            cells = []
            for relax in RELAX_S:
                a, b = old[(prior, score, relax)], new[(prior, score, relax)]
                cells.append(
                    f"relax {relax:4}: plain {a[-1] / a[0]:7.3f}{'*' if growth(a) else ' '} "
                    f"term {b[-1] / b[0]:6.3f}{'*' if growth(b) else ' '}"
                )
            print(f"  {prior:9} score {score:+4} tau {headway(prior, score):5.2f} s | " + " | ".join(cells))


if __name__ == "__main__":
    main()
