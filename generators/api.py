"""The public API of a trained TAE for a batch of agents: encode, decode, predict, generate.

Inputs are batches in the dataset format (dicts of tensors as produced by :class:`generators.dataset.WindowDataset`
and ``DataLoader``). Aggressiveness is exposed two ways: ``headway_s``, the time headway in seconds, and
``aggressiveness``, the standardized score in prior-sigma units, higher = more aggressive:
``aggressiveness = -(ln headway_s - mu) / sigma`` for the log-normal prior LN(mu, sigma) fitted on the training data.

    >>> from generators import load
    >>> tae = TAEModel.from_checkpoint()            # the bundled default
    >>> enc = tae.encode(batch)                     # latents, intention probabilities, headway
    >>> modes, probs = tae.predict(batch, k=6)      # [B, 6, 30, 2], [B, 6]
    >>> close = tae.generate(batch, aggressiveness_offset=1.5)   # 1.5 sigma more aggressive than encoded
    >>> cutin = tae.generate(batch, intention="left")
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch.nn import functional as fnn

from generators.labels import INTENTIONS
from generators.latent_sets import candidate_latents, decode_latent_sets
from generators.tae import N_INTENTIONS, TAE
from generators.training import model_inputs

BEHAVIOR_NAMES = ("most_likely", "aggressive", "conservative", "left", "right", "forward")


class TAEModel:
    """A trained TAE with the user's knobs. All methods run without gradients."""

    def __init__(self, model: TAE, metadata: dict | None = None) -> None:
        if model.vanilla:
            raise ValueError("a vanilla AAE checkpoint has no behavior knobs; load a TAE checkpoint")
        self.model = model.eval()
        self.metadata = metadata or {}
        self.mu = model.cfg.agg_mu
        self.sigma = model.cfg.agg_sigma

    @classmethod
    def from_checkpoint(cls, path: str | Path | None = None) -> TAEModel:
        """Load a checkpoint (the bundled default if ``path`` is None)."""
        from generators.model_store import load

        model, meta = load(path)
        return cls(model, meta)

    # --- conversions ----------------------------------------------------------------------------------------
    def score_from_headway(self, headway_s: torch.Tensor) -> torch.Tensor:
        """Aggressiveness score (sigma units, higher = more aggressive) of time headways (s)."""
        return -(torch.log(headway_s) - self.mu) / self.sigma

    def headway_from_score(self, score: torch.Tensor) -> torch.Tensor:
        """Time headway (s) of aggressiveness scores."""
        return torch.exp(self.mu - self.sigma * score)

    # --- API ------------------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Latents of each agent: ``z_int`` [B, 3], ``u`` [B, 1], ``z_gauss`` [B, 6], the predicted
        ``intention_probs`` [B, 3] (keep, left, right), ``headway_s`` [B] and ``aggressiveness`` [B] (score), plus
        the context (``x``, ``lead``) that :meth:`decode` needs."""
        out = self.model(model_inputs(batch), decode=False)
        out["intention_probs"] = out["z_int"]
        out["headway_s"] = out["tau"][:, 0]
        out["aggressiveness"] = -out["u"][:, 0]
        return out

    @torch.no_grad()
    def decode(self, encoded: dict[str, torch.Tensor], latents: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Trajectories [B, 30, 2] (m, relative to the present position) of latents (default: the encoded ones).

        ``latents`` may give any of ``z_int`` [B, 3], ``u`` [B, 1], ``z_gauss`` [B, 6]; the others are encoded."""
        z = {k: encoded[k] for k in ("z_int", "u", "z_gauss")}
        z.update(latents or {})
        return self.model.decode(z, encoded["x"], encoded["lead"], rollout="numba")

    @torch.no_grad()
    def predict(self, batch: dict[str, torch.Tensor], k: int = 6) -> tuple[torch.Tensor, torch.Tensor]:
        """The k most probable of the six behavior modes: trajectories [B, k, 30, 2] and probabilities [B, k]."""
        if not 1 <= k <= len(BEHAVIOR_NAMES):
            raise ValueError(f"k must be within [1, {len(BEHAVIOR_NAMES)}], got {k}")
        enc = self.encode(batch)
        lat = candidate_latents(self.model, enc)
        trajs = decode_latent_sets(self.model, enc, lat, rollout="numba")
        flat = torch.cat([lat["z_int"], lat["u"], lat["z_gauss"]], dim=-1)
        probs = torch.softmax(self.model.mode_scores(enc["x"], trajs, flat), dim=-1)
        top = probs.topk(k, dim=-1)
        idx = top.indices
        return trajs[torch.arange(trajs.shape[0]).unsqueeze(1), idx], top.values

    @torch.no_grad()
    def generate(
        self,
        batch: dict[str, torch.Tensor],
        aggressiveness_offset: float | torch.Tensor = 0.0,
        intention: str | int | torch.Tensor | None = None,
        headway_s: float | torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Trajectories [B, 30, 2] with edited behavior latents.

        Args:
            aggressiveness_offset: sigma units added to the encoded aggressiveness score (higher = more aggressive).
            intention: force ``"keep"``, ``"left"``, ``"right"`` (or 0 / 1 / 2, or a [B] tensor); None keeps the
                most likely one.
            headway_s: set the time headway (s) directly instead of offsetting it.
        """
        enc = self.encode(batch)
        b = enc["u"].shape[0]
        if headway_s is not None:
            u = -self.score_from_headway(torch.as_tensor(headway_s, dtype=torch.float32).expand(b)).unsqueeze(-1)
        else:
            u = enc["u"] - torch.as_tensor(aggressiveness_offset, dtype=torch.float32).reshape(-1, 1)
        if intention is None:
            cls = enc["z_int"].argmax(-1)
        elif isinstance(intention, str):
            if intention not in INTENTIONS:
                raise ValueError(f"intention must be one of {INTENTIONS}, got {intention!r}")
            cls = torch.full((b,), INTENTIONS.index(intention))
        else:
            cls = torch.as_tensor(intention).long().expand(b)
            if bool(((cls < 0) | (cls >= N_INTENTIONS)).any()):
                raise ValueError(f"intention indices must be 0 (keep), 1 (left) or 2 (right), got {cls.unique()}")
        return self.decode(enc, {"u": u.expand(b, 1), "z_int": fnn.one_hot(cls, N_INTENTIONS).float()})

    @torch.no_grad()
    def six_behaviors(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The paper's six trajectories per agent: most likely, aggressive (+1.5 sigma), conservative (-1.5 sigma),
        left, right, forward. Each [B, 30, 2]."""
        enc = self.encode(batch)
        trajs = decode_latent_sets(self.model, enc, candidate_latents(self.model, enc), rollout="numba")
        return {name: trajs[:, i] for i, name in enumerate(BEHAVIOR_NAMES)}
