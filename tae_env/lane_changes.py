"""Lane changes: the lane-change process of free TAE drivers, feasibility, gap acceptance, route changes before a
lane ends, and the MOBIL lane changes of the IDM vehicles; functions over a :class:`tae_env.scene.Scene`."""

from __future__ import annotations

import math

import numpy as np
import torch

from generators.lane_change_decision import DECISION_HORIZON_S, LANE_SEARCH_M, decision_features
from generators.population import COOLNESS, trait_medians
from tae_env import traffic
from tae_env.scene import OBSTACLE, Scene
from tae_env.traffic import IDM

#: A lane that ends within this distance (m) makes its TAE vehicles change toward the continuing lane.
LANE_END_WARNING_M = 150.0
#: Length (s) of the window over which intention labels and probabilities are defined (2 s history + 3 s future).
INTENTION_WINDOW_S = 5.0


def decision_windows(scene: Scene, rows: np.ndarray) -> dict[str, torch.Tensor]:
    """The present frame of each row's surroundings laid out as a dataset window's (positions relative to the row,
    world axes), as :func:`generators.lane_change_decision.decision_features` reads it: every other vehicle and
    obstacle on the road as a neighbour, and the lane-graph nodes within ``LANE_SEARCH_M`` + 10 m along the road."""
    s = scene.traffic
    others = np.flatnonzero(s.active)
    rel_x = s.x[others][None, :] - s.x[rows, None]  # [R, K]
    rel_y = s.y[others][None, :] - s.y[rows, None]
    vx, vy = s.vx, s.vy
    nbr = np.zeros((len(rows), len(others), 1, 5))
    nbr[:, :, 0, 0], nbr[:, :, 0, 1] = rel_x, rel_y
    nbr[:, :, 0, 2], nbr[:, :, 0, 3] = vx[others][None, :], vy[others][None, :]
    mask = others[None, :] != rows[:, None]
    target = np.zeros((len(rows), 1, 5))
    target[:, 0, 2], target[:, 0, 3] = vx[rows], vy[rows]
    policy = scene.policy
    reach = LANE_SEARCH_M + 10.0
    lo = np.searchsorted(policy.lane_x, s.x[rows] - reach)
    hi = np.searchsorted(policy.lane_x, s.x[rows] + reach)
    m = max(int((hi - lo).max()), 1)
    pick = np.minimum(lo[:, None] + np.arange(m)[None, :], len(policy.lane_x) - 1)
    nodes = policy.lane_nodes.numpy()[pick].astype(np.float64)  # [R, M, 5]
    nodes[..., 0] -= s.x[rows, None]
    nodes[..., 1] -= s.y[rows, None]
    as_t = torch.from_numpy
    return {
        "nbr_hist": as_t(nbr),
        "nbr_mask": as_t(mask[:, :, None]),
        "nbr_size": as_t(np.stack([s.length[others], s.width[others]], -1)[None].repeat(len(rows), 0)),
        "target_size": as_t(np.stack([s.length[rows], s.width[rows]], -1)),
        "target_hist": as_t(target),
        "lane_nodes": as_t(nodes),
        "lane_mask": as_t(np.arange(m)[None, :] < (hi - lo)[:, None]),
    }


def population_safe(u: np.ndarray, feats: dict[str, np.ndarray], side: np.ndarray) -> np.ndarray:
    """[N] whether a change of drivers with scores ``u`` [N] (prior sigmas; aggressiveness -u) into the lane on
    ``side`` [N] (0 left, 1 right; gaps ``feats`` of :func:`decision_features`) passes the synthetic population's
    safety test at the score's trait medians (:func:`generators.population.trait_medians`): bumper gaps of at
    least ``gap_front`` to the new leader and ``gap_rear`` from the new follower, and a braking imposed on the new
    follower of at most ``max_braking_imposed`` m/s^2. The imposed braking is the ACC model's where a cut-in is
    too close for the IIDM: its constant-acceleration heuristic ``-max(dv, 0)^2 / (2 gap)`` (dv the follower's
    closing speed, m/s) less ``COOLNESS`` times the follower's comfortable deceleration (at score 0). A side without
    a neighbour imposes nothing."""
    rows = np.arange(len(u))
    traits = trait_medians(np.asarray(u, dtype=np.float64))
    front, rear = feats["front"][rows, side], feats["rear"][rows, side]
    closing = np.maximum(feats["rear_dv"][rows, side], 0.0)
    comfort = float(trait_medians(0.0)["comfort_decel"])
    imposed = -(closing**2) / (2.0 * np.maximum(rear, 0.1)) - COOLNESS * comfort
    front_ok = np.isnan(front) | (front >= traits["gap_front"])
    rear_ok = np.isnan(rear) | ((rear >= traits["gap_rear"]) & (imposed >= -traits["max_braking_imposed"]))
    return front_ok & rear_ok


def decision_lane_changes(scene: Scene, free: np.ndarray, rng: np.random.Generator) -> None:
    """Free rows start a lane change as TAE's lane-change decision says: it gives the probability of a change to
    each side within ``DECISION_HORIZON_S`` at the driver's score and the neighbouring lanes' gaps, so a row starts
    one in this replan interval with ``p_k * replan_interval / DECISION_HORIZON_S``; the change then begins at once
    (the decision has accepted the gap). One uniform per row from ``rng``."""
    d = scene.drivers
    decision = scene.policy.lane_change_decision
    feats = decision_features(decision_windows(scene, free))
    probs = decision.probabilities(d.u_fixed[free], feats)
    scale = scene.config["replan_interval"] / DECISION_HORIZON_S
    draw = rng.random(len(free))
    left = draw < probs[:, 1] * scale
    right = ~left & (draw < (probs[:, 1] + probs[:, 2]) * scale)
    go = left | right
    if go.any() and scene.config["lane_change_safety"] == "population":
        safe = population_safe(d.u_fixed[free], feats, np.where(left, 0, 1))
        scene.metrics.decision_safety_rejections += int((go & ~safe).sum())
        go &= safe
    if go.any():
        rows = free[go]
        d.intention[rows] = np.where(left[go], 1, 2)
        scores = decision.gap_scores(d.u_fixed[rows], {k: v[go] for k, v in feats.items()}, d.intention[rows] - 1)
        critical = decision.critical_quantiles(scores, rng)
        start_lane_changes(scene, rows, count_infeasible=False)
        ok = d.intention[rows] > 0
        started = rows[ok]
        side = d.intention[started] - 1  # 0 left, 1 right
        picked = np.flatnonzero(go)[ok]
        scene.metrics.add_decision_gaps(feats["front"][picked, side], feats["rear"][picked, side])
        d.critical_z[started] = critical[ok]
        d.decided[started] = True
        d.lane_change_active[started] = True
        scene.metrics.decision_lane_changes += len(started)


def decision_gap_acceptance(scene: Scene, rows: np.ndarray, rng: np.random.Generator) -> None:
    """Gap acceptance of ``rows`` under the lane-change decision, with its critical-gap model.

    A change waiting for its gap (commanded, or a route change before a lane ends) draws its driver's critical-gap
    quantiles once from N(0, 1) (``rng``) and starts when both gaps of the target lane exceed them. Every change
    under way still short of the lane line re-checks its gaps against the same critical gaps (a change the
    decision started drew them at its start): when a gap falls below them it is given up (``decision_aborts``);
    the decision's own changes leave the driver free to decide again, the others wait for another gap.
    """
    d = scene.drivers
    decision = scene.policy.lane_change_decision
    pending = rows[(d.intention[rows] > 0) & ~d.lane_change_active[rows]]
    fresh = pending[np.isnan(d.critical_z[pending, 0])]
    if len(fresh):
        d.critical_z[fresh] = rng.standard_normal((len(fresh), 2))
    under_way = rows[
        d.lane_change_active[rows] & (np.abs(scene.lane_context.centre_y[rows] - d.intention_start_y[rows]) < 0.5)
    ]
    check = np.concatenate([pending, under_way])
    if not len(check):
        return
    feats = decision_features(decision_windows(scene, check))
    side = np.where(d.intention_dir_y[check] < 0, 0, 1)  # left, right
    accepted = (decision.gap_scores(d.u_fixed[check], feats, side) >= d.critical_z[check]).all(1)
    if scene.config["lane_change_safety"] == "population":
        safe = population_safe(d.u_fixed[check], feats, side)
        scene.metrics.decision_safety_rejections += int((accepted & ~safe).sum())
        accepted &= safe
    d.lane_change_active[pending[accepted[: len(pending)]]] = True
    give_up = under_way[~accepted[len(pending) :]]
    if len(give_up):
        d.lane_change_active[give_up] = False
        free_again = give_up[d.decided[give_up]]
        d.intention[free_again] = d.baseline[free_again]
        d.decided[free_again] = False
        scene.metrics.decision_aborts += len(give_up)


def lane_change_process(scene: Scene, rows: np.ndarray, rng: np.random.Generator) -> None:
    """Free rows start a lane change with the probability of one in this replan interval.

    With ``lane_change_model`` "decision", :func:`decision_lane_changes` decides. Otherwise TAE's intention
    probabilities (or, under ``sample``, the training data's class frequencies) are for a 5 s
    window; a free vehicle starts a left / right change in an interval of ``replan_interval`` seconds with
    probability ``p_k * replan_interval / 5 s``, so the lane-change rate matches them. Draws one uniform per free
    row from ``rng``.
    """
    d = scene.drivers
    free = rows[(d.intention[rows] < 0) & (scene.traffic.lane[rows] >= 0)]
    if not len(free):
        return
    if scene.config["lane_change_model"] == "decision":
        decision_lane_changes(scene, free, rng)
        return
    prior = scene.policy.intention_prior / scene.policy.intention_prior.sum()
    probs = np.where(d.use_prior_rates[free, None], prior[None, :], d.change_probs[free])
    scale = scene.config["replan_interval"] / INTENTION_WINDOW_S
    draw = rng.random(len(free))
    p_left, p_right = probs[:, 1] * scale, probs[:, 2] * scale
    left = draw < p_left
    right = ~left & (draw < p_left + p_right)
    go = free[left | right]
    if len(go):
        d.intention[go] = np.where(left[left | right], 1, 2)
        start_lane_changes(scene, go, count_infeasible=False)


def start_lane_changes(scene: Scene, rows: np.ndarray, count_infeasible: bool) -> None:
    """Check the lane changes of ``rows`` (their ``intention`` 1 / 2): infeasible ones (no lane on that side) go
    back to their baseline (commanded ones, ``count_infeasible``, become keep and are counted); the others start
    once the target lane has a gap the driver accepts (see :func:`gaps_accepted`)."""
    if not len(rows):
        return
    s, d = scene.traffic, scene.drivers
    centre_y = scene.lane_context.centre_y
    direction = np.where(d.intention[rows] == 1, -1.0, 1.0)
    width = scene.lanes.width[s.lane[rows].clip(0)]
    feasible = scene.lanes.lane_exists(s.x[rows] + 2.0 * s.speed[rows], centre_y[rows] + direction * width)
    if count_infeasible:
        scene.metrics.infeasible_intentions += int((~feasible).sum())
        d.intention[rows[~feasible]] = 0
    else:
        d.intention[rows[~feasible]] = d.baseline[rows[~feasible]]
    ok = rows[feasible]
    d.critical_z[rows] = np.nan  # drawn when the gap acceptance first checks the change
    d.decided[rows] = False
    d.intention_dir_y[ok] = direction[feasible]
    d.intention_start_y[ok] = centre_y[ok]
    d.lane_change_active[ok] = False


def lane_change_target_y(scene: Scene, rows: np.ndarray) -> np.ndarray:
    """[R] lane-centre y (m) each changing row is heading for."""
    d = scene.drivers
    return d.intention_start_y[rows] + d.intention_dir_y[rows] * scene.lanes.width[scene.traffic.lane[rows].clip(0)]


def gaps_accepted(scene: Scene, rows: np.ndarray) -> np.ndarray:
    """[R] bool: the lane each row wants to move to has an acceptable gap.

    A driver accepts a front and a rear bumper gap of at least ``max(min_gap_m, fraction * tau * v)`` with its
    own time headway tau (s) and the speed v of the vehicle behind the gap (its own for the front gap), after
    ``horizon_s`` seconds of closing at the present speeds (config ``gap_acceptance``): aggressive drivers cut in
    closer.
    Vehicles within 2 m of the target lane's centre count.
    """
    s = scene.traffic
    mu, sigma = scene.tae_prior
    target_y = lane_change_target_y(scene, rows)
    tau = np.exp(mu + sigma * np.nan_to_num(scene.drivers.u_fixed[rows]))
    others = s.active & (s.kind != OBSTACLE)
    dx = s.x[None, :] - s.x[rows, None]  # [R, N]
    in_lane = (np.abs(s.y[None, :] - target_y[:, None]) < 2.0) & others[None, :]
    in_lane[np.arange(len(rows)), rows] = False
    half = 0.5 * (s.length[None, :] + s.length[rows, None])
    # gaps as they will be at the end of the manoeuvre if everyone keeps their speed
    closing = s.speed[None, :] - s.speed[rows, None]  # [R, N]: + = the other is faster
    ga = scene.config["gap_acceptance"]
    need_front = np.maximum(ga["min_gap_m"], ga["fraction"] * tau * s.speed[rows])
    if ga["imposed_decel_mps2"] > 0.0:
        # the new follower (and the changer toward its new leader) keeps closing for horizon_s seconds, then
        # brakes; the driver accepts the braking this asks for up to b(tau) = b_ref (tau_median / tau)^exponent
        react = ga["horizon_s"]
        front_now = np.where(in_lane & (dx >= 0), dx - half, np.inf)
        rear_now = np.where(in_lane & (dx < 0), -dx - half, np.inf)
        front_row, rear_row = front_now.argmin(axis=1), rear_now.argmin(axis=1)
        front, rear = front_now.min(axis=1), rear_now.min(axis=1)
        idx = np.arange(len(rows))
        close_f = np.where(np.isfinite(front), np.maximum(-closing[idx, front_row], 0.0), 0.0)
        close_r = np.where(np.isfinite(rear), np.maximum(closing[idx, rear_row], 0.0), 0.0)
        need_rear = np.maximum(ga["min_gap_m"], ga["fraction"] * tau * s.speed[rear_row])
        room_f = np.maximum(front - close_f * react - ga["min_gap_m"], 0.1)
        room_r = np.maximum(rear - close_r * react - ga["min_gap_m"], 0.1)
        b = ga["imposed_decel_mps2"] * (math.exp(mu) / tau) ** ga["decel_exponent"]
        ok_decel = (close_f**2 / (2 * room_f) <= b) & (close_r**2 / (2 * room_r) <= b)
        return (front >= need_front) & (rear >= need_rear) & ok_decel
    horizon = ga["horizon_s"]
    front_gap = np.where(in_lane & (dx >= 0), dx - half + np.minimum(closing, 0.0) * horizon, np.inf)
    rear_gap = np.where(in_lane & (dx < 0), -dx - half - np.maximum(closing, 0.0) * horizon, np.inf)
    front = front_gap.min(axis=1)
    rear = rear_gap.min(axis=1)
    rear_row = rear_gap.argmin(axis=1)
    need_rear = np.maximum(ga["min_gap_m"], ga["fraction"] * tau * s.speed[rear_row])
    return (front >= need_front) & (rear >= need_rear)


def update_gap_acceptance(scene: Scene, rows: np.ndarray, rng: np.random.Generator) -> None:
    """Changes of ``rows`` waiting for a gap start when it is accepted; a change still short of the lane boundary
    whose gap has closed is given up (the driver steers back and waits for another gap). Under the lane-change
    decision (``lane_change_model`` "decision"), :func:`decision_gap_acceptance` decides with the decision's
    critical gaps (``rng`` draws them)."""
    if scene.config["lane_change_model"] == "decision":
        decision_gap_acceptance(scene, rows, rng)
        return
    d = scene.drivers
    pending = rows[(d.intention[rows] > 0) & ~d.lane_change_active[rows]]
    if len(pending):
        d.lane_change_active[pending[gaps_accepted(scene, pending)]] = True
    under_way = rows[
        d.lane_change_active[rows] & (np.abs(scene.lane_context.centre_y[rows] - d.intention_start_y[rows]) < 0.5)
    ]
    if len(under_way):
        d.lane_change_active[under_way[~gaps_accepted(scene, under_way)]] = False


def update_intentions(scene: Scene) -> None:
    """Finish completed lane changes (back to baseline) and start route lane changes before a lane ends."""
    s, d = scene.traffic, scene.drivers
    lt = scene.lanes
    active = ((d.intention > 0) & s.active).nonzero()[0]
    if len(active):
        shift = (scene.lane_context.centre_y[active] - d.intention_start_y[active]) * d.intention_dir_y[active]
        done = active[shift > 2.0]
        d.intention[done] = d.baseline[done]
        d.lane_change_active[done] = False
        scene.metrics.lane_changes_done += len(done)
    rows = (scene.kinds.tae & s.active & (s.lane >= 0) & (d.intention <= 0)).nonzero()[0]
    if len(rows):
        lane = s.lane[rows]
        ends = (lt.successor[lane] < 0) & (lt.x_end[lane] < lt.road_end_x - 1.0)
        soon = ends & (lt.x_end[lane] - s.x[rows] < LANE_END_WARNING_M)
        side = np.where(lt.left[lane] >= 0, 1, np.where(lt.right[lane] >= 0, 2, 0))
        go = rows[soon & (side > 0)]
        if len(go):
            d.intention[go] = side[soon & (side > 0)]
            start_lane_changes(scene, go, count_infeasible=False)


def idm_lane_changes(scene: Scene) -> None:
    """MOBIL lane changes of the IDM vehicles, decided at every replan (as highway-env's IDM vehicles do)."""
    s, d = scene.traffic, scene.drivers
    if not scene.kinds.has_idm:
        return
    done = ~np.isnan(d.idm_target_y) & (np.abs(s.y - np.nan_to_num(d.idm_target_y)) < 0.3)
    d.idm_target_y[done] = np.nan
    rows = ((s.kind == IDM) & s.active & ~s.crashed & np.isnan(d.idm_target_y) & (s.lane >= 0)).nonzero()[0]
    if not len(rows):
        return
    ctx = scene.lane_context
    own = traffic.idm_acceleration(s, ctx.lead, ctx.lead_gap)[rows]
    width = scene.lanes.width[s.lane[rows]]
    best = np.full(len(rows), -np.inf)
    target = np.full(len(rows), np.nan)
    for side in (-1.0, 1.0):
        y = ctx.centre_y[rows] + side * width
        y = np.where(scene.lanes.lane_exists(s.x[rows], y), y, np.nan)
        gain = traffic.mobil_targets(s, rows, y, own)
        better = gain > np.maximum(best, traffic.MOBIL_THRESHOLD)
        best = np.where(better, gain, best)
        target = np.where(better, y, target)
    d.idm_target_y[rows] = target
