"""Array state and dynamics of all vehicles: kinematic bicycle model, plan-tracking controller, IDM, history buffer.

Row 0 is the ego (moved by highway-env, copied in each frame); the other rows are background vehicles moved here.
Every function works on whole arrays; nothing loops over vehicles.
"""

from __future__ import annotations

import numpy as np

try:  # the ufunc behind np.clip (same results, without np.clip's Python-level dispatch)
    from numpy._core.umath import clip
except ImportError:  # numpy < 2
    clip = np.clip

EGO, TAE, IDM = 0, 1, 2
#: Kind of the static obstacles (rows after the vehicles).
OBSTACLE = 3
#: Kinematic limits of background vehicles.
MAX_STEERING_RAD = 0.35
MAX_ACCEL_MPS2 = 4.0
MAX_BRAKE_MPS2 = 8.0
MAX_SPEED_MPS = 40.0
#: Plan sampling step (s), as TAE's 10 Hz output.
PLAN_DT_S = 0.1
#: Tracking-controller gains: speed (1/s), position along the track (1/s^2), heading (1/s), lateral natural
#: frequency (rad/s).
K_SPEED, K_POSITION, K_HEADING, LATERAL_OMEGA = 1.5, 0.6, 2.7, 1.5
#: IDM parameters (highway-env's defaults; gaps are bumper to bumper).
IDM_ACCEL, IDM_BRAKE, IDM_GAP_M, IDM_HEADWAY_S, IDM_DELTA = 3.0, 5.0, 5.0, 1.5, 4.0
#: Lateral margin (m) beyond touching widths within which a vehicle ahead counts as the leader, so that followers
#: react to a vehicle that is changing into their lane once it is half way over.
LEADER_LATERAL_MARGIN_M = 0.5
HISTORY_STEPS = 20


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


class TrafficState:
    """Per-vehicle arrays, [N] each unless stated.

    Attributes:
        x, y (m), heading (rad), speed (m/s), length, width (m), accel (m/s^2), steering (rad);
        active (on the road and simulated), crashed, kind (EGO / TAE / IDM / OBSTACLE);
        lane (lane-table number, -1 off the lanes), lane_offset (m, + = right of the centreline), on_road;
        target_speed (m/s, IDM desired speed); plan [N, 31, 2] world positions every 0.1 s from the last replan,
        plan_ok (the row follows its plan this interval; else IDM).
    """

    def __init__(self, n: int) -> None:
        self.n = n
        f = lambda: np.zeros(n)  # noqa: E731
        self.x, self.y, self.heading, self.speed = f(), f(), f(), f()
        self.length, self.width = np.full(n, 5.0), np.full(n, 2.0)
        self.accel, self.steering = f(), f()
        self.active = np.zeros(n, dtype=bool)
        self.crashed = np.zeros(n, dtype=bool)
        self.kind = np.full(n, IDM, dtype=np.int8)
        self.lane = np.full(n, -1, dtype=np.int64)
        self.lane_offset = f()
        self.on_road = np.ones(n, dtype=bool)
        self.target_speed = np.full(n, 25.0)
        self.plan = np.zeros((n, 31, 2))
        self.plan_ok = np.zeros(n, dtype=bool)

    @property
    def vx(self) -> np.ndarray:
        return self.speed * np.cos(self.heading)

    @property
    def vy(self) -> np.ndarray:
        return self.speed * np.sin(self.heading)


class HistoryBuffer:
    """10 Hz ring buffer of every row's x, y, vx, vy, heading over the last ``HISTORY_STEPS`` samples."""

    def __init__(self, n: int, steps: int = HISTORY_STEPS) -> None:
        self.steps = steps
        self.states = np.zeros((n, steps, 5))
        self.mask = np.zeros((n, steps), dtype=bool)
        self.head = -1

    def record(self, s: TrafficState, vx: np.ndarray | None = None, vy: np.ndarray | None = None) -> None:
        """Append the current state of all rows (inactive rows are recorded as unobserved); ``vx``, ``vy``: the
        state's velocities [N] (m/s), if already computed."""
        self.head = (self.head + 1) % self.steps
        h = self.head
        self.states[:, h, 0] = s.x
        self.states[:, h, 1] = s.y
        self.states[:, h, 2] = s.vx if vx is None else vx
        self.states[:, h, 3] = s.vy if vy is None else vy
        self.states[:, h, 4] = s.heading
        self.mask[:, h] = s.active

    def backfill(self, s: TrafficState, dt: float = 0.1) -> None:
        """Fill the whole history by extrapolating the current state backwards at constant velocity."""
        t = (np.arange(self.steps) - (self.steps - 1)) * dt  # [-1.9 .. 0]
        self.states[:, :, 0] = s.x[:, None] + s.vx[:, None] * t[None, :]
        self.states[:, :, 1] = s.y[:, None] + s.vy[:, None] * t[None, :]
        self.states[:, :, 2] = s.vx[:, None]
        self.states[:, :, 3] = s.vy[:, None]
        self.states[:, :, 4] = s.heading[:, None]
        self.mask[:] = s.active[:, None]
        self.head = self.steps - 1

    def ordered(self) -> tuple[np.ndarray, np.ndarray]:
        """States [N, H, 5] and mask [N, H], oldest first."""
        idx = (self.head + 1 + np.arange(self.steps)) % self.steps
        return self.states[:, idx], self.mask[:, idx]


def leader_reach(width: np.ndarray) -> np.ndarray:
    """[N, N] lateral distance (m) under which row j counts as row i's leader: half the two widths plus
    ``LEADER_LATERAL_MARGIN_M`` (depends on the widths only, so it can be computed once per episode)."""
    return 0.5 * (width[None, :] + width[:, None]) + LEADER_LATERAL_MARGIN_M


def leaders(s: TrafficState, reach: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Leader row of every row (-1 = none) and the bumper-to-bumper gap to it (m, inf without a leader).

    The leader is the nearest active vehicle ahead along x whose lateral distance is under half the two widths plus
    ``LEADER_LATERAL_MARGIN_M`` (``reach``: :func:`leader_reach` of ``s.width``, if already computed).
    """
    if reach is None:
        reach = leader_reach(s.width)
    dx = s.x[None, :] - s.x[:, None]  # [i, j]: j ahead of i
    ok = (dx > 0) & (np.abs(s.y[None, :] - s.y[:, None]) < reach) & s.active[None, :]
    dist = np.where(ok, dx, np.inf)
    lead = dist.argmin(axis=1)
    nearest = dist.min(axis=1)  # = dist[i, lead[i]]
    has = nearest < np.inf
    gap = np.where(has, nearest - 0.5 * (s.length + s.length[lead]), np.inf)
    return np.where(has, lead, -1), gap


def idm_acceleration(s: TrafficState, lead: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """[N] IDM acceleration (m/s^2) toward ``target_speed`` behind each row's leader."""
    v = np.maximum(s.speed, 0.0)
    free = IDM_ACCEL * (1.0 - (v / np.maximum(s.target_speed, 1.0)) ** IDM_DELTA)
    dv = v - np.where(lead >= 0, s.speed[lead.clip(0)], v)
    desired = IDM_GAP_M + np.maximum(0.0, v * IDM_HEADWAY_S + v * dv / (2.0 * np.sqrt(IDM_ACCEL * IDM_BRAKE)))
    inter = np.where(lead >= 0, IDM_ACCEL * (desired / np.maximum(gap, 0.5)) ** 2, 0.0)
    return free - inter


def required_deceleration(
    s: TrafficState,
    lead: np.ndarray,
    gap: np.ndarray,
    margin_m: float = 2.0,
    lead_accel: np.ndarray | None = None,
    rows: np.ndarray | None = None,
) -> np.ndarray:
    """[N] constant deceleration (m/s^2, >= 0) that stops the closing on each row's leader ``margin_m`` short of it:
    ``dv^2 / (2 (gap - margin))`` for closing speed dv > 0, else 0.

    With ``lead_accel`` [N] (each row's acceleration, m/s^2), a leader braking at b > 0.5 m/s^2 is assumed to
    brake to a stop: the follower also needs ``v^2 / (2 (gap - margin + v_lead^2 / (2 b)))`` to stop behind it.
    With ``rows`` [R], only those rows are computed (returns [R]; ``lead`` and ``gap`` stay [N]).
    """
    speed = s.speed
    if rows is not None:
        lead, gap, speed = lead[rows], gap[rows], speed[rows]
    has = lead >= 0
    lead_row = np.maximum(lead, 0)
    v_lead = s.speed[lead_row]
    dv = np.where(has, speed - v_lead, 0.0)
    room = np.where(has, gap, np.inf) - margin_m
    need = dv * dv / (2.0 * np.maximum(room, 0.05))
    need = np.where(room <= 0.0, MAX_BRAKE_MPS2, need)  # inside the margin and still closing: full braking
    need = np.where(dv > 0, need, 0.0)
    if lead_accel is not None:
        b = np.where(has, -lead_accel[lead_row], 0.0)
        braking = has & (b > 0.5)
        if braking.any():
            stop_room = room + v_lead * v_lead / (2.0 * np.maximum(b, 0.5))
            stop = speed * speed / (2.0 * np.maximum(stop_room, 0.05))
            need = np.where(braking, np.maximum(need, stop), need)
    return need


def steering_for_yaw_rate(yaw_rate: np.ndarray, speed: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Front-wheel angle (rad) that gives ``yaw_rate`` (rad/s) in highway-env's bicycle model, within limits."""
    sin_beta = clip(yaw_rate * 0.5 * length / np.maximum(speed, 1.0), -0.99, 0.99)
    beta = np.arcsin(sin_beta)
    return clip(np.arctan(2.0 * np.tan(beta)), -MAX_STEERING_RAD, MAX_STEERING_RAD)


def lateral_yaw_rate(
    speed: np.ndarray, heading_error: np.ndarray, lateral_error: np.ndarray, curvature: np.ndarray
) -> np.ndarray:
    """Yaw-rate command (rad/s): feedforward ``speed * curvature`` plus heading and lateral-error feedback.

    The feedback places the poles of the linearized error dynamics at ``LATERAL_OMEGA`` with damping 0.9.
    """
    v = np.maximum(speed, 1.0)
    return speed * curvature + K_HEADING * heading_error + (LATERAL_OMEGA**2 / v) * lateral_error


def plan_profiles(plan: np.ndarray, heading_now: np.ndarray) -> dict[str, np.ndarray]:
    """Reference profiles of plans [R, 31, 2] (world positions every 0.1 s from now), computed once per replan.

    Returns per segment k (from point k to k+1), each [R, 30]: ``speed`` (m/s), ``heading`` (rad; the present
    heading where the plan stands still), ``curvature`` (1/m, heading change to the next segment per metre) and
    ``accel`` (m/s^2, speed change to the next segment; 0 on the last).
    """
    seg = (plan[:, 1:] - plan[:, :-1]) / PLAN_DT_S  # [R, 30, 2]
    speed = np.hypot(seg[..., 0], seg[..., 1])
    heading = np.where(speed > 0.5, np.arctan2(seg[..., 1], seg[..., 0]), heading_now[:, None])
    nxt = np.concatenate([heading[:, 1:], heading[:, -1:]], axis=1)
    speed_next = np.concatenate([speed[:, 1:], speed[:, -1:]], axis=1)
    moving = (speed > 0.5) & (speed_next > 0.5)
    curvature = np.where(moving, wrap_angle(nxt - heading) / np.maximum(speed * PLAN_DT_S, 1e-3), 0.0)
    return {"speed": speed, "heading": heading, "curvature": curvature, "accel": (speed_next - speed) / PLAN_DT_S}


def track_plans(
    s: TrafficState, rows: np.ndarray, t_since_plan: float, profiles: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """Acceleration and steering of ``rows`` following their plans (``s.plan``) at ``t_since_plan`` seconds.

    Feedforward: the plan's speed change and curvature at the reference point (``profiles`` of these rows from
    :func:`plan_profiles`); feedback: speed and position error along the track, heading error and lateral error.
    Returns accel [R] (m/s^2) and steering [R] (rad).
    """
    n_seg = s.plan.shape[1] - 1
    tau = min(t_since_plan / PLAN_DT_S, n_seg - 1e-6)
    k = int(np.floor(tau))
    frac = tau - k
    p0, p1 = s.plan[rows, k], s.plan[rows, k + 1]  # [R, 2] the plan points around the reference time
    ref = p0 + frac * (p1 - p0)
    v_ref = profiles["speed"][:, k]
    h_ref = profiles["heading"][:, k]
    heading = s.heading[rows]
    c, sn = np.cos(heading), np.sin(heading)
    ex, ey = ref[:, 0] - s.x[rows], ref[:, 1] - s.y[rows]
    speed = s.speed[rows]
    accel = profiles["accel"][:, k] + K_SPEED * (v_ref - speed) + K_POSITION * (ex * c + ey * sn)
    yaw = lateral_yaw_rate(speed, wrap_angle(h_ref - heading), -ex * sn + ey * c, profiles["curvature"][:, k])
    return accel, steering_for_yaw_rate(yaw, speed, s.length[rows])


def lane_keeping_steering(
    s: TrafficState, rows: np.ndarray, lane_heading: np.ndarray, target_y: np.ndarray | None = None
) -> np.ndarray:
    """Steering (rad) that holds ``rows`` on their lane centrelines (lane heading [R] rad), or steers them toward
    ``target_y`` [R] (m; NaN = the present lane) during an IDM lane change."""
    error = -s.lane_offset[rows]
    if target_y is not None:
        error = np.where(np.isnan(target_y), error, clip(target_y - s.y[rows], -1.5, 1.5))
    yaw = lateral_yaw_rate(s.speed[rows], wrap_angle(lane_heading - s.heading[rows]), error, np.zeros(len(rows)))
    return steering_for_yaw_rate(yaw, s.speed[rows], s.length[rows])


#: MOBIL lane-change model of the IDM vehicles (highway-env's defaults): politeness, incentive threshold (m/s^2),
#: and the largest braking imposed on the new follower (m/s^2).
MOBIL_POLITENESS, MOBIL_THRESHOLD, MOBIL_SAFE_BRAKE = 0.0, 0.2, 2.0


def _idm_free_and_gap(v: np.ndarray, v0: np.ndarray, dv: np.ndarray, gap: np.ndarray) -> np.ndarray:
    """IDM acceleration (m/s^2) of speed v toward v0 behind a leader closing at dv over bumper gap (inf = none)."""
    free = IDM_ACCEL * (1.0 - (np.maximum(v, 0.0) / np.maximum(v0, 1.0)) ** IDM_DELTA)
    desired = IDM_GAP_M + np.maximum(0.0, v * IDM_HEADWAY_S + v * dv / (2.0 * np.sqrt(IDM_ACCEL * IDM_BRAKE)))
    return free - np.where(np.isfinite(gap), IDM_ACCEL * (desired / np.maximum(gap, 0.5)) ** 2, 0.0)


def mobil_targets(s: TrafficState, rows: np.ndarray, side_y: np.ndarray, own_accel: np.ndarray) -> np.ndarray:
    """MOBIL decision of ``rows`` for a lane whose centre is at ``side_y`` [R] (m; NaN = no lane there).

    Returns [R] the incentive (m/s^2) of moving there: the row's IDM acceleration behind its new leader minus
    ``own_accel``, plus politeness times the new follower's change, or -inf where unsafe (the new follower would
    brake harder than ``MOBIL_SAFE_BRAKE``) or where there is no lane.
    """
    others = s.active[None, :] & (np.abs(s.y[None, :] - side_y[:, None]) < 2.0)  # [R, N] vehicles in that lane
    dx = s.x[None, :] - s.x[rows, None]
    half = 0.5 * (s.length[None, :] + s.length[rows, None])
    ahead = np.where(others & (dx > 0), dx - half, np.inf)
    behind = np.where(others & (dx <= 0), -dx - half, np.inf)
    lead, follow = ahead.argmin(axis=1), behind.argmin(axis=1)
    g_lead, g_follow = ahead.min(axis=1), behind.min(axis=1)
    v = s.speed[rows]
    a_self = _idm_free_and_gap(v, s.target_speed[rows], v - s.speed[lead], g_lead)
    vf = s.speed[follow]
    a_follow_new = _idm_free_and_gap(vf, s.target_speed[follow], vf - v, g_follow)
    has_f = np.isfinite(g_follow)
    safe = ~has_f | (a_follow_new >= -MOBIL_SAFE_BRAKE)
    incentive = a_self - own_accel + MOBIL_POLITENESS * np.where(has_f, a_follow_new, 0.0)
    ok = safe & ~np.isnan(side_y) & (g_lead > 0) & (g_follow > 0)
    return np.where(ok, incentive, -np.inf)


def bicycle_step(s: TrafficState, rows: np.ndarray, dt: float) -> None:
    """Advance ``rows`` by ``dt`` seconds with their ``accel`` and ``steering`` (highway-env's bicycle model)."""
    v = s.speed[rows]
    heading = s.heading[rows]
    accel = clip(s.accel[rows], -MAX_BRAKE_MPS2, MAX_ACCEL_MPS2)
    steer = clip(s.steering[rows], -MAX_STEERING_RAD, MAX_STEERING_RAD)
    crashed = s.crashed[rows]
    if crashed.any():  # crashed vehicles brake to a stop with straight wheels
        accel = np.where(crashed, -np.maximum(v, 0.0), accel)
        steer = np.where(crashed, 0.0, steer)
    beta = np.arctan(0.5 * np.tan(steer))
    course = heading + beta
    s.x[rows] += v * np.cos(course) * dt
    s.y[rows] += v * np.sin(course) * dt
    s.heading[rows] = wrap_angle(heading + v * np.sin(beta) / (0.5 * s.length[rows]) * dt)
    s.speed[rows] = clip(v + accel * dt, 0.0, MAX_SPEED_MPS)
