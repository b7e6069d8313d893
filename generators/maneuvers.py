"""Maneuver statistics of a scene: lane changes, accepted gaps, cut-ins, late braking, per aggressiveness band.

Read off :class:`~generators.tracks.SceneTracks` (10 Hz) and the drivers' ground-truth score ``headway_z``
(aggressiveness ``-z``), so the same code measures synthetic and (given scores) real scenes. Definitions:

* **Lane change**: a frame whose lane index is the left or right neighbour of the previous frame's (the recorded
  lane switches at the line crossing). Rate: lane changes per vehicle-km, the distance being the sum of speed x dt
  over observed frames.
* **Accepted gaps** at the crossing frame: bumper-to-bumper distance (m) to the new leader (nearest vehicle ahead in
  the new lane) and from the new follower (the nearest vehicle behind that now has the changer as its leader).
* **Tight cut-in**: a lane change whose new follower's time headway (front to front over its speed, the label
  definition of :mod:`generators.labels`) is below ``CUTIN_HEADWAY_S`` at the crossing.
* **Hard-braking cut-in**: a lane change after which the new follower decelerates harder than
  ``HARD_BRAKE_MPS2`` within ``FOLLOWER_WINDOW_S``.
* **Late braking**: a braking episode (deceleration at least ``BRAKE_ONSET_MPS2`` for at least
  ``BRAKE_MIN_S``) that begins while closing in on the leader with a time to collision below ``LATE_TTC_S``. 90 % of
  naturalistic followers had begun to brake before TTC reached 4.7 s (Yang, Wang & Quddus 2019, Shanghai
  naturalistic driving study); 3 s is well inside that and above the 1.5 s critical TTC of surrogate safety studies.
  The synthetic population does not brake late: the IIDM's desired gap grows with ``v dv / (2 sqrt(a b))``, so a
  driver starts braking at a TTC of at least about ``v / (2 sqrt(a b))`` plus ``H v / dv`` (above 3 s for every
  driver here), and in the dense, held-pace highway scenes braking of 1 m/s^2 for 0.5 s is itself rare (14
  episodes in 4 highway scenes of seed 0, the shortest onset TTC 7 s). The count stays as the measure of real
  or learned-model trajectories, where it does occur; on the synthetic data it is expected to be zero.
* **Approach**: the phase before a lane change commits, logged by the population's vehicles (duration, outcome).

Rates are per vehicle-km and per lane change within aggressiveness bands ``BAND_EDGES``. Per-scene results
(:func:`scene_maneuvers`) hold counts and raw gap / duration lists so that scenes combine exactly
(:func:`combine_maneuvers`). :func:`headway_kl` compares realized headway labels with a reference histogram.
"""

from __future__ import annotations

import numpy as np

from generators.labels import leaders_and_headways
from generators.tracks import DT_S, LEFT_CHANGE, RIGHT_CHANGE, SceneTracks

BAND_EDGES = (-np.inf, -1.0, 0.0, 1.0, 2.0, np.inf)  # aggressiveness score -z; bands are (lo, hi]
BANDS = tuple(f"({lo:g},{hi:g}]" for lo, hi in zip(BAND_EDGES[:-1], BAND_EDGES[1:], strict=True))
CUTIN_HEADWAY_S = 1.0
HARD_BRAKE_MPS2 = 3.0
FOLLOWER_WINDOW_S = 3.0
BRAKE_ONSET_MPS2 = 1.0
BRAKE_MIN_S = 0.5
LATE_TTC_S = 3.0
KL_BINS = 40
KL_EPS = 1e-6
COUNTS = ("vehicles", "lane_changes", "tight_cutins", "hard_brake_cutins", "late_braking", "approaches", "aborted")
LISTS = ("gap_front_m", "gap_rear_m", "approach_s", "drift_m")


def band_of(aggressiveness: np.ndarray) -> np.ndarray:
    """[N] band index (0..4) of aggressiveness scores ``-z``; bands are right-closed."""
    return np.searchsorted(np.asarray(BAND_EDGES[1:-1]), np.asarray(aggressiveness, dtype=np.float64), side="left")


def maneuver_definitions() -> dict:
    """The thresholds of the definitions above, for a manifest."""
    return {
        "bands": "aggressiveness score -z, right-closed: " + " ".join(BANDS),
        "tight_cutin_headway_s": CUTIN_HEADWAY_S,
        "hard_brake_mps2": HARD_BRAKE_MPS2,
        "follower_window_s": FOLLOWER_WINDOW_S,
        "late_braking": {"onset_mps2": BRAKE_ONSET_MPS2, "min_duration_s": BRAKE_MIN_S, "ttc_below_s": LATE_TTC_S},
        "rates": "per vehicle-km; shares per lane change",
    }


def _empty_band() -> dict:
    return {"vehicle_km": 0.0, **{k: 0 for k in COUNTS}, **{k: [] for k in LISTS}}


def scene_maneuvers(scene: SceneTracks, approaches: list | None = None) -> dict:
    """Maneuver counts of one scene per aggressiveness band.

    Args:
        scene: the tracks; ``scene.driver_params["headway_z"]`` must hold each vehicle's score.
        approaches: optional ``[z, duration_s, direction, outcome]`` rows of the scene's approach log
            (outcome 1 committed, 0 aborted).

    Returns:
        ``{band: {"vehicle_km", counts of COUNTS, lists of LISTS}}`` (JSON-ready; lists rounded to 0.01).
    """
    z = np.asarray(scene.driver_params["headway_z"], dtype=np.float64)
    band = band_of(-z)
    out = {name: _empty_band() for name in BANDS}
    speed = scene.speed
    valid = scene.valid
    km = (np.where(valid, speed, 0.0) * DT_S).sum(axis=1) / 1000.0
    accel = np.gradient(speed, DT_S, axis=1) if scene.n_frames > 1 else np.zeros_like(speed)
    for i in range(scene.n_vehicles):
        entry = out[BANDS[band[i]]]
        entry["vehicles"] += 1
        entry["vehicle_km"] += float(km[i])
    if scene.n_frames < 2:
        return _rounded(out)
    leader, headway = leaders_and_headways(scene)
    trans = scene.lane_graph.transition_matrix()
    lane = scene.lane
    both = valid[:, 1:] & valid[:, :-1] & (lane[:, 1:] >= 0) & (lane[:, :-1] >= 0)
    codes = trans[lane[:, :-1].clip(0), lane[:, 1:].clip(0)]
    change = both & ((codes == LEFT_CHANGE) | (codes == RIGHT_CHANGE))
    follow_frames = int(round(FOLLOWER_WINDOW_S / DT_S))
    for i, k in zip(*np.nonzero(change), strict=True):
        t = int(k) + 1  # first frame in the new lane
        entry = out[BANDS[band[i]]]
        entry["lane_changes"] += 1
        lead = int(leader[i, t])
        if lead >= 0:
            gap = scene.x[lead, t] - scene.x[i, t] - 0.5 * (scene.length[lead] + scene.length[i])
            entry["gap_front_m"].append(float(gap))
        behind = np.flatnonzero((leader[:, t] == i) & valid[:, t])
        if behind.size:
            j = int(behind[np.argmax(scene.x[behind, t])])
            gap = scene.x[i, t] - scene.x[j, t] - 0.5 * (scene.length[i] + scene.length[j])
            entry["gap_rear_m"].append(float(gap))
            if headway[j, t] < CUTIN_HEADWAY_S:
                entry["tight_cutins"] += 1
            seg = slice(t, min(t + follow_frames + 1, scene.n_frames))
            seen = valid[j, seg]
            if seen.any() and float(accel[j, seg][seen].min()) < -HARD_BRAKE_MPS2:
                entry["hard_brake_cutins"] += 1
        if t - 30 >= 0 and valid[i, t - 30 : t].all():
            side = -1.0 if codes[i, k] == LEFT_CHANGE else 1.0
            entry["drift_m"].append(float(side * (scene.lane_offset[i, t - 10] - scene.lane_offset[i, t - 30])))
    _late_braking(scene, leader, accel, band, out)
    for row in approaches or []:
        entry = out[BANDS[int(band_of(np.array([-row[0]]))[0])]]
        entry["approaches"] += 1
        entry["aborted"] += int(row[3] == 0)
        entry["approach_s"].append(float(row[1]))
    return _rounded(out)


def _late_braking(scene: SceneTracks, leader: np.ndarray, accel: np.ndarray, band: np.ndarray, out: dict) -> None:
    """Count late-braking onsets (module docstring) into ``out``."""
    min_frames = int(round(BRAKE_MIN_S / DT_S))
    braking = (accel <= -BRAKE_ONSET_MPS2) & scene.valid
    for i in range(scene.n_vehicles):
        b = braking[i].astype(np.int8)
        starts = np.flatnonzero(np.diff(np.concatenate([[0], b])) == 1)
        ends = np.flatnonzero(np.diff(np.concatenate([b, [0]])) == -1)
        for s, e in zip(starts, ends, strict=True):
            if e - s + 1 < min_frames or s == 0 or leader[i, s] < 0:
                continue
            lead = int(leader[i, s])
            gap = scene.x[lead, s] - scene.x[i, s] - 0.5 * (scene.length[lead] + scene.length[i])
            closing = scene.speed[i, s] - scene.speed[lead, s]
            if closing > 0.0 and gap / closing < LATE_TTC_S:
                out[BANDS[band[i]]]["late_braking"] += 1


def _rounded(out: dict) -> dict:
    for entry in out.values():
        entry["vehicle_km"] = round(entry["vehicle_km"], 4)
        for key in LISTS:
            entry[key] = [round(v, 2) for v in entry[key]]
    return out


def combine_maneuvers(scenes: list[dict]) -> dict:
    """Totals and rates over per-scene results of :func:`scene_maneuvers`.

    Returns:
        ``{"bands": {band: {...}}, "all": {...}}`` where each holds ``vehicles``, ``vehicle_km``, the counts, the
        rates per vehicle-km (``*_per_vkm``), the shares of lane changes (``*_share``), the approach abort share and
        the 10/50/90 % quantiles of the accepted gaps, approach durations and pre-crossing drifts.
    """
    totals = {name: _empty_band() for name in BANDS}
    for scene in scenes:
        for name in BANDS:
            src = scene.get(name, {})
            dst = totals[name]
            dst["vehicle_km"] += float(src.get("vehicle_km", 0.0))
            for key in COUNTS:
                dst[key] += int(src.get(key, 0))
            for key in LISTS:
                dst[key].extend(src.get(key, []))
    overall = _empty_band()
    for entry in totals.values():
        overall["vehicle_km"] += entry["vehicle_km"]
        for key in COUNTS:
            overall[key] += entry[key]
        for key in LISTS:
            overall[key].extend(entry[key])
    return {"bands": {name: _rates(entry) for name, entry in totals.items()}, "all": _rates(overall)}


def _rates(entry: dict) -> dict:
    km = entry["vehicle_km"]
    changes = entry["lane_changes"]
    out: dict = {"vehicles": entry["vehicles"], "vehicle_km": round(km, 3)}
    for key in ("lane_changes", "tight_cutins", "hard_brake_cutins", "late_braking"):
        out[key] = entry[key]
        out[f"{key}_per_vkm"] = entry[key] / km if km > 0 else None
    for key in ("tight_cutins", "hard_brake_cutins"):
        out[f"{key}_share"] = entry[key] / changes if changes else None
    out["approaches"] = entry["approaches"]
    out["aborted_share"] = entry["aborted"] / entry["approaches"] if entry["approaches"] else None
    for key in LISTS:
        values = np.asarray(entry[key], dtype=np.float64)
        out[f"{key}_q10_50_90"] = np.quantile(values, [0.1, 0.5, 0.9]).round(2).tolist() if values.size else None
    return out


def headway_edges(reference_s: np.ndarray, bins: int = KL_BINS) -> np.ndarray:
    """[bins + 1] histogram edges between the 0.5 % and 99.5 % quantiles of reference headways (s), the binning of
    :mod:`generators.headway_fit`."""
    h = np.asarray(reference_s, dtype=np.float64)
    h = h[np.isfinite(h) & (h > 0)]
    lo, hi = np.quantile(h, [0.005, 0.995])
    return np.linspace(lo, hi, bins + 1)


def headway_histogram(headways_s: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """[bins] bin probabilities of headways (s); values outside the edges count in the end bins."""
    h = np.asarray(headways_s, dtype=np.float64)
    h = h[np.isfinite(h)]
    counts, _ = np.histogram(np.clip(h, edges[0], edges[-1]), bins=edges)
    return counts / max(counts.sum(), 1)


def lognormal_histogram(mu: float, sigma: float, bins: int = KL_BINS) -> tuple[np.ndarray, np.ndarray]:
    """Edges (0.5 %-99.5 % quantiles) and bin probabilities of a log-normal headway prior (mean/std of ln s); the
    tails beyond the edges count in the end bins, as in :func:`headway_histogram`."""
    from scipy import stats

    dist = stats.lognorm(sigma, 0.0, np.exp(mu))
    edges = np.linspace(dist.ppf(0.005), dist.ppf(0.995), bins + 1)
    p = np.diff(dist.cdf(edges))
    p[0] += dist.cdf(edges[0])
    p[-1] += dist.sf(edges[-1])
    return edges, p / p.sum()


def headway_kl(realized_s: np.ndarray, edges: np.ndarray, reference_p: np.ndarray, eps: float = KL_EPS) -> float:
    """KL(realized || reference) of headway histograms on ``edges``, with ``eps`` added to every bin probability.

    Args:
        realized_s: [N] realized headways (s), e.g. the steady-following labels.
        edges: [B + 1] bin edges (:func:`headway_edges` of the reference sample, or :func:`lognormal_histogram`).
        reference_p: [B] reference bin probabilities.
    """
    return histogram_kl(headway_histogram(realized_s, edges), reference_p, eps)


def histogram_kl(p: np.ndarray, q: np.ndarray, eps: float = KL_EPS) -> float:
    """KL(p || q) of two histograms' bin probabilities [B] on the same bins, with ``eps`` added to every bin
    probability before both are renormalized."""
    p = np.asarray(p, dtype=np.float64) + eps
    q = np.asarray(q, dtype=np.float64) + eps
    p, q = p / p.sum(), q / q.sum()
    return float(np.sum(p * np.log(p / q)))
