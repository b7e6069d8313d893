"""Shared fixtures: tiny synthetic scenes and datasets that build in about a second."""

from __future__ import annotations

import numpy as np
import pytest

from generators.lane_graph import straight_lanes
from generators.synth import SynthConfig, synthesize
from generators.tracks import SceneTracks

LANE_W = 4.0


def make_scene(n_frames: int = 100, lanes: int = 3) -> SceneTracks:
    """Three vehicles on a straight 3-lane road at 10 Hz.

    Vehicle 0 follows vehicle 1 in lane 1 at 20 m/s with a constant 30 m centre gap; vehicle 2 starts in lane 1
    far ahead and changes to lane 0 (left) between frames 40 and 50 by moving linearly in y.
    """
    t = np.arange(n_frames) * 0.1
    v = 20.0
    x = np.stack([v * t, 30.0 + v * t, 200.0 + v * t])
    centres = np.arange(lanes) * LANE_W
    y = np.full((3, n_frames), centres[1])
    ramp = np.clip((np.arange(n_frames) - 40) / 10.0, 0.0, 1.0)
    y[2] = centres[1] - LANE_W * ramp
    lane = np.ones((3, n_frames), dtype=np.int32)
    lane[2] = np.where(y[2] < centres[1] - LANE_W / 2, 0, 1)
    lane_centre = centres[lane]
    vy = np.gradient(y, 0.1, axis=1)
    graph = straight_lanes(centres, -50.0, 2000.0, LANE_W)
    return SceneTracks(
        x=x,
        y=y,
        vx=np.full((3, n_frames), v),
        vy=vy,
        heading=np.arctan2(vy, v),
        valid=np.ones((3, n_frames), dtype=bool),
        lane=lane,
        lane_offset=y - lane_centre,
        length=np.array([5.0, 4.0, 5.0]),
        width=np.full(3, 2.0),
        vehicle_ids=np.array([10, 11, 12]),
        lane_graph=graph,
        driver_params={"time_headway": np.array([1.5, 2.0, 1.0])},
        scene_name="constructed",
    )


@pytest.fixture
def scene() -> SceneTracks:
    return make_scene()


TINY = dict(duration_s=8.0, warmup_s=1.0)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """A 3-scene mixed synthetic dataset (8 s per scene) shared by the read-only tests."""
    root = tmp_path_factory.mktemp("tiny") / "data"
    manifest = synthesize(root, SynthConfig(scenes=3, seed=0, scenario="mixed", **TINY), progress=False)
    return root, manifest
