"""highway-env vehicle objects that are views into the array state.

highway-env's renderer, its observation types and IDM/MOBIL egos read vehicles from ``road.vehicles``. A
:class:`ArrayVehicle` answers them from :class:`~tae_env.traffic.TrafficState` row ``row``; the arrays are the
truth and the object never moves itself (``act`` and ``step`` do nothing).
"""

from __future__ import annotations

from collections import deque

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from tae_env.traffic import TrafficState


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
