"""Replanning: one batched TAE pass for every TAE vehicle every ``replan_interval`` seconds, with the plans shaped
to the lanes and checked before the tracking controller follows them."""

from __future__ import annotations

import numpy as np

from tae_env import lane_changes, traffic
from tae_env.scene import PlanTracking, Scene

#: Why a TAE vehicle is not following its TAE plan in a frame (index 0 = it is).
FALLBACK_REASONS = ("none", "non_finite_plan", "plan_leaves_road", "emergency_braking")
#: What the env changed in a TAE vehicle's plan or command while it follows the plan, one bit each
#: (``drivers.plan_override`` and the tracking step; counted per vehicle-frame in ``episode_metrics["overrides"]``):
#: ``lane_centring`` a keep-lane plan's lateral path moved onto the lane centre, ``lane_change_shaping`` a
#: lane-change plan's lateral path saturated at the target lane's centre (each counted where it moves the part of
#: the plan followed before the next replan by more than ``LATERAL_OVERRIDE_M``), ``gap_rule`` a lane change
#: timed by the env's gap formula (``lane_change_model`` "gap_rule"), ``acceleration_limit`` / ``steering_limit``
#: the tracking command cut by the vehicle limits (by more than ``ACCEL_OVERRIDE_MPS2`` / ``STEERING_OVERRIDE_RAD``).
OVERRIDE_KINDS = ("lane_centring", "lane_change_shaping", "gap_rule", "acceleration_limit", "steering_limit")
#: m: a lateral reshaping that moves the followed part of the plan by less than this is not counted (a tenth of
#: the 2 m side-by-side clearance of adjacent lanes' vehicles).
LATERAL_OVERRIDE_M = 0.2
#: m/s^2 and rad: cuts of the tracking command below these are not counted.
ACCEL_OVERRIDE_MPS2, STEERING_OVERRIDE_RAD = 0.1, 0.01
#: Time constant (s) with which keep-lane plans return to the lane centre.
LANE_CENTRING_S = 1.5


def replan(scene: Scene, rng: np.random.Generator) -> None:
    """Decide lane changes, then plan every active TAE vehicle with TAE; non-finite or off-road plans fall back to
    IDM (``drivers.plan_fallback``). Sets ``traffic.plan`` / ``plan_ok`` / ``target_speed`` and
    ``scene.tracking``."""
    s, d = scene.traffic, scene.drivers
    lane_changes.idm_lane_changes(scene)
    lane_changes.update_intentions(scene)
    rows = (scene.kinds.tae & s.active & ~s.crashed).nonzero()[0]
    s.plan_ok[:] = False
    d.plan_fallback[:] = 0
    d.plan_override[:] = 0
    reset_context = scene.tracking.reset_context
    scene.tracking = PlanTracking(plan_time=scene.time_s)
    if not len(rows):
        return
    lane_changes.lane_change_process(scene, rows, rng)
    lane_changes.update_gap_acceptance(scene, rows, rng)
    commanded = d.intention[rows]
    # free rows and changes still waiting for their gap decode as keep
    model_intention = np.where(((commanded > 0) & ~d.lane_change_active[rows]) | (commanded < 0), 0, commanded)
    ctx = reset_context
    with scene.policy.session():  # one setting of the thread limits for both calls
        if ctx is None or not np.array_equal(ctx["targets"], rows):
            states, mask = scene.history.ordered()
            ctx = scene.policy.encode(states, mask, np.stack([s.length, s.width], 1), rows)
        out = scene.policy.decode(ctx, d.u_fixed[rows], model_intention, d.v_desired[rows])
    plan = out["plan"]
    finite = out["finite"]
    d.change_probs[rows] = out["window_intention_probs"]
    followed = max(1, round(scene.config["replan_interval"] / traffic.PLAN_DT_S))
    tae_y = plan[:, :followed, 1].copy()  # what the lane shaping below may change
    keep = finite & (model_intention == 0)
    if keep.any():
        plan[keep, :, 1] = lane_anchored_lateral(scene, rows[keep], plan[keep, :, 0])
    change = finite & (model_intention > 0)
    if change.any():
        plan[change, :, 1] = lane_change_lateral(scene, rows[change], plan[change, :, 1])
    moved = finite & (np.abs(plan[:, :followed, 1] - tae_y).max(axis=1) > LATERAL_OVERRIDE_M)
    bits = np.where(keep & moved, override_bit("lane_centring"), 0)
    bits |= np.where(change & moved, override_bit("lane_change_shaping"), 0)
    if scene.config["lane_change_model"] == "gap_rule":
        bits |= np.where(commanded > 0, override_bit("gap_rule"), 0)
    d.plan_override[rows] = bits
    end_ok = np.ones(len(rows), dtype=bool)
    if finite.any():
        # the last plan point before the end of the road must lie on a lane
        fp = plan[finite]
        last = np.maximum((fp[:, :, 0] <= scene.lanes.road_end_x - 1.0).sum(axis=1) - 1, 0)
        end = fp[np.arange(len(fp)), last]
        end_ok[finite] = scene.lanes.lane_exists(end[:, 0], end[:, 1])
    ok = finite & end_ok
    d.plan_fallback[rows[~finite]] = FALLBACK_REASONS.index("non_finite_plan")
    d.plan_fallback[rows[finite & ~end_ok]] = FALLBACK_REASONS.index("plan_leaves_road")
    good = rows[ok]
    s.plan[good, 0, 0] = s.x[good]
    s.plan[good, 0, 1] = s.y[good]
    s.plan[good, 1:] = plan[ok]
    s.plan_ok[good] = True
    scene.tracking.rows = good
    scene.tracking.profiles = traffic.plan_profiles(s.plan[good], s.heading[good])
    tail = (plan[ok, -1] - plan[ok, -2]) / traffic.PLAN_DT_S
    s.target_speed[good] = traffic.clip(np.hypot(tail[:, 0], tail[:, 1]), 1.0, traffic.MAX_SPEED_MPS)


def override_bit(kind: str) -> int:
    """The bit of one of ``OVERRIDE_KINDS`` in ``drivers.plan_override``."""
    return 1 << OVERRIDE_KINDS.index(kind)


def lane_anchored_lateral(scene: Scene, rows: np.ndarray, plan_x: np.ndarray) -> np.ndarray:
    """Lateral reference [R, 30] (m) of keep-lane plans at x ``plan_x`` [R, 30] (m): the lane centreline at the
    plan's x, approached from the present offset with time constant ``LANE_CENTRING_S``.

    TAE's decoder extrapolates the present lateral velocity; in closed loop that extrapolation compounds into
    drift, so a keep-lane plan keeps TAE's longitudinal profile and is anchored to its lane laterally.
    """
    s = scene.traffic
    lanes = scene.lanes
    lane = np.maximum(s.lane[rows], 0)
    if lanes.parallel_straight:  # the centreline y does not depend on x
        centre = lanes.y0[lane][:, None]
    else:
        centre, _ = lanes.centre(np.repeat(lane, plan_x.shape[1]), plan_x.reshape(-1))
        centre = centre.reshape(plan_x.shape)
    t = np.arange(1, plan_x.shape[1] + 1) * traffic.PLAN_DT_S
    decay = np.exp(-t / LANE_CENTRING_S)[None, :]
    return centre + s.lane_offset[rows, None] * decay


def lane_change_lateral(scene: Scene, rows: np.ndarray, plan_y: np.ndarray) -> np.ndarray:
    """Lateral reference [R, 30] (m) of lane-change plans from TAE's ``plan_y`` [R, 30] (m): TAE's lateral profile
    toward the target lane, saturated smoothly (tanh) at the target lane's centre, which TAE's 3 s plans otherwise
    overshoot."""
    s = scene.traffic
    target = lane_changes.lane_change_target_y(scene, rows)
    y0 = s.y[rows, None]
    remaining = (target - s.y[rows])[:, None]
    d = plan_y - y0
    same_way = (np.sign(d) == np.sign(remaining)) & (np.abs(remaining) > 0.1)
    safe_r = np.where(np.abs(remaining) > 0.1, remaining, 1.0)
    return np.where(same_way, y0 + safe_r * np.tanh(d / safe_r), plan_y)
