"""Episodes in an env and the worker pool that runs many of them: one implementation for ``eval-agent``, the sweep
and the closed-loop, diversity and importance benchmarks.

- :func:`cached_env`: each process keeps the envs it made, by key, and reuses them across episodes (making a
  TAE-Stress env loads a checkpoint).
- :func:`play_episode`: one episode of an ego policy (or of the IDLE meta-action, for an ego driven by its own model)
  from a seeded reset to termination or truncation.
- :func:`run_tasks`: a function over tasks in local worker processes (``concurrent.futures``) or Ray tasks; the same
  tasks give the same results on either backend and with any number of workers. Workers run torch single-threaded.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Hashable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

from generators.errors import BadInput

BACKENDS = ("local", "ray")
#: The IDLE meta-action of highway-env's discrete meta-actions: an ego with its own driver model ignores it.
IDLE_ACTION = 1
#: highway-env's IDM+MOBIL vehicle, the ego of the benchmarks that measure the traffic rather than an ego policy.
IDM_EGO = "highway_env.vehicle.behavior.IDMVehicle"
#: Envs one process keeps; making another closes the least recently used.
CACHED_ENVS = 4

_ENVS: dict[Hashable, Any] = {}


def cached_env(key: Hashable, make: Callable[[], Any]) -> Any:
    """The env (or any per-process object) this process made for ``key``, made with ``make()`` on first use."""
    if key in _ENVS:
        _ENVS[key] = _ENVS.pop(key)  # most recently used last
        return _ENVS[key]
    while len(_ENVS) >= CACHED_ENVS:
        old = _ENVS.pop(next(iter(_ENVS)))
        close = getattr(old, "close", None)
        if callable(close):
            close()
    _ENVS[key] = make()
    return _ENVS[key]


def cached_envs() -> list[Any]:
    """The objects :func:`cached_env` keeps in this process, least recently used first."""
    return list(_ENVS.values())


def idm_ego_env(env_id: str, config: dict) -> Any:
    """This process's unwrapped ``env_id`` with ``config`` and highway-env's IDM+MOBIL vehicle as the ego (unless
    ``config`` names another ``ego_vehicle_type``), made on first use."""

    def make() -> Any:
        import gymnasium as gym

        import tae_env  # noqa: F401  (registers the ids)

        return gym.make(env_id, config={"ego_vehicle_type": IDM_EGO, **config}).unwrapped

    return cached_env(("idm-ego", env_id, repr(sorted(config.items()))), make)


@dataclass
class Episode:
    """What :func:`play_episode` saw: the reset's info, the last step's info, the steps taken, and the ego's speed
    summed over steps (m/s) and distance travelled (m, speed x step duration)."""

    reset_info: dict
    info: dict
    steps: int
    speed_sum: float
    distance_m: float

    @property
    def mean_speed(self) -> float:
        """Mean ego speed over the steps (m/s; 0 for an episode without steps)."""
        return self.speed_sum / max(self.steps, 1)


def play_episode(
    env: Any,
    seed: int,
    policy: Any = None,
    options: dict | None = None,
    on_step: Callable[[Any], None] | None = None,
) -> Episode:
    """Reset ``env`` with ``seed`` and ``options`` and step it until the episode ends.

    ``policy``: an :class:`agents.policies.EgoPolicy` (told of the reset, then asked for every action), or None for
    the IDLE meta-action every step. ``on_step(env)`` runs after the reset and after every step.
    """
    obs, reset_info = env.reset(seed=seed, options=options)
    if policy is not None:
        policy.reset(env)
    base = env.unwrapped
    dt = 1.0 / base.config["policy_frequency"]
    if on_step is not None:
        on_step(env)
    steps, speed_sum, distance = 0, 0.0, 0.0
    info = reset_info
    done = False
    while not done:
        action = IDLE_ACTION if policy is None else policy.act(obs, env)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        steps += 1
        speed = float(base.vehicle.speed)
        speed_sum += speed
        distance += speed * dt
        if on_step is not None:
            on_step(env)
    return Episode(reset_info, info, steps, speed_sum, distance)


# --- the pool -----------------------------------------------------------------------------------------------------
def init_worker() -> None:
    """Set up a worker process: torch on one thread (the workers are the parallelism)."""
    import torch

    torch.set_num_threads(1)


@contextmanager
def single_threaded_torch() -> Iterator[None]:
    """torch on one thread inside the block, as in a worker; the process's setting is restored afterwards."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def import_ray() -> Any:
    """The ``ray`` module, or a BadInput that says how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise BadInput("--backend ray needs Ray: pip install ray (or pip install 'tae-stress[ray]')") from exc
    return ray


def add_pool_arguments(parser: argparse.ArgumentParser, workers_default: int, workers_help: str) -> None:
    """Add the pool's ``--workers`` (default ``workers_default``), ``--backend`` and ``--address`` to ``parser``."""
    parser.add_argument("--workers", type=int, default=workers_default, help=workers_help)
    parser.add_argument(
        "--backend",
        choices=list(BACKENDS),
        default="local",
        help="local processes, or Ray tasks (same results for the same seeds)",
    )
    parser.add_argument("--address", default=None, help="ray only: cluster address (default: start a local instance)")


def check_pool(workers: int, backend: str, address: str | None = None) -> None:
    """Raise BadInput naming the fix for a bad pool setting (and when Ray is asked for but missing)."""
    if backend not in BACKENDS:
        raise BadInput(f"backend must be 'local' or 'ray', got {backend!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise BadInput(f"workers must be an integer >= 1, got {workers!r}")
    if address and backend != "ray":
        raise BadInput("--address is for --backend ray")
    if backend == "ray":
        import_ray()


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    on_result: Callable[[Any], None] | None = None,
    desc: str | None = None,
) -> list[Any]:
    """``[fn(t) for t in tasks]``, in ``workers`` processes (``backend="local"``) or Ray tasks (``"ray"``, on the
    cluster at ``address`` or a local instance of ``workers`` CPUs).

    ``fn`` must be a module-level function (it is pickled). ``on_result(r)`` runs here for each result as it
    finishes (in completion order); the returned list is in task order. ``desc``: show a progress bar so named.
    On an error or an interruption the pending tasks are cancelled.
    """
    check_pool(workers, backend, address)
    from tqdm import tqdm

    bar = tqdm(total=len(tasks), desc=desc, disable=desc is None)
    results: list[Any] = [None] * len(tasks)

    def finished(i: int, result: Any) -> None:
        results[i] = result
        if on_result is not None:
            on_result(result)
        bar.update()

    try:
        if backend == "ray":
            _run_ray(fn, tasks, workers, address, finished)
        elif workers <= 1 or len(tasks) <= 1:
            with single_threaded_torch():
                for i, task in enumerate(tasks):
                    finished(i, fn(task))
        else:
            _run_processes(fn, tasks, workers, finished)
    finally:
        bar.close()
    return results


def _run_processes(fn: Callable, tasks: Sequence, workers: int, finished: Callable[[int, Any], None]) -> None:
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)), initializer=init_worker)
    try:
        pending = {pool.submit(fn, t): i for i, t in enumerate(tasks)}
        while pending:
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                finished(pending.pop(future), future.result())
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _in_ray_worker(fn: Callable, task: Any) -> Any:
    init_worker()
    return fn(task)


def _run_ray(
    fn: Callable, tasks: Sequence, workers: int, address: str | None, finished: Callable[[int, Any], None]
) -> None:
    ray = import_ray()
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address)
        else:
            ray.init(num_cpus=max(1, workers), include_dashboard=False)
        started = True
    remote = ray.remote(num_cpus=1)(_in_ray_worker)
    index = {remote.remote(fn, t): i for i, t in enumerate(tasks)}
    refs = list(index)
    try:
        while refs:
            ready, refs = ray.wait(refs, num_returns=1)
            for ref in ready:
                finished(index[ref], ray.get(ref))
    finally:
        for ref in refs:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
