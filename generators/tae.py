"""TAE: the behavior-aware semi-supervised adversarial autoencoder (Jiao et al.), as a torch module.

Pipeline for a batch of B agents (shapes in brackets):

- **Feature extractor F** in the spirit of LaneGCN: a 1-D dilated CNN over each actor's 20-step history (target and
  up to K neighbours share it), a lane-graph encoder over the lane segments (message passing along predecessor,
  successor, left and right relations), actor-map attention (the target attends to lane segments) and actor-actor
  attention (the target attends to neighbours): x [B, 128].
- **Multi-head encoder G**: three latent groups, ``z_int`` [B, 3] (intention probabilities keep/left/right,
  categorical prior), ``z_agg`` [B, 1] (time headway tau in s, log-normal prior LN(mu, sigma) fitted on the data's
  headway labels; the network works with the standard score u = (ln tau - mu) / sigma) and ``z_gauss`` [B, 6]
  (standard normal prior).
- **Discriminators D_int, D_agg, D_gauss**: one per latent group, against samples of its prior.
- **Decoder R**: three fully-connected layers from the concatenated latents (plus, if ``decoder_context_dim`` > 0,
  a low-dimensional projection of x) to a 30-step future [B, 30, 2] (m, relative to the present position). With
  ``residual_cv`` the decoder outputs the deviation from a constant-velocity extrapolation of the present velocity.
- **Mode classifier**: scores the behavior-conditioned candidate trajectories for multi-modal prediction.

The user's aggressiveness score is -u (higher = more aggressive, in prior-sigma units).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn
from torch.nn import functional as fnn

N_INTENTIONS = 3
POS_SCALE_M = 50.0
SPEED_SCALE_MPS = 30.0


@dataclass(frozen=True)
class TAEConfig:
    """Network sizes and the fitted aggressiveness prior.

    Attributes:
        feature_dim: size of the per-agent context feature x (the paper: 128).
        actor_channels: channels of the history CNN.
        lane_dim: size of lane-node features.
        lane_layers: rounds of lane-graph message passing.
        gauss_dim: size of the remaining latent z_gauss (the paper: 6).
        decoder_hidden: width of the decoder's hidden layers.
        decoder_context_dim: size of the projection of x the decoder also sees (0 = latents only).
        residual_cv: decode the deviation from constant-velocity motion instead of absolute positions.
        future_steps, history_steps: trajectory lengths at 10 Hz.
        agg_mu, agg_sigma: log-normal prior of the time headway (mean and std of ln tau, tau in s).
        intention_prior: class frequencies of keep, left, right (the categorical prior).
    """

    feature_dim: int = 128
    actor_channels: int = 64
    lane_dim: int = 64
    lane_layers: int = 2
    gauss_dim: int = 6
    decoder_hidden: int = 128
    decoder_context_dim: int = 0
    residual_cv: bool = True
    future_steps: int = 30
    history_steps: int = 20
    agg_mu: float = 1.0
    agg_sigma: float = 0.3
    intention_prior: tuple[float, float, float] = (0.9, 0.05, 0.05)

    def __post_init__(self) -> None:
        for name in (
            "feature_dim",
            "actor_channels",
            "lane_dim",
            "gauss_dim",
            "decoder_hidden",
            "future_steps",
            "history_steps",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.decoder_context_dim < 0:
            raise ValueError(f"decoder_context_dim must be >= 0, got {self.decoder_context_dim!r}")
        if not self.agg_sigma > 0:
            raise ValueError(f"agg_sigma must be > 0, got {self.agg_sigma!r}")
        prior = tuple(float(p) for p in self.intention_prior)
        if len(prior) != N_INTENTIONS or min(prior) <= 0:
            raise ValueError(f"intention_prior must be 3 positive frequencies, got {self.intention_prior!r}")
        object.__setattr__(self, "intention_prior", prior)

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        d = asdict(self)
        d["intention_prior"] = list(self.intention_prior)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> TAEConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``."""
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown TAEConfig keys {unknown}; allowed: {sorted(cls.__dataclass_fields__)}")
        d = dict(data)
        if "intention_prior" in d:
            d["intention_prior"] = tuple(d["intention_prior"])
        return cls(**d)


def actor_inputs(hist: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[..., H, 5] states and [..., H] mask -> [..., 7, H] normalized CNN input (x, y, vx, vy, cos, sin, mask)."""
    m = mask.to(hist.dtype).unsqueeze(-1)
    feats = (
        torch.cat(
            [
                hist[..., :2] / POS_SCALE_M,
                hist[..., 2:4] / SPEED_SCALE_MPS,
                torch.cos(hist[..., 4:5]),
                torch.sin(hist[..., 4:5]),
            ],
            dim=-1,
        )
        * m
    )
    return torch.cat([feats, m], dim=-1).transpose(-1, -2)


class ActorNet(nn.Module):
    """1-D dilated CNN over a history: [N, 7, H] -> [N, C]."""

    def __init__(self, channels: int) -> None:
        super().__init__()
        c = channels
        self.convs = nn.ModuleList(
            [
                nn.Conv1d(7, c // 2, 3, padding=1, dilation=1),
                nn.Conv1d(c // 2, c, 3, padding=2, dilation=2),
                nn.Conv1d(c, c, 3, padding=4, dilation=4),
            ]
        )
        self.norms = nn.ModuleList([nn.GroupNorm(1, c // 2), nn.GroupNorm(1, c), nn.GroupNorm(1, c)])
        self.out = nn.Linear(2 * c, c)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for conv, norm in zip(self.convs, self.norms, strict=True):
            x = fnn.relu(norm(conv(x)))
        return self.out(torch.cat([x[..., -1], x.mean(dim=-1)], dim=-1))


class LaneGraphNet(nn.Module):
    """Lane-segment encoder with message passing along predecessor / successor / left / right relations."""

    def __init__(self, dim: int, layers: int) -> None:
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(5, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.self_w = nn.ModuleList([nn.Linear(dim, dim) for _ in range(layers)])
        self.rel_w = nn.ModuleList([nn.Linear(4 * dim, dim, bias=False) for _ in range(layers)])
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(layers)])

    def forward(self, nodes: torch.Tensor, rel: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """nodes [B, M, 5], rel [B, M, 4] (-1 = none), mask [B, M] -> [B, M, D]."""
        feats = torch.cat([nodes[..., :2] / POS_SCALE_M, nodes[..., 2:4], nodes[..., 4:5] / 4.0], dim=-1)
        h = self.inp(feats) * mask.unsqueeze(-1)
        b, m, d = h.shape
        rel = rel.long()
        has = (rel >= 0).unsqueeze(-1)  # [B, M, 4, 1]
        idx = rel.clamp(min=0).reshape(b, m * 4, 1).expand(b, m * 4, d)
        for self_w, rel_w, norm in zip(self.self_w, self.rel_w, self.norms, strict=True):
            gathered = torch.gather(h, 1, idx).reshape(b, m, 4, d) * has
            h = fnn.relu(norm(self_w(h) + rel_w(gathered.reshape(b, m, 4 * d)))) + h
            h = h * mask.unsqueeze(-1)
        return h


class Attention(nn.Module):
    """Single-query attention from the target to a set (lane nodes or neighbours) with a learned null key."""

    def __init__(self, query_dim: int, key_dim: int, dim: int) -> None:
        super().__init__()
        self.q = nn.Linear(query_dim, dim)
        self.k = nn.Linear(key_dim + 2, dim)
        self.v = nn.Linear(key_dim + 2, dim)
        self.null = nn.Parameter(torch.zeros(1, 1, dim))
        self.scale = dim**-0.5

    def forward(self, query: torch.Tensor, keys: torch.Tensor, rel_pos: torch.Tensor, mask: torch.Tensor):
        """query [B, Dq], keys [B, N, Dk], rel_pos [B, N, 2] (m), mask [B, N] -> [B, dim]."""
        kin = torch.cat([keys, rel_pos / POS_SCALE_M], dim=-1)
        k = torch.cat([self.null.expand(keys.shape[0], 1, -1), self.k(kin)], dim=1)
        v = torch.cat([self.null.expand(keys.shape[0], 1, -1), self.v(kin)], dim=1)
        ok = torch.cat([torch.ones_like(mask[:, :1]), mask], dim=1)
        logits = (self.q(query).unsqueeze(1) * k).sum(-1) * self.scale
        logits = logits.masked_fill(~ok, float("-inf"))
        return (torch.softmax(logits, dim=1).unsqueeze(-1) * v).sum(1)


class FeatureExtractor(nn.Module):
    """Context feature x [B, feature_dim] of each target agent from its history, neighbours and lane graph."""

    def __init__(self, cfg: TAEConfig) -> None:
        super().__init__()
        c = cfg.actor_channels
        self.actor = ActorNet(c)
        self.lanes = LaneGraphNet(cfg.lane_dim, cfg.lane_layers)
        self.actor_map = Attention(c, cfg.lane_dim, c)
        self.actor_actor = Attention(c, c, c)
        self.fuse = nn.Sequential(
            nn.Linear(3 * c, cfg.feature_dim), nn.ReLU(), nn.Linear(cfg.feature_dim, cfg.feature_dim)
        )

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        hist = batch["target_hist"]
        b = hist.shape[0]
        nbr = batch["nbr_hist"]
        nbr_mask = batch["nbr_mask"].bool()
        k = nbr.shape[1]
        states = torch.cat([hist.unsqueeze(1), nbr], dim=1)  # [B, 1+K, H, 5]
        masks = torch.cat([torch.ones_like(nbr_mask[:, :1]), nbr_mask], dim=1)
        feats = self.actor(actor_inputs(states, masks).reshape(b * (1 + k), 7, -1)).reshape(b, 1 + k, -1)
        target = feats[:, 0]
        lane_mask = batch["lane_mask"].bool()
        lanes = self.lanes(batch["lane_nodes"], batch["lane_rel"], lane_mask)
        map_ctx = self.actor_map(target, lanes, batch["lane_nodes"][..., :2], lane_mask)
        present = nbr_mask[..., -1]
        actor_ctx = self.actor_actor(target, feats[:, 1:], nbr[:, :, -1, :2], present)
        return self.fuse(torch.cat([target, map_ctx, actor_ctx], dim=-1))


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class TAE(nn.Module):
    """The full model: feature extractor, multi-head encoder, three discriminators, decoder and mode classifier."""

    def __init__(self, cfg: TAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.feature_dim
        self.features = FeatureExtractor(cfg)
        self.enc_trunk = _mlp([d, d, d])
        self.enc_int = nn.Linear(d, N_INTENTIONS)
        self.enc_agg = nn.Linear(d, 1)
        self.enc_gauss = nn.Linear(d, cfg.gauss_dim)
        self.disc_int = _mlp([N_INTENTIONS, 32, 32, 1])
        self.disc_agg = _mlp([1, 32, 32, 1])
        self.disc_gauss = _mlp([cfg.gauss_dim, 64, 64, 1])
        latent = N_INTENTIONS + 1 + cfg.gauss_dim
        self.dec_context = nn.Linear(d, cfg.decoder_context_dim) if cfg.decoder_context_dim else None
        h = cfg.decoder_hidden
        self.decoder = _mlp([latent + cfg.decoder_context_dim, h, h, cfg.future_steps * 2])
        self.mode_classifier = _mlp([d + cfg.future_steps * 2 + latent, 64, 1])

    # --- encoding -------------------------------------------------------------------------------------------
    def encode_features(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        """x [B, D] -> latents: ``int_logits`` [B, 3], ``z_int`` [B, 3], ``u`` [B, 1] (standard score of ln tau),
        ``tau`` [B, 1] (s), ``z_gauss`` [B, G]."""
        h = fnn.relu(self.enc_trunk(x))
        logits = self.enc_int(h)
        u = self.enc_agg(h)
        return {
            "int_logits": logits,
            "z_int": torch.softmax(logits, dim=-1),
            "u": u,
            "tau": torch.exp(self.cfg.agg_mu + self.cfg.agg_sigma * u),
            "z_gauss": self.enc_gauss(h),
        }

    def decode(
        self,
        z_int: torch.Tensor,
        u: torch.Tensor,
        z_gauss: torch.Tensor,
        x: torch.Tensor | None = None,
        v0: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Latents (z_int [B, 3], u [B, 1], z_gauss [B, G]) -> future positions [B, F, 2] (m).

        ``x`` [B, D] is needed if the decoder uses context, ``v0`` [B, 2] (present velocity, m/s) if ``residual_cv``.
        """
        parts = [z_int, u, z_gauss]
        if self.dec_context is not None:
            if x is None:
                raise ValueError("this TAE's decoder also needs the context feature x; pass x=")
            parts.append(self.dec_context(x))
        out = self.decoder(torch.cat(parts, dim=-1)).reshape(-1, self.cfg.future_steps, 2) * POS_SCALE_M
        if self.cfg.residual_cv:
            if v0 is None:
                raise ValueError("this TAE decodes around constant velocity; pass the present velocity v0=[B, 2]")
            t = torch.arange(1, self.cfg.future_steps + 1, dtype=out.dtype, device=out.device) * 0.1
            out = out + v0.unsqueeze(1) * t.view(1, -1, 1)
        return out

    def forward(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Encode and reconstruct: the latents plus ``x`` [B, D] and ``traj`` [B, F, 2] (m)."""
        x = self.features(batch)
        z = self.encode_features(x)
        z["x"] = x
        z["v0"] = batch["target_hist"][:, -1, 2:4]
        z["traj"] = self.decode(z["z_int"], z["u"], z["z_gauss"], x, z["v0"])
        return z

    def mode_scores(self, x: torch.Tensor, trajs: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        """Classifier logits of candidate trajectories: x [B, D], trajs [B, K, F, 2], latents [B, K, L] -> [B, K]."""
        b, k = trajs.shape[:2]
        inp = torch.cat([x.unsqueeze(1).expand(b, k, -1), trajs.reshape(b, k, -1) / POS_SCALE_M, latents], dim=-1)
        return self.mode_classifier(inp).squeeze(-1)
