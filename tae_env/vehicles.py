"""highway-env vehicle objects that are views into the array state, and the road that holds them.

highway-env's renderer, its observation types and IDM/MOBIL egos read vehicles from ``road.vehicles``. A
:class:`ArrayVehicle` answers them from :class:`~tae_env.traffic.TrafficState` row ``row``; the arrays are the
truth and the object never moves itself (``act`` and ``step`` do nothing). :class:`ArrayRoad` answers highway-env's
neighbour queries with the arrays' help.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from highway_env.road.lane import StraightLane
from highway_env.road.road import Road
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from tae_env.traffic import TrafficState

#: Lateral slack (m) of the array prefilter of :meth:`ArrayRoad.neighbour_vehicles`: vehicles this close to the
#: lane's edge (plus highway-env's 1 m margin) still get highway-env's own test.
OFF_LANE_SLACK_M = 1e-6


class ArrayVehicle(Vehicle):
    """A background vehicle of TAE-Stress, backed by row ``row`` of ``state``."""

    def __init__(self, road, state: TrafficState, row: int, lane_index: list[tuple]) -> None:
        # Vehicle.__init__ is not called: every kinematic attribute is a property over the arrays.
        self.road = road
        self._state = state
        self._row = row
        self._lane_index_of = lane_index
        self.prediction_type = "constant_steering"
        self.action = {"steering": 0.0, "acceleration": 0.0}
        self.impact = None
        self.log = []
        self.history = deque(maxlen=self.HISTORY_SIZE)
        self.collidable = True
        self.solid = True
        self.check_collisions = False
        self.hit = False
        self.color = None
        self.route = None

    # --- kinematics (read from, written to the arrays) --------------------------------------------------------
    @property
    def position(self) -> np.ndarray:
        return np.array([self._state.x[self._row], self._state.y[self._row]])

    @position.setter
    def position(self, value) -> None:
        self._state.x[self._row], self._state.y[self._row] = float(value[0]), float(value[1])

    @property
    def heading(self) -> float:
        return float(self._state.heading[self._row])

    @heading.setter
    def heading(self, value) -> None:
        self._state.heading[self._row] = value

    @property
    def speed(self) -> float:
        return float(self._state.speed[self._row])

    @speed.setter
    def speed(self, value) -> None:
        self._state.speed[self._row] = value

    @property
    def target_speed(self) -> float:
        return float(self._state.target_speed[self._row])

    @property
    def crashed(self) -> bool:
        return bool(self._state.crashed[self._row])

    @crashed.setter
    def crashed(self, value) -> None:
        self._state.crashed[self._row] = bool(value)

    @property
    def LENGTH(self) -> float:  # noqa: N802 (highway-env's attribute name)
        return float(self._state.length[self._row])

    @property
    def WIDTH(self) -> float:  # noqa: N802
        return float(self._state.width[self._row])

    @property
    def diagonal(self) -> float:
        return float(np.hypot(self.LENGTH, self.WIDTH))

    @property
    def lane_index(self):
        k = int(self._state.lane[self._row])
        return self._lane_index_of[k] if k >= 0 else self._lane_index_of[0]

    @lane_index.setter
    def lane_index(self, value) -> None:  # set by highway-env helpers; the arrays decide
        pass

    @property
    def lane(self):
        return self.road.network.get_lane(self.lane_index)

    @lane.setter
    def lane(self, value) -> None:
        pass

    @property
    def on_road(self) -> bool:
        return bool(self._state.on_road[self._row])

    def act(self, action=None) -> None:
        """Background vehicles are driven by the array engine."""

    def step(self, dt: float) -> None:
        """Background vehicles are moved by the array engine."""


class ArrayRoad(Road):
    """highway-env's ``Road`` with the same ``neighbour_vehicles``, faster for :class:`ArrayVehicle` s.

    On a straight lane along +x the lateral lane coordinate of a position is its y offset from the lane, so one
    array test over ``state`` drops the array vehicles that are off the lane (beyond highway-env's 1 m margin); the
    others go through highway-env's own per-vehicle test in ``road.vehicles`` order, which gives the same answer.
    Other lanes, or connected-lane searches, use highway-env's method unchanged.
    """

    state: TrafficState | None = None

    def neighbour_vehicles(self, vehicle, lane_index=None):
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        lane = self.network.get_lane(lane_index)
        if (
            self.state is None
            or getattr(self, "neighbour_vehicles_connected_lanes", False)
            or type(lane) is not StraightLane  # not its subclasses (e.g. SineLane)
            or lane.direction[0] != 1.0
            or lane.direction[1] != 0.0
        ):
            return super().neighbour_vehicles(vehicle, lane_index)
        state = self.state
        off_lane = (np.abs(state.y - lane.start[1]) > lane.width / 2 + 1 + OFF_LANE_SLACK_M).tolist()  # per row
        s = lane.local_coordinates(vehicle.position)[0]
        s_front = s_rear = None
        v_front = v_rear = None
        for v in self.vehicles + self.objects:  # highway-env's loop (one search lane, offset 0)
            if v is vehicle or isinstance(v, Landmark):
                continue
            if getattr(v, "_state", None) is state and off_lane[v._row]:
                continue
            position = v.position
            s_v, lat_v = lane.local_coordinates(position)
            if not lane.on_lane(position, s_v, lat_v, margin=1):
                continue
            s_v += 0
            if s <= s_v and (s_front is None or s_v <= s_front):
                s_front = s_v
                v_front = v
            if s_v < s and (s_rear is None or s_v > s_rear):
                s_rear = s_v
                v_rear = v
        return v_front, v_rear
