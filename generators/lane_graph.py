"""Lane graphs: centreline segments with predecessor / successor / left / right relations.

Built either from a highway-env road network (synthetic scenes) or from straight lanes at known lateral centres
(real data without a map, such as NGSIM or highD).
"""

from __future__ import annotations

import numpy as np

from generators.tracks import LaneGraph

#: Default length of one lane-graph segment (m).
SEGMENT_LENGTH_M = 10.0


def _link_lanes(
    node_lane: np.ndarray, node_xy: np.ndarray, lane_rel: np.ndarray, n_lanes: int, node_s: np.ndarray
) -> np.ndarray:
    """[M, 4] node relations from lane order (pre/suc along lanes) and lane relations (left/right nearest node)."""
    m = len(node_lane)
    rel = np.full((m, 4), -1, dtype=np.int32)
    lane_nodes = [np.flatnonzero(node_lane == k) for k in range(n_lanes)]
    for k, idx in enumerate(lane_nodes):
        idx = idx[np.argsort(node_s[idx])]
        rel[idx[1:], 0] = idx[:-1]
        rel[idx[:-1], 1] = idx[1:]
        pre, suc = lane_rel[k, 0], lane_rel[k, 1]
        if pre >= 0 and len(lane_nodes[pre]):
            p = lane_nodes[pre]
            rel[idx[0], 0] = p[np.argmax(node_s[p])]
        if suc >= 0 and len(lane_nodes[suc]):
            s = lane_nodes[suc]
            rel[idx[-1], 1] = s[np.argmin(node_s[s])]
        for col in (2, 3):
            side = lane_rel[k, col]
            if side < 0 or not len(lane_nodes[side]):
                continue
            other = lane_nodes[side]
            d = np.linalg.norm(node_xy[idx, None, :] - node_xy[None, other, :], axis=-1)
            nearest = d.argmin(axis=1)
            width_ok = d[np.arange(len(idx)), nearest] < 1.5 * SEGMENT_LENGTH_M
            rel[idx[width_ok], col] = other[nearest[width_ok]]
    return rel


def from_highway_network(network, segment_m: float = SEGMENT_LENGTH_M) -> tuple[LaneGraph, dict]:
    """Discretize a highway-env ``RoadNetwork`` into a :class:`LaneGraph`.

    Successors are found geometrically (a lane whose start lies within 1 m of this lane's end), left/right
    neighbours are the adjacent lane indices of the same road segment (highway-env numbers lanes from the left).

    Returns:
        The lane graph, and a dict mapping highway-env lane indices ``(from, to, id)`` to lane numbers.
    """
    lanes, names, index = [], [], {}
    for _from, tos in network.graph.items():
        for _to, road_lanes in tos.items():
            for i, lane in enumerate(road_lanes):
                index[(_from, _to, i)] = len(lanes)
                lanes.append((_from, _to, i, lane))
                names.append(f"{_from}->{_to}:{i}")
    n = len(lanes)
    lane_rel = np.full((n, 4), -1, dtype=np.int32)
    starts = np.array([lane.position(0.0, 0.0) for *_, lane in lanes])
    ends = np.array([lane.position(lane.length, 0.0) for *_, lane in lanes])
    for k, (_from, _to, i, _lane) in enumerate(lanes):
        for j, (f2, _t2, _i2, _l2) in enumerate(lanes):
            if f2 == _to and np.linalg.norm(starts[j] - ends[k]) < 1.0:
                lane_rel[k, 1] = j
                lane_rel[j, 0] = k
        if (_from, _to, i - 1) in index:
            lane_rel[k, 2] = index[(_from, _to, i - 1)]
        if (_from, _to, i + 1) in index:
            lane_rel[k, 3] = index[(_from, _to, i + 1)]
    nodes, node_lane, node_s = [], [], []
    for k, (*_, lane) in enumerate(lanes):
        count = max(1, int(np.ceil(lane.length / segment_m)))
        s_values = (np.arange(count) + 0.5) * (lane.length / count)
        for s in s_values:
            pos = lane.position(float(s), 0.0)
            h = lane.heading_at(float(s))
            nodes.append((pos[0], pos[1], np.cos(h), np.sin(h), lane.width_at(float(s))))
            node_lane.append(k)
            node_s.append(s)
    nodes_arr = np.asarray(nodes, dtype=np.float64)
    node_lane_arr = np.asarray(node_lane, dtype=np.int32)
    node_s_arr = np.asarray(node_s, dtype=np.float64)
    rel = _link_lanes(node_lane_arr, nodes_arr[:, :2], lane_rel, n, node_s_arr)
    return LaneGraph(nodes_arr, node_lane_arr, node_s_arr, rel, lane_rel, names), index


def straight_lanes(
    centres_y: np.ndarray,
    x_min: float,
    x_max: float,
    widths: np.ndarray | float = 3.7,
    names: list[str] | None = None,
    segment_m: float = SEGMENT_LENGTH_M,
) -> LaneGraph:
    """Lane graph of parallel straight lanes along +x at lateral centres ``centres_y`` (m), sorted left to right.

    Args:
        centres_y: [L] lateral centre of each lane (m), increasing (lane 0 is the left-most).
        x_min, x_max: longitudinal extent of the lanes (m).
        widths: lane width(s) (m).
        names: optional lane names.
    """
    centres = np.asarray(centres_y, dtype=np.float64)
    if centres.ndim != 1 or centres.size == 0:
        raise ValueError(f"centres_y must be a non-empty 1-D array, got shape {centres.shape}")
    if np.any(np.diff(centres) <= 0):
        raise ValueError(f"centres_y must increase strictly (left-most lane first), got {centres.tolist()}")
    widths_arr = np.broadcast_to(np.asarray(widths, dtype=np.float64), centres.shape)
    n = centres.size
    lane_rel = np.full((n, 4), -1, dtype=np.int32)
    lane_rel[1:, 2] = np.arange(n - 1)
    lane_rel[:-1, 3] = np.arange(1, n)
    length = max(float(x_max - x_min), segment_m)
    count = max(1, int(np.ceil(length / segment_m)))
    s = (np.arange(count) + 0.5) * (length / count)
    node_lane = np.repeat(np.arange(n, dtype=np.int32), count)
    node_s = np.tile(s, n)
    nodes = np.stack(
        [
            x_min + node_s,
            centres[node_lane],
            np.ones(n * count),
            np.zeros(n * count),
            widths_arr[node_lane],
        ],
        axis=1,
    )
    rel = _link_lanes(node_lane, nodes[:, :2], lane_rel, n, node_s)
    return LaneGraph(nodes, node_lane, node_s, rel, lane_rel, names or [f"lane{k}" for k in range(n)])
