"""The score-conditioned lane-change decision: its probabilities, its fit and its place in the knob authority."""

import numpy as np
import pytest

from generators.errors import BadInput
from generators.lane_change_decision import (
    PARAMETERS,
    LaneChangeDecision,
    decision_of,
    driver_scores,
    fit_lane_change_decision,
)

TRUE = LaneChangeDecision(
    b_left=-1.0, b_right=-1.5, b_u=-0.8, b_dv=0.3, c_f0=3.0, c_f1=0.4, ln_s_f=-0.7, c_r0=2.5, c_r1=0.3, c_r2=0.1,
    ln_s_r=-0.7,
)  # fmt: skip


def _scenes(n: int, seed: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=n)
    front = np.where(rng.random((n, 2)) < 0.8, rng.lognormal(3.0, 0.8, (n, 2)), np.nan)
    rear = np.where(rng.random((n, 2)) < 0.8, rng.lognormal(2.8, 0.8, (n, 2)), np.nan)
    feats = {
        "exists": rng.random((n, 2)) < 0.85,
        "front": front,
        "rear": rear,
        "front_dv": np.where(np.isfinite(front), rng.normal(0, 2, (n, 2)), 0.0),
        "rear_dv": np.where(np.isfinite(rear), rng.normal(0, 2, (n, 2)), 0.0),
    }
    return u, feats


def test_probabilities_are_a_distribution_and_no_lane_means_no_change():
    u, feats = _scenes(4000, 0)
    p = TRUE.probabilities(u, feats)
    assert p.shape == (4000, 3) and (p >= 0).all()
    np.testing.assert_allclose(p.sum(1), 1.0, atol=1e-12)
    assert (p[:, 1:][~feats["exists"]] == 0).all()
    assert (p[:, 1:] <= 0.5).all()


def test_aggressive_scores_change_lanes_more_often_and_into_smaller_gaps():
    u, feats = _scenes(20000, 1)
    calm, bold = TRUE.probabilities(u, feats), TRUE.probabilities(u - 1.5, feats)
    assert bold[:, 1:].sum() > 2.0 * calm[:, 1:].sum()
    gaps = feats["front"].ravel()
    ok = np.isfinite(gaps)

    def weighted_median(w: np.ndarray) -> float:
        order = np.argsort(gaps[ok])
        cum = np.cumsum(w.ravel()[ok][order])
        return float(gaps[ok][order][np.searchsorted(cum, 0.5 * cum[-1])])

    assert weighted_median(bold[:, 1:]) < weighted_median(calm[:, 1:])


def test_the_fit_recovers_the_parameters_that_made_the_data():
    u, feats = _scenes(60000, 2)
    p = TRUE.probabilities(u, feats)
    rng = np.random.default_rng(3)
    draw = rng.random(len(u))
    crossing = np.where(draw < p[:, 1], 1, np.where(draw < p[:, 1] + p[:, 2], 2, 0))
    fitted = fit_lane_change_decision(u, feats, crossing)
    for name in ("b_u", "c_f1", "b_left", "c_f0"):
        assert getattr(fitted, name) == pytest.approx(getattr(TRUE, name), abs=0.25), name
    assert fitted.train_lane_changes == int((crossing > 0).sum())


def test_too_few_lane_changes_is_a_clear_error():
    u, feats = _scenes(100, 4)
    with pytest.raises(BadInput, match="at least 10 lane changes"):
        fit_lane_change_decision(u, feats, np.zeros(100, dtype=np.int64))


def test_metadata_round_trip_and_old_checkpoints():
    assert decision_of({}) is None
    assert decision_of({"lane_change_decision": TRUE.to_dict()}) == TRUE
    broken = {k: v for k, v in TRUE.to_dict().items() if k != PARAMETERS[0]}
    with pytest.raises(BadInput, match="lacks"):
        decision_of({"lane_change_decision": broken})


def test_driver_scores_average_each_drivers_windows():
    u = np.array([1.0, 3.0, 5.0, -1.0])
    out = driver_scores(u, np.array([0, 0, 1, 0]), np.array([7, 7, 7, 8]))
    np.testing.assert_allclose(out, [2.0, 2.0, 5.0, -1.0])


def test_train_generator_fits_the_decision_into_the_checkpoint(tmp_path, tiny_dataset, monkeypatch):
    """The training option fits the decision on the kept weights' encoder and stores it in the metadata (the tiny
    dataset has too few lane changes for a fit, so the data is given ten more by relabelling windows)."""
    from generators import lane_change_decision as lcd
    from generators.checkpoint import read_metadata
    from generators.training import TrainConfig, train_generator

    real = lcd.future_crossing

    def more_crossings(batch):
        out = real(batch)
        out[:10] = 1 + np.arange(10) % 2
        return out

    monkeypatch.setattr(lcd, "future_crossing", more_crossings)
    root, _ = tiny_dataset
    out = tmp_path / "tae.safetensors"
    cfg = TrainConfig(epochs=1, batch_size=16, diversity_epochs=0, lane_change_decision=True)
    small = dict(feature_dim=32, actor_channels=16, lane_dim=16, decoder_hidden=32)
    meta = train_generator(root, out, cfg, small, progress=False, max_train_windows=64)
    stored = decision_of(read_metadata(out))
    assert stored is not None and stored.to_dict() == meta["lane_change_decision"]
    assert stored.train_windows <= 64 and stored.train_lane_changes >= 10


def _checkpoint_with(decision: LaneChangeDecision, path) -> str:
    from generators.checkpoint import save_checkpoint
    from generators.model_store import load

    model, meta = load()
    kept = {k: v for k, v in meta.items() if k not in ("format", "version", "config")}
    save_checkpoint(model, path, {**kept, "lane_change_decision": decision.to_dict()})
    return str(path)


def _decision_episode(
    checkpoint: str, steps: int, seed: int = 0, behavior: dict | None = None, safety: str = "none"
) -> dict:
    import gymnasium as gym

    import tae_env  # noqa: F401 (registers the envs)

    config = {"checkpoint": checkpoint, "lane_change_model": "decision", "vehicles_count": 20, "duration": 40.0}
    config["lane_change_safety"] = safety
    if behavior is not None:
        config["behavior"] = behavior
    env = gym.make("TAE-Stress-v0", config=config)
    env.reset(seed=seed)
    for _ in range(steps):
        env.step(1)
    out = env.unwrapped.episode_metrics()
    env.close()
    return out


def test_closed_loop_lane_changes_follow_the_decision(tmp_path):
    eager = {**TRUE.to_dict(), "b_left": 8.0, "b_right": 8.0, "c_f0": -3.0, "c_r0": -3.0}
    never = {**TRUE.to_dict(), "b_left": -40.0, "b_right": -40.0}
    keen = _checkpoint_with(LaneChangeDecision.from_dict(eager), tmp_path / "keen.safetensors")
    calm = _checkpoint_with(LaneChangeDecision.from_dict(never), tmp_path / "calm.safetensors")
    many = _decision_episode(keen, steps=4)
    assert many["decision_lane_changes"] >= 5
    assert 0.0 < many["tae_vehicle_km"] < 20 * 4.0 * 40.0 / 1000.0  # at most 20 vehicles at 40 m/s for 4 s
    again = _decision_episode(keen, steps=4)
    keys = ("decision_lane_changes", "lane_changes_done", "min_distance")
    assert [again[k] for k in keys] == [many[k] for k in keys]  # seeded
    assert _decision_episode(calm, steps=4)["decision_lane_changes"] == 0


def test_the_decision_model_needs_a_checkpoint_that_has_one():
    import gymnasium as gym

    import tae_env  # noqa: F401

    with pytest.raises(BadInput, match="--lane-change-decision"):
        gym.make("TAE-Stress-v0", config={"lane_change_model": "decision"})
    with pytest.raises(BadInput, match="lane_change_model"):
        gym.make("TAE-Stress-v0", config={"lane_change_model": "mobil"})


def test_critical_gaps_are_drawn_below_the_accepted_gaps():
    u, feats = _scenes(5000, 5)
    side = np.random.default_rng(6).integers(0, 2, 5000)
    scores = TRUE.gap_scores(u, feats, side)
    rows = np.arange(5000)
    assert np.isposinf(scores[~np.isfinite(feats["front"][rows, side]), 0]).all()
    z = TRUE.critical_quantiles(scores, np.random.default_rng(7))
    assert (z <= scores).all()
    free = np.isposinf(scores[:, 0])
    assert abs(z[free, 0].mean()) < 0.1 and abs(z[free, 0].std() - 1.0) < 0.1  # no neighbour: the whole normal
    bolder = TRUE.gap_scores(u - 1.0, feats, side)  # aggressive drivers' critical gaps are smaller
    has = np.isfinite(scores[:, 0])
    assert (bolder[has, 0] > scores[has, 0]).all()


def test_closed_loop_changes_are_given_up_when_their_gap_closes(tmp_path, monkeypatch):
    """Every change under way is re-checked at each replan until the line: with every gap scored as closed, each
    one still short of the line is given up and its driver is free again."""
    eager = {**TRUE.to_dict(), "b_left": 8.0, "b_right": 8.0, "c_f0": -3.0, "c_r0": -3.0}
    keen = _checkpoint_with(LaneChangeDecision.from_dict(eager), tmp_path / "keen.safetensors")
    started = _decision_episode(keen, steps=1)
    assert started["decision_lane_changes"] >= 3 and started["decision_aborts"] == 0
    monkeypatch.setattr(LaneChangeDecision, "gap_scores", lambda self, u, feats, side: np.full((len(u), 2), -np.inf))
    closed = _decision_episode(keen, steps=1)
    assert closed["decision_aborts"] >= started["decision_lane_changes"] - 2


def test_commanded_lane_changes_wait_for_the_decisions_critical_gaps(tmp_path):
    """Under the decision, a commanded change starts once the target lane's gaps exceed the driver's critical gaps:
    with the fitted-scale critical gaps they are done; with critical gaps of kilometres none starts."""
    never = {**TRUE.to_dict(), "b_left": -40.0, "b_right": -40.0}
    huge = {**never, "c_f0": 9.0, "c_r0": 9.0, "ln_s_f": -3.0, "ln_s_r": -3.0}
    left = {"program": "sweep", "offset": 0.0, "intention": "left"}
    usual = _decision_episode(
        _checkpoint_with(LaneChangeDecision.from_dict(never), tmp_path / "a.safetensors"), 8, 0, left
    )
    blocked = _decision_episode(
        _checkpoint_with(LaneChangeDecision.from_dict(huge), tmp_path / "b.safetensors"), 8, 0, left
    )
    assert usual["decision_lane_changes"] == 0 and usual["lane_changes_done"] >= 3
    assert blocked["lane_changes_done"] == 0


def test_population_safety_test_rejects_close_or_fast_closing_followers_and_relaxes_with_aggressiveness():
    from tae_env.lane_changes import population_safe

    def feats(front, rear, rear_dv):
        one = lambda v: np.array([[v, np.nan]])  # noqa: E731 - left side only
        return {"front": one(front), "rear": one(rear), "rear_dv": one(rear_dv), "front_dv": one(0.0)}

    side = np.array([0])
    calm, bold = np.array([0.0]), np.array([-2.0])  # scores u: aggressiveness 0 and +2
    assert population_safe(calm, feats(30.0, 20.0, 0.0), side).all()
    assert population_safe(calm, feats(np.nan, np.nan, 0.0), side).all()  # an empty lane imposes nothing
    assert not population_safe(calm, feats(30.0, 3.0, 0.0), side).any()  # under gap_rear = 6 m at score 0
    assert population_safe(bold, feats(30.0, 3.0, 0.0), side).all()  # 6 exp(-0.9) = 2.4 m at +2
    assert not population_safe(calm, feats(2.0, 20.0, 0.0), side).any()  # under gap_front = 5 m
    # a follower closing at 12 m/s on a 20 m gap would brake 3.6 + 2 m/s^2: more than the 4 m/s^2 at score 0
    assert not population_safe(calm, feats(30.0, 20.0, 12.0), side).any()
    assert population_safe(bold, feats(30.0, 20.0, 12.0), side).all()  # 6.4 m/s^2 at +2


def test_population_safety_counts_the_changes_it_stops(tmp_path):
    eager = {**TRUE.to_dict(), "b_left": 8.0, "b_right": 8.0, "c_f0": -3.0, "c_r0": -3.0}
    keen = _checkpoint_with(LaneChangeDecision.from_dict(eager), tmp_path / "keen.safetensors")
    free = _decision_episode(keen, steps=4)
    safe = _decision_episode(keen, steps=4, safety="population")
    assert free["decision_safety_rejections"] == 0
    assert safe["decision_safety_rejections"] > 0
    assert safe["decision_lane_changes"] < free["decision_lane_changes"]
    # each started change records its target lane's bumper gaps; the eager decision alone takes smaller gaps than
    # it may under the safety test, which keeps every gap open (above the score's gap_front / gap_rear)
    for run in (free, safe):
        gaps = run["decision_accepted_gaps_m"]
        assert len(gaps["front"]) == len(gaps["rear"]) == run["decision_lane_changes"]
    recorded = [g for side in ("front", "rear") for g in safe["decision_accepted_gaps_m"][side] if g is not None]
    loose = [g for side in ("front", "rear") for g in free["decision_accepted_gaps_m"][side] if g is not None]
    assert recorded and min(recorded) > 0.0 and min(loose) < min(recorded)
