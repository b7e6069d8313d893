"""The env leaves the process's thread settings alone and can be stepped from several threads."""

from __future__ import annotations

import threading

import gymnasium as gym
import numpy as np
import pytest
import torch

import tae_env  # noqa: F401 - registers the env ids
from tae_env import tae_policy

CONFIG = {"vehicles_count": 12, "duration": 8.0}


def _blas_threads() -> list[int]:
    return [get() for _, get in tae_policy._blas_libraries()]


def _set_blas_threads(threads: list[int]) -> None:
    for (set_threads_of, _), n in zip(tae_policy._blas_libraries(), threads, strict=True):
        set_threads_of(n)


def test_make_and_step_leave_thread_settings_alone_and_limit_inference():
    """With torch_threads=1 the env's inference runs on one BLAS thread; the process keeps its own settings."""
    before_torch = torch.get_num_threads()
    torch.set_num_threads(3)
    blas_before = _blas_threads()
    _set_blas_threads([3] * len(blas_before))
    try:
        env = gym.make("TAE-Stress-v0", config={**CONFIG, "torch_threads": 1, "vehicles_count": 13}).unwrapped
        seen = []
        encode = env.tae_policy._encode

        def recording(*args, **kwargs):
            seen.append(_blas_threads())
            return encode(*args, **kwargs)

        env.tae_policy._encode = recording
        try:
            env.reset(seed=0)
            for _ in range(2):
                env.step(1)
        finally:
            del env.tae_policy._encode
        assert seen and all(threads == [1] * len(threads) for threads in seen)
        assert torch.get_num_threads() == 3
        assert _blas_threads() == [3] * len(blas_before)
    finally:
        torch.set_num_threads(before_torch)
        _set_blas_threads(blas_before)


def _episode(seed: int, steps: int, backend: str, start: threading.Barrier | None = None) -> list[np.ndarray]:
    env = gym.make("TAE-Stress-v0", config={**CONFIG, "inference_backend": backend}).unwrapped
    out = [env.reset(seed=seed)[0]]
    if start is not None:
        start.wait()
    for _ in range(steps):
        obs, reward, *_ = env.step(1)
        out += [obs, np.array([reward]), env.traffic.x.copy(), env.traffic.y.copy()]
    return out


@pytest.mark.parametrize("backend", ["cpu", "torchscript"])
def test_envs_stepped_from_two_threads_match_their_single_threaded_runs(backend):
    """Two envs on one road (one shared policy) stepped at once from two threads give each one's single-threaded
    run bit for bit, and leave the process's thread settings as they were."""
    steps = 6
    alone = {seed: _episode(seed, steps, backend) for seed in (0, 1)}
    settings = (torch.get_num_threads(), _blas_threads())
    together: dict[int, list[np.ndarray]] = {}
    start = threading.Barrier(2)

    def run(seed: int) -> None:
        together[seed] = _episode(seed, steps, backend, start)

    threads = [threading.Thread(target=run, args=(seed,)) for seed in (0, 1)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert (torch.get_num_threads(), _blas_threads()) == settings
    for seed in (0, 1):
        assert len(together[seed]) == len(alone[seed])
        for a, b in zip(alone[seed], together[seed], strict=True):
            np.testing.assert_array_equal(a, b)
