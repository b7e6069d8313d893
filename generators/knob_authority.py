"""Open-loop authority of TAE's aggressiveness knob: what a commanded score offset does to the decoded behavior.

Per score offset s (prior-sigma units, higher = more aggressive; the latent becomes u - s) over the first windows
of a split, all decoded with the encoded Gaussian latent:

- **headway**: each window with a leader is decoded with intention "keep" at u - s. The commanded headway is
  tau(u - s) (s); the realized one is the gap to the leader at 3 s over the own speed at 3 s, the leader
  extrapolated at its present speed (as :func:`generators.evaluation.controllability` does), gaps front to front as
  in :func:`generators.tae_features.leader_state`, positions along the world ``x`` (the road). A follower *can
  reach* the commanded headway when the constant acceleration a that puts it exactly at headway tau after 3 s,
  ``a = (g0 + (v_lead - v0) T - tau v0) / (T^2 / 2 + tau T)``, lies within ``REACHABLE_ACCEL_MPS2`` and leaves it
  faster than ``MIN_END_SPEED_MPS``. Reported: medians of commanded and realized headway and the share of
  reachable followers whose realized headway is within ``HEADWAY_TOLERANCE`` (relative) of the commanded one;
- **lane change**: the intention head's p(left) + p(right) at u - s (mean over windows), and, with one intention
  per window sampled from that head (seeded), the share of decoded trajectories whose lateral displacement at 3 s
  (along the leftward normal of the nearest lane segment) exceeds half that segment's width;
- **accepted gaps** of those decoded lane changes (side = sign of the displacement): bumper-to-bumper distance (m)
  to the nearest neighbour ahead (front) and behind (rear) in the target lane at the present frame. Neighbours are
  the window's (``nbr_hist`` at the present frame, up to 8 within 80 m); the target lane is the band of one lane
  width centred one width beside the target's lane centre; negative values are vehicles overlapping alongside.
  Quantiles 10 / 50 / 90 % over the lane changes that have such a neighbour (NaN-free counts reported).

**The decision** (when the checkpoint has one, :mod:`generators.lane_change_decision`): per offset, the
decision's lane-change probability within 3 s at the windows' driver scores u - s, and the quantiles of the gaps it
accepts (front and rear bumper gaps of the target lane, each window's gap weighted by its probability of changing
into that lane: the distribution of the gaps of the lane changes it would sample). This is what the behavior
programs sample lane changes from, so the comparison with the population below reads it.

**Against the population** (:func:`population_comparison`, when the dataset's manifest has the maneuver statistics
of :mod:`generators.maneuvers`): the population's lane changes per vehicle-km per aggressiveness band of its highway
scenes are fitted by a log-linear rate ``r(a) = A exp(b a)`` (weighted least squares on log rates, weights = lane
changes, band centres ``BAND_CENTRES``), so shifting every driver's score by s multiplies the rate by ``exp(b s)``
whatever the drivers' scores. The model's counterpart is its lane-change probability at offset s over the one at
offset 0; the two ratios agree when within ``POPULATION_TOLERANCE`` (relative). Accepted gaps likewise: the band
medians of the front and rear gaps fitted by a line in the score give the population's gap change per sigma, set
beside the model's median accepted gap at offset s minus the one at 0.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as fnn

from generators.intention_metrics import target_lane_frame
from generators.lane_change_decision import LaneChangeDecision, decision_features, driver_scores
from generators.tae import N_INTENTIONS, TAE
from generators.training import model_inputs

#: Score offsets of the sweep (prior-sigma units, higher = more aggressive).
SWEEP_OFFSETS = (-3.0, -2.0, -1.0, 0.0, 0.5, 1.0, 1.5)
#: Range of the mean acceleration (m/s^2) over 3 s within which a follower can reach a commanded headway.
REACHABLE_ACCEL_MPS2 = (-3.0, 2.0)
#: Slowest end speed (m/s) at which a headway is defined.
MIN_END_SPEED_MPS = 0.5
#: Relative tolerance of "realized headway within the commanded one".
HEADWAY_TOLERANCE = 0.15
GAP_QUANTILES = (0.1, 0.5, 0.9)
#: Aggressiveness score (prior sigma) standing for each band of :mod:`generators.maneuvers` in the trend fits.
BAND_CENTRES = {"(-inf,-1]": -1.5, "(-1,0]": -0.5, "(0,1]": 0.5, "(1,2]": 1.5, "(2,inf]": 2.5}
#: Relative tolerance of "the model's lane-change ratio moves as the population's".
POPULATION_TOLERANCE = 0.2
DT_S = 0.1


def _median(v: torch.Tensor) -> float | None:
    v = v[torch.isfinite(v)]
    return float(v.median()) if v.numel() else None


def required_acceleration(
    gap_m: torch.Tensor, lead_speed: torch.Tensor, speed: torch.Tensor, tau_s: torch.Tensor, horizon_s: float
) -> torch.Tensor:
    """Constant acceleration (m/s^2) [N] that brings a follower at ``speed`` behind a leader at ``gap_m`` moving at
    constant ``lead_speed`` to time headway ``tau_s`` after ``horizon_s`` (all [N])."""
    t = horizon_s
    return (gap_m + (lead_speed - speed) * t - tau_s * speed) / (0.5 * t * t + tau_s * t)


def headway_authority(model: TAE, out: dict, u: torch.Tensor) -> dict:
    """Commanded vs realized 3 s headway at scores u [N, 1] for the windows of ``out`` (``TAE.forward``)."""
    lead = out["lead"]
    n = u.shape[0]
    keep = fnn.one_hot(torch.zeros(n, dtype=torch.long), N_INTENTIONS).float()
    traj = model.decode({"z_int": keep, "u": u, "z_gauss": out["z_gauss"]}, out["x"], lead, rollout="numba")
    horizon = traj.shape[1] * DT_S
    commanded = model.headway_from_score(u)[:, 0]
    gap_end = lead["gap"] + lead["speed"] * horizon - traj[:, -1, 0]
    v_end = (traj[:, -1, 0] - traj[:, -2, 0]) / DT_S
    realized = torch.where(v_end > MIN_END_SPEED_MPS, gap_end / v_end.clamp(min=MIN_END_SPEED_MPS), torch.nan)
    v0 = lead["v0"][:, 0]
    acc = required_acceleration(lead["gap"], lead["speed"], v0, commanded, horizon)
    lo, hi = REACHABLE_ACCEL_MPS2
    reach = lead["has"] & (acc >= lo) & (acc <= hi) & (v0 + acc * horizon > MIN_END_SPEED_MPS)
    within = (realized[reach] / commanded[reach] - 1.0).abs() <= HEADWAY_TOLERANCE
    has = lead["has"]
    return {
        "windows_with_leader": int(has.sum()),
        "reachable_windows": int(reach.sum()),
        "median_commanded_s": _median(commanded[reach]),
        "median_realized_s": _median(realized[reach]),
        "share_within_tolerance": float(within.float().mean()) if bool(reach.any()) else None,
        "median_commanded_all_leaders_s": _median(commanded[has]),
        "median_realized_all_leaders_s": _median(realized[has]),
    }


def accepted_gaps(batch: dict[str, torch.Tensor], frame: dict[str, torch.Tensor], side: torch.Tensor) -> dict:
    """Front and rear bumper-to-bumper gaps (m) [N] to the nearest present neighbour in the lane on ``side`` [N]
    (+1 left, -1 right) of each target (see the module docstring); NaN where there is none."""
    pos = batch["nbr_hist"][:, :, -1, :2]  # [N, K, 2], relative to the target
    ok = batch["nbr_mask"][:, :, -1].bool()
    lane_centre = frame["centre"] + side.unsqueeze(-1) * frame["width"].unsqueeze(-1) * frame["left"]
    offset = ((pos - lane_centre.unsqueeze(1)) * frame["left"].unsqueeze(1)).sum(-1)
    lon = (pos * frame["direction"].unsqueeze(1)).sum(-1)
    half = 0.5 * (batch["nbr_size"][..., 0] + batch["target_size"][:, :1])
    band = ok & (offset.abs() < 0.5 * frame["width"].unsqueeze(-1))
    inf = torch.full_like(lon, float("inf"))
    front = torch.where(band & (lon > 0), lon - half, inf).min(dim=1).values
    rear = torch.where(band & (lon <= 0), -lon - half, inf).min(dim=1).values
    return {
        "front": torch.where(torch.isfinite(front), front, torch.nan),
        "rear": torch.where(torch.isfinite(rear), rear, torch.nan),
    }


def gap_quantiles(v: torch.Tensor | np.ndarray | list[float]) -> dict:
    """The ``GAP_QUANTILES`` (keys q10, q50, q90; None when empty) of gaps ``v`` [N] (m) and their count, NaN and
    infinite gaps (no neighbour) left out."""
    v = np.asarray(v, dtype=np.float64)
    v = v[np.isfinite(v)]
    out: dict = {"count": int(v.size)}
    for q in GAP_QUANTILES:
        out[f"q{round(q * 100):02d}"] = float(np.quantile(v, q)) if v.size else None
    return out


def lane_change_authority(
    model: TAE, out: dict, batch: dict[str, torch.Tensor], u: torch.Tensor, generator: torch.Generator
) -> dict:
    """Lane-change probability, decoded lane-change share and their accepted gaps at scores u [N, 1]."""
    probs = torch.softmax(model.intention_logits(out["x"], u), dim=-1)
    sampled = torch.multinomial(probs, 1, generator=generator)[:, 0]
    z_int = fnn.one_hot(sampled, N_INTENTIONS).float()
    traj = model.decode({"z_int": z_int, "u": u, "z_gauss": out["z_gauss"]}, out["x"], out["lead"], rollout="numba")
    frame = target_lane_frame(batch)
    lateral = (traj[:, -1] * frame["left"]).sum(-1)
    changed = lateral.abs() > 0.5 * frame["width"]
    side = torch.sign(lateral)
    gaps = accepted_gaps(batch, frame, side)
    return {
        "p_lane_change": float((probs[:, 1] + probs[:, 2]).mean()),
        "p_left": float(probs[:, 1].mean()),
        "p_right": float(probs[:, 2].mean()),
        "sampled_lane_change_share": float((sampled > 0).float().mean()),
        "decoded_lane_change_share": float(changed.float().mean()),
        "decoded_left_share": float((changed & (side > 0)).float().mean()),
        "decoded_right_share": float((changed & (side < 0)).float().mean()),
        "decoded_lane_changes": int(changed.sum()),
        "accepted_gap_front_m": gap_quantiles(gaps["front"][changed]),
        "accepted_gap_rear_m": gap_quantiles(gaps["rear"][changed]),
    }


def _weighted_quantiles(v: np.ndarray, w: np.ndarray) -> dict:
    ok = np.isfinite(v) & (w > 0)
    v, w = v[ok], w[ok]
    out: dict = {"weight": float(w.sum())}
    for q in GAP_QUANTILES:
        value = np.quantile(v, q, weights=w, method="inverted_cdf") if v.size else None
        out[f"q{round(q * 100):02d}"] = None if value is None else float(value)
    return out


def decision_authority(decision: LaneChangeDecision, feats: dict[str, np.ndarray], u: np.ndarray) -> dict:
    """The decision's lane-change probability and accepted-gap quantiles at driver scores u [N] (see the module
    docstring)."""
    p = decision.probabilities(u, feats)
    change = p[:, 1:]  # [N, 2] left, right
    out = {
        "p_lane_change": float(change.sum(1).mean()),
        "p_left": float(change[:, 0].mean()),
        "p_right": float(change[:, 1].mean()),
    }
    for side in ("front", "rear"):
        out[f"accepted_gap_{side}_m"] = _weighted_quantiles(feats[side].ravel(), change.ravel())
    return out


@torch.no_grad()
def knob_authority(
    model: TAE,
    data: dict[str, torch.Tensor],
    seed: int = 0,
    max_windows: int = 2000,
    decision: LaneChangeDecision | None = None,
) -> dict:
    """Headway, lane-change and accepted-gap authority of the aggressiveness knob per offset of ``SWEEP_OFFSETS``
    over the first ``max_windows`` windows of ``data`` (see the module docstring); intentions are sampled from a
    generator seeded with ``seed``. With the checkpoint's ``decision``, each offset also reports it."""
    model.eval()
    n = min(max_windows, data["target_fut"].shape[0])
    batch = {k: v[:n] for k, v in data.items()}
    out = model(model_inputs(batch), rollout="numba", decode=False)
    gen = torch.Generator().manual_seed(seed)
    if decision is not None:
        feats = decision_features(batch)
        u_driver = driver_scores(
            out["u"][:, 0].numpy().astype(np.float64), batch["scene_id"].numpy(), batch["vehicle_id"].numpy()
        )
    rows = []
    for s in SWEEP_OFFSETS:
        u = out["u"] - s  # score offset s -> u - s
        row = {
            "offset_sigma": s,
            "headway": headway_authority(model, out, u),
            **lane_change_authority(model, out, batch, u, gen),
        }
        if decision is not None:
            row["decision"] = decision_authority(decision, feats, u_driver - s)
        rows.append(row)
    return {
        "windows": n,
        "offsets_sigma": list(SWEEP_OFFSETS),
        "reachable_accel_mps2": list(REACHABLE_ACCEL_MPS2),
        "headway_tolerance": HEADWAY_TOLERANCE,
        "seed": seed,
        "per_offset": rows,
    }


def population_trends(maneuvers: dict, scenario: str = "highway") -> dict | None:
    """The population's lane-change rate ratio per sigma ``exp(b)`` and gap slopes (m per sigma) from a dataset
    manifest's ``maneuvers`` entry (see the module docstring); None when it has no such bands."""
    bands = maneuvers.get("by_scenario", {}).get(scenario, {}).get("bands", {})
    rows = [(BAND_CENTRES[k], v) for k, v in bands.items() if k in BAND_CENTRES]
    rated = [(a, v["lane_changes_per_vkm"], v["lane_changes"]) for a, v in rows if v.get("lane_changes", 0) > 0]
    if len(rated) < 2:
        return None
    a, rate, weight = (np.array(c, dtype=np.float64) for c in zip(*rated, strict=True))
    slope, _ = np.polyfit(a, np.log(rate), 1, w=np.sqrt(weight))
    out = {"scenario": scenario, "band_centres": dict(BAND_CENTRES), "lane_change_log_rate_per_sigma": float(slope)}
    for side in ("front", "rear"):
        pts = [(c, v[f"gap_{side}_m_q10_50_90"][1]) for c, v in rows if v.get("lane_changes", 0) >= 5]
        if len(pts) >= 2:
            x, y = np.array(pts, dtype=np.float64).T
            out[f"gap_{side}_median_m_per_sigma"] = float(np.polyfit(x, y, 1)[0])
    return out


def population_comparison(knob: dict, maneuvers: dict) -> dict | None:
    """Per offset: the model's lane-change probability ratio to offset 0 beside the population's ``exp(b s)`` and
    whether they agree within ``POPULATION_TOLERANCE``; median accepted-gap changes beside the population's. The
    model's figures are its decision's where the knob has them (``source``), else the intention head's and the
    decoded lane changes'."""
    trends = population_trends(maneuvers)
    if trends is None:
        return None
    source = "decision" if all("decision" in r for r in knob["per_offset"]) else "intention_head"
    rows = {r["offset_sigma"]: r.get("decision", r) for r in knob["per_offset"]}
    base = rows.get(0.0)
    if base is None or not base["p_lane_change"] > 0:
        return None
    b = trends["lane_change_log_rate_per_sigma"]
    per_offset = []
    for s, r in rows.items():
        model_ratio = r["p_lane_change"] / base["p_lane_change"]
        pop_ratio = float(np.exp(b * s))
        entry = {
            "offset_sigma": s,
            "model_lane_change_ratio": model_ratio,
            "population_lane_change_ratio": pop_ratio,
            "within_tolerance": bool(abs(model_ratio / pop_ratio - 1.0) <= POPULATION_TOLERANCE),
        }
        for side in ("front", "rear"):
            m0, m1 = base[f"accepted_gap_{side}_m"].get("q50"), r[f"accepted_gap_{side}_m"].get("q50")
            slope = trends.get(f"gap_{side}_median_m_per_sigma")
            change = None if m0 is None or m1 is None else m1 - m0
            expected = None if slope is None else slope * s
            entry[f"model_gap_{side}_median_change_m"] = change
            entry[f"population_gap_{side}_median_change_m"] = expected
            if s and change is not None and expected:
                entry[f"gap_{side}_within_tolerance"] = bool(abs(change / expected - 1.0) <= POPULATION_TOLERANCE)
        per_offset.append(entry)
    return {"trends": trends, "tolerance": POPULATION_TOLERANCE, "source": source, "per_offset": per_offset}
