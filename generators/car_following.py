"""The car-following rollout under TAE's decoder: the longitudinal base motion its residual is added to.

Two implementations of one law, one per use:

- :func:`car_following_rollout` with ``rollout="torch"``: torch operators in the inputs' dtype, differentiable and
  traceable (training, TorchScript);
- :func:`follow_leader`, a numba kernel in float64 (inference): :func:`car_following_rollout` with
  ``rollout="numba"`` runs it on torch tensors, and :mod:`generators.cpu_inference` runs it inside its decoder.

Every option of the law (braking relaxation cap, braking urgency, velocity-difference term, relaxation cap relative
to the headway, approach speed, gentle braking for a leader that is not slower) is implemented in both and nowhere
else; the parity test (``tests/test_car_following.py``) checks that they agree and that each option changes both.

The headway options (``relax_headway_ratio``, ``approach_speed_mps``) keep the linear analysis below: the
relaxation cap only sets which ``k`` the gain sees, and the approach speed only raises the speed cap above the
leader's speed, so steady following stays in the following regime (``gap / tau < cap``) and keeps headway tau.

String stability (``velocity_difference``). Linearized about steady following (speed V, gap V tau) in the
following regime, the law is ``a = k (gap / tau - v) + lam (v_lead - v)`` with ``k = 1 / relax`` and ``lam`` the
velocity-difference gain (0 = the plain optimal-velocity law). Integrated as the rollout integrates it (substeps of
h s, ``v' = v + h a``, gaps moved by the trapezoid of both speeds), a follower's speed answers its leader's through

    G(z) = (c (z + 1) + h lam (z - 1)) / ((z - 1)^2 + h (k + lam) (z - 1) + c (z + 1)),   c = h^2 k / (2 tau),

and ``|G(exp(i w h))| <= 1`` at every frequency (no speed dip grows along a platoon) exactly when

    1 / tau - k / 2  <=  lam  <=  1 / h - k / 2

(``|D|^2 - |N|^2`` is linear in ``sin(w h / 2)^2``, so the two ends of the band decide it; the left bound is the
continuous-time one, ``lam + k / 2 >= 1 / tau``, and with ``lam = 0`` it is the optimal-velocity law's
``relax <= tau / 2``, which learned relaxation times break). The rollout takes
``lam = STRING_MARGIN / tau - k / 2`` floored at 0 (a follower that is stable without the term keeps the plain law)
and capped at ``1 / h - k / 2``; with ``k`` the relaxation rate actually used in that substep (accelerating, or
braking with the braking options), it meets the condition with room for every ``tau >= STRING_MARGIN * h`` (0.45 s
at 0.3 s substeps) and every relaxation time, and the step is locally stable too (``h (k + lam) < 2``). The term
vanishes in steady following (``v = v_lead``), so steady following keeps time headway exactly tau, and it acts only
behind a leader (the gap given is below ``NO_LEADER_GAP_M``) while following binds (``gap / tau < v_desired``), not
in free flow.

The CPU backend compiles the kernel's source again inside its decoder (with its fastmath flags), and numba's cache
of that decoder only notices changes of ``generators/cpu_kernels.py``: after editing the kernel here, delete
``generators/__pycache__/cpu_kernels*.nbi`` (or touch cpu_kernels.py).
"""

from __future__ import annotations

import numba
import numpy as np
import torch

from generators.tae_features import NO_LEADER_GAP_M

DT_S = 0.1  # s, sampling period of the rollout's output (10 Hz)
SUBSTEP_S = 0.3  # s, integration step of the car-following rollout
MIN_GAP_M = 7.0  # m, the gap the optimal velocity is computed from never goes below this
#: String-stability margin of the velocity-difference term: the gain makes ``lam + k / 2 = STRING_MARGIN / tau``,
#: half as much again as the linear condition's least ``1 / tau`` (see the module docstring).
STRING_MARGIN = 1.5
#: ``rollout`` values of :func:`car_following_rollout`: differentiable torch operators, or the numba kernel.
ROLLOUTS = ("torch", "numba")


def substeps(steps: int, substep_s: float = SUBSTEP_S) -> tuple[int, float]:
    """Number of integration substeps and their length (s) for a horizon of ``steps`` samples of ``DT_S``."""
    horizon = steps * DT_S
    n_sub = int(round(horizon / substep_s))
    return n_sub, horizon / n_sub


@numba.njit(cache=True)  # IEEE arithmetic, no fastmath: the float64 operations in the order written
def follow_leader(
    v_now, gap, lead_speed, tau, v_desired, relax, brake_relax, n_sub, h, min_gap_m, urgency_power,
    velocity_difference, relax_ratio, approach_speed, cut_in_braking, coarse, coarse_v,
):  # pragma: no cover - compiled  # fmt: skip
    """One follower's positions ``coarse`` and speeds ``coarse_v`` [n_sub + 1] (m from now and m/s, at 0, h, 2h,
    ... s) under the law of :func:`car_following_rollout` (all arguments scalars: speeds m/s, gap m, times s;
    ``velocity_difference`` bool; ``relax_ratio``, ``approach_speed`` and ``cut_in_braking`` 0 = off)."""
    v = max(v_now, 0.0)
    lead_step = lead_speed * h
    has_leader = gap < NO_LEADER_GAP_M
    behind_leader = velocity_difference and has_leader
    if relax_ratio > 0:
        relax_cap = max(relax_ratio * tau, h)
        relax = min(relax, relax_cap)
        brake_relax = min(brake_relax, relax_cap)
    speed_cap = v_desired
    if approach_speed > 0 and has_leader:
        speed_cap = max(v_desired, lead_speed + approach_speed)
    x = 0.0
    coarse[0] = 0.0
    coarse_v[0] = v
    for i in range(n_sub):
        follow = max(gap, min_gap_m) / tau
        v_opt = min(speed_cap, follow)
        dv = v_opt - v
        if dv > 0:
            relax_now = relax
        elif urgency_power > 0:
            relax_now = max(brake_relax * min(max(v_opt / max(v, 1e-3), 0.0), 1.0) ** urgency_power, h)
        else:
            relax_now = brake_relax
        acc = dv / relax_now
        if behind_leader and follow < speed_cap:
            half_rate = 0.5 / relax_now
            gain = min(max(STRING_MARGIN / tau - half_rate, 0.0), 1.0 / h - half_rate)
            acc = acc + gain * (lead_speed - v)
        limit = 3.0 if acc > 0 else 8.0  # soft limits: 3 tanh(a / 3) accelerating, 8 tanh(a / 8) braking
        if cut_in_braking > 0 and acc < 0 and has_leader and lead_speed >= v:
            limit = cut_in_braking  # a leader that is not slower: brake gently, the gap opens by itself
        acc = limit * np.tanh(acc / limit)
        v_next = max(v + acc * h, 0.0)
        step = 0.5 * (v + v_next) * h
        x = x + step
        coarse[i + 1] = x
        coarse_v[i + 1] = v_next
        gap = gap + lead_step - step
        v = v_next


@numba.njit(cache=True)
def sample_times(steps, n_sub, h):  # pragma: no cover - compiled
    """Where the 0.1 s samples 1..steps fall on the substep grid: index of the substep before [steps] (int64)
    and the fraction of the way to the next [steps]."""
    lo = np.empty(steps, np.int64)
    frac = np.empty(steps)
    for j in range(steps):
        t = (j + 1) * DT_S / h
        lo[j] = min(int(np.floor(t)), n_sub - 1)
        frac[j] = t - lo[j]
    return lo, frac


@numba.njit(cache=True)
def sample_position(coarse, coarse_v, k, frac, h, kinematic):  # pragma: no cover - compiled
    """Position (m) a fraction ``frac`` of the way through substep ``k`` of :func:`follow_leader`'s output:
    on the substep's constant-acceleration motion (``kinematic``; speed continuous) or linearly between its ends
    (speed constant within a substep and jumping between them)."""
    if kinematic:
        return coarse[k] + frac * h * (coarse_v[k] + 0.5 * frac * (coarse_v[k + 1] - coarse_v[k]))
    return coarse[k] * (1 - frac) + coarse[k + 1] * frac


@numba.njit(cache=True)
def follow_leaders(
    v_now, gap, lead_speed, tau, v_desired, relax, brake_relax, steps, n_sub, h, min_gap_m, urgency_power,
    velocity_difference, relax_ratio, approach_speed, cut_in_braking, kinematic,
):  # pragma: no cover - compiled  # fmt: skip
    """:func:`follow_leader` for B followers (float64 arrays [B]) sampled every 0.1 s (:func:`sample_position`)
    -> positions [B, steps] (m)."""
    b_count = v_now.shape[0]
    out = np.empty((b_count, steps))
    coarse = np.empty(n_sub + 1)
    coarse_v = np.empty(n_sub + 1)
    lo, frac = sample_times(steps, n_sub, h)
    for b in range(b_count):
        follow_leader(
            v_now[b], gap[b], lead_speed[b], tau[b], v_desired[b], relax[b], brake_relax[b], n_sub, h, min_gap_m,
            urgency_power, velocity_difference, relax_ratio, approach_speed, cut_in_braking, coarse, coarse_v,
        )  # fmt: skip
        for j in range(steps):
            out[b, j] = sample_position(coarse, coarse_v, lo[j], frac[j], h, kinematic)
    return out


def car_following_rollout(
    v_now: torch.Tensor,
    gap_now: torch.Tensor,
    lead_speed: torch.Tensor,
    tau: torch.Tensor,
    v_desired: torch.Tensor,
    relax_s: torch.Tensor,
    steps: int,
    min_gap_m: float = MIN_GAP_M,
    substep_s: float = SUBSTEP_S,
    braking_relax_s: float = 0.0,
    braking_urgency_power: float = 0.0,
    velocity_difference: bool = False,
    relax_headway_ratio: float = 0.0,
    approach_speed_mps: float = 0.0,
    kinematic_sampling: bool = False,
    rollout: str = "torch",
    cut_in_braking_mps2: float = 0.0,
) -> torch.Tensor:
    """Longitudinal positions [B, steps] (m from now, every 0.1 s) of a follower under an optimal-velocity law.

    The follower relaxes within ``relax_s`` seconds toward ``min(v_desired, gap / tau)`` (with ``gap`` the
    front-to-front distance, floored at ``min_gap_m``), the speed at which its time headway would be ``tau`` (s):
    steady following has exactly the headway of the aggressiveness latent, and a shorter ``tau`` never gives less
    progress. Slowing down, it relaxes within at most ``braking_relax_s`` seconds (0 = ``relax_s`` either way),
    times ``(v_target / v) ** braking_urgency_power`` (0 = off). With ``velocity_difference``, behind a leader
    (``gap_now < NO_LEADER_GAP_M``) and while following binds (``gap / tau < v_desired``), the acceleration also
    has ``lam * (lead_speed - v)`` with the string-stabilizing gain ``lam`` of the module docstring (1/s), which
    vanishes in steady following; off = the plain optimal-velocity law. With ``relax_headway_ratio`` c > 0 both
    relaxation times are at most ``c * tau`` (at least one substep), so a driver commanded a short headway also
    responds fast enough to reach it within the horizon (0 = off). With ``approach_speed_mps`` A > 0, behind a
    leader the target speed is ``min(max(v_desired, lead_speed + A), gap / tau)``: a follower closes up to its
    headway at up to A m/s faster than its leader whatever its decoded desired speed (0 = off). The leader keeps
    its speed. With ``cut_in_braking_mps2`` B > 0, behind a leader that is not slower than the follower the braking is
    soft-limited at B (``B tanh(a / B)``) instead of 8 m/s^2: a follower cut in on by a car at its own speed brakes
    gently and lets the gap open, as the ACC model's constant-acceleration heuristic does (0 = off). Integrated with
    ``substep_s`` steps (semi-implicit in v, exact positions for piecewise-constant acceleration) and sampled at
    0.1 s on that motion with ``kinematic_sampling`` (the samples' speed is continuous), else by linear
    interpolation between substeps (the samples' speed jumps at every substep, and their acceleration spikes).
    Inputs are [B] (speeds m/s, gap m, times s).

    ``rollout``: ``"torch"`` (differentiable, traceable, in the inputs' dtype: training) or ``"numba"`` (the
    inference kernel :func:`follow_leaders` in float64, returned in the inputs' dtype; no gradients).
    """
    if rollout not in ROLLOUTS:
        raise ValueError(f"rollout must be one of {ROLLOUTS}, got {rollout!r}; use 'torch' to train, 'numba' to infer")
    n_sub, h = substeps(steps, substep_s)
    relax = relax_s.clamp(min=h)
    brake_relax = relax.clamp(max=braking_relax_s) if braking_relax_s > 0 else relax
    if rollout == "numba":
        arrays = (v_now, gap_now, lead_speed, tau, v_desired, relax, brake_relax)
        if torch.jit.is_tracing() or (torch.is_grad_enabled() and any(a.requires_grad for a in arrays)):
            raise ValueError("rollout='numba' has no gradients and cannot be traced; use rollout='torch' for that")
        out = follow_leaders(
            *(a.detach().cpu().numpy().astype(np.float64) for a in arrays),
            steps,
            n_sub,
            h,
            float(min_gap_m),
            float(braking_urgency_power),
            bool(velocity_difference),
            float(relax_headway_ratio),
            float(approach_speed_mps),
            float(cut_in_braking_mps2),
            bool(kinematic_sampling),
        )
        return torch.as_tensor(out, dtype=v_now.dtype, device=v_now.device)
    if relax_headway_ratio > 0:
        relax_cap = (relax_headway_ratio * tau).clamp(min=h)
        relax = torch.minimum(relax, relax_cap)
        brake_relax = torch.minimum(brake_relax, relax_cap)
    v = v_now.clamp(min=0.0)
    gap = gap_now
    has_leader = gap_now < NO_LEADER_GAP_M
    behind_leader = has_leader if velocity_difference else None
    speed_cap = v_desired
    if approach_speed_mps > 0:
        speed_cap = torch.where(has_leader, torch.maximum(v_desired, lead_speed + approach_speed_mps), v_desired)
    x = torch.zeros_like(v_now)
    xs, vs = [x], [v]
    for _ in range(n_sub):
        follow = gap.clamp(min=min_gap_m) / tau
        v_opt = torch.minimum(speed_cap, follow)
        dv = v_opt - v
        braking = brake_relax
        if braking_urgency_power > 0:
            ratio = (v_opt / v.clamp(min=1e-3)).clamp(min=0.0, max=1.0)
            braking = (brake_relax * ratio**braking_urgency_power).clamp(min=h)
        relax_now = torch.where(dv > 0, relax, braking)
        acc = dv / relax_now
        if velocity_difference:
            half_rate = 0.5 / relax_now
            gain = torch.minimum((STRING_MARGIN / tau - half_rate).clamp(min=0.0), 1.0 / h - half_rate)
            acc = acc + torch.where(behind_leader & (follow < speed_cap), gain, 0.0) * (lead_speed - v)
        braking_limit = 8.0
        if cut_in_braking_mps2 > 0:  # a leader that is not slower: brake gently
            braking_limit = torch.where(has_leader & (lead_speed >= v), cut_in_braking_mps2, 8.0)
        acc = torch.where(acc > 0, 3.0 * torch.tanh(acc / 3.0), braking_limit * torch.tanh(acc / braking_limit))
        v_next = (v + acc * h).clamp(min=0.0)
        step = 0.5 * (v + v_next) * h
        x = x + step
        gap = gap + lead_speed * h - step
        v = v_next
        xs.append(x)
        vs.append(v)
    coarse = torch.stack(xs, dim=1)  # [B, n_sub + 1] at 0, h, 2h, ...
    t = torch.arange(1, steps + 1, dtype=v_now.dtype, device=v_now.device) * DT_S / h
    lo = t.floor().long().clamp(max=n_sub - 1)
    frac = (t - lo.to(t.dtype)).view(1, -1)
    if kinematic_sampling:  # as sample_position
        coarse_v = torch.stack(vs, dim=1)
        return coarse[:, lo] + frac * h * (coarse_v[:, lo] + 0.5 * frac * (coarse_v[:, lo + 1] - coarse_v[:, lo]))
    return coarse[:, lo] * (1 - frac) + coarse[:, lo + 1] * frac
