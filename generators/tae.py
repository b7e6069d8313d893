"""TAE: the behavior-aware semi-supervised adversarial autoencoder (Jiao et al.), as a torch module.

Pipeline for a batch of B agents (shapes in brackets):

- **Feature extractor F** in the spirit of LaneGCN: a 1-D dilated CNN over each actor's 20-step history (target and
  neighbours share it; each history is expressed relative to the actor's own present position), a lane-graph
  encoder over the lane segments (message passing along predecessor, successor, left and right relations),
  actor-map attention (the target attends to lane segments) and actor-actor attention (the target attends to its
  neighbours), both keyed by relative positions, plus the leader's gap and closing speed: x [B, 128].
- **Multi-head encoder G**: three latent groups, ``z_int`` [B, 3] (intention probabilities keep/left/right,
  categorical prior), ``z_agg`` [B, 1] (time headway tau in s, log-normal prior LN(mu, sigma) fitted on the data's
  headway labels; the network works with the standard score u = (ln tau - mu) / sigma) and ``z_gauss`` [B, 6]
  (standard normal prior).
- **Discriminators D_int, D_agg, D_gauss**: one per latent group, against samples of its prior.
- **Decoder R**: three fully-connected layers from the latents (and a 16-d projection of x) to the 30-step future
  [B, 30, 2] (m, relative to the present position), as the deviation from a car-following rollout: the longitudinal
  base motion follows an optimal-velocity law behind the leader whose steady-state time headway is tau itself
  (:func:`car_following_rollout`), so the aggressiveness latent means what its label means and acts monotonically
  (a shorter tau closes the gap). The fully-connected layers do not see tau.
- **Mode classifier**: scores the behavior-conditioned candidate trajectories for multi-modal prediction.

``variant="vanilla"`` is the baseline adversarial autoencoder: the same feature extractor and decoder layers, a
single 10-d Gaussian latent, no semi-supervision and no car-following layer.

The user's aggressiveness score is -u (higher = more aggressive, in prior-sigma units).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch import nn
from torch.nn import functional as fnn

N_INTENTIONS = 3
POS_SCALE_M = 50.0
SPEED_SCALE_MPS = 30.0
DT_S = 0.1
SUBSTEP_S = 0.3  # s, integration step of the car-following rollout
VARIANTS = ("tae", "vanilla")
#: A neighbour counts as the leader if it is ahead and within this lateral distance (m) at the present frame.
LEADER_LATERAL_M = 1.8
NO_LEADER_GAP_M = 1000.0


@dataclass(frozen=True)
class TAEConfig:
    """Network sizes and the fitted aggressiveness prior.

    Attributes:
        variant: ``"tae"`` or ``"vanilla"`` (single Gaussian latent baseline).
        feature_dim: size of the per-agent context feature x (the paper: 128).
        actor_channels: channels of the history CNN.
        lane_dim: size of lane-node features.
        lane_layers: rounds of lane-graph message passing.
        gauss_dim: size of the remaining latent z_gauss (the paper: 6; the vanilla AAE uses gauss_dim + 4).
        decoder_hidden: width of the decoder's hidden layers.
        decoder_context_dim: size of the projection of x the decoder also sees (0 = latents only).
        decoder_headway_input: the decoder's fully-connected layers also see the aggressiveness score u, not only
            the rollout through tau, so a driver's desired speed and response time can go with its headway (off by
            default, as in checkpoints of 0.2.0 and before; package 0.3.0's bundled checkpoint has it on).
        desired_speed_margin: centre of the decoded desired speed above the present speed (m/s); the decoder
            moves it by up to +-5 m/s. Training moves it too: a follower that wants to go faster speeds up
            whenever its headway is misjudged short, so the prediction loss pulls followers' desired speed to
            their present one whatever the centre (0 in checkpoints of 0.2.0 and before; see the README).
        braking_relax_s: longest relaxation time (s) of the rollout when the follower slows down, so a driver
            brakes promptly for a closing gap however slowly it speeds up; 0 = the decoded relaxation time either
            way (as in checkpoints of 0.2.0 and before). Otherwise at least one rollout substep (0.3 s).
        braking_urgency_power: slowing down, the rollout's relaxation time is multiplied by
            ``(v_target / v) ** p``, so a driver brakes gently when a little too fast and promptly when far too
            fast for its gap (the intelligent driver model's (s*/s)^2 in spirit); 0 = off (as in checkpoints of
            0.2.0 and before), else within (0, 4].
        future_steps, history_steps: trajectory lengths at 10 Hz.
        agg_mu, agg_sigma: log-normal prior of the time headway (mean and std of ln tau, tau in s).
        intention_prior: class frequencies of keep, left, right (the categorical prior).
    """

    variant: str = field(
        default="tae",
        metadata={
            "choices": VARIANTS,
            "help": "tae, or vanilla (the baseline AAE: one Gaussian latent, no semi-supervision)",
        },
    )
    feature_dim: int = 128
    actor_channels: int = field(default=32, metadata={"help": "channels of the history CNN (default 32)"})
    lane_dim: int = field(default=32, metadata={"help": "lane-node feature size (default 32)"})
    lane_layers: int = 2
    gauss_dim: int = 6
    decoder_hidden: int = 128
    decoder_context_dim: int = 16
    decoder_headway_input: bool = field(
        default=False,
        metadata={
            "negatable": True,
            "help": "let the decoder's layers also see the aggressiveness score, not only the rollout's headway "
            "(default off; the bundled checkpoint's recipe turns it on, see the README)",
        },
    )
    desired_speed_margin: float = field(
        default=0.0,
        metadata={
            "help": "centre of the decoded desired speed above the present speed, m/s (default 0; the decoder moves "
            "it by up to +-5)"
        },
    )
    braking_relax_s: float = field(
        default=0.0,
        metadata={
            "flag": "--braking-relax",
            "help": "longest relaxation time of the car-following rollout when slowing down, s (default 0: the "
            "decoded one either way; else 0.3 to 5)",
        },
    )
    braking_urgency_power: float = field(
        default=0.0,
        metadata={
            "flag": "--braking-urgency",
            "metavar": "P",
            "help": "slowing down, the rollout's relaxation time is multiplied by (target speed / speed)^P: gentle "
            "when a little too fast, prompt when far too fast for the gap (default 0: off; else up to 4)",
        },
    )
    future_steps: int = 30
    history_steps: int = 20
    agg_mu: float = 1.0
    agg_sigma: float = 0.3
    intention_prior: tuple[float, float, float] = (0.9, 0.05, 0.05)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {VARIANTS}, got {self.variant!r}")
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
        if self.actor_channels % 2:
            raise ValueError(f"actor_channels must be even, got {self.actor_channels}")
        if self.decoder_context_dim < 0:
            raise ValueError(f"decoder_context_dim must be >= 0, got {self.decoder_context_dim!r}")
        if not (isinstance(self.desired_speed_margin, int | float) and 0.0 <= self.desired_speed_margin <= 10.0):
            raise ValueError(f"desired_speed_margin must be within [0, 10] m/s, got {self.desired_speed_margin!r}")
        object.__setattr__(self, "desired_speed_margin", float(self.desired_speed_margin))
        brake = self.braking_relax_s
        if not (isinstance(brake, int | float) and (brake == 0 or SUBSTEP_S <= brake <= 5.0)):
            raise ValueError(f"braking_relax_s must be 0 (off) or within [{SUBSTEP_S}, 5] s, got {brake!r}")
        object.__setattr__(self, "braking_relax_s", float(brake))
        power = self.braking_urgency_power
        if not (isinstance(power, int | float) and 0.0 <= power <= 4.0):
            raise ValueError(f"braking_urgency_power must be 0 (off) or within (0, 4], got {power!r}")
        object.__setattr__(self, "braking_urgency_power", float(power))
        if not self.agg_sigma > 0:
            raise ValueError(f"agg_sigma must be > 0, got {self.agg_sigma!r}")
        prior = tuple(float(p) for p in self.intention_prior)
        if len(prior) != N_INTENTIONS or min(prior) <= 0:
            raise ValueError(f"intention_prior must be 3 positive frequencies, got {self.intention_prior!r}")
        object.__setattr__(self, "intention_prior", prior)

    @property
    def latent_dim(self) -> int:
        """Total latent size (10 for the paper's sizes, both variants)."""
        return N_INTENTIONS + 1 + self.gauss_dim

    def to_dict(self) -> dict:
        """Plain-JSON form."""
        d = asdict(self)
        d["intention_prior"] = list(self.intention_prior)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> TAEConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ``ValueError``, missing ones take the defaults."""
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown TAEConfig keys {unknown}; allowed: {sorted(cls.__dataclass_fields__)}")
        d = dict(data)
        if "intention_prior" in d:
            d["intention_prior"] = tuple(d["intention_prior"])
        return cls(**d)


def actor_inputs(hist: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[..., H, 5] states and [..., H] mask -> [..., 7, H] CNN input relative to the actor's present position.

    Channels: x, y (relative to the last step, / 50 m), vx, vy (/ 30 m/s), cos and sin of heading, mask.
    """
    m = mask.to(hist.dtype).unsqueeze(-1)
    rel = (hist[..., :2] - hist[..., -1:, :2]) / POS_SCALE_M
    feats = torch.cat(
        [rel, hist[..., 2:4] / SPEED_SCALE_MPS, torch.cos(hist[..., 4:5]), torch.sin(hist[..., 4:5])], dim=-1
    )
    return torch.cat([feats * m, m], dim=-1).transpose(-1, -2)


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
    """Lane-segment encoder with message passing along predecessor / successor / left / right relations.

    Node inputs are translation-invariant (direction, width, which relations exist), so a scene's lane graph is
    encoded once for all agents.
    """

    def __init__(self, dim: int, layers: int) -> None:
        super().__init__()
        self.inp = nn.Sequential(nn.Linear(7, dim), nn.ReLU(), nn.Linear(dim, dim))
        self.self_w = nn.ModuleList([nn.Linear(dim, dim) for _ in range(layers)])
        self.rel_w = nn.ModuleList([nn.Linear(4 * dim, dim, bias=False) for _ in range(layers)])
        self.norms = nn.ModuleList([nn.LayerNorm(dim) for _ in range(layers)])

    def forward(self, nodes: torch.Tensor, rel: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """nodes [B, M, 5], rel [B, M, 4] (-1 = none), mask [B, M] -> [B, M, D]."""
        rel = rel.long()
        has = rel >= 0
        feats = torch.cat([nodes[..., 2:4], nodes[..., 4:5] / 4.0, has.to(nodes.dtype)], dim=-1)
        h = self.inp(feats) * mask.unsqueeze(-1)
        b, m, d = h.shape
        idx = rel.clamp(min=0).reshape(b, m * 4, 1).expand(b, m * 4, d)
        has_f = has.unsqueeze(-1)
        for self_w, rel_w, norm in zip(self.self_w, self.rel_w, self.norms, strict=True):
            gathered = torch.gather(h, 1, idx).reshape(b, m, 4, d) * has_f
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
        return self._attend(query, self.k(kin), self.v(kin), mask)

    def project_keys(self, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Key and value projections [..., dim] of the key features alone (with the biases), so that keys shared
        by many queries are projected once; finish with :meth:`forward_projected`."""
        d = keys.shape[-1]
        k = fnn.linear(keys, self.k.weight[:, :d], self.k.bias)
        v = fnn.linear(keys, self.v.weight[:, :d], self.v.bias)
        return k, v

    def forward_projected(
        self, query: torch.Tensor, k_part: torch.Tensor, v_part: torch.Tensor, rel_pos: torch.Tensor, mask: torch.Tensor
    ) -> torch.Tensor:
        """As :meth:`forward` with gathered :meth:`project_keys` outputs k_part, v_part [B, N, dim]."""
        rel = rel_pos / POS_SCALE_M
        d = self.k.weight.shape[1] - 2
        k = k_part + fnn.linear(rel, self.k.weight[:, d:])
        v = v_part + fnn.linear(rel, self.v.weight[:, d:])
        return self._attend(query, k, v, mask)

    def attend_gathered(
        self,
        query: torch.Tensor,
        k_src: torch.Tensor,
        v_src: torch.Tensor,
        index: torch.Tensor,
        rel_pos: torch.Tensor,
        mask: torch.Tensor,
    ) -> torch.Tensor:
        """``forward_projected(query, k_src[index], v_src[index], rel_pos, mask)`` with the gather done here.

        ``k_src``, ``v_src`` [L, dim] are :meth:`project_keys` outputs of a key set shared by the queries and
        ``index`` [B, N] (long) picks each query's keys. Same values as :meth:`forward_projected` with fewer
        intermediate [B, N, dim] tensors (it works in place: inference only).
        """
        rel = rel_pos / POS_SCALE_M
        d = self.k.weight.shape[1] - 2
        # row 0 of the sources is the null key, so one gather gives the [B, 1 + N, dim] keys in attention order
        b, n = index.shape
        flat = torch.cat([torch.zeros_like(index[:, :1]), index + 1], dim=1).reshape(-1)
        null = self.null[0]
        k = torch.cat([null, k_src]).index_select(0, flat).view(b, n + 1, -1)
        v = torch.cat([null, v_src]).index_select(0, flat).view(b, n + 1, -1)
        k[:, 1:] += fnn.linear(rel, self.k.weight[:, d:])
        v[:, 1:] += fnn.linear(rel, self.v.weight[:, d:])
        ok = torch.cat([torch.ones_like(mask[:, :1]), mask], dim=1)
        logits = k.mul_(self.q(query).unsqueeze(1)).sum(-1) * self.scale
        logits = logits.masked_fill(~ok, float("-inf"))
        return v.mul_(torch.softmax(logits, dim=1).unsqueeze(-1)).sum(1)

    def _attend(self, query: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        k = torch.cat([self.null.expand(k.shape[0], 1, -1), k], dim=1)
        v = torch.cat([self.null.expand(v.shape[0], 1, -1), v], dim=1)
        ok = torch.cat([torch.ones_like(mask[:, :1]), mask], dim=1)
        logits = (self.q(query).unsqueeze(1) * k).sum(-1) * self.scale
        logits = logits.masked_fill(~ok, float("-inf"))
        return (torch.softmax(logits, dim=1).unsqueeze(-1) * v).sum(1)


def leader_state(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The leader of each target from its neighbours at the present frame.

    Returns ``gap`` [B] front-to-front distance (m; ``NO_LEADER_GAP_M`` without a leader), ``speed`` [B] leader
    speed along x (m/s), ``has`` [B] bool, and ``v0`` [B, 2] the target's present velocity (m/s).
    """
    nbr = batch["nbr_hist"][:, :, -1]  # [B, K, 5]
    present = batch["nbr_mask"][:, :, -1].bool()
    dx, dy = nbr[..., 0], nbr[..., 1]
    ahead = present & (dx > 0) & (dy.abs() < LEADER_LATERAL_M)
    dist = torch.where(ahead, dx, torch.full_like(dx, float("inf")))
    best = dist.argmin(dim=1)
    rows = torch.arange(dx.shape[0])
    has = ahead[rows, best]
    lead_len = batch["nbr_size"][rows, best, 0] if "nbr_size" in batch else torch.full_like(dx[:, 0], 4.7)
    own_len = batch["target_size"][:, 0] if "target_size" in batch else torch.full_like(dx[:, 0], 4.7)
    gap = dx[rows, best] + 0.5 * (lead_len - own_len)
    gap = torch.where(has, gap, torch.full_like(gap, NO_LEADER_GAP_M))
    speed = torch.where(has, nbr[rows, best, 2], torch.zeros_like(gap))
    return {"gap": gap, "speed": speed, "has": has, "v0": batch["target_hist"][:, -1, 2:4]}


def leader_features(lead: dict[str, torch.Tensor]) -> torch.Tensor:
    """[B, 3]: has leader, time headway to it (/ 10 s, clipped), closing speed (/ 10 m/s)."""
    v = lead["v0"][:, 0].clamp(min=0.5)
    hw = torch.where(lead["has"], lead["gap"] / v, torch.full_like(v, 10.0)).clamp(max=10.0) / 10.0
    closing = torch.where(lead["has"], lead["v0"][:, 0] - lead["speed"], torch.zeros_like(v)) / 10.0
    return torch.stack([lead["has"].to(v.dtype), hw, closing], dim=-1)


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
            nn.Linear(3 * c + 3, cfg.feature_dim), nn.ReLU(), nn.Linear(cfg.feature_dim, cfg.feature_dim)
        )

    def combine(
        self,
        target: torch.Tensor,
        nbr_feats: torch.Tensor,
        nbr_pos: torch.Tensor,
        nbr_ok: torch.Tensor,
        lane_feats: torch.Tensor,
        lane_pos: torch.Tensor,
        lane_ok: torch.Tensor,
        lead: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """Attention and fusion from encoded actors / lanes gathered per target -> x [B, D]."""
        map_ctx = self.actor_map(target, lane_feats, lane_pos, lane_ok)
        actor_ctx = self.actor_actor(target, nbr_feats, nbr_pos, nbr_ok)
        return self.fuse(torch.cat([target, map_ctx, actor_ctx, leader_features(lead)], dim=-1))

    def forward(self, batch: dict[str, torch.Tensor], lead: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Per-window path: batch tensors of the dataset format -> x [B, D]."""
        hist = batch["target_hist"]
        b = hist.shape[0]
        nbr = batch["nbr_hist"]
        nbr_mask = batch["nbr_mask"].bool()
        k = nbr.shape[1]
        states = torch.cat([hist.unsqueeze(1), nbr], dim=1)  # [B, 1+K, H, 5]
        masks = torch.cat([torch.ones_like(nbr_mask[:, :1]), nbr_mask], dim=1)
        feats = self.actor(actor_inputs(states, masks).reshape(b * (1 + k), 7, -1)).reshape(b, 1 + k, -1)
        lane_mask = batch["lane_mask"].bool()
        lanes = self.lanes(batch["lane_nodes"], batch["lane_rel"], lane_mask)
        lead = lead if lead is not None else leader_state(batch)
        return self.combine(
            feats[:, 0],
            feats[:, 1:],
            nbr[:, :, -1, :2],
            nbr_mask[..., -1],
            lanes,
            batch["lane_nodes"][..., :2],
            lane_mask,
            lead,
        )


def _mlp(sizes: list[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def car_following_rollout(
    v_now: torch.Tensor,
    gap_now: torch.Tensor,
    lead_speed: torch.Tensor,
    tau: torch.Tensor,
    v_desired: torch.Tensor,
    relax_s: torch.Tensor,
    steps: int,
    min_gap_m: float = 7.0,
    substep_s: float = SUBSTEP_S,
    braking_relax_s: float = 0.0,
    braking_urgency_power: float = 0.0,
) -> torch.Tensor:
    """Longitudinal positions [B, steps] (m from now, every 0.1 s) of a follower under an optimal-velocity law.

    The follower relaxes within ``relax_s`` seconds toward ``min(v_desired, gap / tau)`` (with ``gap`` the
    front-to-front distance, floored at ``min_gap_m``), the speed at which its time headway would be ``tau`` (s):
    steady following has exactly the headway of the aggressiveness latent, and a shorter ``tau`` never gives less
    progress. Slowing down, it relaxes within at most ``braking_relax_s`` seconds (0 = ``relax_s`` either way).
    The leader keeps its speed. Integrated with ``substep_s`` steps (semi-implicit in v, exact positions
    for piecewise-constant acceleration) and sampled at 0.1 s by linear interpolation. Inputs are [B]; differentiable.
    """
    horizon = steps * DT_S
    n_sub = int(round(horizon / substep_s))
    h = horizon / n_sub
    relax = relax_s.clamp(min=h)
    brake_relax = relax.clamp(max=braking_relax_s) if braking_relax_s > 0 else relax
    if not torch.is_grad_enabled() and not torch.jit.is_tracing():  # inference: the same law in numpy, faster on CPU
        arrays = (v_now, gap_now, lead_speed, tau, v_desired, relax, brake_relax)
        out = _car_following_numpy(
            *(a.detach().cpu().numpy().astype(np.float64) for a in arrays),
            steps,
            n_sub,
            h,
            min_gap_m,
            braking_urgency_power,
        )
        return torch.as_tensor(out, dtype=v_now.dtype, device=v_now.device)
    v = v_now.clamp(min=0.0)
    gap = gap_now
    x = torch.zeros_like(v_now)
    xs = [x]
    for _ in range(n_sub):
        v_opt = torch.minimum(v_desired, gap.clamp(min=min_gap_m) / tau)
        dv = v_opt - v
        braking = brake_relax
        if braking_urgency_power > 0:
            ratio = (v_opt / v.clamp(min=1e-3)).clamp(min=0.0, max=1.0)
            braking = (brake_relax * ratio**braking_urgency_power).clamp(min=h)
        acc = dv / torch.where(dv > 0, relax, braking)
        acc = torch.where(acc > 0, 3.0 * torch.tanh(acc / 3.0), 8.0 * torch.tanh(acc / 8.0))  # soft limits, m/s^2
        v_next = (v + acc * h).clamp(min=0.0)
        step = 0.5 * (v + v_next) * h
        x = x + step
        gap = gap + lead_speed * h - step
        v = v_next
        xs.append(x)
    coarse = torch.stack(xs, dim=1)  # [B, n_sub + 1] at 0, h, 2h, ...
    t = torch.arange(1, steps + 1, dtype=v_now.dtype, device=v_now.device) * DT_S / h
    lo = t.floor().long().clamp(max=n_sub - 1)
    frac = (t - lo.to(t.dtype)).view(1, -1)
    return coarse[:, lo] * (1 - frac) + coarse[:, lo + 1] * frac


def _car_following_numpy(
    v_now: np.ndarray,
    gap: np.ndarray,
    lead_speed: np.ndarray,
    tau: np.ndarray,
    v_desired: np.ndarray,
    relax: np.ndarray,
    brake_relax: np.ndarray,
    steps: int,
    n_sub: int,
    h: float,
    min_gap_m: float,
    urgency_power: float = 0.0,
) -> np.ndarray:
    """Numpy twin of :func:`car_following_rollout`'s loop (same law and integration) -> [B, steps]."""
    v = np.maximum(v_now, 0.0)
    coarse = np.zeros((len(v), n_sub + 1))  # [B, n_sub + 1] positions at 0, h, 2h, ...
    x = coarse[:, 0]
    lead_step = lead_speed * h
    for i in range(n_sub):
        v_opt = np.minimum(v_desired, np.maximum(gap, min_gap_m) / tau)
        dv = v_opt - v
        braking = brake_relax
        if urgency_power > 0:
            braking = np.maximum(brake_relax * np.clip(v_opt / np.maximum(v, 1e-3), 0.0, 1.0) ** urgency_power, h)
        acc = dv / np.where(dv > 0, relax, braking)
        limit = np.where(acc > 0, 3.0, 8.0)  # soft limits: 3 tanh(a / 3) accelerating, 8 tanh(a / 8) braking
        acc = limit * np.tanh(acc / limit)
        v_next = np.maximum(v + acc * h, 0.0)
        step = 0.5 * (v + v_next) * h
        x = x + step
        coarse[:, i + 1] = x
        gap = gap + lead_step - step
        v = v_next
    t = np.arange(1, steps + 1) * DT_S / h
    lo = np.minimum(np.floor(t).astype(np.int64), n_sub - 1)
    frac = (t - lo)[None, :]
    return coarse[:, lo] * (1 - frac) + coarse[:, lo + 1] * frac


class TAE(nn.Module):
    """The full model: feature extractor, multi-head encoder, three discriminators, decoder and mode classifier."""

    def __init__(self, cfg: TAEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.feature_dim
        self.features = FeatureExtractor(cfg)
        self.enc_trunk = _mlp([d, d, d])
        self.vanilla = cfg.variant == "vanilla"
        if self.vanilla:
            self.enc_gauss = nn.Linear(d, cfg.latent_dim)
            self.disc_gauss = _mlp([cfg.latent_dim, 64, 64, 1])
        else:
            self.enc_int = nn.Linear(d, N_INTENTIONS)
            self.enc_agg = nn.Linear(d, 1)
            self.enc_gauss = nn.Linear(d, cfg.gauss_dim)
            self.disc_int = _mlp([N_INTENTIONS, 32, 32, 1])
            self.disc_agg = _mlp([1, 32, 32, 1])
            self.disc_gauss = _mlp([cfg.gauss_dim, 64, 64, 1])
        self.dec_context = nn.Linear(d, cfg.decoder_context_dim) if cfg.decoder_context_dim else None
        h = cfg.decoder_hidden
        self.decoder_sees_u = cfg.decoder_headway_input and not self.vanilla
        fc_in = cfg.latent_dim - (0 if self.vanilla or self.decoder_sees_u else 1) + cfg.decoder_context_dim
        self.decoder = _mlp([fc_in, h, h, cfg.future_steps * 2 + 2])
        self.mode_classifier = _mlp([d + cfg.future_steps * 2 + cfg.latent_dim, 64, 1])

    def discriminators(self) -> list[nn.Module]:
        """The discriminators, one per latent group."""
        return [self.disc_gauss] if self.vanilla else [self.disc_int, self.disc_agg, self.disc_gauss]

    def encoder_heads(self) -> list[nn.Module]:
        """The encoder G (trunk and heads)."""
        heads = [self.enc_trunk, self.enc_gauss]
        return heads if self.vanilla else [*heads, self.enc_int, self.enc_agg]

    # --- encoding -------------------------------------------------------------------------------------------
    def observed_score(self, lead: dict[str, torch.Tensor]) -> torch.Tensor:
        """[B, 1] standard score of the currently observed time headway to the leader (0 without a leader)."""
        v = lead["v0"][:, 0].clamp(min=0.5)
        hw = (lead["gap"] / v).clamp(min=0.3, max=20.0)
        u = (torch.log(hw) - self.cfg.agg_mu) / self.cfg.agg_sigma
        return torch.where(lead["has"], u, torch.zeros_like(u)).unsqueeze(-1)

    def encode_features(self, x: torch.Tensor, lead: dict[str, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
        """x [B, D] -> latents: ``int_logits`` [B, 3], ``z_int`` [B, 3], ``u`` [B, 1] (standard score of ln tau),
        ``tau`` [B, 1] (s), ``z_gauss`` [B, G]. The vanilla variant has only ``z_gauss`` [B, 10].

        With the leader state ``lead``, the aggressiveness head predicts a correction to the standard score of the
        observed headway (a prior of domain knowledge: a driver's headway is close to what it is seen keeping)."""
        h = fnn.relu(self.enc_trunk(x))
        if self.vanilla:
            return {"z_gauss": self.enc_gauss(h)}
        logits = self.enc_int(h)
        u = self.enc_agg(h)
        if lead is not None:
            u = u + self.observed_score(lead)
        return {
            "int_logits": logits,
            "z_int": torch.softmax(logits, dim=-1),
            "u": u,
            "tau": self.headway_from_score(u),
            "z_gauss": self.enc_gauss(h),
        }

    def headway_from_score(self, u: torch.Tensor) -> torch.Tensor:
        """Time headway tau (s) from the standard score u of ln tau."""
        return torch.exp(self.cfg.agg_mu + self.cfg.agg_sigma * u)

    def decode(
        self,
        latents: dict[str, torch.Tensor],
        x: torch.Tensor,
        lead: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """Latents (``z_int`` [B, 3], ``u`` [B, 1], ``z_gauss`` [B, G]), context x [B, D] and the leader state (see
        :func:`leader_state`) -> future positions [B, F, 2] (m, relative to the present position)."""
        return self.decode_with_speed(latents, x, lead)[0]

    def decode_with_speed(
        self,
        latents: dict[str, torch.Tensor],
        x: torch.Tensor,
        lead: dict[str, torch.Tensor],
        v_desired: torch.Tensor | None = None,
        terms=None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`decode`, also returning the desired speed [B] (m/s) of the car-following rollout.

        ``v_desired`` [B] (m/s), if given, replaces the decoded desired speed where it is not NaN (closed loop
        keeps a driver's desired speed for the episode; the decoded one is relative to the present speed). The
        vanilla variant has no rollout and returns its present speed. ``terms``: a callable computing
        :meth:`decoder_terms` (e.g. a traced one; default the method itself).
        """
        cfg = self.cfg
        v0 = lead["v0"]
        if self.vanilla:
            parts = [latents["z_gauss"]]
            if self.dec_context is not None:
                parts.append(self.dec_context(x))
            raw = self.decoder(torch.cat(parts, dim=-1))
            res = raw[:, : cfg.future_steps * 2].reshape(-1, cfg.future_steps, 2) * (POS_SCALE_M / 10.0)
            t = torch.arange(1, cfg.future_steps + 1, dtype=raw.dtype, device=raw.device) * DT_S
            return v0.unsqueeze(1) * t.view(1, -1, 1) + res, v0[:, 0]
        terms = terms or self.decoder_terms
        res, tau, v_desired, relax, lat = terms(latents["z_int"], latents["u"], latents["z_gauss"], x, v0, v_desired)
        long = car_following_rollout(
            v0[:, 0],
            lead["gap"],
            lead["speed"],
            tau,
            v_desired,
            relax,
            cfg.future_steps,
            braking_relax_s=cfg.braking_relax_s,
            braking_urgency_power=cfg.braking_urgency_power,
        )
        return torch.stack([long, lat], dim=-1) + res, v_desired

    def decoder_terms(
        self,
        z_int: torch.Tensor,
        u: torch.Tensor,
        z_gauss: torch.Tensor,
        x: torch.Tensor,
        v0: torch.Tensor,
        v_desired: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, ...]:
        """The fully-connected part of :meth:`decode_with_speed` (TAE variant), everything but the car-following
        rollout: residual [B, F, 2] (m), tau [B] (s), desired speed [B] (m/s), relaxation time [B] (s) and the
        lateral base motion [B, F] (m), from the latents, x [B, D] and the present velocity v0 [B, 2] (m/s)."""
        cfg = self.cfg
        parts = [z_int, z_gauss]
        if self.dec_context is not None:
            parts.append(self.dec_context(x))
        if self.decoder_sees_u:
            parts.append(u)
        raw = self.decoder(torch.cat(parts, dim=-1))
        res = raw[:, : cfg.future_steps * 2].reshape(-1, cfg.future_steps, 2) * (POS_SCALE_M / 10.0)
        t = torch.arange(1, cfg.future_steps + 1, dtype=raw.dtype, device=raw.device) * DT_S
        tau = self.headway_from_score(u)[:, 0]
        decoded = v0[:, 0] + cfg.desired_speed_margin + 5.0 * torch.tanh(raw[:, -2])
        v_desired = decoded if v_desired is None else torch.where(torch.isnan(v_desired), decoded, v_desired)
        relax = 0.5 + 4.5 * torch.sigmoid(raw[:, -1])
        lat = v0[:, 1:2] * t.view(1, -1)
        return res, tau, v_desired, relax, lat

    def forward(self, batch: dict[str, torch.Tensor], decode: bool = True) -> dict[str, torch.Tensor]:
        """Encode and reconstruct: the latents plus ``x`` [B, D], ``lead`` (leader state) and, if ``decode``,
        ``traj`` [B, F, 2] (m)."""
        lead = leader_state(batch)
        x = self.features(batch, lead)
        z = self.encode_features(x, lead)
        z["x"] = x
        z["lead"] = lead
        if decode:
            z["traj"] = self.decode(z, x, lead)
        return z

    def mode_scores(self, x: torch.Tensor, trajs: torch.Tensor, latents: torch.Tensor) -> torch.Tensor:
        """Classifier logits of candidate trajectories: x [B, D], trajs [B, K, F, 2], latents [B, K, L] -> [B, K]."""
        b, k = trajs.shape[:2]
        inp = torch.cat([x.unsqueeze(1).expand(b, k, -1), trajs.reshape(b, k, -1) / POS_SCALE_M, latents], dim=-1)
        return self.mode_classifier(inp).squeeze(-1)


@torch.no_grad()
def encode_lane_graph(model: TAE, lane_nodes: torch.Tensor, lane_rel: torch.Tensor) -> torch.Tensor:
    """Lane-segment features [L, D] of a scene's lane graph (static: compute once per road and reuse)."""
    ones = torch.ones(1, lane_nodes.shape[0], dtype=torch.bool)
    return model.features.lanes(lane_nodes.unsqueeze(0), lane_rel.unsqueeze(0), ones)[0]


def _rows(src: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``src[index]`` for a 2-D ``src`` [L, D] and an index tensor [...] (by index_select: faster than indexing)."""
    return src.index_select(0, index.reshape(-1)).view(*index.shape, src.shape[1])


@torch.no_grad()
def scene_context(
    model: TAE,
    states: torch.Tensor,
    mask: torch.Tensor,
    sizes: torch.Tensor,
    lane_nodes: torch.Tensor,
    lane_rel: torch.Tensor,
    targets: torch.Tensor,
    max_neighbours: int = 8,
    max_lane_nodes: int = 64,
    neighbour_radius_m: float = 80.0,
    lane_radius_m: float = 60.0,
    lane_feats: torch.Tensor | None = None,
    lane_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    lane_select: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Context features of many agents of ONE scene in a single batched pass (the closed-loop path).

    Every vehicle's history is encoded once and the scene's lane graph once; each target then gathers its nearest
    neighbours and lane segments, as the per-window path does with its cropped inputs.

    Args:
        states: [V, H, 5] world-frame x, y (m), vx, vy (m/s), heading (rad) of all vehicles over the history.
        mask: [V, H] bool, observed frames.
        sizes: [V, 2] length, width (m).
        lane_nodes: [L, 5] world-frame lane segments (x, y, dir_x, dir_y, width); lane_rel: [L, 4] relations.
        targets: [B] long, the vehicles to encode.
        lane_feats: [L, D] output of :func:`encode_lane_graph` for these lane nodes, if already computed.
        lane_kv: the actor-map attention's ``project_keys(lane_feats)`` for these nodes, if already computed.
        lane_select: each target's lane nodes, if already chosen: indices [B, M] and validity [B, M] (the nodes
            within ``lane_radius_m``, at most ``max_lane_nodes``; their order does not matter to the attention).

    Returns:
        x [B, D] and the leader state of each target (see :func:`leader_state`).
    """
    f = model.features
    actor = f.actor(actor_inputs(states, mask))  # [V, C]
    lanes = lane_feats if lane_feats is not None else encode_lane_graph(model, lane_nodes, lane_rel)  # [L, D]
    pos = states[:, -1, :2]
    present = mask[:, -1]
    tpos = pos[targets]  # [B, 2]
    d = torch.cdist(tpos, pos)
    d = d.masked_fill(~present.unsqueeze(0), float("inf"))
    d[torch.arange(len(targets)), targets] = float("inf")
    d = d.masked_fill(d > neighbour_radius_m, float("inf"))
    k = min(max_neighbours, pos.shape[0])
    nd, nidx = torch.topk(d, k, dim=1, largest=False)
    nbr_ok = torch.isfinite(nd)
    nbr_rel = _rows(states[:, -1], nidx) - torch.cat([tpos, torch.zeros(len(targets), 3)], dim=1).unsqueeze(
        1
    )  # [B, K, 5]
    if lane_select is not None:
        lidx, lane_ok = lane_select
    else:
        dl = torch.cdist(tpos, lane_nodes[:, :2])
        dl = dl.masked_fill(dl > lane_radius_m, float("inf"))
        m = min(max_lane_nodes, lane_nodes.shape[0])
        ld, lidx = torch.topk(dl, m, dim=1, largest=False)
        lane_ok = torch.isfinite(ld)
    lead = leader_state(
        {
            "nbr_hist": nbr_rel.unsqueeze(2),
            "nbr_mask": nbr_ok.unsqueeze(2),
            "nbr_size": _rows(sizes, nidx),
            "target_size": sizes[targets],
            "target_hist": states[targets, -1:, :],
        }
    )
    # keys shared by many targets are projected once per vehicle / lane node, then gathered
    if lane_kv is None:
        lane_kv = f.actor_map.project_keys(lanes)
    actor_kv = f.actor_actor.project_keys(actor)
    target = actor[targets]
    lane_rel = _rows(lane_nodes[:, :2], lidx) - tpos.unsqueeze(1)
    map_ctx = f.actor_map.attend_gathered(target, lane_kv[0], lane_kv[1], lidx, lane_rel, lane_ok)
    actor_ctx = f.actor_actor.attend_gathered(target, actor_kv[0], actor_kv[1], nidx, nbr_rel[..., :2], nbr_ok)
    x = f.fuse(torch.cat([target, map_ctx, actor_ctx, leader_features(lead)], dim=-1))
    return x, lead
