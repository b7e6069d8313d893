"""Intention-prediction metrics and the two baselines they are read against.

Classes are :data:`generators.labels.INTENTIONS` (0 keep, 1 left, 2 right); only labelled windows (label >= 0)
count. Sign convention (:mod:`generators.tracks`): the world ``y`` grows to the right of the direction of travel,
so "left" is the lane normal ``(dir_y, -dir_x)`` of a lane direction ``(dir_x, dir_y)``; windows are translated to
the target's present position but not rotated, so every lateral quantity here is taken along the normal of the
target's nearest lane-graph segment.

Baselines:

- majority class: always "keep" (class 0, by far the most frequent label);
- lateral velocity: "left" when the target's mean leftward velocity over the last 1 s of its history exceeds a
  threshold (m/s), "right" when its rightward one does, else "keep". The threshold maximizes balanced accuracy on
  a split other than the one reported (:func:`fit_lateral_threshold`).
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.metrics import confusion_matrix, precision_recall_fscore_support

from generators.labels import INTENTIONS
from generators.tae_features import LATERAL_WINDOW_S, lane_kinematics, nearest_lane_segment

#: Candidate thresholds of the lateral-velocity baseline (m/s).
LATERAL_THRESHOLDS_MPS = tuple(float(v) for v in np.round(np.arange(0.02, 2.001, 0.02), 2))


def classification_report(pred: np.ndarray, label: np.ndarray) -> dict:
    """Accuracy, balanced accuracy (mean recall over the classes present in ``label``), per-class recall and
    precision (None where undefined) and the confusion matrix (rows true class, columns predicted, in
    :data:`INTENTIONS` order) of predictions [N] against labels [N]; windows with label < 0 are left out."""
    pred = np.asarray(pred).astype(np.int64)
    label = np.asarray(label).astype(np.int64)
    has = label >= 0
    pred, label = pred[has], label[has]
    classes = list(range(len(INTENTIONS)))
    out: dict = {"windows": int(has.sum())}
    if not has.any():
        return {**out, "accuracy": None, "balanced_accuracy": None, "recall": None, "precision": None}
    prec, rec, _, support = precision_recall_fscore_support(
        label, pred, labels=classes, zero_division=np.nan, average=None
    )
    predicted = np.bincount(pred, minlength=len(classes))
    present = support > 0
    return {
        **out,
        "accuracy": float((pred == label).mean()),
        "balanced_accuracy": float(rec[present].mean()),
        "recall": {n: float(rec[k]) if support[k] else None for k, n in enumerate(INTENTIONS)},
        "precision": {n: float(prec[k]) if predicted[k] else None for k, n in enumerate(INTENTIONS)},
        "support": {n: int(support[k]) for k, n in enumerate(INTENTIONS)},
        "confusion_matrix": confusion_matrix(label, pred, labels=classes).tolist(),
    }


def target_lane_frame(data: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The lane-graph segment nearest each target's present position (the window origin): ``centre`` [N, 2] (m,
    window frame), unit ``direction`` [N, 2], leftward unit ``left`` [N, 2], ``width`` [N] (m) and its
    relations ``rel`` [N, 4] (predecessor, successor, left, right node index within the window; -1 none; only
    when ``data`` has ``lane_rel``)."""
    nodes = data["lane_nodes"]
    origin = torch.zeros(nodes.shape[0], 2, dtype=nodes.dtype)
    nearest, direction, left = nearest_lane_segment(origin, nodes, data["lane_mask"].bool())
    rows = torch.arange(nodes.shape[0])
    node = nodes[rows, nearest]
    frame = {"centre": node[:, :2], "direction": direction, "left": left, "width": node[:, 4]}
    if "lane_rel" in data:
        frame["rel"] = data["lane_rel"][rows, nearest].long()
    return frame


def leftward_velocity(data: dict[str, torch.Tensor]) -> np.ndarray:
    """Mean leftward velocity (m/s) of each target over the last ``LATERAL_WINDOW_S`` of its history [N]
    (negative = rightward; :func:`generators.tae_features.lane_kinematics`)."""
    hist = data["target_hist"]
    observed = torch.ones_like(hist[..., 0], dtype=torch.bool)
    kin = lane_kinematics(hist, observed, data["lane_nodes"], data["lane_mask"].bool())
    return kin[:, 1].numpy().astype(np.float64)


def lateral_prediction(v_left: np.ndarray, threshold_mps: float) -> np.ndarray:
    """Lateral-velocity baseline's classes [N]: 1 left when ``v_left`` > threshold, 2 right when < -threshold,
    else 0 keep."""
    return np.where(v_left > threshold_mps, 1, np.where(v_left < -threshold_mps, 2, 0))


def fit_lateral_threshold(v_left: np.ndarray, label: np.ndarray) -> float:
    """The threshold of ``LATERAL_THRESHOLDS_MPS`` with the highest balanced accuracy on (``v_left``, ``label``)
    (the smallest one on ties)."""
    scores = [
        classification_report(lateral_prediction(v_left, t), label)["balanced_accuracy"] or 0.0
        for t in LATERAL_THRESHOLDS_MPS
    ]
    return LATERAL_THRESHOLDS_MPS[int(np.argmax(scores))]


def intention_baselines(
    data: dict[str, torch.Tensor], fit_data: dict[str, torch.Tensor] | None, fit_split: str | None
) -> dict:
    """Reports of the majority-class baseline and (when ``fit_data``, the windows of split ``fit_split``, is given)
    of the lateral-velocity baseline with its threshold fitted there."""
    label = data["intention_label"].numpy()
    out = {"majority_class": classification_report(np.zeros_like(label), label)}
    if fit_data is not None:
        threshold = fit_lateral_threshold(leftward_velocity(fit_data), fit_data["intention_label"].numpy())
        out["lateral_velocity"] = {
            "threshold_mps": threshold,
            "threshold_fitted_on_split": fit_split,
            "history_s": LATERAL_WINDOW_S,
            **classification_report(lateral_prediction(leftward_velocity(data), threshold), label),
        }
    return out
