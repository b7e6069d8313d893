"""Cut per-vehicle training windows out of a :class:`~generators.tracks.SceneTracks`.

A window is centred on a *target* vehicle at a *present* frame: 2 s of history (20 frames, the present included),
3 s of future (30 frames), the histories of up to 8 nearest neighbours and the lane-graph segments around the
target. Coordinates are translated so that the target's present position is the origin (no rotation; the world
frame of :mod:`generators.tracks`); ``origin`` keeps the translation in float64.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from generators.labels import intention_labels, leaders_and_headways, steady_following_labels
from generators.tracks import SceneTracks

HISTORY_STEPS = 20
FUTURE_STEPS = 30
MAX_NEIGHBOURS = 8
MAX_LANE_NODES = 64
#: Per-frame state features of histories, in this order.
STATE_FEATURES = ("x", "y", "vx", "vy", "heading")
#: Per-node lane features, in this order.
LANE_FEATURES = ("x", "y", "dir_x", "dir_y", "width")


@dataclass(frozen=True)
class WindowConfig:
    """How windows are cut.

    Attributes:
        stride_steps: frames between two present frames of the same vehicle (5 = 0.5 s).
        neighbour_radius_m: neighbours farther than this at the present frame are left out (m).
        lane_radius_m: lane segments whose centre is farther than this from the target are left out (m).
    """

    stride_steps: int = 5
    neighbour_radius_m: float = 80.0
    lane_radius_m: float = 60.0

    def __post_init__(self) -> None:
        if not isinstance(self.stride_steps, int) or self.stride_steps < 1:
            raise ValueError(f"stride_steps must be an integer >= 1, got {self.stride_steps!r}")
        for name in ("neighbour_radius_m", "lane_radius_m"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"{name} must be > 0 (m), got {value!r}")


def window_positions(scene: SceneTracks, stride_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Vehicle index and present frame of every window whose 50 frames are all observed. Both [N] int64."""
    span = HISTORY_STEPS + FUTURE_STEPS
    if scene.n_frames < span:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    valid = scene.valid.astype(np.int32)
    csum = np.concatenate([np.zeros((valid.shape[0], 1), np.int32), np.cumsum(valid, axis=1)], axis=1)
    starts = np.arange(0, scene.n_frames - span + 1)
    full = (csum[:, starts + span] - csum[:, starts]) == span  # [V, S]
    present = starts + HISTORY_STEPS - 1
    keep = (present % stride_steps) == 0
    v_idx, s_idx = np.nonzero(full & keep[None, :])
    return v_idx.astype(np.int64), present[s_idx].astype(np.int64)


def _states(scene: SceneTracks, veh: np.ndarray, frames: np.ndarray) -> np.ndarray:
    """Stack the state features at the given (broadcast) vehicle and frame indices -> [..., 5] float64."""
    return np.stack(
        [
            scene.x[veh, frames],
            scene.y[veh, frames],
            scene.vx[veh, frames],
            scene.vy[veh, frames],
            scene.heading[veh, frames],
        ],
        axis=-1,
    )


def cut_windows(scene: SceneTracks, scene_index: int, config: WindowConfig = WindowConfig()) -> dict[str, np.ndarray]:
    """All windows of one scene as arrays of the dataset format (see :mod:`generators.dataset`).

    Args:
        scene: the scene; validated first.
        scene_index: the scene's number within its dataset, stored in ``scene_id``.
        config: window settings.
    """
    scene.validate()
    vehicle, present = window_positions(scene, config.stride_steps)
    n = len(vehicle)
    leader, headway = leaders_and_headways(scene)
    hist_off = np.arange(-HISTORY_STEPS + 1, 1)
    fut_off = np.arange(1, FUTURE_STEPS + 1)
    origin = np.stack([scene.x[vehicle, present], scene.y[vehicle, present]], axis=1)  # [N, 2]

    hist = _states(scene, vehicle[:, None], present[:, None] + hist_off[None, :])  # [N, H, 5]
    hist[..., :2] -= origin[:, None, :]
    fut_frames = present[:, None] + fut_off[None, :]
    fut = np.stack([scene.x[vehicle[:, None], fut_frames], scene.y[vehicle[:, None], fut_frames]], axis=-1)
    fut -= origin[:, None, :]

    # neighbours: nearest vehicles observed at the present frame
    px = scene.x[:, present].T  # [N, V]
    py = scene.y[:, present].T
    dist = np.hypot(px - origin[:, :1], py - origin[:, 1:])
    dist[~scene.valid[:, present].T] = np.inf
    dist[np.arange(n), vehicle] = np.inf
    dist[dist > config.neighbour_radius_m] = np.inf
    k = min(MAX_NEIGHBOURS, max(scene.n_vehicles - 1, 0))
    nbr = np.full((n, MAX_NEIGHBOURS), -1, dtype=np.int64)
    if k > 0 and n:
        order = np.argsort(dist, axis=1, kind="stable")[:, :k]
        close = np.isfinite(np.take_along_axis(dist, order, axis=1))
        nbr[:, :k] = np.where(close, order, -1)
    nbr_frames = present[:, None, None] + hist_off[None, None, :]  # [N, 1, H]
    nbr_c = nbr.clip(0)[:, :, None]
    nbr_hist = _states(scene, nbr_c, nbr_frames)  # [N, K, H, 5]
    nbr_hist[..., :2] -= origin[:, None, None, :]
    nbr_mask = scene.valid[nbr_c, nbr_frames] & (nbr[:, :, None] >= 0)
    nbr_hist[~nbr_mask] = 0.0

    # lane graph around the target
    g = scene.lane_graph
    lane_nodes = np.zeros((n, MAX_LANE_NODES, 5))
    lane_rel = np.full((n, MAX_LANE_NODES, 4), -1, dtype=np.int16)
    lane_mask = np.zeros((n, MAX_LANE_NODES), dtype=bool)
    for i in range(n):
        d = np.hypot(g.nodes[:, 0] - origin[i, 0], g.nodes[:, 1] - origin[i, 1])
        sel = np.flatnonzero(d <= config.lane_radius_m)
        sel = sel[np.argsort(d[sel], kind="stable")][:MAX_LANE_NODES]
        local = np.full(len(g.nodes) + 1, -1, dtype=np.int32)
        local[sel] = np.arange(len(sel))
        m = len(sel)
        lane_nodes[i, :m] = g.nodes[sel]
        lane_nodes[i, :m, :2] -= origin[i]
        lane_rel[i, :m] = local[g.node_rel[sel]]  # -1 indexes the sentinel, which stays -1
        lane_mask[i, :m] = True

    return {
        "target_hist": hist.astype(np.float32),
        "target_fut": fut.astype(np.float32),
        "target_size": np.stack([scene.length[vehicle], scene.width[vehicle]], axis=1).astype(np.float32),
        "nbr_hist": nbr_hist.astype(np.float32),
        "nbr_mask": nbr_mask,
        "nbr_size": np.stack([scene.length[nbr.clip(0)], scene.width[nbr.clip(0)]], axis=-1).astype(np.float32)
        * (nbr[..., None] >= 0),
        "lane_nodes": lane_nodes.astype(np.float32),
        "lane_rel": lane_rel,
        "lane_mask": lane_mask,
        "origin": origin,
        "headway_label": steady_following_labels(scene, vehicle, present, leader, headway, HISTORY_STEPS).astype(
            np.float32
        ),
        "intention_label": intention_labels(scene, vehicle, present, HISTORY_STEPS, FUTURE_STEPS),
        "scene_id": np.full(n, scene_index, dtype=np.int32),
        "vehicle_id": scene.vehicle_ids[vehicle].astype(np.int64),
        "present_frame": present.astype(np.int32),
        **{f"gt_{k}": np.asarray(v)[vehicle].astype(np.float32) for k, v in sorted(scene.driver_params.items())},
    }
