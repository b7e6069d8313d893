"""Behavior latent sets of TAE: prior samples, the paper's six behavior candidates per agent, decoding K sets at
once, and the diversity loss over them (eq. diversity_loss). Shapes: B agents, K sets, F future steps."""

from __future__ import annotations

import torch
from torch.nn import functional as fnn

from generators.tae import N_INTENTIONS, TAE, TAEConfig


def sample_priors(cfg: TAEConfig, n: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Samples of the three latent priors: one-hot intentions [n, 3], u ~ N(0, 1) [n, 1], z_gauss ~ N(0, I)."""
    probs = torch.tensor(cfg.intention_prior, dtype=torch.float32)
    classes = torch.multinomial(probs, n, replacement=True, generator=generator)
    return {
        "z_int": fnn.one_hot(classes, N_INTENTIONS).float(),
        "u": torch.randn(n, 1, generator=generator),
        "z_gauss": torch.randn(n, cfg.gauss_dim, generator=generator),
    }


def behavior_candidates(z: dict[str, torch.Tensor], offset_sigma: float = 1.5) -> tuple[torch.Tensor, torch.Tensor]:
    """The paper's six behaviors per agent as latent sets: most likely, aggressive, conservative, left, right,
    forward. Returns (z_int [B, 6, 3], u [B, 6, 1]); z_gauss is kept from the encoding."""
    b = z["u"].shape[0]
    most = z["z_int"].argmax(-1)
    onehot = fnn.one_hot(most, N_INTENTIONS).float()
    ints = [onehot, onehot, onehot] + [
        fnn.one_hot(torch.full((b,), k, dtype=torch.long), N_INTENTIONS).float() for k in (1, 2, 0)
    ]
    u = z["u"]
    us = [u, u - offset_sigma, u + offset_sigma, u, u, u]  # lower u = shorter headway = more aggressive
    return torch.stack(ints, dim=1), torch.stack(us, dim=1)


def _repeat(t: torch.Tensor, k: int) -> torch.Tensor:
    """[B, ...] -> [B * k, ...], each row k times in a row."""
    return t.unsqueeze(1).expand(t.shape[0], k, *t.shape[1:]).reshape(t.shape[0] * k, *t.shape[1:])


def decode_latent_sets(
    model: TAE, z: dict[str, torch.Tensor], latents: dict[str, torch.Tensor], rollout: str = "torch"
) -> torch.Tensor:
    """Decode K latent sets per agent: ``latents`` has [B, K, ...] tensors; ``z`` is the output of
    ``TAE.forward`` (for x and the leader state). Returns [B, K, F, 2] (m); ``rollout`` as in :meth:`TAE.decode`."""
    b, k = next(iter(latents.values())).shape[:2]
    flat = {name: v.reshape(b * k, *v.shape[2:]) for name, v in latents.items()}
    lead = {name: _repeat(v, k) for name, v in z["lead"].items()}
    trajs = model.decode(flat, _repeat(z["x"], k), lead, rollout=rollout)
    return trajs.reshape(b, k, model.cfg.future_steps, 2)


def candidate_latents(model: TAE, z: dict[str, torch.Tensor], generator: torch.Generator | None = None) -> dict:
    """Six latent sets per agent [B, 6, ...]: the paper's six behaviors for TAE; for the vanilla AAE the encoded
    latent and five prior samples (it has no behavior knobs)."""
    if model.vanilla:
        g = z["z_gauss"]
        samples = torch.randn(g.shape[0], 5, g.shape[1], generator=generator)
        return {"z_gauss": torch.cat([g.unsqueeze(1), samples], dim=1)}
    ints, us = behavior_candidates(z)
    return {"z_int": ints, "u": us, "z_gauss": z["z_gauss"].unsqueeze(1).expand(-1, 6, -1)}


def generation_latents(model: TAE, z: dict[str, torch.Tensor], generator: torch.Generator) -> dict:
    """Six latent sets per agent [B, 6, ...] for generation: TAE's six behaviors with the remaining latent of the
    most likely one encoded and of the five edited ones drawn from its standard-Gaussian prior, as the vanilla AAE
    generates (encoded latent and five prior samples, :func:`candidate_latents`)."""
    if model.vanilla:
        return candidate_latents(model, z, generator)
    lat = candidate_latents(model, z)
    g = z["z_gauss"]
    samples = torch.randn(g.shape[0], 5, g.shape[1], generator=generator)
    return {**lat, "z_gauss": torch.cat([g.unsqueeze(1), samples], dim=1)}


def flat_latents(latents: dict[str, torch.Tensor]) -> torch.Tensor:
    """Concatenate latent sets [B, K, ...] in a fixed order -> [B, K, L]."""
    return torch.cat([latents[k] for k in ("z_int", "u", "z_gauss") if k in latents], dim=-1)


def diversity_loss(
    trajs: torch.Tensor, sigma_d: float, detach_anchor: bool = False, agents: torch.Tensor | None = None
) -> torch.Tensor:
    """Eq. (diversity_loss): mean over pairs i != j of exp(-D^2(x_i, x_j) / sigma_d); trajs [B, K, F, 2] (m).
    With ``detach_anchor`` the first trajectory of each set is a constant: only the others move. ``agents`` [B]
    (bool), if given, keeps only those sets (0 if none is kept)."""
    if agents is not None:
        if not bool(agents.any()):
            return trajs.sum() * 0.0
        trajs = trajs[agents]
    k = trajs.shape[1]
    if detach_anchor:
        trajs = torch.cat([trajs[:, :1].detach(), trajs[:, 1:]], dim=1)
    flat = trajs.reshape(trajs.shape[0], k, -1)
    d2 = torch.cdist(flat, flat).pow(2)
    off = ~torch.eye(k, dtype=torch.bool)
    return torch.exp(-d2[:, off] / sigma_d).mean()
