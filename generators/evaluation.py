"""Evaluation of a TAE checkpoint on a dataset split, against baselines (``tae-stress eval-generator``).

Models and settings are compared and chosen on the validation split; the test split is for the chosen model,
reported once. Metrics (all on the same windows):

- prediction: ADE / FDE at 3 s (m) of the decoding of the encoded latents (the autoencoder's reconstruction, which
  training's val figures and model selection read; TAE's intention as the encoded probabilities), of the most-likely
  behavior mode (``most_likely_mode_*``: TAE's most probable intention as one-hot; the same trajectory for the
  vanilla AAE) and minADE / minFDE over the six behavior modes;
- behavior prediction: intention accuracy, balanced accuracy, per-class recall and precision and the confusion
  matrix (:mod:`generators.intention_metrics`), beside a majority-class and a lateral-velocity baseline;
  aggressiveness MSE (s^2) and MSE / label variance;
- generation diversity (the paper's Table I): number of DPGMM clusters (scikit-learn's Dirichlet-process
  ``BayesianGaussianMixture``) whose weight exceeds 0.05 / 0.03 / 0.01, over the six generated trajectories per
  window (PCA-reduced, standardized), and over the logged futures. Both models generate alike: the encoded latent
  for the first trajectory and the remaining (Gaussian) latent drawn from its prior for the other five; TAE also
  edits its behavior latents (aggressive, conservative, left, right, forward), the vanilla AAE has none. TAE's
  count over its prediction modes (encoded remaining latent for all six) is reported too
  (``dpgmm_clusters_encoded_remaining``);
- controllability: per window with a leader, Spearman correlation between the aggressiveness offset (prior-sigma
  units, higher = more aggressive) and the generated trajectory's gap to the (constant-velocity) leader at 3 s and
  its mean acceleration, averaged over windows; for forced intentions, the share of feasible windows (a lane exists
  on that side) whose generated lateral displacement at 3 s goes the commanded way by at least 1 m;
- knob authority, open loop (:mod:`generators.knob_authority`): per offset, commanded vs realized 3 s time
  headway, lane-change probability and decoded lane-change share, accepted gaps of the decoded lane changes;
- constant velocity: the baseline ADE / FDE.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy import stats
from sklearn.decomposition import PCA
from sklearn.mixture import BayesianGaussianMixture

from generators.atomic_io import json_safe
from generators.errors import BadInput
from generators.intention_metrics import classification_report, intention_baselines, target_lane_frame
from generators.knob_authority import SWEEP_OFFSETS, knob_authority, population_comparison
from generators.latent_sets import candidate_latents, decode_latent_sets, generation_latents
from generators.tae import TAE
from generators.training import _to_tensors, model_inputs

DPGMM_THRESHOLDS = (0.05, 0.03, 0.01)
LATERAL_COMMAND_M = 1.0


def constant_velocity(data: dict[str, torch.Tensor], steps: int = 30) -> torch.Tensor:
    """Constant-velocity futures [N, F, 2] (m) from the present velocity."""
    t = torch.arange(1, steps + 1, dtype=torch.float32) * 0.1
    return data["target_hist"][:, -1, 2:4].unsqueeze(1) * t.view(1, -1, 1)


def displacement_errors(pred: torch.Tensor, truth: torch.Tensor) -> dict[str, float]:
    """ADE and FDE (m) of [N, F, 2] predictions; with [N, K, F, 2] also minADE / minFDE over K."""
    if pred.dim() == 4:
        err = (pred - truth.unsqueeze(1)).norm(dim=-1)
        return {
            "min_ade_m": float(err.mean(-1).min(1).values.mean()),
            "min_fde_m": float(err[..., -1].min(1).values.mean()),
        }
    err = (pred - truth).norm(dim=-1)
    return {"ade_m": float(err.mean()), "fde_m": float(err[:, -1].mean())}


@torch.no_grad()
def run_model(model: TAE, data: dict[str, torch.Tensor], batch_size: int = 1024, seed: int = 0) -> dict:
    """Encodings and trajectories of every window (tensors concatenated over batches): ``encoded`` [N, F, 2] decodes
    the encoded latents, ``cands`` [N, 6, F, 2] the six behavior modes with the encoded remaining latent
    (``most_likely`` is the first), ``generated`` the :func:`generation_latents` (generation diversity)."""
    model.eval()
    gen = torch.Generator().manual_seed(seed)
    parts: dict[str, list] = {}
    n = data["target_fut"].shape[0]
    for s in range(0, n, batch_size):
        b = {k: v[s : s + batch_size] for k, v in data.items()}
        out = model(model_inputs(b), rollout="numba")
        lat = candidate_latents(model, out, gen)
        cands = decode_latent_sets(model, out, lat, rollout="numba")
        rec = {"encoded": out["traj"], "cands": cands, "most_likely": cands[:, 0], "generated": cands}
        if not model.vanilla:
            rec["generated"] = decode_latent_sets(model, out, generation_latents(model, out, gen), rollout="numba")
            rec.update(int_logits=out["int_logits"], tau=out["tau"][:, 0], u=out["u"][:, 0])
            rec["has_leader"] = out["lead"]["has"]
        for k, v in rec.items():
            parts.setdefault(k, []).append(v)
    return {k: torch.cat(v) for k, v in parts.items()}


def behavior_metrics(res: dict, data: dict[str, torch.Tensor]) -> dict:
    """Intention metrics (:func:`classification_report` of the encoded intention) and aggressiveness MSE against
    the labels."""
    report = classification_report(res["int_logits"].argmax(-1).numpy(), data["intention_label"].numpy())
    hw = data["headway_label"]
    ok = torch.isfinite(hw)
    mse = float(((res["tau"][ok] - hw[ok]) ** 2).mean())
    var = float(hw[ok].var())
    return {
        "intention_accuracy": report["accuracy"],
        "intention_balanced_accuracy": report["balanced_accuracy"],
        "intention_recall": report["recall"],
        "intention_precision": report["precision"],
        "intention_confusion_matrix": report.get("confusion_matrix"),
        "intention_windows": report["windows"],
        "aggressiveness_mse_s2": mse,
        "aggressiveness_label_var_s2": var,
        "aggressiveness_mse_over_var": mse / var if var > 0 else None,
        "aggressiveness_windows": int(ok.sum()),
    }


def dpgmm_cluster_counts(trajs: np.ndarray, seed: int = 0, max_components: int = 30, max_points: int = 6000) -> dict:
    """DPGMM cluster counts at ``DPGMM_THRESHOLDS`` for trajectories [N, F, 2] (m)."""
    rng = np.random.default_rng(seed)
    flat = trajs.reshape(trajs.shape[0], -1).astype(np.float64)
    if flat.shape[0] > max_points:
        flat = flat[rng.choice(flat.shape[0], max_points, replace=False)]
    flat = (flat - flat.mean(0)) / (flat.std(0) + 1e-6)
    reduced = PCA(n_components=min(6, flat.shape[1]), random_state=seed).fit_transform(flat)
    mix = BayesianGaussianMixture(
        n_components=max_components,
        weight_concentration_prior_type="dirichlet_process",
        max_iter=300,
        random_state=seed,
    ).fit(reduced)
    return {f"{t:.2f}": int((mix.weights_ > t).sum()) for t in DPGMM_THRESHOLDS}


@torch.no_grad()
def controllability(model: TAE, data: dict[str, torch.Tensor], max_windows: int = 2000) -> dict:
    """Spearman of offset vs gap / mean acceleration, and forced-intention success rates (see module docstring)."""
    model.eval()
    n = min(max_windows, data["target_fut"].shape[0])
    b = {k: v[:n] for k, v in data.items()}
    out = model(model_inputs(b), rollout="numba")
    lead = out["lead"]
    offsets = torch.tensor(SWEEP_OFFSETS)
    k = len(SWEEP_OFFSETS)
    most = torch.nn.functional.one_hot(out["z_int"].argmax(-1), 3).float()
    lat = {
        "z_int": most.unsqueeze(1).expand(-1, k, -1),
        "u": (out["u"] - offsets.view(1, -1)).unsqueeze(-1),  # score offset s -> u - s
        "z_gauss": out["z_gauss"].unsqueeze(1).expand(-1, k, -1),
    }
    trajs = decode_latent_sets(model, out, lat, rollout="numba")  # [n, k, F, 2]
    horizon = trajs.shape[2] * 0.1
    lead_end = lead["gap"].unsqueeze(1) + lead["speed"].unsqueeze(1) * horizon
    gap_end = (lead_end - trajs[:, :, -1, 0]).numpy()
    v_start = lead["v0"][:, 0].unsqueeze(1)
    v_end = (trajs[:, :, -1, 0] - trajs[:, :, -2, 0]) / 0.1
    mean_acc = ((v_end - v_start) / horizon).numpy()
    has = lead["has"].numpy()
    rho_gap, rho_acc = [], []
    for i in np.flatnonzero(has):
        if np.ptp(gap_end[i]) > 1e-6:
            rho_gap.append(stats.spearmanr(SWEEP_OFFSETS, gap_end[i]).statistic)
        if np.ptp(mean_acc[i]) > 1e-6:
            rho_acc.append(stats.spearmanr(SWEEP_OFFSETS, mean_acc[i]).statistic)
    # forced intentions: feasible when the target's nearest lane node has a neighbour on that side
    rel = target_lane_frame(b)["rel"]  # [n, 4]
    forced = {}
    for name, cls, col, sign in (("left", 1, 2, -1.0), ("right", 2, 3, 1.0)):
        feasible = rel[:, col] >= 0
        latf = {
            "z_int": torch.nn.functional.one_hot(torch.full((n,), cls), 3).float().unsqueeze(1),
            "u": out["u"].unsqueeze(1),
            "z_gauss": out["z_gauss"].unsqueeze(1),
        }
        lat_end = decode_latent_sets(model, out, latf, rollout="numba")[:, 0, -1, 1]
        ok = (sign * lat_end >= LATERAL_COMMAND_M) & feasible
        forced[name] = {
            "feasible_windows": int(feasible.sum()),
            "success_rate": float(ok.sum() / feasible.sum()) if bool(feasible.any()) else None,
        }
    return {
        "offsets_sigma": list(SWEEP_OFFSETS),
        "windows_with_leader": int(has.sum()),
        "spearman_offset_vs_gap": float(np.mean(rho_gap)) if rho_gap else None,
        "spearman_offset_vs_mean_accel": float(np.mean(rho_acc)) if rho_acc else None,
        "mean_gap_m_per_offset": [float(v) for v in gap_end[has].mean(0)] if has.any() else None,
        "forced_intention": forced,
    }


def evaluate(
    models: dict[str, TAE],
    arrays: dict[str, np.ndarray],
    seed: int = 0,
    max_windows: int | None = None,
    diversity_windows: int = 1000,
    dpgmm_repeats: int = 1,
    baseline_fit: dict[str, np.ndarray] | None = None,
    baseline_fit_split: str | None = None,
    knob_windows: int = 2000,
    maneuvers: dict | None = None,
    decisions: dict | None = None,
) -> dict:
    """All metrics for each named model and the baselines on windows ``arrays``.

    With ``dpgmm_repeats`` > 1, each model's generated trajectories are also clustered with DPGMM seeds ``seed`` ...
    ``seed + dpgmm_repeats - 1`` (``dpgmm_clusters_per_seed``; ``dpgmm_clusters`` is the first).
    ``baseline_fit``: the windows of another split (named ``baseline_fit_split``) on which the lateral-velocity
    intention baseline's threshold is chosen; without it only the majority-class baseline is reported.
    ``knob_windows``: windows of the knob-authority sweep. ``maneuvers``: the dataset manifest's maneuver
    statistics, against which the knob's lane-change and gap trends are compared (``population_comparison``).
    ``decisions``: per model name, its checkpoint's lane-change decision (:mod:`generators.lane_change_decision`),
    reported by the knob authority."""
    if dpgmm_repeats < 1:
        raise BadInput(f"dpgmm_repeats must be >= 1, got {dpgmm_repeats}; pass --dpgmm-repeats 1 or more")
    if max_windows:
        arrays = {k: v[:max_windows] for k, v in arrays.items()}
    data = _to_tensors(arrays)
    truth = data["target_fut"]
    result: dict = {"windows": int(truth.shape[0])}
    cv = constant_velocity(data)
    result["constant_velocity"] = displacement_errors(cv, truth)
    fit = _to_tensors(baseline_fit) if baseline_fit is not None else None
    result["intention_baselines"] = intention_baselines(data, fit, baseline_fit_split)
    result["logged_dpgmm_clusters"] = dpgmm_cluster_counts(truth[: diversity_windows * 6].numpy(), seed)
    for name, model in models.items():
        res = run_model(model, data, seed=seed)
        mode = displacement_errors(res["most_likely"], truth)
        entry = {
            **displacement_errors(res["encoded"], truth),
            **{f"most_likely_mode_{k}": v for k, v in mode.items()},
            **displacement_errors(res["cands"], truth),
        }
        gen = res["generated"][:diversity_windows].reshape(-1, *truth.shape[1:]).numpy()
        entry["dpgmm_clusters"] = dpgmm_cluster_counts(gen, seed)
        if dpgmm_repeats > 1:
            rest = [dpgmm_cluster_counts(gen, seed + r) for r in range(1, dpgmm_repeats)]
            entry["dpgmm_clusters_per_seed"] = [entry["dpgmm_clusters"], *rest]
        if not model.vanilla:
            modes = res["cands"][:diversity_windows].reshape(-1, *truth.shape[1:]).numpy()
            entry["dpgmm_clusters_encoded_remaining"] = dpgmm_cluster_counts(modes, seed)
            entry.update(behavior_metrics(res, data))
            entry["controllability"] = controllability(model, data)
            entry["knob_authority"] = knob_authority(
                model, data, seed=seed, max_windows=knob_windows, decision=(decisions or {}).get(name)
            )
            if maneuvers:
                entry["population_comparison"] = population_comparison(entry["knob_authority"], maneuvers)
        result[name] = entry
    return json_safe(result)


def longitudinal_errors(pred: torch.Tensor, truth: torch.Tensor) -> dict[str, float]:
    """ADE / FDE (m) of the longitudinal coordinate only (for car-following data without lateral positions)."""
    err = (pred[..., 0] - truth[..., 0]).abs()
    return {"ade_m": float(err.mean()), "fde_m": float(err[:, -1].mean())}


def evaluate_real_pairs(model: TAE, pairs_dir: str, work_dir: str) -> dict:
    """ADE / FDE (longitudinal) of TAE's decoding of its encoded latents and of constant velocity on the held-out
    ``test/`` split of NGSIM car-following pairs (imported into ``work_dir``). Never trains or tunes on that split."""
    from generators import dataset as ds
    from generators.real_data import import_dataset

    import_dataset("cf-pairs", pairs_dir, work_dir, progress=False)
    arrays = ds.load_split(work_dir, "test")
    data = _to_tensors(arrays)
    res = run_model(model, data)
    return json_safe(
        {
            "windows": int(data["target_fut"].shape[0]),
            "tae": longitudinal_errors(res["encoded"], data["target_fut"]),
            "constant_velocity": longitudinal_errors(constant_velocity(data), data["target_fut"]),
        }
    )


def _fmt(v: object, digits: int = 3) -> str:
    return f"{v:.{digits}f}" if isinstance(v, float) else ("-" if v is None else str(v))


def intention_table(result: dict) -> list[str]:
    """Markdown rows: intention accuracy, balanced accuracy and per-class recall of each TAE model and the
    baselines of :func:`evaluate`."""
    rows = [
        "| intention (labelled windows) | accuracy | balanced acc | recall keep | recall left | recall right |",
        "|---|---|---|---|---|---|",
    ]
    entries = [(k, v, "intention_") for k, v in result.items() if isinstance(v, dict) and "intention_recall" in v]
    base = result.get("intention_baselines", {})
    for key, label in (("majority_class", "majority class (keep)"), ("lateral_velocity", "lateral velocity")):
        if key in base:
            b = base[key]
            if key == "lateral_velocity":
                label += f" ({b['threshold_mps']:.2f} m/s, fitted on {b['threshold_fitted_on_split']})"
            entries.append((label, b, ""))
    for name, e, pre in entries:
        rec = e.get(f"{pre}recall") or {}
        acc = e.get("intention_accuracy" if pre else "accuracy")
        rows.append(
            f"| {name} | {_fmt(acc)} | {_fmt(e.get(f'{pre}balanced_accuracy'))} | {_fmt(rec.get('keep'))} | "
            f"{_fmt(rec.get('left'))} | {_fmt(rec.get('right'))} |"
        )
    return rows


def knob_table(name: str, knob: dict) -> list[str]:
    """Markdown rows of a model's knob authority (:func:`generators.knob_authority.knob_authority`)."""
    lo, hi = knob["reachable_accel_mps2"]
    tol = round(100 * knob["headway_tolerance"])
    rows = [
        f"| {name}: offset (sigma) | commanded tau (s) | realized tau (s) | within {tol} % (reachable: a in "
        f"[{lo:g}, {hi:g}] m/s^2) | p(lane change) | decoded lane changes | front gap q10/50/90 (m) | "
        "rear gap q10/50/90 (m) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in knob["per_offset"]:
        h = r["headway"]

        def q(g: dict) -> str:
            return "/".join(_fmt(g[k], 1) for k in ("q10", "q50", "q90"))

        rows.append(
            f"| {r['offset_sigma']:+.1f} | {_fmt(h['median_commanded_s'], 2)} | {_fmt(h['median_realized_s'], 2)} | "
            f"{_fmt(h['share_within_tolerance'])} (n={h['reachable_windows']}) | {_fmt(r['p_lane_change'])} | "
            f"{_fmt(r['decoded_lane_change_share'])} | {q(r['accepted_gap_front_m'])} | "
            f"{q(r['accepted_gap_rear_m'])} |"
        )
    return rows


def markdown_table(result: dict) -> str:
    """The headline figures of :func:`evaluate` as markdown tables: prediction and diversity per model, intention
    against the baselines, and the knob authority of each TAE model."""
    names = [k for k, v in result.items() if isinstance(v, dict) and "ade_m" in v and k != "real_data"]
    rows = [
        "| model | ADE (m) | FDE (m) | minADE6 | minFDE6 | intention acc | intention bal. acc | agg MSE/var | "
        "DPGMM 0.05/0.03/0.01 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in names:
        e = result[name]
        clusters = e.get("dpgmm_clusters", {})
        dp = "/".join(str(clusters.get(f"{t:.2f}", "-")) for t in DPGMM_THRESHOLDS) if clusters else "-"
        cols = ("ade_m", "fde_m", "min_ade_m", "min_fde_m", "intention_accuracy", "intention_balanced_accuracy")
        rows.append(
            f"| {name} | "
            + " | ".join(_fmt(e.get(c)) for c in cols)
            + f" | {_fmt(e.get('aggressiveness_mse_over_var'))}"
            f" | {dp} |"
        )
    for name in names:
        modes = result[name].get("dpgmm_clusters_encoded_remaining")
        if modes:
            counts = "/".join(str(modes[f"{t:.2f}"]) for t in DPGMM_THRESHOLDS)
            rows.append(f"| {name}, six prediction modes (encoded remaining latent) | | | | | | | | {counts} |")
    logged = result.get("logged_dpgmm_clusters")
    if logged:
        rows.append(
            "| logged futures | | | | | | | | " + "/".join(str(logged[f"{t:.2f}"]) for t in DPGMM_THRESHOLDS) + " |"
        )
    blocks = ["\n".join(rows), "\n".join(intention_table(result))]
    for name in names:
        if "knob_authority" in result[name]:
            blocks.append("\n".join(knob_table(name, result[name]["knob_authority"])))
    return "\n\n".join(blocks)
