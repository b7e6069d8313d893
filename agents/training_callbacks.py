"""The callbacks of a ``train-agent`` run: curriculum progress, evaluation on fixed held-out seeds, atomic
checkpoints and the progress bar."""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback, EvalCallback

from generators.atomic_io import atomic_path


class CurriculumCallback(BaseCallback):
    """Sends the training progress ``num_timesteps / total_timesteps`` to the sub-envs' ``set_progress``.

    Progress is sent at the start and whenever it has grown by ``min_delta`` (so SubprocVecEnv is not called
    every step).
    """

    def __init__(self, total_timesteps: int, min_delta: float = 0.01) -> None:
        super().__init__(verbose=0)
        self.total_timesteps = int(total_timesteps)
        self.min_delta = float(min_delta)
        self.sent: float | None = None

    def _progress(self) -> float:
        return float(np.clip(self.num_timesteps / self.total_timesteps, 0.0, 1.0))

    def _send(self, force: bool = False) -> None:
        p = self._progress()
        if force or self.sent is None or p - self.sent >= self.min_delta or (p >= 1.0 > self.sent):
            self.training_env.env_method("set_progress", p)
            self.sent = p

    def _on_training_start(self) -> None:
        self._send(force=True)

    def _on_step(self) -> bool:
        self._send()
        return True


class FixedSeedEvalCallback(EvalCallback):
    """``EvalCallback`` that rewinds the eval env's :class:`FixedSeedsWrapper` before every evaluation."""

    def _on_step(self) -> bool:
        if self.eval_freq > 0 and self.n_calls % self.eval_freq == 0:
            self.eval_env.env_method("rewind")
        return super()._on_step()

    def preload(self, path: Path, up_to: int) -> None:
        """Continue the evaluation history of ``path`` (entries at or before ``up_to`` timesteps)."""
        with np.load(path) as data:
            keep = data["timesteps"] <= up_to
            self.evaluations_timesteps = [int(t) for t in data["timesteps"][keep]]
            self.evaluations_results = [list(map(float, r)) for r in data["results"][keep]]
            self.evaluations_length = [list(map(int, r)) for r in data["ep_lengths"][keep]]
        if self.evaluations_results:
            self.best_mean_reward = max(float(np.mean(r)) for r in self.evaluations_results)
            self.last_mean_reward = float(np.mean(self.evaluations_results[-1]))

    def evaluate_now(self, num_timesteps: int) -> None:
        """Run one evaluation outside the step schedule (at the end of training)."""
        self.num_timesteps = num_timesteps
        freq, self.eval_freq = self.eval_freq, 1
        try:
            self._on_step()
        finally:
            self.eval_freq = freq


def atomic_save(path: Path, save: Callable[[Any], None]) -> None:
    """Call ``save(file object)`` on a temporary file beside ``path``, then rename it onto ``path`` (atomically)."""
    with atomic_path(path, suffix=path.suffix) as tmp, open(tmp, "wb") as fh:
        save(fh)


class AtomicCheckpointCallback(CheckpointCallback):
    """``CheckpointCallback`` whose files are written atomically (the replay buffer before the model)."""

    def _on_step(self) -> bool:
        if self.n_calls % self.save_freq == 0:
            self.save_now()
        return True

    def save_now(self) -> Path:
        """Write the checkpoint of the present timestep; returns the model path."""
        os.makedirs(self.save_path, exist_ok=True)
        buffer = getattr(self.model, "replay_buffer", None)
        if self.save_replay_buffer and buffer is not None:
            atomic_save(Path(self._checkpoint_path("replay_buffer_", extension="pkl")), self.model.save_replay_buffer)
        path = Path(self._checkpoint_path(extension="zip"))
        atomic_save(path, self.model.save)
        return path


class TqdmCallback(BaseCallback):
    """Plain-tqdm progress bar (SB3's own bar needs rich)."""

    def _on_training_start(self) -> None:
        from tqdm import tqdm

        self.pbar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps, unit="step")

    def _on_step(self) -> bool:
        self.pbar.update(self.training_env.num_envs)
        return True

    def _on_training_end(self) -> None:
        self.pbar.close()
