"""Outline geometry, the broad phase against brute force, collision typing and fault rules, and the lane table."""

from __future__ import annotations

import numpy as np
import pytest
from highway_env.road.road import RoadNetwork

from tae_env.collisions import colliding_pairs, corners, nearest_outline, overlap_sat, time_to_collision
from tae_env.metrics import classify_collision
from tae_env.road_geometry import LaneTable


def test_broad_phase_finds_exactly_the_brute_force_pairs():
    rng = np.random.default_rng(1)
    for _ in range(100):
        n = 30
        x, y = rng.random(n) * 60, rng.random(n) * 12
        h = rng.standard_normal(n) * 0.5
        length, width = rng.uniform(4, 12, n), rng.uniform(1.8, 2.6, n)
        active = rng.random(n) < 0.9
        i, j = colliding_pairs(x, y, h, length, width, active)
        got = set(zip(np.minimum(i, j).tolist(), np.maximum(i, j).tolist(), strict=True))
        a, b = np.triu_indices(n, 1)
        c = corners(x, y, h, length, width)
        hit = overlap_sat(c[a], c[b], h[a], h[b]) & active[a] & active[b]
        assert got == set(zip(a[hit].tolist(), b[hit].tolist(), strict=True))


def test_outline_distance_and_ttc_on_known_layouts():
    x, y = np.array([0.0, 10.0, 0.0, 3.0]), np.array([0.0, 0.0, 3.0, 0.0])
    h, length, width = np.zeros(4), np.full(4, 5.0), np.full(4, 2.0)
    active = np.array([True, True, True, False])
    d, partner = nearest_outline(0, x, y, h, length, width, active)
    assert d == pytest.approx(1.0) and partner == 2  # side by side, 3 m between centres, 1 m between outlines
    active[3] = True
    assert nearest_outline(0, x, y, h, length, width, active) == (0.0, 3)  # overlapping outline
    # turned 90 degrees: the lateral extent becomes the length
    d, _ = nearest_outline(0, np.array([0.0, 0.0]), np.array([0.0, 4.0]), np.array([0.0, np.pi / 2]),
                           np.full(2, 5.0), np.full(2, 2.0), np.ones(2, bool))  # fmt: skip
    assert d == pytest.approx(4.0 - 1.0 - 2.5)
    vx = np.array([30.0, 20.0, 20.0, 0.0])
    ttc = time_to_collision(0, x, y, vx, length, width, np.array([True, True, True, False]))
    assert ttc == pytest.approx((10.0 - 5.0) / 10.0)
    assert time_to_collision(0, x, y, np.array([10.0, 20.0, 0, 0]), length, width, np.ones(4, bool)) == np.inf


@pytest.mark.parametrize(
    ("y_b", "lat_a", "lat_b", "recent", "x_b", "expected"),
    [
        (0.2, 0.0, 0.0, (False, False), 4.0, ("rear-end", 0)),  # a runs into b ahead
        (0.2, 0.0, 0.0, (False, False), -4.0, ("rear-end", 1)),  # b runs into a ahead
        (2.0, 0.0, -1.0, (False, False), 3.0, ("cut-in", 1)),  # b moves toward a, ahead of it
        (2.0, 0.0, -1.0, (False, False), -1.0, ("side-swipe", 1)),  # b moves toward a, beside / behind
        (2.0, 0.0, 0.0, (False, True), 3.0, ("cut-in", 1)),  # b changed lane just before
        (2.0, 0.8, -0.2, (False, False), 0.5, ("side-swipe", 0)),  # a drifts toward b
        (1.2, 0.0, 0.0, (False, False), -4.0, ("side-swipe", 1)),  # offset, neither drifts: b runs into a
        (1.2, 0.0, 0.0, (False, False), 4.0, ("side-swipe", 0)),  # offset, neither drifts: a runs into b
        (2.0, 0.5, -1.0, (False, False), 0.5, ("side-swipe", 1)),  # both change lanes, b faster sideways
    ],
)
def test_collision_type_and_fault_rules(y_b, lat_a, lat_b, recent, x_b, expected):
    x, y = np.array([0.0, x_b]), np.array([0.0, y_b])
    got = classify_collision(0, 1, x, y, np.array([lat_a, lat_b]), np.array(recent), np.full(2, 2.0))
    assert got == expected


def test_lane_table_locates_vehicles_on_straight_lanes():
    table = LaneTable(RoadNetwork.straight_road_network(3, length=500))
    lane, offset, on_road, centre, heading = table.locate(np.array([10.0, 250.0, 100.0, 600.0]),
                                                          np.array([0.3, 7.0, 11.0, 4.0]))  # fmt: skip
    assert lane.tolist() == [0, 2, 2, -1]  # nearest lane even off the road; -1 where no lane covers x
    assert offset[:2] == pytest.approx([0.3, -1.0])
    assert on_road.tolist() == [True, True, False, False]
    assert centre[:2] == pytest.approx([0.0, 8.0]) and heading[:2] == pytest.approx([0.0, 0.0])
    assert table.chains() == [[0], [1], [2]]


def test_closed_form_lane_lookup_matches_the_general_one():
    table = LaneTable(RoadNetwork.straight_road_network(4, length=300))
    assert table.parallel_straight
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-20, 320, 500), rng.uniform(-4, 16, 500)
    fast = table.locate(x, y)
    table.parallel_straight = False
    general = table.locate(x, y)
    covered = general[0] >= 0
    for a, b in zip(fast, general, strict=True):
        np.testing.assert_allclose(np.asarray(a)[covered], np.asarray(b)[covered])
    assert (fast[0][~covered] == -1).all() and not fast[2][~covered].any()
