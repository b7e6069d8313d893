"""The calibrated driver population, its maneuver statistics and the headway fits."""

from __future__ import annotations

import numpy as np
import pytest

from generators.headway_fit import fit_headways, load_headway_prior
from generators.maneuvers import (
    BANDS,
    band_of,
    combine_maneuvers,
    headway_edges,
    headway_histogram,
    headway_kl,
    lognormal_histogram,
    scene_maneuvers,
)
from generators.population import (
    COMMITTED,
    STYLE_AGGRESSIVE,
    TRUCK_SHARE,
    PopulationVehicle,
    acc_blend,
    bumper_gap,
    driver_table,
    sample_driver,
    trait_medians,
)
from generators.synth import SynthConfig, simulate_scene


def test_headway_fit_recovers_lognormal_and_ranks_it_best():
    rng = np.random.default_rng(0)
    h = np.exp(rng.normal(0.8, 0.3, size=20000))
    fit = fit_headways(h)
    assert fit["best"] == "lognormal"
    assert fit["lognormal"]["mu"] == pytest.approx(0.8, abs=0.01)
    assert fit["lognormal"]["sigma"] == pytest.approx(0.3, abs=0.01)
    assert fit["lognormal"]["sse"] < fit["normal"]["sse"]
    with pytest.raises(ValueError, match="at least 10"):
        fit_headways(np.array([1.0, -1.0]))


def test_bundled_prior_is_the_ngsim_fit():
    prior = load_headway_prior()
    assert prior["median_s"] == pytest.approx(2.18, abs=0.01)
    assert prior["lognormal"]["sigma"] == pytest.approx(0.295, abs=0.005)
    assert prior["lognormal"]["kl"] < prior["gamma"]["kl"] < prior["normal"]["kl"]


def test_population_shares_and_headway_marginal():
    rng = np.random.default_rng(1)
    drivers = driver_table([sample_driver(rng, 0.77, 0.295) for _ in range(4000)])
    assert np.mean(drivers["style"] == STYLE_AGGRESSIVE) == pytest.approx(0.10, abs=0.02)
    assert np.mean(drivers["truck"]) == pytest.approx(TRUCK_SHARE, abs=0.02)
    log_h = np.log(drivers["time_headway"])
    assert log_h.mean() == pytest.approx(0.77, abs=0.02) and log_h.std() == pytest.approx(0.295, abs=0.02)


# trait -> +1 if it grows with aggressiveness (-z), -1 if it shrinks
AGGRESSIVE_DIRECTION = {
    "desired_speed": 1,
    "min_gap": -1,
    "comfort_accel": 1,
    "comfort_decel": 1,
    "politeness": -1,
    "lane_change_gain": -1,
    "max_braking_imposed": 1,
    "gap_front": -1,
    "gap_rear": -1,
    "approach_median": -1,
    "approach_drift": 1,
}


def test_traits_vary_continuously_and_monotonically_with_the_score():
    z = np.linspace(-3.0, 3.0, 61)
    medians = trait_medians(z)
    assert set(AGGRESSIVE_DIRECTION) == set(medians)
    for key, sign in AGGRESSIVE_DIRECTION.items():
        step = np.diff(medians[key]) * -sign  # along increasing z, an aggressive trait falls
        assert np.all(step >= 0) and step.sum() > 0, key
        assert np.max(np.abs(np.diff(medians[key]))) < 0.1 * (np.ptp(medians[key]) + 1e-9) + 1e-9, key  # no jumps
    # sampled drivers (with their noise) follow the medians in expectation: compare the extreme score thirds
    rng = np.random.default_rng(2)
    table = driver_table([sample_driver(rng, 0.77, 0.295) for _ in range(3000)])
    cars = table["truck"] == 0
    low, high = cars & (table["headway_z"] < -0.5), cars & (table["headway_z"] > 0.5)
    for key, sign in AGGRESSIVE_DIRECTION.items():
        assert sign * (table[key][low].mean() - table[key][high].mean()) > 0, key
    assert len(np.unique(table["comfort_accel"])) > 2000  # per-driver noise, not bins


def test_band_of_is_right_closed():
    assert band_of(np.array([-5.0, -1.0, -0.5, 0.0, 1.0, 1.5, 2.0, 2.5])).tolist() == [0, 0, 1, 1, 2, 3, 3, 4]
    assert len(BANDS) == 5


def test_headway_kl_on_a_known_case():
    edges, p = lognormal_histogram(0.77, 0.3)
    rng = np.random.default_rng(3)
    same = np.exp(rng.normal(0.77, 0.3, size=50000))
    shifted = np.exp(rng.normal(0.77 + 0.3, 0.3, size=50000))
    assert headway_kl(same, edges, p) < 0.005
    # two log-normals one sigma apart: KL = 0.5 in the continuum; binned and clipped it stays close to that
    assert 0.3 < headway_kl(shifted, edges, p) < 0.6
    ref_edges = headway_edges(same)
    assert headway_kl(same, ref_edges, headway_histogram(same, ref_edges)) == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(headway_histogram(np.array([-1.0, 100.0]), edges)[[0, -1]], [0.5, 0.5])


def test_an_approach_phase_precedes_each_lane_change():
    tracks, summary = simulate_scene(SynthConfig(scenes=1, seed=0, scenario="highway", duration_s=30.0), 0)
    committed = [row for row in summary["approaches"] if row[3] == COMMITTED]
    assert committed and all(row[1] >= 0.5 for row in committed)
    man = combine_maneuvers([scene_maneuvers(tracks, summary["approaches"])])["all"]
    assert man["lane_changes"] > 0
    # the drift toward the line 3 s to 1 s before the crossing is visible (m)
    assert man["drift_m_q10_50_90"][1] > 0.15


def test_vehicle_drifts_toward_the_line_before_it_crosses():
    from dataclasses import replace

    from highway_env.road.road import RoadNetwork

    from generators.synth import StraightRoad

    net = RoadNetwork.straight_road_network(2, length=3000.0, speed_limit=30.0)
    road = StraightRoad(network=net, np_random=np.random.RandomState(0), record_history=False)
    rng = np.random.default_rng(4)
    base = replace(sample_driver(rng, 0.77, 0.295), truck=0.0, length=4.5, width=1.9, wander_amplitude=0.0)
    lane = net.get_lane(("0", "1", 0))
    cars = []
    for s, speed, driver in (
        (80.0, 15.0, replace(base, desired_speed=15.0)),
        (20.0, 22.0, replace(base, desired_speed=30.0, lane_change_gain=0.05, approach_median=3.0)),
    ):
        v = PopulationVehicle(road, lane.position(s, 0.0), heading=0.0, speed=speed)
        v.apply_driver(replace(driver, approach_drift=0.6), np.random.default_rng(5))
        road.vehicles.append(v)
        cars.append(v)
    follower = cars[1]
    lanes, approach_offsets = [], []
    for _ in range(150):
        road.act()
        road.step(0.1)
        lanes.append(follower.lane_index[2])
        if follower.approach is not None:
            approach_offsets.append(follower.lane.local_coordinates(follower.position)[1])
    lanes = np.array(lanes)
    assert lanes[0] == 0 and lanes[-1] == 1
    log = [row for row in follower.maneuver_log if row[3] == COMMITTED]
    assert log and log[0][1] >= 0.5 and log[0][2] == 1
    # during the approach the follower drifts toward the right line of its lane (y grows to the right) ...
    assert approach_offsets[0] < 0.1 and max(approach_offsets) > 0.3
    # ... and the recorded lane switches only at the crossing, after the approach
    assert int(np.argmax(lanes == 1)) > len(approach_offsets)


@pytest.mark.parametrize("scenario", ["highway", "merge"])
def test_scene_rollout_is_realistic(scenario):
    tracks, summary = simulate_scene(SynthConfig(scenes=1, seed=3, scenario=scenario, duration_s=10.0), 0)
    tracks.validate()
    assert summary["crashed_vehicles"] == 0
    assert tracks.n_frames == 100
    speed = tracks.speed[tracks.valid]
    assert speed.min() >= 0.0 and speed.max() < 45.0
    # every vehicle drives its own parameters
    assert len(np.unique(tracks.driver_params["time_headway"])) == tracks.n_vehicles
    assert np.all(tracks.lane[tracks.valid] >= 0)


def test_manifest_holds_maneuver_rates(tiny_dataset):
    import json

    root, _ = tiny_dataset
    manifest = json.loads((root / "manifest.json").read_text())
    man = manifest["maneuvers"]
    assert man["definitions"]["tight_cutin_headway_s"] == 1.0
    assert set(man["by_scenario"]) <= {"highway", "merge"} and man["by_scenario"]
    for totals in man["by_scenario"].values():
        assert set(totals["bands"]) == set(BANDS)
        assert totals["all"]["vehicle_km"] > 0
        assert "lane_changes_per_vkm" in totals["all"] and "gap_rear_m_q10_50_90" in totals["all"]
    # per-scene counts sum to the totals, so a resumed job recombines them exactly
    scenes = manifest["shards"]
    assert all("maneuvers" in s for s in scenes)
    for scenario, totals in man["by_scenario"].items():
        km = sum(b["vehicle_km"] for s in scenes if s["scenario"] == scenario for b in s["maneuvers"].values())
        assert totals["all"]["vehicle_km"] == pytest.approx(km, abs=1e-2)


def test_acc_blend_brakes_comfortably_for_a_faster_cut_in_and_hard_for_a_stopped_car():
    accel, decel = 1.4, 2.0
    # an 8 m cut-in at 31 m/s in front of a 30 m/s follower: the IIDM alone would brake at its limit
    iidm = -9.0
    cut_in = acc_blend(iidm, 30.0, 31.0, 8.0, 0.0, accel, decel)
    assert -decel - 0.2 < cut_in < -0.5 * decel
    # a stopped car 40 m ahead of a 30 m/s follower: the heuristic itself asks v^2 / (2 s) = 11 m/s^2, so the
    # IIDM's hard braking is kept
    assert acc_blend(iidm, 30.0, 0.0, 40.0, 0.0, accel, decel) == iidm
    # a slower or braking car cutting in asks for more braking than a faster one, never more than the IIDM's
    slower = acc_blend(iidm, 30.0, 27.0, 8.0, 0.0, accel, decel)
    braking = acc_blend(iidm, 30.0, 31.0, 8.0, -3.0, accel, decel)
    assert iidm <= slower < cut_in and iidm <= braking < cut_in
    # where the IIDM asks for more than the heuristic (normal following), it is used unchanged
    assert acc_blend(0.3, 30.0, 30.0, 60.0, 0.0, accel, decel) == 0.3


def test_mobil_safety_lets_a_faster_car_cut_in_close_ahead_of_a_follower():
    from dataclasses import replace

    from highway_env.road.road import RoadNetwork

    from generators.synth import StraightRoad

    net = RoadNetwork.straight_road_network(2, length=3000.0, speed_limit=30.0)
    road = StraightRoad(network=net, np_random=np.random.RandomState(0), record_history=False)
    base = replace(sample_driver(np.random.default_rng(4), 0.77, 0.295), truck=0.0, length=4.5, width=1.9)
    placed = []
    for lane_id, s, speed in ((1, 100.0, 30.0), (0, 112.0, 31.0)):  # follower in lane 1, changer 7.5 m ahead
        lane = net.get_lane(("0", "1", lane_id))
        v = PopulationVehicle(road, lane.position(s, 0.0), heading=0.0, speed=speed)
        v.apply_driver(replace(base, time_headway=2.0, max_braking_imposed=4.0, gap_rear=5.0, gap_front=5.0))
        road.vehicles.append(v)
        placed.append(v)
    follower, changer = placed
    assert changer.lane_change_ok(("0", "1", 1), gain_threshold=-np.inf)
    # the follower's own IIDM would have asked for emergency braking, which MOBIL's safety test rejects
    assert follower._iidm_acceleration(follower, changer, bumper_gap(follower, changer)) < -4.0
