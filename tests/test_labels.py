"""Headway and intention labels on constructed scenes with known answers."""

from __future__ import annotations

import numpy as np

from generators.labels import KEEP_MAX_LATERAL_RANGE_M, leaders_and_headways
from generators.windows import FUTURE_STEPS, HISTORY_STEPS, WindowConfig, cut_windows, window_positions


def test_leader_and_headway_match_constructed_gap(scene):
    leader, headway = leaders_and_headways(scene)
    assert np.all(leader[0] == 1)
    # front-to-front gap = 30 + (4 - 5) / 2 = 29.5 m at 20 m/s
    np.testing.assert_allclose(headway[0], 29.5 / 20.0)
    # vehicle 1 follows vehicle 2 only while both are in lane 1
    assert np.all(leader[1, :45] == 2)
    assert np.all(leader[1, 46:] == -1)
    assert np.all(np.isnan(headway[1, 46:]))


def test_window_labels(scene):
    w = cut_windows(scene, scene_index=7)
    veh = w["vehicle_id"]
    present = w["present_frame"]
    # the follower is in steady following in every window, with the exact headway
    np.testing.assert_allclose(w["headway_label"][veh == 10], 29.5 / 20.0, rtol=1e-6)
    # the lead vehicle loses its leader when it changes lane: not labelled in windows that see the change
    lead_windows = veh == 11
    assert np.all(np.isnan(w["headway_label"][lead_windows & (present >= 45)]))
    # intention: the lane changer is "left" when its first frame in the new lane is in the future part
    changer = veh == 12
    first_new = int(np.argmax(scene.lane[2] == 0))
    assert first_new == 46
    labels = dict(zip(present[changer].tolist(), w["intention_label"][changer].tolist(), strict=True))
    for p, label in labels.items():
        if p < first_new <= p + FUTURE_STEPS:
            assert label == 1
        elif p - HISTORY_STEPS + 1 < first_new <= p:
            assert label == -1
    assert 1 in labels.values() and -1 in labels.values()
    assert np.all(w["intention_label"][veh == 10] == 0)
    assert np.all(w["scene_id"] == 7)


def test_lateral_wander_is_unlabelled(scene):
    scene.lane_offset[0] = (KEEP_MAX_LATERAL_RANGE_M * 0.8) * np.sin(np.arange(scene.n_frames) * 0.3)
    w = cut_windows(scene, 0)
    assert np.all(w["intention_label"][w["vehicle_id"] == 10] == -1)


def test_window_positions_need_full_observation(scene):
    scene.valid[0, 30] = False
    veh, present = window_positions(scene, stride_steps=1)
    bad = (veh == 0) & (present - HISTORY_STEPS + 1 <= 30) & (present + FUTURE_STEPS >= 30)
    assert not bad.any()
    assert ((veh == 1).sum()) == scene.n_frames - HISTORY_STEPS - FUTURE_STEPS + 1


def test_window_geometry(scene):
    w = cut_windows(scene, 0)
    i = int(np.flatnonzero(w["vehicle_id"] == 10)[0])
    np.testing.assert_allclose(w["target_hist"][i, -1, :2], 0.0, atol=1e-6)
    np.testing.assert_allclose(w["target_fut"][i, :, 0], 2.0 * np.arange(1, FUTURE_STEPS + 1), rtol=1e-5)
    # nearest neighbour is the leader, 30 m ahead
    np.testing.assert_allclose(w["nbr_hist"][i, 0, -1, 0], 30.0, rtol=1e-6)
    assert w["nbr_mask"][i, 0].all()
    assert not w["nbr_mask"][i, 2:].any()
    # lane nodes: relations point at used slots only
    rel = w["lane_rel"][i]
    used = w["lane_mask"][i]
    assert np.all(used[rel[rel >= 0]])
    assert np.any(rel[:, 2] >= 0) and np.any(rel[:, 3] >= 0)


def test_headway_label_at_first_observed_frames(scene):
    # a follower observed only from frame 1 still gets its label in its first window
    scene.valid[0, 0] = False
    w = cut_windows(scene, 0, config=WindowConfig(stride_steps=1))
    first = (w["vehicle_id"] == 10) & (w["present_frame"] == 20)
    assert first.sum() == 1
    np.testing.assert_allclose(w["headway_label"][first], 29.5 / 20.0, rtol=1e-6)
