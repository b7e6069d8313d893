"""A heterogeneous, NGSIM-calibrated driver population for synthetic highway-env scenes.

Every vehicle draws its own desired time headway from the log-normal fitted to NGSIM I-80 time headways
(:mod:`generators.headway_fit`), through a standard-normal score ``z`` (headway = exp(mu + sigma z)). The score also
sets the driver's style: the most aggressive 10 % (z < -1.28) drive with short headways, small minimum gaps,
no politeness and eager cut-ins (low lane-change gain threshold, accept imposing hard braking); the most defensive
15 % (z > 1.04) keep long gaps, are polite and change lanes reluctantly; the rest are normal drivers with their own
draws of every parameter. Drivers also wander laterally inside their lane (a sinusoid of their own amplitude and
period), as real drivers do. A share ``TRUCK_SHARE`` of vehicles are trucks: long, slow and gentle, so that faster
cars overtake them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle

STYLE_NORMAL, STYLE_AGGRESSIVE, STYLE_DEFENSIVE = 0, 1, 2
AGGRESSIVE_Z = -1.2816  # 10 % quantile of the standard normal
DEFENSIVE_Z = 1.0364  # 85 % quantile
TRUCK_SHARE = 0.1


@dataclass(frozen=True)
class DriverParams:
    """One driver's parameters (SI units). Stored per vehicle as evaluation-only ground truth."""

    time_headway: float  # desired IDM time headway (s)
    headway_z: float  # standard score of ln(time_headway) under the fitted log-normal
    style: int  # 0 normal, 1 aggressive, 2 defensive
    desired_speed: float  # m/s
    min_gap: float  # bumper-to-bumper jam gap (m)
    comfort_accel: float  # IDM maximum acceleration a (m/s^2)
    comfort_decel: float  # IDM comfortable deceleration b (m/s^2, positive)
    politeness: float  # MOBIL politeness p in [0, 1]
    lane_change_gain: float  # MOBIL acceleration-gain threshold (m/s^2)
    max_braking_imposed: float  # MOBIL safe deceleration limit for the new follower (m/s^2)
    wander_amplitude: float  # lateral wander amplitude inside the lane (m)
    wander_period: float  # s
    wander_phase: float  # rad
    length: float  # m
    width: float  # m
    truck: float  # 1.0 for a truck, 0.0 for a car


def sample_driver(rng: np.random.Generator, mu: float, sigma: float, speed_limit: float = 30.0) -> DriverParams:
    """Draw one driver.

    Args:
        rng: the scene's generator.
        mu, sigma: log-normal time-headway prior (mean and std of ln headway in s).
        speed_limit: the road's nominal speed (m/s); desired speeds scatter around it.
    """
    z = float(rng.standard_normal())
    style = STYLE_AGGRESSIVE if z < AGGRESSIVE_Z else STYLE_DEFENSIVE if z > DEFENSIVE_Z else STYLE_NORMAL
    u = rng.uniform
    if style == STYLE_AGGRESSIVE:
        speed = speed_limit + u(1.0, 6.0)
        gap, acc, dec = u(0.8, 1.8), u(2.0, 3.0), u(3.0, 4.5)
        polite, gain, braking = u(0.0, 0.1), u(0.02, 0.1), u(3.0, 5.0)
    elif style == STYLE_DEFENSIVE:
        speed = speed_limit + u(-7.0, -2.0)
        gap, acc, dec = u(3.0, 5.0), u(0.8, 1.5), u(1.5, 2.5)
        polite, gain, braking = u(0.5, 1.0), u(0.4, 1.0), u(1.0, 1.5)
    else:
        speed = speed_limit + float(np.clip(rng.normal(0.0, 4.0), -8.0, 6.0))
        gap, acc, dec = u(1.5, 3.0), u(1.2, 2.2), u(2.0, 3.5)
        polite, gain, braking = u(0.0, 0.4), u(0.05, 0.3), u(1.5, 3.0)
    truck = bool(rng.uniform() < TRUCK_SHARE)
    if truck:
        speed = min(speed, speed_limit - u(5.0, 9.0))
        acc = min(acc, u(0.6, 1.0))
    return DriverParams(
        time_headway=float(np.exp(mu + sigma * z)),
        headway_z=z,
        style=style,
        desired_speed=float(speed),
        min_gap=float(gap),
        comfort_accel=float(acc),
        comfort_decel=float(dec),
        politeness=float(polite),
        lane_change_gain=float(gain),
        max_braking_imposed=float(braking),
        wander_amplitude=float(u(0.0, 0.4)),
        wander_period=float(u(6.0, 20.0)),
        wander_phase=float(u(0.0, 2 * np.pi)),
        length=float(u(10.0, 14.0) if truck else u(4.2, 5.2)),
        width=float(u(2.3, 2.55) if truck else u(1.75, 2.05)),
        truck=float(truck),
    )


def driver_table(drivers: list[DriverParams]) -> dict[str, np.ndarray]:
    """Column arrays ([V] float64) of a list of drivers, for ``SceneTracks.driver_params``."""
    rows = [asdict(d) for d in drivers]
    keys = list(rows[0]) if rows else [f for f in DriverParams.__dataclass_fields__]
    return {k: np.array([r[k] for r in rows], dtype=np.float64) for k in keys}


class PopulationVehicle(IDMVehicle):
    """An IDM + MOBIL vehicle with its own driver parameters and in-lane lateral wander.

    The parameters are instance attributes that shadow highway-env's class constants, so highway-env's IDM and MOBIL
    code reads each driver's own values.
    """

    driver: DriverParams | None = None

    def apply_driver(self, driver: DriverParams) -> None:
        """Give the vehicle a driver's parameters."""
        self.driver = driver
        self.LENGTH = driver.length
        self.WIDTH = driver.width
        self.diagonal = float(np.hypot(self.LENGTH, self.WIDTH))
        self.target_speed = driver.desired_speed
        self.TIME_WANTED = driver.time_headway
        self.DISTANCE_WANTED = driver.min_gap + driver.length
        self.COMFORT_ACC_MAX = driver.comfort_accel
        self.COMFORT_ACC_MIN = -driver.comfort_decel
        self.POLITENESS = driver.politeness
        self.LANE_CHANGE_MIN_ACC_GAIN = driver.lane_change_gain
        self.LANE_CHANGE_MAX_BRAKING_IMPOSED = driver.max_braking_imposed
        self.clock_s = 0.0

    def randomize_behavior(self) -> None:
        """Parameters come from :meth:`apply_driver`; nothing is randomized here."""

    def step(self, dt: float) -> None:
        """Advance the dynamics by ``dt`` seconds and the wander clock with them."""
        self.clock_s = getattr(self, "clock_s", 0.0) + dt
        super().step(dt)

    def lateral_reference(self) -> float:
        """Current in-lane lateral offset the driver aims for (m, positive to the right); 0 while changing lanes."""
        d = self.driver
        if d is None or d.wander_amplitude == 0.0 or self.lane_index != self.target_lane_index:
            return 0.0
        return d.wander_amplitude * float(np.sin(2 * np.pi * self.clock_s / d.wander_period + d.wander_phase))

    def steering_control(self, target_lane_index) -> float:
        """highway-env's lane-following steering, aimed at the wandering offset instead of the lane centre."""
        offset = self.lateral_reference()
        if offset == 0.0:
            return super().steering_control(target_lane_index)
        lane = self.road.network.get_lane(target_lane_index)
        s, _ = lane.local_coordinates(self.position)
        h = lane.heading_at(s)
        true_position = self.position
        # Shifting the position by -offset along the lane normal makes the controller settle at +offset.
        self.position = true_position - offset * np.array([-np.sin(h), np.cos(h)])
        try:
            return super().steering_control(target_lane_index)
        finally:
            self.position = true_position
