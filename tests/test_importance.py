"""The importance-sampling proposal of the ``sample`` program and the estimator of benchmarks/importance.py."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import tae_env  # noqa: F401
from benchmarks.importance import estimate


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


def test_bench_importance_rejects_bad_arguments(capsys):
    from tae_env.cli import main

    assert main(["bench", "importance", "--episodes", "5", "--reference-episodes", "2"]) == 2
    assert "--reference-episodes >= --episodes" in capsys.readouterr().err
    assert main(["bench", "importance", "--shift", "0"]) == 2
    assert "--shift must be > 0" in capsys.readouterr().err
