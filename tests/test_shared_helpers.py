"""The shared helpers: the JSON policy for non-finite numbers, the statistics module, the episode runner and pool."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from agents import rollouts
from agents.statistics import bootstrap_interval, mean_interval, wilson_interval
from generators.atomic_io import atomic_write_json, json_safe, json_text


# --- the JSON policy --------------------------------------------------------------------------------------------------
def test_json_policy_writes_infinities_as_strings_and_nan_as_null(tmp_path):
    obj = {"a": float("inf"), "b": [float("-inf"), float("nan")], "c": np.float32(1.5), "d": (np.int64(3), np.bool_(1))}
    assert json_safe(obj) == {"a": "inf", "b": ["-inf", None], "c": 1.5, "d": [3, True]}
    path = tmp_path / "r.json"
    atomic_write_json(path, obj)
    back = json.loads(path.read_text())
    assert float(back["a"]) == math.inf and float(back["b"][0]) == -math.inf and back["b"][1] is None
    assert path.read_text().endswith("\n") and "Infinity" not in path.read_text() and "NaN" not in path.read_text()


def test_json_policy_spells_keys_as_json_does():
    assert json.loads(json_text({2: 0, 1.5: 0, True: 0, None: 0, "x": np.array([1.0, np.inf])})) == {
        "2": 0,
        "1.5": 0,
        "true": 0,
        "null": 0,
        "x": [1.0, "inf"],
    }
    assert "\n" not in json_text({"a": [1, 2]}, indent=None)


# --- statistics -------------------------------------------------------------------------------------------------------
def _wilson_by_formula(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return centre - half, centre + half


@pytest.mark.parametrize("n", [1, 2, 7, 50, 200, 1000])
def test_wilson_interval_is_the_wilson_formula(n):
    for k in sorted({0, 1, n // 3, n // 2, n - 1, n}):
        lo, hi = wilson_interval(k, n)
        want_lo, want_hi = _wilson_by_formula(k, n)
        assert lo == pytest.approx(max(want_lo, 0.0), rel=1e-12, abs=1e-15)
        assert hi == pytest.approx(min(want_hi, 1.0), rel=1e-12, abs=1e-15)


def test_intervals_of_too_few_samples_are_undefined():
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    assert all(math.isnan(v) for v in mean_interval(np.array([1.0])))
    assert all(math.isnan(v) for v in bootstrap_interval((np.array([1.0]),), np.mean, np.random.default_rng(0), 99))


def test_mean_interval_is_the_student_t_interval():
    x = np.array([1.0, 2.0, 4.0, 8.0])
    lo, hi = mean_interval(x)
    half = 3.182446305284263 * x.std(ddof=1) / 2.0  # t_{0.975, 3}
    assert (lo, hi) == pytest.approx((x.mean() - half, x.mean() + half), rel=1e-12)


def test_paired_bootstrap_is_seeded_and_pairs_the_samples():
    rng = np.random.default_rng(1)
    a = rng.normal(size=40)
    b = a + 0.5  # paired: every resample's difference of means is exactly 0.5

    def diff(x, y, axis=-1):
        return np.mean(x, axis=axis) - np.mean(y, axis=axis)

    lo, hi = bootstrap_interval((b, a), diff, np.random.default_rng(7), 999, paired=True)
    assert lo == pytest.approx(0.5) and hi == pytest.approx(0.5)
    first = bootstrap_interval((a,), np.mean, np.random.default_rng(7), 999)
    assert first == bootstrap_interval((a,), np.mean, np.random.default_rng(7), 999)
    assert first[0] < a.mean() < first[1]


# --- the runner and the pool ------------------------------------------------------------------------------------------
def test_run_tasks_keeps_task_order_and_reports_each_result_once():
    tasks = [-3, 1, -2, 5]
    seen: list[int] = []
    assert rollouts.run_tasks(abs, tasks, on_result=seen.append) == [3, 1, 2, 5]
    assert sorted(seen) == [1, 2, 3, 5]
    seen.clear()
    assert rollouts.run_tasks(abs, tasks, workers=2, on_result=seen.append) == [3, 1, 2, 5]
    assert sorted(seen) == [1, 2, 3, 5]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"workers": 0}, "workers must be an integer >= 1"),
        ({"backend": "dask"}, "backend must be 'local' or 'ray'"),
        ({"address": "auto"}, "--address is for --backend ray"),
    ],
)
def test_run_tasks_refuses_bad_pool_settings(kwargs, message):
    with pytest.raises(ValueError, match=message):
        rollouts.run_tasks(abs, [1], **kwargs)


def test_in_process_runs_leave_the_thread_count_as_it_was():
    import torch

    before = torch.get_num_threads()
    rollouts.run_tasks(abs, [1, 2])
    assert torch.get_num_threads() == before


class _Closable:
    def __init__(self) -> None:
        self.closed = False

    def close(self) -> None:
        self.closed = True


def test_cached_env_reuses_by_key_and_closes_the_least_recently_used(monkeypatch):
    monkeypatch.setattr(rollouts, "_ENVS", {})
    made = [rollouts.cached_env(("k", i), _Closable) for i in range(rollouts.CACHED_ENVS)]
    assert rollouts.cached_env(("k", 0), _Closable) is made[0]  # now the most recently used
    extra = rollouts.cached_env(("k", "new"), _Closable)
    assert made[1].closed and not made[0].closed
    assert rollouts.cached_envs()[-1] is extra and len(rollouts.cached_envs()) == rollouts.CACHED_ENVS


class _Vehicle:
    speed = 0.0


class _LineEnv:
    """Steps at 2 Hz; the ego's speed is the number of steps taken (m/s); the episode ends after 3 steps."""

    config = {"policy_frequency": 2}

    def __init__(self) -> None:
        self.vehicle = _Vehicle()
        self.actions: list = []

    @property
    def unwrapped(self):
        return self

    def reset(self, seed=None, options=None):
        self.vehicle.speed, self.actions = 0.0, []
        return 0, {"seed": seed, "options": options}

    def step(self, action):
        self.actions.append(action)
        self.vehicle.speed = float(len(self.actions))
        return len(self.actions), 0.0, len(self.actions) == 3, False, {"step": len(self.actions)}


class _CountingPolicy:
    def __init__(self) -> None:
        self.resets = 0

    def reset(self, env) -> None:
        self.resets += 1

    def act(self, obs, env):
        return 10 + obs


def test_play_episode_runs_the_policy_to_the_end_and_sums_speed_and_distance():
    env, policy = _LineEnv(), _CountingPolicy()
    seen = []
    ep = rollouts.play_episode(env, 5, policy, {"behavior": "x"}, on_step=lambda e: seen.append(len(e.actions)))
    assert ep.reset_info == {"seed": 5, "options": {"behavior": "x"}} and ep.info == {"step": 3}
    assert env.actions == [10, 11, 12] and policy.resets == 1 and seen == [0, 1, 2, 3]
    assert (ep.steps, ep.speed_sum, ep.distance_m, ep.mean_speed) == (3, 6.0, 3.0, 2.0)
    rollouts.play_episode(env, 6)
    assert env.actions == [rollouts.IDLE_ACTION] * 3
