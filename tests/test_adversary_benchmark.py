"""The adversary benchmark on the shared episode pool: the same records for any number of workers."""

from __future__ import annotations

import json

import pytest

SMALL = {"vehicles_count": 10, "duration": 5}
#: Summary fields measured with the wall clock: they differ between any two runs.
TIMED = ("wall_s", "steps_per_s")


@pytest.fixture(scope="module")
def adversary_run(tmp_path_factory):
    """A train-adversary run directory with a barely trained model (one PPO rollout)."""
    from tae_env.cli import main

    out = tmp_path_factory.mktemp("adversary") / "run"
    argv = ["train-adversary", "--ego", "idm", "--timesteps", "32", "--k", "2", "--seed", "0", "--out", str(out)]
    assert main([*argv, "--n-steps", "32", "--env-config", json.dumps(SMALL)]) == 0
    return out


@pytest.fixture(scope="module")
def results(tmp_path_factory, adversary_run):
    """The benchmark's results with 1 and with 2 workers, by worker count."""
    from benchmarks.adversary import main

    out = {}
    for workers in (1, 2):
        path = tmp_path_factory.mktemp("bench") / f"workers{workers}.json"
        argv = ["--model", str(adversary_run), "--episodes", "2", "--sweep-offsets", "1.5", "--workers", str(workers)]
        assert main([*argv, "--json", str(path)]) == 0
        out[workers] = json.loads(path.read_text())
    return out


def untimed(summaries: dict) -> dict:
    return {m: {k: v for k, v in s.items() if k not in TIMED} for m, s in summaries.items()}


def test_one_and_two_workers_give_the_same_records(results):
    one, two = results[1], results[2]
    assert list(one["episodes"]) == ["adversary", "random", "sample", "scripted", "sweep +1.5"]
    for mode, records in one["episodes"].items():
        assert [r["seed"] for r in records] == [100_000, 100_001], mode
    assert one["episodes"] == two["episodes"]
    assert untimed(one["modes"]) == untimed(two["modes"])
    assert one["best_sweep"] == two["best_sweep"] and one["comparison"] == two["comparison"]
    assert two["settings"]["workers"] == 2


def test_the_result_names_the_checkpoint_that_drove_the_traffic(results):
    """Its provenance carries the bundled v1 checkpoint's sha256, not "no TAE checkpoint"."""
    from benchmarks.report import provenance
    from generators.model_store import bundled_checkpoint_shas

    one = results[1]
    assert one["env"] == "TAE-Stress-v1"
    assert one["checkpoint"]["sha256"] == bundled_checkpoint_shas()["v1"]
    assert provenance(one)["checkpoint_sha256"] == one["checkpoint"]["sha256"]


def test_random_mode_keeps_one_action_generator_across_its_episodes(results):
    """The random mode seeds the action spaces once: the pool runs its episodes in order in one env, as one
    sequential run does, and its second episode differs from a fresh run of the second seed alone."""
    from agents.adversary_env import parallel_env
    from benchmarks.adversary import run_mode

    def records(seeds):
        env = parallel_env(ego="idm", k=2, config=dict(SMALL))
        return run_mode(env, "random", seeds)["episodes"]

    both = records([100_000, 100_001])
    assert results[2]["episodes"]["random"] == both
    assert both[1] != records([100_001])[0]


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--workers", "0"], "workers must be an integer >= 1"),
        (["--address", "auto"], "--address is for --backend ray"),
    ],
)
def test_bad_pool_settings_are_refused_with_the_fix(argv, message, capsys):
    from benchmarks.adversary import main

    with pytest.raises(SystemExit) as exc:
        main(["--modes", "sample", "--episodes", "1", *argv])
    assert exc.value.code == 2
    assert message in capsys.readouterr().err
