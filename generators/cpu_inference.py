"""Inference-only CPU twin of TAE's closed-loop path, for the environment's replans.

:class:`CpuTAE` holds the weights of a trained :class:`generators.tae.TAE` (variant ``"tae"``) as float32 arrays
and computes what :func:`generators.tae.scene_context`, :meth:`TAE.encode_features` and
:meth:`TAE.decode_with_speed` compute in eval mode, for many agents of one scene at once; its outputs equal
torch's to float32 rounding (tested). The network's tensors are small (tens of agents, 32 to 128 channels), so
torch spends most of a replan dispatching operators and writing intermediate tensors. Here the matrix products go
to BLAS through numpy, and everything between them (the history features, each convolution's im2col, group norm
and ReLU, the neighbour search, both attentions, the car-following rollout) runs as a few loops compiled by numba
that read and write each value once (:mod:`generators.cpu_kernels`).
"""

from __future__ import annotations

import numpy as np
import torch

from generators.car_following import DT_S, SUBSTEP_S
from generators.cpu_kernels import crop_and_windows, decode_plans, encode_scene, history_cnn, lane_windows
from generators.tae import TAE
from generators.tae_features import POS_SCALE_M, lane_kinematics

#: Kernels of :mod:`generators.cpu_kernels` that callers import from here.
__all__ = ["CpuTAE", "crop_and_windows", "lane_windows"]


def _np(t: torch.Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().cpu().numpy().astype(np.float32))


# --- the model ------------------------------------------------------------------------------------------------
def _fold(*mats: np.ndarray) -> np.ndarray:
    """The product of weight matrices, computed in float64 and stored as float32."""
    out = mats[0].astype(np.float64)
    for m in mats[1:]:
        out = out @ m.astype(np.float64)
    return np.ascontiguousarray(out.astype(np.float32))


class CpuTAE:
    """A trained TAE's closed-loop inference on the CPU (float32 weights; no autograd, no torch operators).

    Args:
        model: a :class:`generators.tae.TAE` of the ``"tae"`` variant (its weights are copied; later changes to
            the module are not seen).
    """

    def __init__(self, model: TAE) -> None:
        if model.vanilla:
            raise ValueError("CpuTAE needs a TAE with behavior latents, got the vanilla variant")
        cfg = model.cfg
        self.cfg = cfg
        f = model.features
        act = f.actor
        if [int(cv.dilation[0]) for cv in act.convs] != [1, 2, 4] or [int(cv.kernel_size[0]) for cv in act.convs] != [
            3
        ] * 3:
            raise ValueError(
                "CpuTAE supports the history CNN of generators.tae_features.ActorNet (kernel 3, dilations 1, 2, 4)"
            )
        # im2col weights [(tap, in) + 1, out]: rows tap by tap, then the bias (the buffers' last column is ones)
        self._convs = tuple(
            np.ascontiguousarray(
                np.concatenate([_np(cv.weight).transpose(2, 1, 0).reshape(-1, cv.weight.shape[0]), _np(cv.bias)[None]])
            )
            for cv in act.convs
        )
        self._conv_vecs = (tuple(_np(nm.weight) for nm in act.norms), tuple(_np(nm.bias) for nm in act.norms))
        self._actor_out = (_np(act.out.weight).T.copy(), _np(act.out.bias))
        am, aa = f.actor_map, f.actor_actor
        c = cfg.actor_channels
        lane_dim = am.k.weight.shape[1] - 2
        self._lane_proj = (
            _np(am.k.weight[:, :lane_dim]).T,
            _np(am.k.bias),
            _np(am.v.weight[:, :lane_dim]).T,
            _np(am.v.bias),
        )
        self.att = np.ascontiguousarray(
            np.concatenate(
                [
                    _np(am.k.weight[:, lane_dim:]).T,  # 0-1
                    _np(am.v.weight[:, lane_dim:]).T,  # 2-3
                    _np(am.null[0]),  # 4
                    _np(aa.k.weight[:, c:]).T,  # 5-6
                    _np(aa.v.weight[:, c:]).T,  # 7-8
                    _np(aa.null[0]),  # 9
                ]
            )
        )
        # 0: every vehicle's actor-actor query (scaled), key, value and actor-map query (scaled)
        proj_w = np.concatenate(
            [_np(aa.q.weight).T * np.float32(aa.scale), _np(aa.k.weight[:, :c]).T, _np(aa.v.weight[:, :c]).T,
             _np(am.q.weight).T * np.float32(am.scale)], axis=1)  # fmt: skip
        proj_b = np.concatenate(
            [
                _np(aa.q.bias) * np.float32(aa.scale),
                _np(aa.k.bias),
                _np(aa.v.bias),
                _np(am.q.bias) * np.float32(am.scale),
            ]
        )
        # 1: the fusion layer's first linear; 2: its second folded into the trunk's first and the decoder context
        f1, f2 = f.fuse[0], f.fuse[2]
        t1, t2 = model.enc_trunk[0], model.enc_trunk[2]
        dec = [model.decoder[0], model.decoder[2], model.decoder[4]]
        w1 = _np(dec[0].weight).T  # rows: z_int (3), z_gauss (G), context (C), score u (1, if the decoder sees it)
        # the score's row is added in decode_plans (zeros for a decoder that does not see it)
        w_u = w1[-1] if model.decoder_sees_u else np.zeros(w1.shape[1], np.float32)
        g = cfg.gauss_dim
        f2w, f2b = _np(f2.weight).T, _np(f2.bias)
        t1w = _np(t1.weight).T
        x_w, x_b = [_fold(f2w, t1w)], [_fold(f2b[None], t1w)[0] + _np(t1.bias)]
        w_ctx = np.zeros((0, w1.shape[1]), np.float32)
        if model.dec_context is not None:  # 2: the context projection, 6: its rows of the decoder's first layer
            wc, bc = _np(model.dec_context.weight).T, _np(model.dec_context.bias)
            x_w.append(_fold(f2w, wc))
            x_b.append(_fold(f2b[None], wc)[0] + bc)
            w_ctx = w1[3 + g : 3 + g + cfg.decoder_context_dim]
        #: the refiner (TAEConfig.refiner): its first layer's rows of z_int, z_gauss and the reference plan, with
        #: its bias, then its second and third layers; its rows of x are folded into mats[2]'s last columns
        self._refiner = None
        if model.refiner is not None:
            r1, r2, r3 = model.refiner[0], model.refiner[2], model.refiner[4]
            rw = _np(r1.weight).T  # rows: z_int (3), z_gauss (G), x (D), reference plan (2F)
            d = cfg.feature_dim
            x_w.append(_fold(f2w, rw[3 + g : 3 + g + d]))
            x_b.append(_fold(f2b[None], rw[3 + g : 3 + g + d])[0])
            self._refiner = tuple(
                np.ascontiguousarray(a)
                for a in (rw[:3], rw[3 : 3 + g], rw[3 + g + d :], _np(r1.bias), _np(r2.weight).T, _np(r2.bias),
                          _np(r3.weight).T, _np(r3.bias))
            )  # fmt: skip
        heads = (model.enc_int, model.enc_agg, model.enc_gauss)
        width = model.enc_trunk[2].weight.shape[0]
        int_w = _np(model.enc_int.weight).T  # [D (+ 1 for the score u), 3]
        #: the intention head's row of the score u (added in encode_scene; None when the head does not see u)
        self._int_u = np.ascontiguousarray(int_w[width]) if model.intention_sees_u else None
        #: the dense layers' weights and biases: 0 projections, 1 fusion, 2 folded trunk and context, 3 trunk,
        #: 4 heads (intention 3, aggressiveness 1, gaussian G), 5 z_gauss's rows of the decoder's first layer (with
        #: its bias), 6 the context's rows (no bias)
        self.mats = tuple(
            np.ascontiguousarray(m)
            for m in (
                proj_w,
                _np(f1.weight).T,
                np.concatenate(x_w, 1),
                _np(t2.weight).T,
                np.concatenate([int_w[:width], *(_np(h.weight).T for h in heads[1:])], 1),
                w1[3 : 3 + g],
                w_ctx,
            )
        )
        self.vecs = tuple(
            np.ascontiguousarray(v)
            for v in (
                proj_b,
                _np(f1.bias),
                np.concatenate(x_b),
                _np(t2.bias),
                np.concatenate([_np(h.bias) for h in heads]),
                _np(dec[0].bias),
                np.zeros(w1.shape[1], np.float32),
            )
        )
        self._dec = (
            np.ascontiguousarray(w1[:3]),
            np.ascontiguousarray(w_u),
            _np(dec[1].weight).T.copy(),
            _np(dec[1].bias),
            _np(dec[2].weight).T.copy(),
            _np(dec[2].bias),
        )
        self.mu, self.sigma = float(cfg.agg_mu), float(cfg.agg_sigma)
        self.n_sub = int(round(cfg.future_steps * DT_S / SUBSTEP_S))
        self.speed_margin = float(cfg.desired_speed_margin)
        self.braking_relax = float(cfg.braking_relax_s)
        self.urgency_power = float(cfg.braking_urgency_power)
        self.velocity_difference = bool(cfg.velocity_difference)
        self.relax_ratio = float(cfg.relax_headway_ratio)
        self.approach_speed = float(cfg.approach_speed_mps)
        self.cut_in_braking = float(cfg.cut_in_braking_mps2)
        self.kinematic_sampling = bool(cfg.kinematic_sampling)
        self._buffers: dict[tuple[int, int], tuple[np.ndarray, ...]] = {}

    def _cnn(self, v: int, h: int) -> tuple:
        """The history CNN's arrays with im2col buffers [V, H, 3 * C_in + 1] for V histories of H frames: zeros
        (the padding, never written) with a last column of ones (the bias); reused across calls of one shape."""
        key = (v, h)
        if key not in self._buffers:
            if len(self._buffers) >= 16:
                self._buffers.pop(next(iter(self._buffers)))
            bufs = tuple(np.zeros((v, h, w.shape[0]), dtype=np.float32) for w in self._convs)
            for buf in bufs:
                buf[..., -1] = 1.0
            self._buffers[key] = bufs
        return (self._convs, *self._conv_vecs, *self._buffers[key], *self._actor_out)

    def actor_features(self, states: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """The history CNN over every vehicle: states [V, H, 5] (float32), mask [V, H] bool -> [V, C]."""
        states = np.ascontiguousarray(states, dtype=np.float32)
        mask = np.ascontiguousarray(mask, dtype=np.bool_)
        return history_cnn(states, mask, *self._cnn(*mask.shape))

    def lane_keys(self, lane_feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actor-map keys and values, each [L, D], of a road's lane-segment features [L, lane_dim] (static:
        compute once per road)."""
        wk, bk, wv, bv = self._lane_proj
        feats = np.asarray(lane_feats, dtype=np.float32)
        return np.ascontiguousarray(feats @ wk + bk), np.ascontiguousarray(feats @ wv + bv)

    def encode(
        self,
        states: np.ndarray,
        mask: np.ndarray,
        sizes: np.ndarray,
        targets: np.ndarray,
        lane_xy: np.ndarray,
        lane_kv: tuple[np.ndarray, np.ndarray],
        lane_idx: np.ndarray,
        lane_ok: np.ndarray,
        max_neighbours: int = 8,
        neighbour_radius_m: float = 80.0,
        lane_nodes: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """Context and latents of ``targets`` of one scene (as :func:`generators.tae.scene_context` followed by
        :meth:`TAE.encode_features`).

        Args:
            states: [V, H, 5] world-frame x, y (m), vx, vy (m/s), heading (rad); mask [V, H] bool; sizes [V, 2]
                length, width (m); targets [B] int rows.
            lane_xy: [L, 2] lane-segment positions (m); lane_kv: :meth:`lane_keys` of those segments;
            lane_idx, lane_ok: [B, M] each target's segments (indices into lane_xy) and their validity.
            lane_nodes: [L, 5] the same segments with direction and width (x, y, dir_x, dir_y, width); needed by a
                model whose context feature reads the lane kinematics (``TAEConfig.lane_kinematics_input``).

        Returns:
            The leader state ``lead`` [B, 5] (gap m, speed m/s, has, present vx, vy m/s) also as ``gap``,
            ``speed``, ``has`` (bool) and ``v0`` [B, 2]; the latents ``int_logits`` [B, 3], ``z_int`` [B, 3],
            ``u`` [B] (standard score of ln tau), ``z_gauss`` [B, G]; ``int_base`` [B, 3], the intention head on
            the encoder trunk alone (without the score's term: see :meth:`intention_logits`); and ``dec_base``
            [B, hidden], the decoder's first layer on everything but z_int and the score u.
        """
        mask = np.ascontiguousarray(mask, dtype=np.bool_)
        lane_kin = np.zeros((len(targets), 0), np.float32)
        if self.cfg.lane_kinematics_input:
            if lane_nodes is None:
                raise ValueError(
                    "this checkpoint's context feature reads the lane kinematics: pass lane_nodes [L, 5] "
                    "(x, y, dir_x, dir_y, width of the segments lane_xy indexes)"
                )
            rows = torch.as_tensor(np.asarray(targets, dtype=np.int64))
            lane_kin = lane_kinematics(
                torch.as_tensor(states, dtype=torch.float32)[rows],
                torch.as_tensor(mask)[rows],
                torch.as_tensor(lane_nodes, dtype=torch.float32)[torch.as_tensor(lane_idx, dtype=torch.int64)],
                torch.as_tensor(lane_ok, dtype=torch.bool),
            ).numpy()
        lead, int_base, logits, z_int, u, z_gauss, dec_base, refiner_x = encode_scene(
            np.ascontiguousarray(states, dtype=np.float32),
            mask,
            np.ascontiguousarray(sizes, dtype=np.float32),
            np.ascontiguousarray(targets, dtype=np.int64),
            np.ascontiguousarray(lane_xy, dtype=np.float32),
            lane_kv[0],
            lane_kv[1],
            np.ascontiguousarray(lane_idx, dtype=np.int64),
            np.ascontiguousarray(lane_ok, dtype=np.bool_),
            int(max_neighbours),
            float(neighbour_radius_m),
            self._cnn(*mask.shape),
            self.mats,
            self.vecs,
            self.att,
            self.mu,
            self.sigma,
            np.zeros(3, np.float32) if self._int_u is None else self._int_u,
            self._int_u is not None,
            np.ascontiguousarray(lane_kin, dtype=np.float32),
        )
        enc = {
            "lead": lead,
            "gap": lead[:, 0],
            "speed": lead[:, 1],
            "has": lead[:, 2] > 0,
            "v0": lead[:, 3:5],
            "int_base": int_base,
            "int_logits": logits,
            "z_int": z_int,
            "u": u,
            "z_gauss": z_gauss,
            "dec_base": dec_base,
        }
        if self._refiner is not None:
            enc["refiner_base"] = refiner_x + z_gauss @ self._refiner[1] + self._refiner[3]
        return enc

    def intention_logits(self, enc: dict[str, np.ndarray], u: np.ndarray) -> np.ndarray:
        """Intention logits [B, 3] (float32) of an :meth:`encode` output at the aggressiveness scores u [B] (as
        :meth:`generators.tae.TAE.intention_logits`); a model whose intention head does not see the score
        returns the encoded logits whatever u."""
        if self._int_u is None:
            return enc["int_base"].copy()
        u = np.asarray(u, dtype=np.float32)
        return (enc["int_base"] + u[:, None] * self._int_u[None, :]).astype(np.float32)

    def decode(
        self,
        enc: dict[str, np.ndarray],
        u_fixed: np.ndarray,
        intention: np.ndarray,
        v_desired: np.ndarray | None = None,
        origin: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Plans from an :meth:`encode` output with the episode's behavior latents.

        Args:
            u_fixed: [B] standard score of ln tau to decode with (NaN = the encoded ``u``).
            intention: [B] int, 0 keep / 1 left / 2 right forced as one-hot, -1 = the encoded probabilities.
            v_desired: [B] desired speeds (m/s) replacing the decoded ones where not NaN (None = all decoded).
            origin: [B, 2] added to the plans (m; None = plans relative to the present positions).

        Returns:
            Plans [B, F, 2] (m, float64), the desired speeds decoded with [B] (m/s, float32), and [B] bool
            whether each plan and the encoded score are finite.
        """
        b = len(enc["lead"])
        given = np.full(b, np.nan) if v_desired is None else np.ascontiguousarray(v_desired, dtype=np.float64)
        origin = np.zeros((b, 2)) if origin is None else np.ascontiguousarray(origin, dtype=np.float64)
        u_fixed = np.ascontiguousarray(u_fixed, dtype=np.float64)
        intention = np.ascontiguousarray(intention, dtype=np.int64)
        plan, speed, finite = self._first_stage(enc, u_fixed, intention, given, origin)
        if self._refiner is None:
            return plan, speed, finite
        reference = plan
        if not np.isnan(u_fixed).all():  # the first stage at the encoded score
            reference = self._first_stage(enc, np.full(b, np.nan), intention, given, origin)[0]
        plan = plan + self._refinement(enc, intention, reference - origin[:, None, :])
        return plan, speed, finite & np.isfinite(plan).all(axis=(1, 2))

    def _refinement(self, enc: dict[str, np.ndarray], intention: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """The refiner's correction [B, F, 2] (m) of plans whose first stage at the encoded score is ``reference``
        [B, F, 2] (m, relative to the present positions); as :meth:`generators.tae.TAE.refinement`."""
        w_int, _, w_ref, _, w2, b2, w3, b3 = self._refiner
        steps = self.cfg.future_steps
        z_int = np.where((intention >= 0)[:, None], np.eye(3, dtype=np.float32)[intention.clip(min=0)], enc["z_int"])
        t = np.arange(1, steps + 1) * DT_S
        rel = ((reference - enc["v0"][:, None, :] * t[None, :, None]) * (10.0 / POS_SCALE_M)).astype(np.float32)
        h = np.maximum(enc["refiner_base"] + z_int.astype(np.float32) @ w_int + rel.reshape(len(rel), -1) @ w_ref, 0.0)
        h = np.maximum(h @ w2 + b2, 0.0)
        return (h @ w3 + b3).reshape(-1, steps, 2).astype(np.float64) * (POS_SCALE_M / 10.0)

    def _first_stage(
        self, enc: dict[str, np.ndarray], u_fixed: np.ndarray, intention: np.ndarray, given: np.ndarray, origin
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`decode` without the refiner."""
        return decode_plans(
            enc["dec_base"],
            enc["z_int"],
            enc["u"],
            u_fixed,
            intention,
            given,
            origin,
            *self._dec,
            enc["lead"],
            self.mu,
            self.sigma,
            POS_SCALE_M / 10.0,
            self.n_sub,
            self.speed_margin,
            self.braking_relax,
            self.urgency_power,
            self.velocity_difference,
            self.relax_ratio,
            self.approach_speed,
            self.kinematic_sampling,
            self.cut_in_braking,
        )
