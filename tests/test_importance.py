"""The importance-sampling proposal of the ``sample`` program and the estimator of benchmarks/importance.py."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import tae_env  # noqa: F401
from benchmarks.importance import EVENTS, PILOT_MIN_HITS, choose_shift, estimate, markdown


@pytest.fixture(scope="module")
def merge_env():
    env = gym.make("TAE-Stress-Merge-v0").unwrapped
    yield env
    env.close()


def _reset(env, seed: int, **behavior) -> dict:
    _, info = env.reset(seed=seed, options={"behavior": {"program": "sample", **behavior}})
    return info


def test_zero_shift_is_the_prior(merge_env):
    plain = _reset(merge_env, 5)
    zero = _reset(merge_env, 5, shift=0.0, shift_vehicles=3)
    assert zero["log_likelihood_ratio"] == 0.0
    assert plain["behaviors"] == zero["behaviors"]


def test_tilted_draws_and_their_likelihood_ratio(merge_env):
    _reset(merge_env, 7)
    plain = merge_env.spawn_draws.copy()
    info = _reset(merge_env, 7, shift=1.0, shift_vehicles=3)
    tilted = merge_env.proposal_tilted
    assert len(tilted) == 3 and 0 not in tilted  # the ego's draw is never tilted
    # the same seed gives the same standard-normal draws; the tilted ones are 1 sigma more aggressive (u - 1)
    expected = plain.copy()
    expected[tilted] -= 1.0
    np.testing.assert_allclose(merge_env.spawn_draws, expected)
    # ln p/q = sum over the tilted draws u of shift * u + shift^2 / 2
    u = merge_env.spawn_draws[tilted]
    assert info["log_likelihood_ratio"] == pytest.approx(float(np.sum(u + 0.5)))
    # the choice does not depend on the draws: another shift tilts the same vehicles
    _reset(merge_env, 7, shift=2.0, shift_vehicles=3)
    np.testing.assert_array_equal(merge_env.proposal_tilted, tilted)


def test_defensive_mixture_draws_and_its_bounded_likelihood_ratio(merge_env):
    """With ``defensive`` a each tilted draw keeps its prior value with probability a, else is shifted; ln p/q per
    draw is -ln(a + (1 - a) exp(-s u - s^2 / 2)), so every weight stays below (1 / a) ** tilted."""
    _reset(merge_env, 11)
    plain = merge_env.spawn_draws.copy()
    kept = 0
    for seed in range(11, 41):
        _reset(merge_env, seed)
        plain = merge_env.spawn_draws.copy()
        info = _reset(merge_env, seed, shift=1.0, shift_vehicles=4, defensive=0.5)
        tilted = merge_env.proposal_tilted
        moved = plain[tilted] - merge_env.spawn_draws[tilted]
        assert np.all(np.isclose(moved, 0.0) | np.isclose(moved, 1.0))
        kept += int(np.isclose(moved, 0.0).sum())
        u = merge_env.spawn_draws[tilted]
        want = -np.sum(np.log(0.5 + 0.5 * np.exp(-u - 0.5)))
        assert info["log_likelihood_ratio"] == pytest.approx(float(want))
        assert info["log_likelihood_ratio"] < 4 * np.log(2.0)
    assert 30 < kept < 90  # about half of the 120 tilted draws keep their prior value
    w = [
        np.exp(_reset(merge_env, 500 + s, shift=1.0, shift_vehicles=3, defensive=0.3)["log_likelihood_ratio"])
        for s in range(150)
    ]
    assert abs(np.mean(w) - 1.0) < 0.2  # E_q[p/q] = 1 under the mixture too
    with pytest.raises(ValueError, match="defensive"):
        merge_env.reset(seed=0, options={"behavior": {"program": "sample", "defensive": 0.5}})
    with pytest.raises(ValueError, match="defensive"):
        merge_env.reset(seed=0, options={"behavior": {"program": "sample", "shift": 1.0, "defensive": 1.0}})


def test_weights_average_to_one_under_the_proposal(merge_env):
    """E_q[p/q] = 1: a sign or scale error in the ratio moves this mean far from 1."""
    w = [np.exp(_reset(merge_env, 100 + s, shift=0.5, shift_vehicles=3)["log_likelihood_ratio"]) for s in range(150)]
    assert abs(np.mean(w) - 1.0) < 0.3
    # and the tilted vehicles' scores are shifted: mean aggressiveness of the tilted draws near +0.5
    ratios = [_reset(merge_env, 300 + s, shift=0.5, shift_vehicles="all")["log_likelihood_ratio"] for s in range(30)]
    assert np.mean(ratios) < 0.0  # E_q[ln p/q] = -KL(q || p) < 0


def test_shift_needs_the_sample_program(merge_env):
    with pytest.raises(ValueError, match="shift"):
        merge_env.reset(seed=0, options={"behavior": {"program": "encode", "shift": 1.0}})
    with pytest.raises(ValueError, match="shift_vehicles"):
        merge_env.reset(seed=0, options={"behavior": {"program": "sample", "shift": 1.0, "shift_vehicles": -1}})


def test_estimator_weights_the_hits():
    reference = [
        {"collision": i < 2, "any_collision": i < 10, "ttc_below_2s": i < 20, "conflict": i < 20} for i in range(100)
    ]
    proposal = [
        {
            "collision": i % 2 == 0,
            "any_collision": True,
            "ttc_below_2s": True,
            "conflict": i < 10,
            "log_likelihood_ratio": float(np.log(0.1 if i % 2 else 0.04)),
        }
        for i in range(50)
    ]
    out = estimate(reference, proposal, n=50)
    assert out["collision"]["reference"]["rate"] == pytest.approx(0.02)
    assert out["collision"]["naive"]["rate"] == pytest.approx(0.04)
    assert out["collision"]["importance"]["rate"] == pytest.approx(0.5 * 0.04)
    assert out["any_collision"]["importance"]["rate"] == pytest.approx(0.5 * 0.04 + 0.5 * 0.1)
    assert out["collision"]["importance_covers_reference"]
    assert out["collision"]["variance_ratio_naive_over_importance"] > 1.0
    lo, hi = out["collision"]["variance_ratio_ci95_joint_bootstrap"]
    assert lo < out["collision"]["variance_ratio_naive_over_importance"] < hi
    # the 25 collision hits all weigh 0.04: ESS 25, each a 1/25 share; the 10 conflict hits weigh 0.04 and 0.1
    assert out["collision"]["importance_hits"] == pytest.approx(
        {"hits": 25, "effective_sample_size": 25.0, "max_share": 0.04}
    )
    w = np.array([0.04, 0.1] * 5)
    conflict = out["conflict"]["importance_hits"]
    assert conflict["hits"] == 10 and conflict["max_share"] == pytest.approx(0.1 / w.sum())
    assert conflict["effective_sample_size"] == pytest.approx(w.sum() ** 2 / (w * w).sum())


def test_bench_importance_end_to_end(tmp_path):
    """The command runs both estimates over disjoint seeds and writes every episode record."""
    import json

    from tae_env.cli import main

    out = tmp_path / "is.json"
    argv = ["bench", "importance", "--episodes", "2", "--reference-episodes", "3", "--workers", "1"]
    argv += ["--shift", "1.0", "--tilted", "2", "--env-config", '{"duration": 2}', "--json", str(out)]
    assert main(argv) == 0
    result = json.loads(out.read_text())
    ref, prop = result["episodes"]["reference"], result["episodes"]["importance"]
    assert [r["seed"] for r in ref] == [0, 1, 2] and all(r["log_likelihood_ratio"] == 0.0 for r in ref)
    assert len(prop) == 2 and not {r["seed"] for r in prop} & {r["seed"] for r in ref}
    assert all(r["log_likelihood_ratio"] != 0.0 for r in prop)
    assert set(result["estimates"]) == {"weights", "collision", "any_collision", "ttc_below_2s", "conflict"}
    table = markdown(result)  # a written result prints its table again, bounds the bootstrap lacked as n/a
    assert table.count("\n") == 5 and all(f"| {ev} |" in table for ev in EVENTS)
    result["estimates"]["collision"]["variance_ratio_naive_over_importance"] = 1.0
    result["estimates"]["collision"]["variance_ratio_ci95_joint_bootstrap"] = [None, "inf"]
    assert "| 1.00x [n/a, inf] |" in markdown(result)


def test_bench_importance_rejects_bad_arguments(capsys):
    from tae_env.cli import main

    assert main(["bench", "importance", "--episodes", "5", "--reference-episodes", "2"]) == 2
    assert "--reference-episodes >= --episodes" in capsys.readouterr().err
    assert main(["bench", "importance", "--shift", "0"]) == 2
    assert "--shift must be > 0" in capsys.readouterr().err


def test_the_pilot_chooses_the_shift_with_the_smallest_second_moment_among_those_with_hits():
    def recs(hits: int, w: float, n: int = 20) -> list[dict]:
        return [{"conflict": i < hits, "log_likelihood_ratio": float(np.log(w))} for i in range(n)]

    pilot = choose_shift({0.3: recs(8, 0.9), 0.6: recs(10, 0.5), 1.2: recs(PILOT_MIN_HITS - 1, 0.01)}, "conflict")
    assert pilot["chosen_shift"] == 0.6  # 1.2's tiny weights rest on too few hits
    assert [r["hits"] for r in pilot["candidates"]] == [8, 10, PILOT_MIN_HITS - 1]
    assert pilot["candidates"][1]["second_moment"] == pytest.approx(10 / 20 * 0.25)
    assert choose_shift({1.0: recs(0, 1.0)}, "conflict")["chosen_shift"] is None
