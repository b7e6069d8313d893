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
- **Refiner** (optional, :attr:`TAEConfig.refiner`): a second stage that corrects the plan from x, the intention
  and remaining latents and the plan at the window's own encoded score, the same correction whatever score the
  caller commands.
- **Mode classifier**: scores the behavior-conditioned candidate trajectories for multi-modal prediction.

``variant="vanilla"`` is the baseline adversarial autoencoder: the same feature extractor and decoder layers, a
single 10-d Gaussian latent, no semi-supervision and no car-following layer.

The user's aggressiveness score is -u (higher = more aggressive, in prior-sigma units).
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as fnn

from generators.car_following import DT_S, car_following_rollout
from generators.tae_config import N_INTENTIONS, TAEConfig
from generators.tae_features import (
    POS_SCALE_M,
    FeatureExtractor,
    actor_inputs,
    lane_kinematics,
    leader_state,
)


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
        self.vanilla = cfg.variant == "vanilla"
        if self.vanilla:
            self.enc_gauss = nn.Linear(d, cfg.latent_dim)
            self.disc_gauss = _mlp([cfg.latent_dim, 64, 64, 1])
        else:
            self.enc_int = nn.Linear(d + (1 if cfg.intention_headway_input else 0), N_INTENTIONS)
            self.enc_agg = nn.Linear(d, 1)
            self.enc_gauss = nn.Linear(d, cfg.gauss_dim)
            self.disc_int = _mlp([N_INTENTIONS, 32, 32, 1])
            self.disc_agg = _mlp([1, 32, 32, 1])
            self.disc_gauss = _mlp([cfg.gauss_dim, 64, 64, 1])
        self.dec_context = nn.Linear(d, cfg.decoder_context_dim) if cfg.decoder_context_dim else None
        h = cfg.decoder_hidden
        self.decoder_sees_u = cfg.decoder_headway_input and not self.vanilla
        self.intention_sees_u = cfg.intention_headway_input and not self.vanilla
        fc_in = cfg.latent_dim - (0 if self.vanilla or self.decoder_sees_u else 1) + cfg.decoder_context_dim
        self.decoder = _mlp([fc_in, h, h, cfg.future_steps * 2 + 2])
        self.mode_classifier = _mlp([d + cfg.future_steps * 2 + cfg.latent_dim, 64, 1])
        ref_in = (cfg.latent_dim if self.vanilla else N_INTENTIONS + cfg.gauss_dim) + d + cfg.future_steps * 2
        self.refiner = _mlp([ref_in, h, h, cfg.future_steps * 2]) if cfg.refiner else None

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
        # without the score's input, the intention head runs before the score's: the order of gradient
        # accumulation into h is pinned
        logits = None if self.intention_sees_u else self.enc_int(h)
        u = self.enc_agg(h)
        if lead is not None:
            u = u + self.observed_score(lead)
        if logits is None:  # the score is an input of the intention head, not a target of its loss
            logits = self.intention_head(h, u.detach())
        return {
            "int_logits": logits,
            "z_int": torch.softmax(logits, dim=-1),
            "u": u,
            "tau": self.headway_from_score(u),
            "z_gauss": self.enc_gauss(h),
        }

    def intention_head(self, h: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Intention logits [B, 3] (keep, left, right) from the encoder trunk's output h [B, D] and the
        aggressiveness score u [B, 1] (the encoded one, or one a caller commands); u is read only with
        ``intention_headway_input`` (one linear layer over ``[h, u]``)."""
        if self.intention_sees_u:
            return self.enc_int(torch.cat([h, u], dim=-1))
        return self.enc_int(h)

    def intention_logits(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Intention logits [B, 3] of context features x [B, D] at the aggressiveness score u [B, 1]."""
        return self.intention_head(fnn.relu(self.enc_trunk(x)), u)

    def headway_from_score(self, u: torch.Tensor) -> torch.Tensor:
        """Time headway tau (s) from the standard score u of ln tau."""
        return torch.exp(self.cfg.agg_mu + self.cfg.agg_sigma * u)

    def decode(
        self,
        latents: dict[str, torch.Tensor],
        x: torch.Tensor,
        lead: dict[str, torch.Tensor],
        rollout: str = "torch",
    ) -> torch.Tensor:
        """Latents (``z_int`` [B, 3], ``u`` [B, 1], ``z_gauss`` [B, G]), context x [B, D] and the leader state (see
        :func:`leader_state`) -> future positions [B, F, 2] (m, relative to the present position).

        ``rollout``: the car-following rollout's implementation, ``"torch"`` (differentiable: training) or
        ``"numba"`` (the float64 inference kernel); see :func:`generators.car_following.car_following_rollout`."""
        return self.decode_with_speed(latents, x, lead, rollout=rollout)[0]

    def decode_with_speed(
        self,
        latents: dict[str, torch.Tensor],
        x: torch.Tensor,
        lead: dict[str, torch.Tensor],
        v_desired: torch.Tensor | None = None,
        terms=None,
        rollout: str = "torch",
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`decode`, also returning the desired speed [B] (m/s) of the car-following rollout.

        ``v_desired`` [B] (m/s), if given, replaces the decoded desired speed where it is not NaN (closed loop
        keeps a driver's desired speed for the episode; the decoded one is relative to the present speed). The
        vanilla variant has no rollout and returns its present speed. ``terms``: a callable computing
        :meth:`decoder_terms` (e.g. a traced one; default the method itself). ``rollout``: as in :meth:`decode`.
        """
        plan, speed = self._first_stage(latents, x, lead, v_desired, terms, rollout)
        if self.refiner is None:
            return plan, speed
        reference = plan
        if not self.vanilla:  # the first stage at the encoded score, for the rows decoded with another one
            u_own = self.encode_features(x, lead)["u"]
            rows = (u_own != latents["u"]).any(-1).nonzero()[:, 0]
            if rows.numel():
                sub = {k: latents[k][rows] for k in ("z_int", "z_gauss")}
                sub["u"] = u_own[rows]
                given = None if v_desired is None else v_desired[rows]
                lead_rows = {k: v[rows] for k, v in lead.items()}
                again = self._first_stage(sub, x[rows], lead_rows, given, terms, rollout)[0]
                reference = plan.index_put((rows,), again)
        return plan + self.refinement(latents, x, lead, reference), speed

    def _first_stage(self, latents, x, lead, v_desired, terms, rollout) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`decode_with_speed` without the refiner."""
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
            velocity_difference=cfg.velocity_difference,
            relax_headway_ratio=cfg.relax_headway_ratio,
            approach_speed_mps=cfg.approach_speed_mps,
            cut_in_braking_mps2=cfg.cut_in_braking_mps2,
            kinematic_sampling=cfg.kinematic_sampling,
            rollout=rollout,
        )
        return torch.stack([long, lat], dim=-1) + res, v_desired

    def refinement(
        self, latents: dict[str, torch.Tensor], x: torch.Tensor, lead: dict[str, torch.Tensor], reference: torch.Tensor
    ) -> torch.Tensor:
        """The refiner's correction [B, F, 2] (m) from the latents (``z_int`` [B, 3] and ``z_gauss``; not the
        score), the context x [B, D] and the first stage's ``reference`` plan [B, F, 2] (m) at the window's encoded
        score, read relative to constant velocity (:attr:`TAEConfig.refiner`)."""
        cfg = self.cfg
        t = torch.arange(1, cfg.future_steps + 1, dtype=x.dtype, device=x.device) * DT_S
        rel = (reference - lead["v0"].unsqueeze(1) * t.view(1, -1, 1)) * (10.0 / POS_SCALE_M)
        parts = [latents["z_gauss"], x, rel.reshape(rel.shape[0], -1)]
        if not self.vanilla:
            parts.insert(0, latents["z_int"])
        out = self.refiner(torch.cat(parts, dim=-1))
        return out.reshape(-1, cfg.future_steps, 2) * (POS_SCALE_M / 10.0)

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

    def forward(
        self, batch: dict[str, torch.Tensor], decode: bool = True, rollout: str = "torch"
    ) -> dict[str, torch.Tensor]:
        """Encode and reconstruct: the latents plus ``x`` [B, D], ``lead`` (leader state) and, if ``decode``,
        ``traj`` [B, F, 2] (m; ``rollout`` as in :meth:`decode`)."""
        lead = leader_state(batch)
        x = self.features(batch, lead)
        z = self.encode_features(x, lead)
        z["x"] = x
        z["lead"] = lead
        if decode:
            z["traj"] = self.decode(z, x, lead, rollout=rollout)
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
    lane_kin = None
    if f.sees_lane_kinematics:
        lane_kin = lane_kinematics(states[targets], mask[targets], _rows(lane_nodes, lidx), lane_ok)
    x = f.fuse_features(target, map_ctx, actor_ctx, lead, lane_kin)
    return x, lead
