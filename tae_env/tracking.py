"""Tracking and emergency braking: one simulation frame of the background vehicles (plan tracking, IDM fallback,
the bicycle model) and the lane and leader update after it; functions over a :class:`tae_env.scene.Scene`."""

from __future__ import annotations

import numpy as np

from tae_env import traffic
from tae_env.replanning import (
    ACCEL_OVERRIDE_MPS2,
    FALLBACK_REASONS,
    OVERRIDE_KINDS,
    STEERING_OVERRIDE_RAD,
    override_bit,
)
from tae_env.scene import Scene

#: A TAE vehicle whose closing speed needs more than this deceleration (m/s^2) to stop 2 m behind its leader
#: brakes with that deceleration (an override of TAE's longitudinal command, counted as a fallback where it brakes
#: harder than TAE's command).
EMERGENCY_DECEL_MPS2 = 3.0


def step_background(scene: Scene, dt: float) -> None:
    """Advance the active background vehicles by one frame of ``dt`` seconds.

    TAE vehicles with a plan follow it (:func:`tae_env.traffic.track_plans`) and brake when the closing on their
    leader needs more than ``EMERGENCY_DECEL_MPS2`` (after ``reaction_time_s``); the others drive IDM with lane
    keeping (or their MOBIL lane change). Counts each TAE vehicle's frame by why it left its plan, or by what the
    env changed in the plan it follows (``OVERRIDE_KINDS``; the control share counts frames with neither).
    """
    s, d = scene.traffic, scene.drivers
    bg = (s.active & scene.kinds.background).nonzero()[0]
    if not len(bg):
        return
    lead, gap = scene.lane_context.lead, scene.lane_context.lead_gap
    tae = scene.kinds.tae[bg]
    on_plan = tae & s.plan_ok[bg]
    tracked = bg[on_plan]
    reason = d.plan_fallback.copy()
    override = d.plan_override.copy()
    if len(tracked):
        plans = scene.tracking
        t = (scene.frame - round(plans.plan_time * scene.config["simulation_frequency"])) * dt
        rows = plans.rows
        if len(tracked) != len(rows) or not (tracked == rows).all():  # rows left since the replan (exits)
            pick = np.searchsorted(rows, tracked)
            plans.rows, plans.profiles = tracked, {k: v[pick] for k, v in plans.profiles.items()}
        s.accel[tracked], s.steering[tracked] = traffic.track_plans(s, tracked, t, plans.profiles)
        applied = np.where(s.crashed, -s.speed, traffic.clip(s.accel, -traffic.MAX_BRAKE_MPS2, traffic.MAX_ACCEL_MPS2))
        need = traffic.required_deceleration(s, lead, gap, lead_accel=applied, rows=tracked)
        brake = need > EMERGENCY_DECEL_MPS2
        react = scene.config["reaction_time_s"]
        if react > 0.0:
            # a driver brakes only ``reaction_time_s`` after the danger began; it ends when the braking it
            # needs falls under half the emergency level
            now = scene.frame * dt
            since = d.danger_since[tracked]
            since = np.where(brake & np.isinf(since), now, since)
            since = np.where(need < 0.5 * EMERGENCY_DECEL_MPS2, np.inf, since)
            d.danger_since[tracked] = since
            brake &= now - since >= react - 1e-9
        if brake.any():
            rows = tracked[brake]
            # counted where it cuts TAE's command, not where TAE already brakes that hard
            cuts = s.accel[rows] > -need[brake] + ACCEL_OVERRIDE_MPS2
            reason[rows[cuts]] = FALLBACK_REASONS.index("emergency_braking")
            s.accel[rows] = np.minimum(s.accel[rows], -need[brake])
        a, st = s.accel[tracked], s.steering[tracked]
        cut_a = np.abs(a - traffic.clip(a, -traffic.MAX_BRAKE_MPS2, traffic.MAX_ACCEL_MPS2)) > ACCEL_OVERRIDE_MPS2
        cut_s = np.abs(st - traffic.clip(st, -traffic.MAX_STEERING_RAD, traffic.MAX_STEERING_RAD))
        override[tracked] |= np.where(cut_a, override_bit("acceleration_limit"), 0)
        override[tracked] |= np.where(cut_s > STEERING_OVERRIDE_RAD, override_bit("steering_limit"), 0)
    idm = bg[~on_plan]
    if len(idm):
        s.accel[idm] = traffic.idm_acceleration(s, lead, gap)[idm]
        s.steering[idm] = traffic.lane_keeping_steering(s, idm, scene.lane_context.heading[idm], d.idm_target_y[idm])
    traffic.bicycle_step(s, bg, dt)
    bg_tae = bg[tae & ~s.crashed[bg]]  # crashed vehicles are out of play, not counted
    m = scene.metrics
    m.tae_designated_steps += len(bg_tae)
    m.tae_distance_m += float(s.speed[bg_tae].sum()) * dt
    m.add_tae_speeds(scene.time_s, s.speed[bg_tae])
    reason, override = reason[bg_tae], override[bg_tae]
    counts = np.bincount(reason, minlength=len(FALLBACK_REASONS)).tolist()
    for k in range(1, len(counts)):
        if counts[k]:
            m.fallbacks[FALLBACK_REASONS[k]] += counts[k]
    on_plan_bits = override[reason == 0]
    m.tae_steps += int(np.count_nonzero(on_plan_bits == 0))
    for kind in OVERRIDE_KINDS:
        hits = int(np.count_nonzero(on_plan_bits & override_bit(kind)))
        if hits:
            m.overrides[kind] += hits


def update_lanes(scene: Scene) -> np.ndarray:
    """Locate every row on the lanes after a frame, record lane changes, deactivate background vehicles past the
    end of the road and find the leaders. Returns the rows that left the road in this frame."""
    s, ctx, kinds = scene.traffic, scene.lane_context, scene.kinds
    lane, off, on_road, centre, heading = scene.lanes.locate(s.x, s.y)
    if kinds.has_obstacles:  # obstacles keep their lane values
        moving = kinds.moving
        s.lane = np.where(moving, lane, s.lane)
        s.lane_offset = np.where(moving, off, s.lane_offset)
        s.on_road = np.where(moving, on_road, s.on_road)
        changed = moving & (np.abs(centre - ctx.centre_y) > 2.0)
    else:
        s.lane, s.lane_offset, s.on_road = lane, off, on_road
        changed = np.abs(centre - ctx.centre_y) > 2.0
    scene.drivers.last_lane_change[changed] = scene.time_s
    ctx.centre_y = centre
    ctx.heading = heading
    bg = s.active & kinds.background
    scene.metrics.background_steps += int(np.count_nonzero(bg))
    scene.metrics.offroad_steps += int(np.count_nonzero(bg & ~s.on_road))
    exited = bg & (s.x > scene.lanes.road_end_x - 1.0)
    gone = np.flatnonzero(exited)
    if len(gone):
        s.active[exited] = False
    ctx.lead, ctx.lead_gap = traffic.leaders(s, kinds.leader_reach)
    return gone
