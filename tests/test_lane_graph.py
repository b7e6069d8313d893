"""Lane graphs from highway-env networks and from straight lanes."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from generators.lane_graph import from_highway_network, straight_lanes
from generators.synth import _merge_network
from generators.tracks import LEFT_CHANGE, OTHER_TRANSITION, RIGHT_CHANGE, SAME_LANE


def test_merge_network_relations():
    net, _ = _merge_network()
    graph, index = from_highway_network(net)
    ramp_merge = index[("b", "c", 2)]
    main_right = index[("b", "c", 1)]
    assert graph.lane_rel[ramp_merge, 2] == main_right
    assert graph.lane_rel[main_right, 3] == ramp_merge
    assert graph.lane_rel[index[("k", "b", 0)], 1] == ramp_merge
    assert graph.lane_rel[index[("a", "b", 0)], 1] == index[("b", "c", 0)]
    trans = graph.transition_matrix()
    assert trans[index[("a", "b", 1)], index[("b", "c", 1)]] == SAME_LANE
    assert trans[ramp_merge, main_right] == LEFT_CHANGE
    assert trans[main_right, index[("c", "d", 0)]] == LEFT_CHANGE
    assert trans[index[("a", "b", 0)], index[("j", "k", 0)]] == OTHER_TRANSITION
    # node-level successor chains follow the lane and cross segment boundaries
    node = int(np.flatnonzero(graph.node_lane == index[("a", "b", 0)])[-1])
    succ = graph.node_rel[node, 1]
    assert graph.node_lane[succ] == index[("b", "c", 0)]


@given(st.integers(min_value=1, max_value=6))
def test_straight_lanes_left_right(lanes):
    graph = straight_lanes(np.arange(lanes) * 3.7, 0.0, 100.0)
    trans = graph.transition_matrix()
    for a in range(lanes):
        assert trans[a, a] == SAME_LANE
        if a > 0:
            assert trans[a, a - 1] == LEFT_CHANGE
        if a < lanes - 1:
            assert trans[a, a + 1] == RIGHT_CHANGE
    left = graph.node_rel[:, 2]
    has = left >= 0
    assert np.all(graph.node_lane[left[has]] == graph.node_lane[has] - 1)


def test_straight_lanes_rejects_unsorted_centres():
    with pytest.raises(ValueError, match="increase strictly"):
        straight_lanes(np.array([3.7, 0.0]), 0.0, 10.0)
