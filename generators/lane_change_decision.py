"""TAE's lane-change decision: when a driver of a given aggressiveness score changes lanes, and into what gap.

The intention head of :class:`generators.tae.TAE` predicts a window's intention from its history, where the
approach to the lane line already shows; read with the score, it cannot say how *often* and into *what gap* a driver
of another score would change lanes, because the history has already explained the data. This module is the part
of the model that does: a gap-acceptance model of the driver's decision, conditioned on the score u (ln tau in
prior sigmas, as TAE encodes it; aggressiveness = -u) and on the gaps of the two neighbouring lanes only.

For each side k (left, right) of a window, with the target lane present (``exists``):

    p_k = 0.5 * sigmoid(b_k + b_u u + b_dv dv_front) * A_front * A_rear
    A_front = Phi((ln g_front - c_f0 - c_f1 u) / s_f)                    (1 without a front neighbour)
    A_rear  = Phi((ln g_rear - c_r0 - c_r1 u - c_r2 max(dv_rear, 0)) / s_r)   (1 without a rear neighbour)

``p_k`` is the probability that the driver crosses into lane k within the window's 3 s future, ``p_keep`` the rest.
The first factor is the driver's wish to change lanes (more often when aggressive, and when the front neighbour of
the target lane is faster, ``dv_front`` m/s); the others are the log-normal critical-gap acceptance of Ahmed (1999)
and Toledo et al. (2003): the driver accepts a gap g (bumper to bumper, m) when it exceeds a critical gap whose
log is normal with a mean that falls with aggressiveness (and, behind, rises with the closing speed of the new
follower, ``dv_rear`` m/s). The 0.5 keeps ``p_left + p_right <= 1``. Shifting u therefore moves both the rate of
lane changes and the gaps accepted: small gaps become acceptable to aggressive drivers.

In closed loop a driver re-checks the gaps while it approaches the lane line, as the population's drivers do
before they commit: its critical gaps are drawn once, when it starts, from the log-normal conditioned on accepting
the gaps it started with (:meth:`LaneChangeDecision.critical_quantiles`), and it gives up when a gap falls below
them.

The parameters are fitted by maximum likelihood (``scipy.optimize.minimize``, L-BFGS-B) on the training windows,
with the encoder's score and the crossing label of :func:`future_crossing`; the fitted parameters live in the
checkpoint's metadata (``lane_change_decision``).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
from scipy.optimize import minimize
from scipy.special import ndtr, ndtri
from torch.nn import functional as fnn

from generators.errors import BadInput
from generators.intention_metrics import target_lane_frame
from generators.tae_features import model_inputs

#: Horizon (s) of the decision's probabilities: the windows' future.
DECISION_HORIZON_S = 3.0
#: Sides of the decision, in the intention classes' order after "keep" (1 left, 2 right).
SIDES = (("left", 1.0), ("right", -1.0))
#: A lane-graph node within this share of a lane width of one width beside the target's lane centre, and within
#: ``LANE_SEARCH_M`` along the road, makes that neighbouring lane present.
LANE_OFFSET_TOLERANCE = 0.3
LANE_SEARCH_M = 30.0
#: Gaps (m) are floored here before their log: a vehicle alongside (negative gap) is an unacceptable gap.
MIN_GAP_M = 0.1
#: Speed differences (m/s) are clipped to this magnitude.
MAX_DV_MPS = 10.0
PARAMETERS = ("b_left", "b_right", "b_u", "b_dv", "c_f0", "c_f1", "ln_s_f", "c_r0", "c_r1", "c_r2", "ln_s_r")


def neighbour_lane_gaps(batch: dict[str, torch.Tensor], frame: dict[str, torch.Tensor], side: float) -> dict:
    """Gaps of the lane on ``side`` (+1 left, -1 right) of each window's target at the present frame.

    Returns [N] tensors: ``exists`` (bool, a lane-graph node lies there), ``front`` / ``rear`` bumper-to-bumper
    distances (m) to the nearest neighbour ahead / behind in that lane (NaN without one), ``front_dv`` /
    ``rear_dv`` that neighbour's speed minus the target's along the lane (m/s, 0 without one). A neighbour is in
    the lane when its centre lies within half a lane width of the lane's centre line.
    """
    pos = batch["nbr_hist"][:, :, -1, :2]
    vel = batch["nbr_hist"][:, :, -1, 2:4]
    ok = batch["nbr_mask"][:, :, -1].bool()
    width = frame["width"].unsqueeze(-1)
    centre = frame["centre"] + side * width * frame["left"]
    lateral = ((pos - centre.unsqueeze(1)) * frame["left"].unsqueeze(1)).sum(-1)
    along = (pos * frame["direction"].unsqueeze(1)).sum(-1)
    speed = (vel * frame["direction"].unsqueeze(1)).sum(-1)
    own = (batch["target_hist"][:, -1, 2:4] * frame["direction"]).sum(-1)
    half = 0.5 * (batch["nbr_size"][..., 0] + batch["target_size"][:, :1])
    in_lane = ok & (lateral.abs() < 0.5 * width)
    inf = torch.full_like(along, float("inf"))
    ahead = torch.where(in_lane & (along > 0), along - half, inf)
    behind = torch.where(in_lane & (along <= 0), -along - half, inf)
    rows = torch.arange(pos.shape[0])
    fi, ri = ahead.argmin(1), behind.argmin(1)
    front, rear = ahead[rows, fi], behind[rows, ri]
    has_f, has_r = torch.isfinite(front), torch.isfinite(rear)
    zero = torch.zeros_like(own)
    nodes = batch["lane_nodes"][..., :2]
    node_lat = ((nodes - centre.unsqueeze(1)) * frame["left"].unsqueeze(1)).sum(-1)
    node_lon = (nodes * frame["direction"].unsqueeze(1)).sum(-1)
    exists = (
        batch["lane_mask"].bool() & (node_lat.abs() < LANE_OFFSET_TOLERANCE * width) & (node_lon.abs() < LANE_SEARCH_M)
    ).any(1)
    return {
        "exists": exists,
        "front": torch.where(has_f, front, torch.nan),
        "rear": torch.where(has_r, rear, torch.nan),
        "front_dv": torch.where(has_f, speed[rows, fi] - own, zero),
        "rear_dv": torch.where(has_r, speed[rows, ri] - own, zero),
    }


def decision_features(batch: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """The decision's inputs of every window of ``batch`` (a dataset split as tensors): per key of
    :func:`neighbour_lane_gaps` a float64 / bool array [N, 2], columns left, right."""
    frame = target_lane_frame(batch)
    per_side = [neighbour_lane_gaps(batch, frame, side) for _, side in SIDES]
    return {
        k: np.stack([g[k].numpy() for g in per_side], 1).astype(bool if k == "exists" else np.float64)
        for k in per_side[0]
    }


def future_crossing(batch: dict[str, torch.Tensor]) -> np.ndarray:
    """[N] int: 1 when the target's position 3 s ahead lies more than half a lane width left of its present lane
    segment's centre line, 2 when right, else 0 (the decoded-lane-change rule of :mod:`generators.knob_authority`)."""
    frame = target_lane_frame(batch)
    lateral = (batch["target_fut"][:, -1] * frame["left"]).sum(-1)
    half = 0.5 * frame["width"]
    return torch.where(lateral > half, 1, torch.where(lateral < -half, 2, 0)).numpy().astype(np.int64)


@dataclass(frozen=True)
class LaneChangeDecision:
    """Fitted parameters of the decision (see the module docstring), the data rate and the fit's provenance."""

    b_left: float
    b_right: float
    b_u: float
    b_dv: float
    c_f0: float
    c_f1: float
    ln_s_f: float
    c_r0: float
    c_r1: float
    c_r2: float
    ln_s_r: float
    train_windows: int = 0
    train_lane_changes: int = 0

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> LaneChangeDecision:
        missing = set(PARAMETERS) - set(data)
        if missing:
            raise BadInput(f"lane_change_decision metadata lacks {sorted(missing)}; refit it with train-generator")
        return cls(**{k: float(data[k]) if k in PARAMETERS else int(data[k]) for k in data})

    def gap_scores(self, u: np.ndarray, feats: dict[str, np.ndarray], side: np.ndarray) -> np.ndarray:
        """[N, 2] standardized log gaps (front, rear) of the lane on ``side`` [N] (0 left, 1 right) at scores u
        [N]: ``(ln g - mean ln critical gap) / s``, the argument of the acceptance's Phi (+inf without a
        neighbour). A gap is accepted by a driver whose critical-gap quantile z lies below its score."""
        with torch.no_grad():
            front, rear = _gap_scores(self._theta(), torch.as_tensor(u, dtype=torch.float64), _tensors(feats))
        rows = np.arange(len(u))
        return np.stack([front.numpy()[rows, side], rear.numpy()[rows, side]], 1)

    def critical_quantiles(self, scores: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """[N, 2] critical-gap quantiles z (standard normal) of drivers who accepted gaps with ``scores`` [N, 2]
        (:meth:`gap_scores`): drawn from N(0, 1) truncated above at the score (unbounded without a neighbour),
        one uniform each from ``rng``."""
        return ndtri(rng.random(scores.shape) * ndtr(scores)).clip(-10.0, 10.0)

    def probabilities(self, u: np.ndarray, feats: dict[str, np.ndarray]) -> np.ndarray:
        """[N, 3] probabilities of keep / left / right within 3 s at scores ``u`` [N] for ``feats``."""
        with torch.no_grad():
            return _probabilities(self._theta(), torch.as_tensor(u, dtype=torch.float64), _tensors(feats)).numpy()

    def _theta(self) -> torch.Tensor:
        return torch.tensor([getattr(self, k) for k in PARAMETERS], dtype=torch.float64)


def _tensors(feats: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(v) for k, v in feats.items()}


def _gap_scores(theta: torch.Tensor, u: torch.Tensor, f: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Standardized log gaps [N, 2] (sides left, right) of the front and of the rear neighbour, the arguments of the
    acceptance's Phi, for parameters ``theta`` (``PARAMETERS`` order) and scores u [N]; +inf without one."""
    _, _, _, _, c_f0, c_f1, ln_s_f, c_r0, c_r1, c_r2, ln_s_r = theta
    u = u.unsqueeze(1)  # [N, 1] against the [N, 2] sides
    ln_f = torch.log(torch.nan_to_num(f["front"], nan=1.0).clamp(min=MIN_GAP_M))
    ln_r = torch.log(torch.nan_to_num(f["rear"], nan=1.0).clamp(min=MIN_GAP_M))
    dv_r = f["rear_dv"].clamp(0.0, MAX_DV_MPS)
    inf = torch.full_like(ln_f, float("inf"))
    front = torch.where(torch.isfinite(f["front"]), (ln_f - c_f0 - c_f1 * u) / torch.exp(ln_s_f), inf)
    rear = torch.where(torch.isfinite(f["rear"]), (ln_r - c_r0 - c_r1 * u - c_r2 * dv_r) / torch.exp(ln_s_r), inf)
    return front, rear


def _probabilities(theta: torch.Tensor, u: torch.Tensor, f: dict[str, torch.Tensor]) -> torch.Tensor:
    """Differentiable [N, 3] probabilities for parameters ``theta`` (``PARAMETERS`` order), scores u [N]."""
    b_l, b_r, b_u, b_dv = theta[:4]
    dv_f = f["front_dv"].clamp(-MAX_DV_MPS, MAX_DV_MPS)
    intercept = torch.stack([b_l, b_r]).unsqueeze(0)
    log_wish = fnn.logsigmoid(intercept + b_u * u.unsqueeze(1) + b_dv * dv_f) + math.log(0.5)
    front, rear = _gap_scores(theta, u, f)  # log Phi(+inf) = 0: no neighbour, no constraint
    log_accept = torch.special.log_ndtr(front) + torch.special.log_ndtr(rear)
    change = torch.where(f["exists"], torch.exp(log_wish + log_accept), torch.zeros_like(dv_f))
    return torch.cat([(1.0 - change.sum(1, keepdim=True)), change], 1)


def fit_lane_change_decision(u: np.ndarray, feats: dict[str, np.ndarray], crossing: np.ndarray) -> LaneChangeDecision:
    """Maximum-likelihood fit of the decision to windows with encoded scores ``u`` [N], features ``feats``
    (:func:`decision_features`) and crossing labels ``crossing`` [N] (:func:`future_crossing`)."""
    crossing = np.asarray(crossing, dtype=np.int64)
    if crossing.size != len(u) or (crossing > 0).sum() < 10:
        raise BadInput(
            f"the lane-change decision needs at least 10 lane changes among its windows, got {(crossing > 0).sum()}; "
            "make the dataset with more scenes or train without --lane-change-decision"
        )
    f = _tensors(feats)
    uu = torch.as_tensor(u, dtype=torch.float64)
    y = torch.as_tensor(crossing)
    rate = float((crossing > 0).mean())
    start = np.zeros(len(PARAMETERS))
    start[0] = start[1] = math.log(max(rate, 1e-4) / 0.5)  # the wish factor at the data's rate
    start[PARAMETERS.index("c_f0")] = start[PARAMETERS.index("c_r0")] = math.log(10.0)

    def objective(x: np.ndarray) -> tuple[float, np.ndarray]:
        theta = torch.tensor(x, dtype=torch.float64, requires_grad=True)
        p = _probabilities(theta, uu, f).gather(1, y.unsqueeze(1)).clamp(min=1e-12)
        loss = -torch.log(p).mean()
        loss.backward()
        return float(loss.detach()), theta.grad.numpy().copy()

    res = minimize(objective, start, jac=True, method="L-BFGS-B", options={"maxiter": 500})
    values = dict(zip(PARAMETERS, (float(v) for v in res.x), strict=True))
    return LaneChangeDecision(**values, train_windows=int(len(u)), train_lane_changes=int((crossing > 0).sum()))


def driver_scores(u: np.ndarray, scene_id: np.ndarray, vehicle_id: np.ndarray) -> np.ndarray:
    """[N] each window's driver score: the mean of ``u`` [N] over the windows of the same driver (scene and
    vehicle id). A driver's score is constant over its drive, as the closed loop holds it; the mean also keeps the
    approach cues of a lane-change window's own history out of the score."""
    key = np.asarray(scene_id, dtype=np.int64) * (int(np.max(vehicle_id)) + 1) + np.asarray(vehicle_id, np.int64)
    _, inverse = np.unique(key, return_inverse=True)
    return (np.bincount(inverse, u) / np.bincount(inverse))[inverse]


def encoded_scores(model, data: dict[str, torch.Tensor], batch_size: int = 4096) -> np.ndarray:
    """[N] the score u the encoder of ``model`` (:class:`generators.tae.TAE`) reads from each window."""
    out = []
    with torch.no_grad():
        for i in range(0, data["target_fut"].shape[0], batch_size):
            batch = {k: v[i : i + batch_size] for k, v in data.items()}
            out.append(model(model_inputs(batch), rollout="numba", decode=False)["u"][:, 0].numpy())
    return np.concatenate(out).astype(np.float64)


def fit_for_model(model, data: dict[str, torch.Tensor]) -> LaneChangeDecision:
    """Fit the decision of ``model`` on windows ``data`` (tensors of a dataset split): driver scores from the
    model's encoder, features and crossing labels of the windows. Windows whose crossing goes into a side with no
    lane in the lane graph (a ramp merging into the road) are left out."""
    feats = decision_features(data)
    crossing = future_crossing(data)
    u = driver_scores(encoded_scores(model, data), data["scene_id"].numpy(), data["vehicle_id"].numpy())
    side = np.clip(crossing - 1, 0, 1)
    keep = (crossing == 0) | feats["exists"][np.arange(len(crossing)), side]
    return fit_lane_change_decision(u[keep], {k: v[keep] for k, v in feats.items()}, crossing[keep])


def decision_of(metadata: dict) -> LaneChangeDecision | None:
    """The decision stored in a checkpoint's metadata (:func:`generators.checkpoint.read_metadata`), or None for a
    checkpoint made before it existed."""
    stored = metadata.get("lane_change_decision")
    return None if stored is None else LaneChangeDecision.from_dict(stored)
