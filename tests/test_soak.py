"""The soak benchmark: its result file describes itself, and an exception in the env is counted, not fatal."""

import json
import math

import gymnasium as gym
import pytest

from benchmarks import soak
from generators.model_store import checkpoint_identity


class FailingAt(gym.Wrapper):
    """Raises ``RuntimeError`` on the given step calls (0-based, counted over the wrapper's life)."""

    def __init__(self, env: gym.Env, failing_calls: set[int]):
        super().__init__(env)
        self.failing_calls, self.calls = failing_calls, 0

    def step(self, action):
        self.calls += 1
        if self.calls - 1 in self.failing_calls:
            raise RuntimeError(f"injected failure at call {self.calls - 1}")
        return self.env.step(action)


def test_soak_writes_a_self_describing_result(tmp_path):
    out = tmp_path / "soak.json"
    assert soak.main(["--steps", "300", "--seed", "3", "--no-progress", "--json", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["command"] == f"python -m benchmarks.soak --steps 300 --seed 3 --no-progress --json {out}"
    assert result["package_version"] and result["date"].endswith("+00:00") and result["machine"]["cpus"] >= 1
    assert result["checkpoint"]["sha256"] == checkpoint_identity()["sha256"]
    assert result["env_id"] == "TAE-Stress-v1" and result["steps"] == 300 and result["warmup_steps"] == 15
    assert result["resets"] >= 1 and result["exceptions"] == 0 and result["exception_records"] == []
    rss = result["rss_bytes"]
    assert rss["after_warmup"] > 0 and rss["end"] > 0 and rss["trace"][0] == [15, rss["after_warmup"]]
    assert rss["trace"][-1][0] == 300
    assert math.isclose(result["rss_growth_percent"], 100 * (rss["end"] / rss["after_warmup"] - 1))
    assert result["steps_per_s"] > 0 and result["passed"] == (result["rss_growth_percent"] < 5.0)


def test_soak_counts_exceptions_keeps_their_tracebacks_and_goes_on():
    result = soak.soak(steps=60, seed=0, make_env=lambda: FailingAt(gym.make("CartPole-v1"), {4, 9}), progress=False)
    assert result["steps"] == 60 and result["exceptions"] == 2
    assert [r["step"] for r in result["exception_records"]] == [4, 9]
    first = result["exception_records"][0]
    assert first["type"] == "RuntimeError" and first["message"] == "injected failure at call 4"
    assert "Traceback" in first["traceback"] and "injected failure" in first["traceback"]
    # each failure restarts from a reset with the next seed
    assert result["exception_records"][1]["episode_seed"] > first["episode_seed"]


@pytest.mark.parametrize(
    ("argv", "message"),
    [(["--steps", "0"], "steps must be at least 1"), (["--warmup-fraction", "1"], "warmup fraction must lie in")],
)
def test_soak_refuses_settings_it_cannot_run(capsys, argv, message):
    with pytest.raises(SystemExit) as exit_info:
        soak.main(argv)
    assert exit_info.value.code == 2 and message in capsys.readouterr().err
