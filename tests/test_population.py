"""The calibrated driver population and the headway fits."""

from __future__ import annotations

import numpy as np
import pytest

from generators.headway_fit import fit_headways, load_headway_prior
from generators.population import STYLE_AGGRESSIVE, STYLE_DEFENSIVE, TRUCK_SHARE, driver_table, sample_driver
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
    style = drivers["style"]
    assert np.mean(style == STYLE_AGGRESSIVE) == pytest.approx(0.10, abs=0.02)
    assert np.mean(style == STYLE_DEFENSIVE) == pytest.approx(0.15, abs=0.02)
    assert np.mean(drivers["truck"]) == pytest.approx(TRUCK_SHARE, abs=0.02)
    log_h = np.log(drivers["time_headway"])
    assert log_h.mean() == pytest.approx(0.77, abs=0.02) and log_h.std() == pytest.approx(0.295, abs=0.02)
    aggressive = style == STYLE_AGGRESSIVE
    assert drivers["time_headway"][aggressive].max() < drivers["time_headway"][~aggressive].min() + 1e-9
    assert drivers["lane_change_gain"][aggressive].mean() < drivers["lane_change_gain"][~aggressive].mean()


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
