"""Scene trajectories on a common 10 Hz clock and the lane graph they drive on.

Both the synthetic highway-env rollouts and the real-data importers produce :class:`SceneTracks`; the window
cutter (:mod:`generators.windows`) turns any of them into training windows of one dataset format.

World frame (highway-env and NGSIM convention): ``x`` runs along the road in the direction of travel (m), ``y`` is
lateral and grows to the **right** of the direction of travel (m), so "left" means decreasing ``y``. Positions are
vehicle centres.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

#: Sampling period of every scene (s); TAE data is 10 Hz.
DT_S = 0.1

#: Lane-to-lane transition codes of :meth:`LaneGraph.transition_matrix`.
SAME_LANE, LEFT_CHANGE, RIGHT_CHANGE, OTHER_TRANSITION = 0, 1, 2, 3

#: Column order of ``LaneGraph.node_rel`` and ``LaneGraph.lane_rel``.
RELATIONS = ("predecessor", "successor", "left", "right")


@dataclass
class LaneGraph:
    """Lane centreline segments of a road with their relations.

    Attributes:
        nodes: [M, 5] float64, per segment centre ``x, y`` (m), unit direction ``dx, dy`` and lane width (m).
        node_lane: [M] int32, index of the lane each segment lies on.
        node_s: [M] float64, arc length of the segment centre along its lane (m).
        node_rel: [M, 4] int32, segment index of the predecessor, successor, left and right neighbour; -1 = none.
        lane_rel: [L, 4] int32, the same relations between whole lanes; -1 = none.
        lane_names: L names of the lanes (for example ``"0->1:2"`` for highway-env's lane ``("0", "1", 2)``).
    """

    nodes: np.ndarray
    node_lane: np.ndarray
    node_s: np.ndarray
    node_rel: np.ndarray
    lane_rel: np.ndarray
    lane_names: list[str]

    @property
    def n_lanes(self) -> int:
        """Number of lanes L."""
        return len(self.lane_names)

    def transition_matrix(self) -> np.ndarray:
        """[L, L] int8 code of a vehicle moving from lane a (row) to lane b (column) between two frames.

        ``SAME_LANE`` for the same lane or its successor/predecessor (a road-segment boundary, not a lane change),
        ``LEFT_CHANGE`` / ``RIGHT_CHANGE`` for the left / right neighbour of a, of its successor or of its
        predecessor, ``OTHER_TRANSITION`` otherwise (a jump that is no single lane change).
        """
        n = self.n_lanes
        out = np.full((n, n), OTHER_TRANSITION, dtype=np.int8)
        pre, suc, left, right = (self.lane_rel[:, k] for k in range(4))
        for a in range(n):
            along = {a} | {int(v) for v in (pre[a], suc[a]) if v >= 0}
            for b in along:
                out[a, b] = SAME_LANE
            for code, side in ((LEFT_CHANGE, left), (RIGHT_CHANGE, right)):
                for b in along:
                    s = int(side[b])
                    if s < 0:
                        continue
                    out[a, s] = code
                    for c in (pre[s], suc[s]):
                        if c >= 0 and out[a, c] == OTHER_TRANSITION:
                            out[a, c] = code
        return out


@dataclass
class SceneTracks:
    """All vehicles of one scene sampled every ``DT_S`` seconds. Arrays are [V, T] unless noted.

    Attributes:
        x, y: centre position (m), world frame of the module docstring.
        vx, vy: velocity (m/s).
        heading: yaw (rad), 0 along +x.
        valid: whether the vehicle is observed at that frame.
        lane: index into ``lane_graph`` lanes, -1 where unknown.
        lane_offset: lateral offset from the centre of that lane (m), positive to the right.
        length, width: [V] vehicle size (m).
        vehicle_ids: [V] int64 ids as in the source.
        lane_graph: the road's lane graph.
        driver_params: evaluation-only ground truth per vehicle ([V] arrays), never a training label.
        scene_name: a name that identifies the scene in its source.
    """

    x: np.ndarray
    y: np.ndarray
    vx: np.ndarray
    vy: np.ndarray
    heading: np.ndarray
    valid: np.ndarray
    lane: np.ndarray
    lane_offset: np.ndarray
    length: np.ndarray
    width: np.ndarray
    vehicle_ids: np.ndarray
    lane_graph: LaneGraph
    driver_params: dict[str, np.ndarray] = field(default_factory=dict)
    scene_name: str = ""

    @property
    def n_vehicles(self) -> int:
        """Number of vehicles V."""
        return int(self.x.shape[0])

    @property
    def n_frames(self) -> int:
        """Number of frames T."""
        return int(self.x.shape[1])

    @property
    def speed(self) -> np.ndarray:
        """[V, T] speed (m/s)."""
        return np.hypot(self.vx, self.vy)

    def validate(self) -> None:
        """Raise ``ValueError`` on inconsistent shapes or physically impossible values."""
        shape = self.x.shape
        for name in ("y", "vx", "vy", "heading", "valid", "lane", "lane_offset"):
            arr = getattr(self, name)
            if arr.shape != shape:
                raise ValueError(f"scene {self.scene_name!r}: {name} has shape {arr.shape}, expected {shape}")
        for name in ("length", "width", "vehicle_ids"):
            arr = getattr(self, name)
            if arr.shape != (shape[0],):
                raise ValueError(f"scene {self.scene_name!r}: {name} has shape {arr.shape}, expected ({shape[0]},)")
        if np.any(self.length <= 0) or np.any(self.width <= 0):
            bad = self.vehicle_ids[(self.length <= 0) | (self.width <= 0)][:5].tolist()
            raise ValueError(
                f"scene {self.scene_name!r}: vehicle length/width must be positive (m); vehicles {bad} are not"
            )
        speed = self.speed[self.valid]
        if speed.size and float(np.nanmax(speed)) > 100.0:
            raise ValueError(
                f"scene {self.scene_name!r}: speed {float(np.nanmax(speed)):.1f} m/s exceeds 100 m/s; "
                "check the input units (feet vs metres, km/h vs m/s)"
            )
        for name in ("x", "y", "vx", "vy", "heading"):
            arr = getattr(self, name)[self.valid]
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"scene {self.scene_name!r}: {name} has NaN or inf at observed frames")
