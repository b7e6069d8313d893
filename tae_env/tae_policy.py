"""TAE as the background traffic policy: one batched encode + decode for all TAE vehicles of a scene.

The policy sees arrays (10 Hz histories of every vehicle, sizes, the road's lane graph) and returns 3 s plans in the
world frame. The behavior latents (aggressiveness score ``u`` of ln tau and intention) come from the episode's
behavior program; the remaining latents are TAE's most likely values for the current context.

Backends (same plans to float32 rounding): ``"cpu"`` (default) runs :class:`generators.cpu_inference.CpuTAE`, the
network's BLAS products with compiled loops between them; ``"torchscript"`` and ``"eager"`` run the torch module
(traced per shape, or as is), the reference implementation.
"""

from __future__ import annotations

import logging
import threading
import warnings
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path

import numpy as np
import torch

from generators.cpu_inference import CpuTAE, crop_and_windows, lane_windows
from generators.errors import BadInput
from generators.lane_graph import from_highway_network
from generators.tae import TAE, encode_lane_graph, scene_context

#: Lane-graph nodes farther than this beyond the targets' x range are left out of a replan (m).
LANE_CROP_M = 70.0
#: Lane nodes each target attends to: within this radius (m), at most this many (as the training windows).
LANE_RADIUS_M, MAX_LANE_NODES = 60.0, 64
#: Traced encoders: targets and the lane crop are padded to multiples of these, and at most MAX_TRACES are kept.
TARGET_BUCKET, LANE_BUCKET, MAX_TRACES = 8, 512, 32
#: Inference backends of :class:`TAEPolicy`.
BACKENDS = ("cpu", "torchscript", "eager")

_MODELS: dict[str, tuple[TAE, dict]] = {}
_LOG = logging.getLogger(__name__)
#: Seconds a first replan may take (numba loading its cache) before the user is told the kernels are compiling.
COMPILE_NOTICE_S = 3.0
_BLAS_THREADS: list[int] = []
#: Held by every inference call: policies are shared by the envs of a road, and their scratch buffers (and the
#: thread limits below) must not be used by two threads at once.
_INFERENCE_LOCK = threading.RLock()
_ACTIVE_LIMITS: list[tuple[int, bool]] = []  # the (threads, torch_too) in force, outermost first (under the lock)
_BLAS_LIBS: list = []  # (set, get) of the BLAS threads of each loaded BLAS library, found on first use


def set_threads(threads: int) -> None:
    """Process-wide intra-op threads of torch and of the BLAS libraries behind numpy and the ``"cpu"`` backend
    (for scripts that want them; the envs limit threads only inside their inference, see
    :func:`inference_threads`)."""
    if torch.get_num_threads() != threads:
        torch.set_num_threads(threads)
    if _BLAS_THREADS != [threads]:
        from threadpoolctl import threadpool_limits

        threadpool_limits(threads, user_api="blas")
        _BLAS_THREADS[:] = [threads]


def _blas_libraries() -> list:
    """Setters and getters of the BLAS threads of the libraries loaded in the process (numpy's, scipy's), as
    (set, get) pairs.

    threadpoolctl ignores OpenBLAS limits set from any thread but the first that set one (so that threads do not
    fight over the process-wide pool); :func:`inference_threads` serializes its callers, so it uses the library's
    own setter (threadpoolctl's ``_real_set_num_threads`` where it has one).
    """
    if not _BLAS_LIBS:
        from threadpoolctl import ThreadpoolController

        for lib in ThreadpoolController().select(user_api="blas").lib_controllers:
            _BLAS_LIBS.append((getattr(lib, "_real_set_num_threads", lib.set_num_threads), lib.get_num_threads))
    return _BLAS_LIBS


@contextmanager
def inference_threads(threads: int | None, torch_too: bool = True) -> Iterator[None]:
    """Hold the process's inference lock and, with ``threads``, run with that many BLAS threads (and torch
    intra-op threads unless ``torch_too`` is False), restoring the process's settings afterwards.

    ``threads`` None leaves the thread settings alone (the lock is still held); inside an enclosing call with the
    same limits nothing is set again.
    """
    with _INFERENCE_LOCK:
        if threads is None or (threads, torch_too) in _ACTIVE_LIMITS:
            yield
            return
        _ACTIVE_LIMITS.append((threads, torch_too))
        torch_before = torch.get_num_threads() if torch_too else threads
        blas = _blas_libraries()
        blas_before = [get() for _, get in blas]
        if torch_before != threads:
            torch.set_num_threads(threads)
        for (set_threads_of, _), n in zip(blas, blas_before, strict=True):
            if n != threads:
                set_threads_of(threads)
        try:
            yield
        finally:
            for (set_threads_of, _), n in zip(blas, blas_before, strict=True):
                if n != threads:
                    set_threads_of(n)
            if torch_before != threads:
                torch.set_num_threads(torch_before)
            _ACTIVE_LIMITS.pop()


def load_model(checkpoint: str | Path | None, version: str | None = None) -> tuple[TAE, dict]:
    """The TAE of ``checkpoint`` (None = the bundled one of env ``version``, default the current version), loaded
    once per process and shared read-only."""
    from generators.model_store import DEFAULT_VERSION, default_checkpoint_path, load

    bundled = default_checkpoint_path(version or DEFAULT_VERSION)
    key = str(Path(checkpoint).resolve()) if checkpoint else str(bundled)
    if key not in _MODELS:
        model, meta = load(key)
        if model.vanilla:
            raise BadInput(
                f"checkpoint {key} is a vanilla AAE without behavior latents; TAE-Stress needs a TAE checkpoint "
                "(train one with `tae-stress train-generator --variant tae`)"
            )
        model.eval()
        for p in model.parameters():
            p.requires_grad_(False)
        _MODELS[key] = (model, meta)
    return _MODELS[key]


class _Encoder(torch.nn.Module):
    """Scene context and latents as a module of tensors only (so that it can be traced)."""

    def __init__(self, model: TAE) -> None:
        super().__init__()
        self.model = model

    def forward(self, states, mask, sizes, lane_nodes, targets, lane_feats, k_part, v_part, lane_idx, lane_ok):
        select = None if lane_idx is None else (lane_idx, lane_ok)
        x, lead = scene_context(
            self.model,
            states,
            mask,
            sizes,
            lane_nodes,
            None,
            targets,
            lane_feats=lane_feats,
            lane_kv=(k_part, v_part),
            lane_select=select,
        )
        z = self.model.encode_features(x, lead)
        return x, lead["gap"], lead["speed"], lead["has"], lead["v0"], z["int_logits"], z["z_int"], z["u"], z["z_gauss"]


class TAEPolicy:
    """Batched TAE planner for one road.

    Args:
        model: a trained TAE (eval mode).
        network: the highway-env road network the vehicles drive on; its lane graph is encoded once.
        backend: one of :data:`BACKENDS` (see the module docstring).
        threads: torch and BLAS threads of its inference (set for each call and restored after, see
            :func:`inference_threads`); None = the process's settings.
        lane_change_decision: the checkpoint's lane-change decision (:mod:`generators.lane_change_decision`),
            None when it has none.

    Calls are serialized by a process-wide lock, so one policy may serve envs stepped from several threads.
    """

    def __init__(
        self, model: TAE, network, backend: str = "cpu", threads: int | None = None, lane_change_decision=None
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self.threads = threads
        self.lane_change_decision = lane_change_decision
        with inference_threads(threads):
            self._build(model, network, backend)

    def session(self) -> AbstractContextManager[None]:
        """The lock and thread limits of this policy's inference (see :func:`inference_threads`), for a caller
        that runs several calls in a row: calls inside it do not set the limits again."""
        return inference_threads(self.threads, torch_too=self.cpu is None)

    def _build(self, model: TAE, network, backend: str) -> None:
        """Encode the road's lane graph and prepare the backend (the body of the constructor)."""
        self.model = model
        self.backend = backend
        self.traced = backend == "torchscript"
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}
        self._encoder = _Encoder(model).eval()
        self._decoder_traces: dict[int, torch.jit.ScriptFunction] = {}
        graph, _ = from_highway_network(network)
        nodes = torch.as_tensor(graph.nodes, dtype=torch.float32)
        rel = torch.as_tensor(graph.node_rel, dtype=torch.long)
        feats = encode_lane_graph(model, nodes, rel)
        # nodes sorted by x: a replan's crop is a slice and each target's window a searchsorted range
        order = torch.as_tensor(np.argsort(graph.nodes[:, 0], kind="stable"))
        self.lane_nodes = nodes[order].contiguous()
        self.lane_x = graph.nodes[order.numpy(), 0]
        self.lane_y = graph.nodes[order.numpy(), 1]
        self._one_hot = torch.eye(3)  # row k: intention k forced
        self.lane_feats = feats[order].contiguous()
        with torch.inference_mode():
            self.lane_kv = tuple(t.contiguous() for t in model.features.actor_map.project_keys(self.lane_feats))
        self.cpu = CpuTAE(model) if backend == "cpu" else None
        if self.cpu is not None:
            self.lane_xy = np.ascontiguousarray(self.lane_nodes[:, :2].numpy())
            self.cpu_lane_kv = self.cpu.lane_keys(self.lane_feats.numpy())
        self.mu = float(model.cfg.agg_mu)
        self.sigma = float(model.cfg.agg_sigma)
        self.intention_prior = np.asarray(model.cfg.intention_prior, dtype=float)
        self._sqrt_prior = np.sqrt(self.intention_prior)[None, :]
        if self.cpu is not None:
            self._warm_up()

    def _warm_up(self) -> None:
        """Run the CPU kernels once on a tiny scene, so that numba compiles them (first use after an install,
        about half a minute) or loads them from its cache now; a notice goes to the log if that takes a while."""
        timer = threading.Timer(
            COMPILE_NOTICE_S,
            _LOG.warning,
            ("compiling TAE's CPU inference kernels (first use after install; numba caches them for later runs)",),
        )
        timer.daemon = True
        timer.start()
        try:
            states = np.zeros((3, 20, 5))
            states[:, :, 0] = self.lane_x[0] + np.arange(3)[:, None] * 10.0 + np.arange(20)[None, :]
            states[:, :, 1] = self.lane_y[0]
            states[:, :, 2] = 10.0
            ctx = self.encode(states, np.ones((3, 20), dtype=bool), np.tile([4.7, 2.0], (3, 1)), np.array([1, 2]))
            self.decode(ctx, np.full(2, np.nan), np.full(2, -1))
        finally:
            timer.cancel()

    def __deepcopy__(self, memo: dict) -> TAEPolicy:
        """The policy is a read-only asset of its road, shared by the envs on it: a deep copy of an env shares it
        (its traced functions cannot be copied)."""
        return self

    def _traced_encoder(self, args: tuple, select: tuple) -> tuple:
        """The encoder traced with TorchScript for these shapes (traced once per shape, then reused)."""
        key = (tuple(args[0].shape), len(args[4]), len(args[3]))
        fn = self._traces.get(key)
        if fn is None:
            try:
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # shape-dependent Python values are fixed per key
                    fn = torch.jit.freeze(torch.jit.trace(self._encoder, (*args, *select), check_trace=False))
            except (RuntimeError, torch.jit.Error):  # pragma: no cover - tracing unsupported: stay eager
                self.traced = False
                return self._encoder(*args, *select)
            if len(self._traces) >= MAX_TRACES:
                self._traces.pop(next(iter(self._traces)))
            self._traces[key] = fn
        return fn(*args, *select)

    def _traced_decoder_terms(self, *args: torch.Tensor) -> tuple:
        """:meth:`TAE.decoder_terms` traced with TorchScript as a function, once per batch size (the same
        operations as eager mode, with the weights as constants)."""
        b = len(args[0])
        fn = self._decoder_traces.get(b)
        if fn is None:
            try:
                with torch.no_grad(), warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    model = self.model

                    def decoder_terms(*tensors):
                        return model.decoder_terms(*tensors)

                    fn = torch.jit.trace(decoder_terms, args, check_trace=False)
            except (RuntimeError, torch.jit.Error):  # pragma: no cover - tracing unsupported: stay eager
                self.traced = False
                return self.model.decoder_terms(*args)
            if len(self._decoder_traces) >= MAX_TRACES:
                self._decoder_traces.pop(next(iter(self._decoder_traces)))
            self._decoder_traces[b] = fn
        return fn(*args)

    def _nearest_lanes(self, pos: np.ndarray, lo: int, hi: int) -> tuple[np.ndarray, np.ndarray]:
        """Each target's lane nodes for any crowding, as (indices into the crop [lo, hi), validity): the nearest
        ``MAX_LANE_NODES`` nodes of the crop within ``LANE_RADIUS_M`` (the torch path's ``cdist`` and ``topk``)."""
        d = np.hypot(self.lane_x[None, lo:hi] - pos[:, :1], self.lane_y[None, lo:hi] - pos[:, 1:])
        d[d > LANE_RADIUS_M] = np.inf
        m = min(MAX_LANE_NODES, hi - lo)
        idx = np.argpartition(d, m - 1, axis=1)[:, :m] if m < hi - lo else np.broadcast_to(np.arange(m), d.shape)
        return np.ascontiguousarray(idx), np.isfinite(np.take_along_axis(d, idx, axis=1))

    def calibrated_intentions(self, probs: np.ndarray) -> np.ndarray:
        """[B, 3] intention probabilities of a 5 s window from the encoder's [B, 3].

        TAE's intention head is trained with inverse-square-root class weights, which inflates the rare lane-change
        classes by ``1 / sqrt(prior)``; multiplying by ``sqrt(prior)`` and renormalizing undoes it.
        """
        w = probs * self._sqrt_prior
        w /= w.sum(axis=1, keepdims=True)
        return w

    def encode(self, states: np.ndarray, mask: np.ndarray, sizes: np.ndarray, targets: np.ndarray) -> dict:
        """Context features and latents of ``targets`` (the encoder half of :meth:`plan`).

        Args:
            states: [V, 20, 5] world-frame x, y (m), vx, vy (m/s), heading (rad), oldest first; mask: [V, 20].
            sizes: [V, 2] length, width (m).
            targets: [B] rows to encode.

        Returns:
            A context for :meth:`decode`, with ``u`` [B] (encoded score of ln tau), ``intention_probs`` [B, 3]
            (encoder) and ``window_intention_probs`` [B, 3] (calibrated to the data's class frequencies, see
            :meth:`calibrated_intentions`) as numpy arrays.
        """
        with self.session():
            return self._encode(states, mask, sizes, np.asarray(targets))

    def _encode(self, states: np.ndarray, mask: np.ndarray, sizes: np.ndarray, targets: np.ndarray) -> dict:
        """:meth:`encode` under the inference lock."""
        if self.cpu is not None:
            lo, hi, pos, idx, ok, overflow = crop_and_windows(
                self.lane_x, self.lane_y, states, targets, LANE_CROP_M, LANE_RADIUS_M, MAX_LANE_NODES
            )
            if overflow:
                idx, ok = self._nearest_lanes(pos, lo, hi)
            lane_kv = (self.cpu_lane_kv[0][lo:hi], self.cpu_lane_kv[1][lo:hi])
            # the whole segments, for a checkpoint whose context feature reads the lane kinematics
            nodes = self.lane_nodes[lo:hi].numpy() if self.cpu.cfg.lane_kinematics_input else None
            enc = self.cpu.encode(states, mask, sizes, targets, self.lane_xy[lo:hi], lane_kv, idx, ok, lane_nodes=nodes)
            probs = enc["z_int"].astype(np.float64)
            return {
                "cpu": enc,
                "origin": pos,
                "targets": targets.copy(),
                "u": enc["u"].astype(np.float64),
                "intention_probs": probs,
                "window_intention_probs": self.calibrated_intentions(probs),
            }
        tx = states[targets, -1, 0]
        lo = int(np.searchsorted(self.lane_x, tx.min() - LANE_CROP_M, side="left"))
        hi = int(np.searchsorted(self.lane_x, tx.max() + LANE_CROP_M, side="right"))
        with torch.inference_mode():
            return self._encode_torch(states, mask, sizes, targets, lo, hi)

    def _encode_torch(
        self, states: np.ndarray, mask: np.ndarray, sizes: np.ndarray, targets: np.ndarray, lo: int, hi: int
    ) -> dict:
        """:meth:`encode` with the torch module, on the lane crop [lo, hi)."""
        b = len(targets)
        if self.traced:
            # pad targets and the lane crop to buckets, so that a few traces serve all replans
            b_pad = -(-b // TARGET_BUCKET) * TARGET_BUCKET
            targets_in = np.concatenate([targets, np.full(b_pad - b, targets[-1])])
            size = min(-(-(hi - lo) // LANE_BUCKET) * LANE_BUCKET, len(self.lane_x))
            lo = min(lo, len(self.lane_x) - size)
            hi = lo + size
        else:
            targets_in = targets
        pos = np.ascontiguousarray(states[targets_in, -1, :2], dtype=np.float64)
        idx, ok, overflow = lane_windows(self.lane_x, self.lane_y, pos, lo, hi, LANE_RADIUS_M, MAX_LANE_NODES)
        select = None if overflow else (torch.from_numpy(idx), torch.from_numpy(ok))
        args = (
            torch.as_tensor(states, dtype=torch.float32),
            torch.as_tensor(mask),
            torch.as_tensor(sizes, dtype=torch.float32),
            self.lane_nodes[lo:hi],
            torch.as_tensor(targets_in, dtype=torch.long),
            self.lane_feats[lo:hi],
            self.lane_kv[0][lo:hi],
            self.lane_kv[1][lo:hi],
        )
        if select is not None and self.traced:
            out = self._traced_encoder(args, select)
        else:
            out = self._encoder(*args, *(select or (None, None)))
        x, lead_gap, lead_speed, lead_has, lead_v0, int_logits, z_int, u, z_gauss = (t[:b] for t in out)
        m = self.model
        lead = {"gap": lead_gap, "speed": lead_speed, "has": lead_has, "v0": lead_v0}
        enc = {"int_logits": int_logits, "z_int": z_int, "u": u, "tau": m.headway_from_score(u), "z_gauss": z_gauss}
        probs = enc["z_int"].numpy().astype(np.float64)
        return {
            "x": x,
            "lead": lead,
            "latents": enc,
            "origin": states[targets, -1, :2].copy(),
            "targets": np.asarray(targets).copy(),
            "u": enc["u"][:, 0].numpy().astype(np.float64),
            "intention_probs": probs,
            "window_intention_probs": self.calibrated_intentions(probs),
        }

    @staticmethod
    def select_context(ctx: dict, keep: np.ndarray) -> dict:
        """The part of an :meth:`encode` context for the targets where ``keep`` [B] (bool) is True."""
        keep = np.asarray(keep, dtype=bool)
        out = {k: v[keep] for k, v in ctx.items() if isinstance(v, np.ndarray)}
        if "cpu" in ctx:
            out["cpu"] = {k: v[keep] for k, v in ctx["cpu"].items()}
            return out
        mask = torch.as_tensor(keep)
        out["x"] = ctx["x"][mask]
        out["lead"] = {k: v[mask] for k, v in ctx["lead"].items()}
        out["latents"] = {k: v[mask] for k, v in ctx["latents"].items()}
        return out

    def decode(
        self, ctx: dict, u_fixed: np.ndarray, intention: np.ndarray, v_desired: np.ndarray | None = None
    ) -> dict[str, np.ndarray]:
        """Plans from an :meth:`encode` context with the episode's behavior latents.

        Args:
            u_fixed: [B] standard score of ln tau to decode with (NaN = TAE's encoded value).
            intention: [B] int, 0 keep / 1 left / 2 right forced as one-hot, -1 = TAE's encoded probabilities.
            v_desired: [B] desired speeds (m/s) to decode with (NaN or None = TAE's decoded value).

        Returns:
            The context's numpy entries plus ``plan`` [B, 30, 2] world positions every 0.1 s (m), ``finite`` [B]
            bool (the plan has no NaN or inf) and ``v_desired`` [B] the desired speeds decoded with (m/s).
        """
        with self.session():
            if "cpu" in ctx:
                return self._decode_cpu(ctx, u_fixed, intention, v_desired)
            with torch.inference_mode():
                return self._decode_torch(ctx, u_fixed, intention, v_desired)

    def _decode_torch(
        self, ctx: dict, u_fixed: np.ndarray, intention: np.ndarray, v_desired: np.ndarray | None
    ) -> dict[str, np.ndarray]:
        """:meth:`decode` of a context made by a torch backend."""
        enc = ctx["latents"]
        u_enc = enc["u"][:, 0]
        uf = torch.as_tensor(u_fixed, dtype=torch.float32)
        u = torch.where(torch.isnan(uf), u_enc, uf).unsqueeze(-1)
        forced = torch.as_tensor(intention, dtype=torch.long)
        onehot = self._one_hot[forced.clamp(min=0)]
        z_int = torch.where((forced >= 0).unsqueeze(-1), onehot, enc["z_int"])
        latents = {"z_int": z_int, "u": u, "z_gauss": enc["z_gauss"]}
        if self.traced:  # NaN = the decoded desired speed (a tensor either way, for the traced terms)
            given = (
                torch.full((len(u),), float("nan"))
                if v_desired is None
                else torch.as_tensor(v_desired, dtype=torch.float32)
            )
            terms = self._traced_decoder_terms
        else:
            given = None if v_desired is None else torch.as_tensor(v_desired, dtype=torch.float32)
            terms = None
        rel, vd = self.model.decode_with_speed(latents, ctx["x"], ctx["lead"], given, terms=terms, rollout="numba")
        plan = rel.numpy().astype(np.float64) + ctx["origin"][:, None, :]
        finite = np.isfinite(plan).all(axis=(1, 2)) & np.isfinite(ctx["u"])
        return self._decoded(ctx, plan, finite, vd.numpy())

    def _decode_cpu(
        self, ctx: dict, u_fixed: np.ndarray, intention: np.ndarray, v_desired: np.ndarray | None
    ) -> dict[str, np.ndarray]:
        """:meth:`decode` of a context made by the ``"cpu"`` backend."""
        plan, vd, finite = self.cpu.decode(ctx["cpu"], u_fixed, intention, v_desired, origin=ctx["origin"])
        return self._decoded(ctx, plan, finite, vd)

    @staticmethod
    def _decoded(ctx: dict, plan: np.ndarray, finite: np.ndarray, v_desired: np.ndarray) -> dict[str, np.ndarray]:
        """:meth:`decode`'s result: the plans [B, 30, 2] (m), their finiteness [B] and the desired speeds [B]
        (m/s) with the context's encoded score and intention probabilities."""
        return {
            "plan": plan,
            "u": ctx["u"],
            "intention_probs": ctx["intention_probs"],
            "window_intention_probs": ctx["window_intention_probs"],
            "finite": finite,
            "v_desired": v_desired.astype(np.float64),
        }

    def plan(
        self,
        states: np.ndarray,
        mask: np.ndarray,
        sizes: np.ndarray,
        targets: np.ndarray,
        u_fixed: np.ndarray,
        intention: np.ndarray,
        v_desired: np.ndarray | None = None,
    ) -> dict[str, np.ndarray]:
        """:meth:`encode` then :meth:`decode`: one batched pass for all ``targets`` (see both for the arrays)."""
        with self.session():
            return self.decode(self.encode(states, mask, sizes, targets), u_fixed, intention, v_desired)
