"""TAE's feature extractor F: the context feature x of each target agent from its history, neighbours and lanes.

A 1-D dilated CNN over each actor's history (:class:`ActorNet`), a lane-graph encoder (:class:`LaneGraphNet`),
actor-map and actor-actor attention (:class:`Attention`) and the leader's gap and closing speed
(:func:`leader_state`, :func:`leader_features`) and, as an option, the target's lateral kinematics relative to its
nearest lane segment (:func:`lane_kinematics`), fused by :class:`FeatureExtractor` into x [B, feature_dim].

Sign convention (:mod:`generators.tracks`): the world ``y`` grows to the right of the direction of travel, so
"left" of a lane direction ``(dir_x, dir_y)`` is ``(dir_y, -dir_x)``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from torch import nn
from torch.nn import functional as fnn

if TYPE_CHECKING:
    from generators.tae import TAEConfig

POS_SCALE_M = 50.0
SPEED_SCALE_MPS = 30.0
#: A neighbour counts as the leader if it is ahead and within this lateral distance (m) at the present frame.
LEADER_LATERAL_M = 1.8
NO_LEADER_GAP_M = 1000.0
#: History span (s) of the mean lateral velocity in :func:`lane_kinematics`; 10 frames at 10 Hz.
LATERAL_WINDOW_S = 1.0
#: Number of lane-kinematics features (:func:`lane_kinematics`).
LANE_KINEMATICS_DIM = 3


def nearest_lane_segment(
    point: torch.Tensor, lane_nodes: torch.Tensor, lane_ok: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Index [B] of the lane segment nearest each ``point`` [B, 2] among ``lane_nodes`` [B, M, 5] (x, y, dir_x,
    dir_y, width in the points' frame; ``lane_ok`` [B, M] bool), its unit direction [B, 2] and leftward unit
    normal [B, 2]."""
    dist = (lane_nodes[..., :2] - point.unsqueeze(1)).norm(dim=-1).masked_fill(~lane_ok, float("inf"))
    nearest = dist.argmin(dim=1)
    node = lane_nodes[torch.arange(lane_nodes.shape[0]), nearest]
    direction = node[:, 2:4] / node[:, 2:4].norm(dim=-1, keepdim=True).clamp(min=1e-6)
    left = torch.stack([direction[:, 1], -direction[:, 0]], dim=-1)
    return nearest, direction, left


def lane_kinematics(
    hist: torch.Tensor, mask: torch.Tensor, lane_nodes: torch.Tensor, lane_ok: torch.Tensor
) -> torch.Tensor:
    """[B, 3] lateral kinematics of each target relative to its nearest lane segment at the present frame: the
    leftward offset from the segment's centre line / the lane width (clipped to +-1), the mean leftward velocity
    over the last ``LATERAL_WINDOW_S`` (m/s; the present velocity where that frame was not observed) and the
    present leftward velocity (m/s), both clipped to +-3 m/s. What precedes a lane change: a drift toward the line.

    Args:
        hist: [B, H, 5] x, y (m), vx, vy (m/s), heading; mask: [B, H] bool observed frames.
        lane_nodes: [B, M, 5] lane segments in the same frame as ``hist``; lane_ok: [B, M] bool.
    """
    present = hist[:, -1, :2]
    nearest, _, left = nearest_lane_segment(present, lane_nodes, lane_ok)
    node = lane_nodes[torch.arange(lane_nodes.shape[0]), nearest]
    offset = ((present - node[:, :2]) * left).sum(-1) / node[:, 4].clamp(min=1.0)
    steps = int(round(LATERAL_WINDOW_S / 0.1))
    v_now = (hist[:, -1, 2:4] * left).sum(-1)
    v_mean = ((present - hist[:, -1 - steps, :2]) * left).sum(-1) / LATERAL_WINDOW_S
    v_mean = torch.where(mask[:, -1 - steps].bool(), v_mean, v_now)
    return torch.stack([offset.clamp(-1.0, 1.0), v_mean.clamp(-3.0, 3.0), v_now.clamp(-3.0, 3.0)], dim=-1)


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
        self.sees_lane_kinematics = cfg.lane_kinematics_input
        extra = LANE_KINEMATICS_DIM if self.sees_lane_kinematics else 0
        self.fuse = nn.Sequential(
            nn.Linear(3 * c + 3 + extra, cfg.feature_dim), nn.ReLU(), nn.Linear(cfg.feature_dim, cfg.feature_dim)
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
        lane_kin: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Attention and fusion from encoded actors / lanes gathered per target (and, with the option, the
        :func:`lane_kinematics` [B, 3]) -> x [B, D]."""
        map_ctx = self.actor_map(target, lane_feats, lane_pos, lane_ok)
        actor_ctx = self.actor_actor(target, nbr_feats, nbr_pos, nbr_ok)
        return self.fuse_features(target, map_ctx, actor_ctx, lead, lane_kin)

    def fuse_features(
        self,
        target: torch.Tensor,
        map_ctx: torch.Tensor,
        actor_ctx: torch.Tensor,
        lead: dict[str, torch.Tensor],
        lane_kin: torch.Tensor | None,
    ) -> torch.Tensor:
        """The fusion layers over the target's features, both attention contexts, the leader features and (with
        the option) the lane kinematics -> x [B, D]."""
        parts = [target, map_ctx, actor_ctx, leader_features(lead)]
        if self.sees_lane_kinematics:
            if lane_kin is None:
                raise ValueError("this model's context feature reads the lane kinematics; pass lane_kin [B, 3]")
            parts.append(lane_kin)
        return self.fuse(torch.cat(parts, dim=-1))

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
        lane_kin = None
        if self.sees_lane_kinematics:
            observed = torch.ones_like(hist[..., 0], dtype=torch.bool)  # a window's target is seen all along
            lane_kin = lane_kinematics(hist, observed, batch["lane_nodes"], lane_mask)
        return self.combine(
            feats[:, 0],
            feats[:, 1:],
            nbr[:, :, -1, :2],
            nbr_mask[..., -1],
            lanes,
            batch["lane_nodes"][..., :2],
            lane_mask,
            lead,
            lane_kin,
        )


#: Window tensors TAE reads (the rest of a window is labels and bookkeeping).
MODEL_KEYS = ("target_hist", "target_size", "nbr_hist", "nbr_mask", "nbr_size", "lane_nodes", "lane_rel", "lane_mask")


def model_inputs(batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The tensors the model reads, in float32 / bool."""
    out = {k: batch[k] for k in MODEL_KEYS}
    out["nbr_mask"] = out["nbr_mask"].bool()
    out["lane_mask"] = out["lane_mask"].bool()
    return out
