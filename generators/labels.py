"""Behavior labels of the dataset: time headway (aggressiveness) and lane-change intention.

Both labels are partial by design, as in TAE's semi-supervised setting: a window is labelled only where the
behavior can be read off the trajectories without doubt.

**Time headway** (s) of a follower at a frame is the front-bumper-to-front-bumper distance to its leader divided by
the follower's speed (the NGSIM ``Time_Headway`` definition). The *leader* is the nearest vehicle ahead (larger x)
in the same lane or its continuation.

**Steady following** (the aggressiveness label exists only then) holds for a window when, over all 20 frames of its
2 s history: the vehicle has a leader, the same leader, and stays in the same lane; its speed is at least
``STEADY_MIN_SPEED_MPS``; the time headway is below ``STEADY_MAX_HEADWAY_S`` (closer than that the leader constrains
the follower); the speed difference to the leader is at most ``STEADY_MAX_REL_SPEED_MPS`` and the follower's
acceleration magnitude at most ``STEADY_MAX_ACCEL_MPS2``. The label is the mean time headway over the history.

**Intention** (0 keep, 1 left, 2 right; -1 unlabelled) is read over the whole 5 s window (2 s history + 3 s
future). *Left* / *right*: exactly one lane change, to the left / right neighbour lane, happening in the future part,
with no change in the history. *Keep*: no lane change in the 5 s and a lateral wander (max minus min of the offset
from the lane centre) below ``KEEP_MAX_LATERAL_RANGE_M``. Anything else (a change in the history, several changes,
a wander that could be the start of a change, a jump between unrelated lanes) is unlabelled.
"""

from __future__ import annotations

import numpy as np

from generators.tracks import DT_S, LEFT_CHANGE, OTHER_TRANSITION, RIGHT_CHANGE, SAME_LANE, SceneTracks

STEADY_MIN_SPEED_MPS = 3.0
STEADY_MAX_HEADWAY_S = 6.0
STEADY_MAX_REL_SPEED_MPS = 2.0
STEADY_MAX_ACCEL_MPS2 = 1.5
KEEP_MAX_LATERAL_RANGE_M = 0.5

INTENTIONS = ("keep", "left", "right")
UNLABELLED = -1


def leaders_and_headways(scene: SceneTracks, chunk: int = 256) -> tuple[np.ndarray, np.ndarray]:
    """Leader index and time headway of every vehicle at every frame.

    Returns:
        leader: [V, T] int32 index of the leader vehicle, -1 where none.
        headway: [V, T] float64 time headway (s), NaN where there is no leader or the speed is below 0.5 m/s.
    """
    trans = scene.lane_graph.transition_matrix()
    v_count, t_count = scene.x.shape
    leader = np.full((v_count, t_count), -1, dtype=np.int32)
    headway = np.full((v_count, t_count), np.nan)
    front = scene.x + 0.5 * scene.length[:, None]
    speed = scene.speed
    for t0 in range(0, t_count, chunk):
        sl = slice(t0, min(t0 + chunk, t_count))
        lane = scene.lane[:, sl].T  # [t, V]
        ok = scene.valid[:, sl].T & (lane >= 0)
        same = trans[np.clip(lane, 0, None)[:, :, None], np.clip(lane, 0, None)[:, None, :]] == SAME_LANE
        xs = scene.x[:, sl].T
        dx = xs[:, None, :] - xs[:, :, None]  # [t, follower, candidate]
        cand = same & ok[:, :, None] & ok[:, None, :] & (dx > 0)
        dx = np.where(cand, dx, np.inf)
        best = dx.argmin(axis=2)  # [t, V]
        has = np.isfinite(np.take_along_axis(dx, best[:, :, None], axis=2)[:, :, 0])
        lead = np.where(has, best, -1).T
        leader[:, sl] = lead
        gap = front[lead.clip(0), np.arange(t0, sl.stop)[None, :]] - front[:, sl]
        sp = speed[:, sl]
        hw = np.where((lead >= 0) & (sp >= 0.5), gap / np.maximum(sp, 0.5), np.nan)
        headway[:, sl] = hw
    return leader, headway


def steady_following_labels(
    scene: SceneTracks,
    vehicle: np.ndarray,
    present: np.ndarray,
    leader: np.ndarray,
    headway: np.ndarray,
    history_steps: int,
) -> np.ndarray:
    """Aggressiveness label (mean time headway over the history, s) per window, NaN where not steady following.

    Args:
        vehicle, present: [N] vehicle index and present frame index of each window.
        leader, headway: outputs of :func:`leaders_and_headways`.
        history_steps: frames in the history (20 at 10 Hz).
    """
    offs = np.arange(-history_steps + 1, 1)
    frames = present[:, None] + offs[None, :]  # [N, H]
    veh = vehicle[:, None]
    lead = leader[veh, frames]
    hw = headway[veh, frames]
    speed = scene.speed[veh, frames]
    accel = np.gradient(speed, DT_S, axis=1)  # over the window's own (observed) frames only
    lane = scene.lane[veh, frames]
    lead_speed = scene.speed[lead.clip(0), frames]
    steady = (
        np.all(lead >= 0, axis=1)
        & np.all(lead == lead[:, :1], axis=1)
        & np.all(lane == lane[:, :1], axis=1)
        & np.all(speed >= STEADY_MIN_SPEED_MPS, axis=1)
        & np.all(np.nan_to_num(hw, nan=np.inf) < STEADY_MAX_HEADWAY_S, axis=1)
        & np.all(np.abs(speed - lead_speed) <= STEADY_MAX_REL_SPEED_MPS, axis=1)
        & np.all(np.abs(accel) <= STEADY_MAX_ACCEL_MPS2, axis=1)
    )
    out = np.full(len(vehicle), np.nan)
    if steady.any():
        out[steady] = hw[steady].mean(axis=1)
    return out


def intention_labels(
    scene: SceneTracks, vehicle: np.ndarray, present: np.ndarray, history_steps: int, future_steps: int
) -> np.ndarray:
    """Intention label per window: 0 keep, 1 left, 2 right, -1 unlabelled (rules in the module docstring).

    Args:
        vehicle, present: [N] vehicle index and present frame index of each window.
        history_steps, future_steps: frames before (including the present) and after the present.
    """
    trans = scene.lane_graph.transition_matrix()
    offs = np.arange(-history_steps + 1, future_steps + 1)
    frames = present[:, None] + offs[None, :]
    lane = scene.lane[vehicle[:, None], frames]  # [N, W]
    codes = np.where(
        (lane[:, :-1] >= 0) & (lane[:, 1:] >= 0),
        trans[lane[:, :-1].clip(0), lane[:, 1:].clip(0)],
        OTHER_TRANSITION,
    )  # [N, W-1]; transition k is between frame k and k+1
    hist = codes[:, : history_steps - 1]
    fut = codes[:, history_steps - 1 :]
    n_left = (fut == LEFT_CHANGE).sum(axis=1)
    n_right = (fut == RIGHT_CHANGE).sum(axis=1)
    clean = np.all(hist == SAME_LANE, axis=1) & ~np.any(fut == OTHER_TRANSITION, axis=1)
    offset = scene.lane_offset[vehicle[:, None], frames]
    wander = offset.max(axis=1) - offset.min(axis=1)
    out = np.full(len(vehicle), UNLABELLED, dtype=np.int8)
    out[clean & (n_left == 0) & (n_right == 0) & (wander < KEEP_MAX_LATERAL_RANGE_M)] = 0
    out[clean & (n_left == 1) & (n_right == 0)] = 1
    out[clean & (n_left == 0) & (n_right == 1)] = 2
    return out
