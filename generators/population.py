"""A heterogeneous, NGSIM-calibrated driver population for synthetic highway-env scenes.

Every driver has a standard-normal score ``z``: its desired time headway is ``exp(mu + sigma z)`` under the
log-normal fitted to NGSIM I-80 time headways (:mod:`generators.headway_fit`), and its aggressiveness score is
``-z``. Every trait that makes a driver aggressive is a continuous function of ``a = -z`` times per-driver noise (no
style bins); the numbers and where they come from:

* **Time headway** ``H = exp(mu + sigma z)`` (s), front bumper to front bumper, the NGSIM ``Time_Headway`` definition.
  The car-following model keeps the realized front-to-front headway at ``H`` in steady following at any speed: its
  desired gap is ``max(s0 + T_min v, H v - L_leader)`` (the IDM ``s0 + T v`` with ``T = H - (s0 + L_leader) / v``,
  so the jam gap and the leader's length are not added on top of ``H``), floored by ``T_MIN_S``.
* **Car following**: the improved IDM (IIDM) of Treiber & Kesting, *Traffic Flow Dynamics* (2013, sec. 11.3.7), whose
  steady-state gap equals the desired gap (plain IDM's is larger by ``1/sqrt(1 - (v/v0)^4)``), with IDM exponent 4
  and the intelligent braking term ``v dv / (2 sqrt(a b))``, blended as in the ACC model of Kesting, Treiber &
  Helbing (2010, "Enhanced intelligent driver model to access the impact of driving strategies on traffic capacity",
  coolness 0.99) with the constant-acceleration heuristic (:func:`acc_blend`): a driver brakes about its
  comfortable deceleration, not the IIDM's emergency braking, when a car that is not slower cuts in close ahead, as
  human drivers do. MOBIL's safety test predicts the new follower by the same model, so tight cut-ins (Waymo's 9.6 m
  median) pass it.
* **Desired speed** ``v0 = limit + 2.2 + 1.5 a + N(0, 3)`` m/s, within [limit - 8, limit + 10]: free-flow speeds
  are normal around about 5 mi/h (2.2 m/s) above the posted limit (HCM rule of thumb checked by Deardoff, Wiesner &
  Fazio 2011) with a spread of about 7 mi/h (FHWA *Speed Concepts Informational Guide*); faster for aggressive
  drivers. Trucks drive 3-6 m/s below the limit (on the synthetic highway still above the scene's pace, so that
  they follow and do not drop out of the platoon, which had put 40-60 % of the labels far above the driver's
  headway). Unlike highway-env's IDM the desired speed is not cut at the limit.
* **Jam gap** ``s0 = 2.0 exp(-0.25 a)`` m, **comfortable acceleration** ``1.4 exp(0.2 a)`` m/s^2 and
  **comfortable deceleration** ``2.0 exp(0.2 a)`` m/s^2, each times log-normal noise (sd 0.2), clipped to [0.8, 5],
  [0.6, 3.5], [1, 4.5]: the IDM values Treiber & Kesting report as typical (s0 2 m, a 1-1.5, b 1.5-2) and their
  calibrations on trajectory data (Kesting & Treiber 2008, "Calibrating car-following models by using trajectory
  data") spread over about these ranges.
* **MOBIL** (Kesting, Treiber & Helbing 2007, "General lane-changing model MOBIL for car-following models"):
  politeness ``p = 0.3 - 0.15 a + N(0, 0.08)`` within [0, 1] (realistic p in (0, 0.5], 0 purely selfish); incentive
  threshold ``2.1 exp(-0.5 a)`` m/s^2 times log-normal noise (sd 0.3), within [0.02, 5] (above the paper's 0.1-0.2:
  the threshold calibrates the lane-change rate to the naturalistic 0.23 per vehicle-km of Lee, Olsen & Wierwille
  2004, since MOBIL's incentive is the only discretionary trigger here, and the ACC model's safety test lets
  nearly every wished-for change through; on 8 dense highway scenes, seed 0, a median threshold of 1.8 gave 0.31
  lane changes per vehicle-km, 2.6 gave 0.17); the braking the driver is willing to impose
  on the new follower ``b_safe = 4 + 1.2 a + N(0, 0.4)`` within [1.5, 8] m/s^2 (the paper's 4 m/s^2, below the ~9
  m/s^2 physical limit). MOBIL here predicts every affected driver with that driver's own model, not with the deciding
  driver's parameters as highway-env does.
* **Gap acceptance**: besides MOBIL's safety test a change needs a bumper-to-bumper gap of at least
  ``g_front = 5.0 exp(-0.4 a)`` m to the new leader and ``g_rear = 6.0 exp(-0.45 a)`` m to the new follower (times
  log-normal noise, sd 0.3). The rear threshold puts the median accepted gap of a cut-in near the 9.6 m of
  human-in-front-of-human cut-ins in the Waymo Open Motion Dataset (Alhuraish, Wang & Zhou 2026: 3,172 events,
  52 % below 10 m); aggressive drivers take gaps of 2-4 m.
* **Approach phase**: a lane change starts with an approach during which the driver drifts toward the lane line
  (``approach_drift = 0.6 + 0.1 a + N(0, 0.12)`` m within [0.3, 0.9], reached smoothly over the approach) and fits
  its speed to the new leader, then re-checks the gap and commits or aborts. Single lane changes take 6.28 s on
  average, sd 2.0 (Lee, Olsen & Wierwille 2004, VTTI/NHTSA, 7,192 single lane changes from 8,667 naturalistic
  changes); the crossing after the commit takes highway-env's lateral controller about ``CROSSING_S`` s, so an
  approach lasts a log-normal with mean ``6.28 - CROSSING_S`` s and sd 2.0 (``APPROACH_MEAN_S``, ``APPROACH_SD_S``),
  scaled by ``exp(-0.1 a)`` (aggressive drivers change faster). Leaving a lane that ends (an on-ramp) is mandatory
  and has no approach.
* **Style** (0 normal, 1 aggressive, 2 defensive) is only a descriptive bin of z (10 % / 15 % tails), kept as a
  ground-truth column; no trait depends on it.
* **Lane wander** inside the lane (a sinusoid of the driver's own amplitude and period), as real drivers do.

A share ``TRUCK_SHARE`` of vehicles are trucks: long, slow and gentle, so that faster cars overtake them.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.utils import do_every
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

STYLE_NORMAL, STYLE_AGGRESSIVE, STYLE_DEFENSIVE = 0, 1, 2
AGGRESSIVE_Z = -1.2816  # 10 % quantile of the standard normal
DEFENSIVE_Z = 1.0364  # 85 % quantile
TRUCK_SHARE = 0.1
T_MIN_S = 0.4  # floor of the desired time gap at low speed (s)
CROSSING_S = 1.8  # commit -> settled in the new lane with highway-env's lateral controller (s)
APPROACH_MEAN_S = 6.28 - CROSSING_S
APPROACH_SD_S = 2.0
APPROACH_SIGMA_LN = float(np.sqrt(np.log1p((APPROACH_SD_S / APPROACH_MEAN_S) ** 2)))
IDM_DELTA = 4.0
MAX_DECEL_MPS2 = 9.0  # physical braking limit (m/s^2)
COOLNESS = 0.99  # the ACC model's weight of the constant-acceleration heuristic (Kesting, Treiber & Helbing 2010)

#: Maneuver log outcome codes.
COMMITTED, ABORTED = 1, 0


@dataclass(frozen=True)
class DriverParams:
    """One driver's parameters (SI units). Stored per vehicle as evaluation-only ground truth."""

    time_headway: float  # desired front-to-front time headway in steady following (s)
    headway_z: float  # standard score of ln(time_headway) under the fitted log-normal; aggressiveness = -z
    style: int  # descriptive bin of z only (0 normal, 1 aggressive z < AGGRESSIVE_Z, 2 defensive z > DEFENSIVE_Z)
    desired_speed: float  # m/s
    min_gap: float  # bumper-to-bumper jam gap s0 (m)
    comfort_accel: float  # IDM maximum acceleration a (m/s^2)
    comfort_decel: float  # IDM comfortable deceleration b (m/s^2, positive)
    politeness: float  # MOBIL politeness p in [0, 1]
    lane_change_gain: float  # MOBIL acceleration-gain threshold (m/s^2)
    max_braking_imposed: float  # MOBIL safe deceleration limit for the new follower (m/s^2)
    gap_front: float  # smallest accepted bumper-to-bumper gap to the new leader (m)
    gap_rear: float  # smallest accepted bumper-to-bumper gap to the new follower (m)
    approach_median: float  # median approach duration before a lane change commits (s)
    approach_drift: float  # lateral drift toward the lane line reached at the end of the approach (m)
    wander_amplitude: float  # lateral wander amplitude inside the lane (m)
    wander_period: float  # s
    wander_phase: float  # rad
    length: float  # m
    width: float  # m
    truck: float  # 1.0 for a truck, 0.0 for a car


def trait_medians(z: np.ndarray | float, speed_limit: float = 30.0) -> dict[str, np.ndarray]:
    """Median of each z-dependent trait (noise-free), the mappings of the module docstring.

    Args:
        z: [N] driver scores (aggressiveness is ``-z``).
        speed_limit: the road's nominal speed (m/s).

    Returns:
        ``{trait: [N] float64}`` in the units of :class:`DriverParams`.
    """
    a = -np.asarray(z, dtype=np.float64)
    return {
        "desired_speed": speed_limit + 2.2 + 1.5 * a,
        "min_gap": 2.0 * np.exp(-0.25 * a),
        "comfort_accel": 1.4 * np.exp(0.2 * a),
        "comfort_decel": 2.0 * np.exp(0.2 * a),
        "politeness": np.clip(0.3 - 0.15 * a, 0.0, 1.0),
        "lane_change_gain": 2.1 * np.exp(-0.5 * a),
        "max_braking_imposed": 4.0 + 1.2 * a,
        "gap_front": 5.0 * np.exp(-0.4 * a),
        "gap_rear": 6.0 * np.exp(-0.45 * a),
        "approach_median": APPROACH_MEAN_S * np.exp(-0.5 * APPROACH_SIGMA_LN**2 - 0.1 * a),
        "approach_drift": 0.6 + 0.1 * a,
    }


def sample_driver(rng: np.random.Generator, mu: float, sigma: float, speed_limit: float = 30.0) -> DriverParams:
    """Draw one driver.

    Args:
        rng: the scene's generator.
        mu, sigma: log-normal time-headway prior (mean and std of ln headway in s).
        speed_limit: the road's nominal speed (m/s); desired speeds scatter around it.
    """
    z = float(rng.standard_normal())
    m = {k: float(v) for k, v in trait_medians(z, speed_limit).items()}
    u = rng.uniform

    def noisy(key: str, sd: float, lo: float, hi: float) -> float:
        return float(np.clip(m[key] * np.exp(rng.normal(0.0, sd)), lo, hi))

    speed = float(np.clip(m["desired_speed"] + rng.normal(0.0, 3.0), speed_limit - 8.0, speed_limit + 10.0))
    gap = noisy("min_gap", 0.2, 0.8, 5.0)
    acc = noisy("comfort_accel", 0.2, 0.6, 3.5)
    dec = noisy("comfort_decel", 0.2, 1.0, 4.5)
    polite = float(np.clip(m["politeness"] + rng.normal(0.0, 0.08), 0.0, 1.0))
    gain = noisy("lane_change_gain", 0.3, 0.02, 5.0)
    braking = float(np.clip(m["max_braking_imposed"] + rng.normal(0.0, 0.4), 1.5, 8.0))
    g_front = noisy("gap_front", 0.3, 1.0, 30.0)
    g_rear = noisy("gap_rear", 0.3, 1.0, 30.0)
    approach = noisy("approach_median", 0.15, 1.0, 10.0)
    drift = float(np.clip(m["approach_drift"] + rng.normal(0.0, 0.12), 0.3, 0.9))
    truck = bool(rng.uniform() < TRUCK_SHARE)
    if truck:
        speed = min(speed, speed_limit - u(3.0, 6.0))
        acc = min(acc, u(0.6, 1.0))
    return DriverParams(
        time_headway=float(np.exp(mu + sigma * z)),
        headway_z=z,
        style=STYLE_AGGRESSIVE if z < AGGRESSIVE_Z else STYLE_DEFENSIVE if z > DEFENSIVE_Z else STYLE_NORMAL,
        desired_speed=speed,
        min_gap=gap,
        comfort_accel=acc,
        comfort_decel=dec,
        politeness=polite,
        lane_change_gain=gain,
        max_braking_imposed=braking,
        gap_front=g_front,
        gap_rear=g_rear,
        approach_median=approach,
        approach_drift=drift,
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


def acc_blend(
    iidm: float, speed: float, leader_speed: float, gap: float, leader_accel: float, accel: float, decel: float
) -> float:
    """The ACC model's acceleration (m/s^2) of Kesting, Treiber & Helbing (2010): the IIDM's ``iidm`` where it is
    at least the constant-acceleration heuristic's (CAH), else ``(1 - c) iidm + c (cah + b tanh((iidm - cah) / b))``
    with coolness ``c = COOLNESS``. The CAH is the acceleration that avoids a crash if the leader keeps its
    acceleration ``min(leader_accel, accel)``; a follower therefore brakes about ``b`` (``decel``) rather than
    the IIDM's emergency braking when a faster car cuts in close ahead.

    Args:
        speed, leader_speed: m/s; gap: bumper to bumper (m); leader_accel, accel (the driver's a), decel (b): m/s^2.
    """
    gap = max(gap, 0.1)
    v, vl = max(speed, 0.0), max(leader_speed, 0.0)
    al = min(leader_accel, accel)
    if al < 0.0 and vl * (v - vl) <= -2.0 * gap * al:  # a braking leader stops before the gap closes
        cah = v * v * al / (vl * vl - 2.0 * gap * al)
    else:
        cah = al - (max(v - vl, 0.0) ** 2) / (2.0 * gap)
    if iidm >= cah:
        return float(iidm)
    return float((1.0 - COOLNESS) * iidm + COOLNESS * (cah + decel * np.tanh((iidm - cah) / decel)))


def bumper_gap(rear: Vehicle, front: Vehicle) -> float:
    """Bumper-to-bumper distance (m) from ``rear`` to ``front`` along ``rear``'s lane."""
    return float(rear.lane_distance_to(front) - 0.5 * (rear.LENGTH + front.LENGTH))


class PopulationVehicle(IDMVehicle):
    """An IIDM + MOBIL vehicle with its own driver parameters, gap acceptance, an approach phase before each lane
    change and in-lane lateral wander.

    The parameters are instance attributes that shadow highway-env's class constants. ``maneuver_log`` holds one
    ``(start_s, duration_s, direction, outcome)`` tuple per approach (times on the vehicle's clock, direction -1 left
    / +1 right, outcome ``COMMITTED`` or ``ABORTED``).
    """

    driver: DriverParams | None = None
    ACC_MAX = MAX_DECEL_MPS2

    def apply_driver(self, driver: DriverParams, rng: np.random.Generator | None = None) -> None:
        """Give the vehicle a driver's parameters; ``rng`` draws the approach durations (seeded from the scene)."""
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
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.approach: tuple[LaneIndex, float, float] | None = None  # (lane, start_s, duration_s)
        self.maneuver_log: list[tuple[float, float, int, int]] = []

    def randomize_behavior(self) -> None:
        """Parameters come from :meth:`apply_driver`; nothing is randomized here."""

    def step(self, dt: float) -> None:
        """Advance the dynamics by ``dt`` seconds and the wander clock with them."""
        self.clock_s = getattr(self, "clock_s", 0.0) + dt
        super().step(dt)

    # --- longitudinal: IIDM with the headway-corrected desired gap -------------------------------------------------

    def desired_gap(self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, projected: bool = True) -> float:
        """Desired centre-to-centre distance (m) of ``ego_vehicle`` to ``front_vehicle`` (its own parameters when it
        is a population driver): bumper gap ``max(s0 + T_min v, H v - L_front) + v dv / (2 sqrt(a b))``, at least s0,
        plus half of both lengths."""
        d = getattr(ego_vehicle, "driver", None)
        if d is None:
            return super().desired_gap(ego_vehicle, front_vehicle, projected)
        v = max(ego_vehicle.speed, 0.0)
        dv = (
            float(np.dot(ego_vehicle.velocity - front_vehicle.velocity, ego_vehicle.direction))
            if projected
            else ego_vehicle.speed - front_vehicle.speed
        )
        base = max(d.min_gap + T_MIN_S * v, d.time_headway * v - front_vehicle.LENGTH)
        s_star = max(d.min_gap, base + v * dv / (2.0 * np.sqrt(d.comfort_accel * d.comfort_decel)))
        return s_star + 0.5 * (ego_vehicle.LENGTH + front_vehicle.LENGTH)

    def acceleration(self, ego_vehicle: Vehicle, front_vehicle: Vehicle = None, rear_vehicle: Vehicle = None) -> float:
        """Acceleration (m/s^2) of ``ego_vehicle`` behind ``front_vehicle`` by the ACC model (IIDM blended with the
        constant-acceleration heuristic, module docstring) with that driver's own parameters; highway-env's IDM with
        this vehicle's parameters for vehicles that are not population drivers."""
        d = getattr(ego_vehicle, "driver", None)
        if d is None or not isinstance(ego_vehicle, PopulationVehicle):
            return super().acceleration(ego_vehicle, front_vehicle, rear_vehicle)
        if not front_vehicle:
            return self._iidm_acceleration(ego_vehicle, None, 0.0)
        gap = bumper_gap(ego_vehicle, front_vehicle)
        iidm = self._iidm_acceleration(ego_vehicle, front_vehicle, gap)
        leader_accel = float(getattr(front_vehicle, "action", {}).get("acceleration", 0.0))
        return acc_blend(
            iidm, ego_vehicle.speed, front_vehicle.speed, gap, leader_accel, d.comfort_accel, d.comfort_decel
        )

    def _iidm_acceleration(self, ego_vehicle: Vehicle, front_vehicle: Vehicle | None, gap: float) -> float:
        """IIDM acceleration (m/s^2) of the population driver ``ego_vehicle`` behind ``front_vehicle`` at bumper gap
        ``gap`` (m; unused without a front vehicle)."""
        d = ego_vehicle.driver
        a, b = d.comfort_accel, d.comfort_decel
        v = max(ego_vehicle.speed, 0.0)
        v0 = max(ego_vehicle.target_speed, 0.1)
        if v <= v0:
            free = a * (1.0 - (v / v0) ** IDM_DELTA)
        else:
            free = -b * (1.0 - (v0 / v) ** (a * IDM_DELTA / b))
        if not front_vehicle:
            return float(free)
        want = self.desired_gap(ego_vehicle, front_vehicle) - 0.5 * (ego_vehicle.LENGTH + front_vehicle.LENGTH)
        ratio = want / max(gap, 0.1)
        if v <= v0:
            if ratio >= 1.0:
                return float(a * (1.0 - ratio**2))
            return float(free * (1.0 - ratio ** min(2.0 * a / max(free, 1e-6), 200.0)))
        return float(free + a * (1.0 - ratio**2)) if ratio >= 1.0 else float(free)

    # --- lateral: MOBIL with gap acceptance and an approach phase ----------------------------------------------------

    def _accel_of(self, vehicle: Vehicle | None, front: Vehicle | None) -> float:
        """Acceleration of ``vehicle`` behind ``front`` by its own model (0 for no vehicle)."""
        if vehicle is None or not isinstance(vehicle, Vehicle):
            return 0.0
        if isinstance(vehicle, PopulationVehicle) and vehicle.driver is not None:
            return vehicle.acceleration(vehicle, front)
        return IDMVehicle.acceleration(self, vehicle, front)

    def lane_change_ok(self, lane_index: LaneIndex, gain_threshold: float | None = None) -> bool:
        """Gap acceptance, MOBIL safety and (unless ``gain_threshold`` is -inf) the MOBIL incentive for a change to
        ``lane_index``; ``gain_threshold`` defaults to the driver's own."""
        d = self.driver
        new_front, new_rear = self.road.neighbour_vehicles(self, lane_index)
        if new_front is not None and bumper_gap(self, new_front) < d.gap_front:
            return False
        if new_rear is not None and bumper_gap(new_rear, self) < d.gap_rear:
            return False
        new_rear_pred = self._accel_of(new_rear, self)
        if new_rear_pred < -d.max_braking_imposed:
            return False
        threshold = d.lane_change_gain if gain_threshold is None else gain_threshold
        if threshold == -np.inf:
            return True
        old_front, old_rear = self.road.neighbour_vehicles(self)
        gain = (
            self._accel_of(self, new_front)
            - self._accel_of(self, old_front)
            + d.politeness
            * (
                new_rear_pred
                - self._accel_of(new_rear, new_front)
                + self._accel_of(old_rear, old_front)
                - self._accel_of(old_rear, self)
            )
        )
        return gain >= threshold

    def mobil(self, lane_index: LaneIndex) -> bool:
        """MOBIL with gap acceptance (see :meth:`lane_change_ok`); highway-env's MOBIL without a driver."""
        if self.driver is None:
            return super().mobil(lane_index)
        return self.lane_change_ok(lane_index)

    def _mandatory(self) -> bool:
        """Whether the current lane ends for good (an on-ramp: highway-env marks it ``forbidden``)."""
        return bool(getattr(self.lane, "forbidden", False))

    def change_lane_policy(self) -> None:
        """Decide, approach, then commit or abort lane changes."""
        if self.driver is None or self.lane_index != self.target_lane_index:
            super().change_lane_policy()  # no driver, or a committed change under way (highway-env's abort rule)
            return
        if self.approach is not None:
            lane_index, start, duration = self.approach
            if lane_index not in self.road.network.side_lanes(self.lane_index):
                self._end_approach(ABORTED)
            elif self.clock_s - start >= duration:
                ok = self.lane_change_ok(lane_index, gain_threshold=0.0)
                if ok:
                    self.target_lane_index = lane_index
                self._end_approach(COMMITTED if ok else ABORTED)
            return
        if not do_every(self.LANE_CHANGE_DELAY, self.timer):
            return
        self.timer = 0
        mandatory = self._mandatory()
        for lane_index in self.road.network.side_lanes(self.lane_index):
            lane = self.road.network.get_lane(lane_index)
            if getattr(lane, "forbidden", False) or not lane.is_reachable_from(self.position) or abs(self.speed) < 1:
                continue
            if not self.lane_change_ok(lane_index, gain_threshold=-np.inf if mandatory else None):
                continue
            if mandatory:
                self.target_lane_index = lane_index
                self.maneuver_log.append((self.clock_s, 0.0, lane_index[2] - self.lane_index[2], COMMITTED))
            else:
                duration = float(self.driver.approach_median * np.exp(self.rng.normal(0.0, APPROACH_SIGMA_LN)))
                self.approach = (lane_index, self.clock_s, float(np.clip(duration, 0.5, 15.0)))
            return

    def _end_approach(self, outcome: int) -> None:
        lane_index, start, _ = self.approach
        self.maneuver_log.append(
            (start, self.clock_s - start, int(np.sign(lane_index[2] - self.lane_index[2])), outcome)
        )
        self.approach = None

    def act(self, action: dict | str = None) -> None:
        """highway-env's IDM/MOBIL step; during an approach the speed is also fitted to the new leader (at most the
        comfortable deceleration)."""
        super().act(action)
        if self.crashed or getattr(self, "approach", None) is None or self.lane_index != self.target_lane_index:
            return
        front, _ = self.road.neighbour_vehicles(self, self.approach[0])
        if front is not None:
            fit = max(self.acceleration(self, front), -self.driver.comfort_decel)
            self.action["acceleration"] = float(min(self.action["acceleration"], fit))

    def lateral_reference(self) -> float:
        """In-lane lateral offset the driver aims for (m, positive to the right): the wander, blended into the drift
        toward the line during an approach; 0 while crossing."""
        d = self.driver
        if d is None or self.lane_index != self.target_lane_index:
            return 0.0
        wander = 0.0
        if d.wander_amplitude > 0.0:
            wander = d.wander_amplitude * float(np.sin(2 * np.pi * self.clock_s / d.wander_period + d.wander_phase))
        approach = getattr(self, "approach", None)
        if approach is None:
            return wander
        lane_index, start, duration = approach
        frac = float(np.clip((self.clock_s - start) / max(duration, 1e-6), 0.0, 1.0))
        frac = frac * frac * (3.0 - 2.0 * frac)  # smoothstep
        side = float(np.sign(lane_index[2] - self.lane_index[2]))  # lane ids grow to the right (+y)
        return (1.0 - frac) * wander + frac * side * d.approach_drift

    def steering_control(self, target_lane_index) -> float:
        """highway-env's lane-following steering, aimed at the lateral reference instead of the lane centre."""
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
