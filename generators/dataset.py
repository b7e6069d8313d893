"""The one on-disk dataset format of tae-stress, its writer, reader and torch ``Dataset``.

A dataset is a directory::

    DIR/manifest.json             schema version, units, frequency, source, generator config, seed, splits, stats
    DIR/shards/scene_00000.safetensors   all windows of scene 0 (arrays below, first axis = window)
    ...

Every shard holds the windows of exactly one scene, and splits are assigned per scene, so no scene has windows in
two splits. Shards are safetensors files (no pickle; byte-identical for identical content) written atomically.

Arrays of a shard (N windows; H = 20 history, F = 30 future, K = 8 neighbours, M = 64 lane nodes):

=================  ==============  =========  ===============================================================
name               shape           dtype      meaning (units)
=================  ==============  =========  ===============================================================
target_hist        [N, H, 5]       float32    x, y (m, relative to ``origin``), vx, vy (m/s), heading (rad)
target_fut         [N, F, 2]       float32    future x, y (m, relative to ``origin``)
target_size        [N, 2]          float32    length, width (m)
nbr_hist           [N, K, H, 5]    float32    neighbour histories, same features and frame; 0 where masked
nbr_mask           [N, K, H]       bool       neighbour observed at that frame
nbr_size           [N, K, 2]       float32    neighbour length, width (m); 0 for empty slots
lane_nodes         [N, M, 5]       float32    segment centre x, y (m, relative), direction dx, dy, width (m)
lane_rel           [N, M, 4]       int16      local index of predecessor, successor, left, right node; -1 none
lane_mask          [N, M]          bool       lane node slot used
origin             [N, 2]          float64    world position of the target at the present frame (m)
headway_label      [N]             float32    time headway label (s); NaN = unlabelled
intention_label    [N]             int8       0 keep, 1 left, 2 right; -1 = unlabelled
scene_id           [N]             int32      scene number within the dataset
vehicle_id         [N]             int64      vehicle id within the scene
present_frame      [N]             int32      frame index of the present (last history) frame in the scene
gt_*               [N]             float32    evaluation-only true driver parameters; never a training label
=================  ==============  =========  ===============================================================
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from pathlib import Path

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load_file, save_file
from torch.utils.data import Dataset

from generators.atomic_io import atomic_path, atomic_write_json
from generators.errors import BadInput
from generators.labels import INTENTIONS
from generators.windows import (
    FUTURE_STEPS,
    HISTORY_STEPS,
    LANE_FEATURES,
    MAX_LANE_NODES,
    MAX_NEIGHBOURS,
    STATE_FEATURES,
)

SCHEMA_VERSION = 1
MANIFEST_NAME = "manifest.json"
SHARD_DIR = "shards"
SPLITS = ("train", "val", "test")
REQUIRED_ARRAYS = (
    "target_hist",
    "target_fut",
    "target_size",
    "nbr_hist",
    "nbr_mask",
    "nbr_size",
    "lane_nodes",
    "lane_rel",
    "lane_mask",
    "origin",
    "headway_label",
    "intention_label",
    "scene_id",
    "vehicle_id",
    "present_frame",
)
UNITS = {
    "position": "m",
    "velocity": "m/s",
    "heading": "rad",
    "time_headway": "s",
    "size": "m",
    "frequency": "Hz",
}


def shard_name(scene_index: int) -> str:
    """File name (relative to the dataset directory) of the shard of a scene."""
    return f"{SHARD_DIR}/scene_{scene_index:05d}.safetensors"


def write_shard(root: Path, scene_index: int, arrays: dict[str, np.ndarray]) -> tuple[str, str]:
    """Write one scene's windows atomically. Returns (relative file name, sha256 of the file)."""
    missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
    if missing:
        raise ValueError(f"shard of scene {scene_index} lacks arrays {missing}")
    rel = shard_name(scene_index)
    path = Path(root) / rel
    with atomic_path(path) as tmp:
        save_file({k: np.ascontiguousarray(v) for k, v in arrays.items()}, tmp, metadata={"scene_id": str(scene_index)})
    return rel, file_sha256(path)


def file_sha256(path: Path) -> str:
    """Hex sha256 of a file."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_shard(path: Path) -> dict[str, np.ndarray]:
    """Load a shard; raise ``ValueError`` naming the file if it is missing, truncated or lacks arrays."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"shard {path} does not exist; the dataset is incomplete (rerun with --resume)")
    try:
        arrays = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as exc:
        raise BadInput(
            f"shard {path} is not a readable safetensors file ({exc}); delete it and rerun with --resume"
        ) from exc
    missing = [k for k in REQUIRED_ARRAYS if k not in arrays]
    if missing:
        raise BadInput(f"shard {path} lacks arrays {missing}; it was not written by this version of tae-stress")
    return arrays


def assign_splits(n_scenes: int, seed: int, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)) -> list[str]:
    """Split name of every scene: a seeded permutation cut by ``fractions``; val and test get a scene if n >= 3."""
    order = np.random.default_rng([seed, 0x5EED]).permutation(n_scenes)
    n_test = int(round(fractions[2] * n_scenes))
    n_val = int(round(fractions[1] * n_scenes))
    if n_scenes >= 3:
        n_test, n_val = max(n_test, 1), max(n_val, 1)
    out = ["train"] * n_scenes
    for rank, scene in enumerate(order):
        if rank < n_test:
            out[scene] = "test"
        elif rank < n_test + n_val:
            out[scene] = "val"
    return out


def dataset_statistics(shards: Iterable[dict[str, np.ndarray]]) -> dict:
    """Label rates, intention class balance and headway statistics over all windows of the given shards."""
    hw_parts, it_parts = [], []
    for arrays in shards:
        hw_parts.append(arrays["headway_label"])
        it_parts.append(arrays["intention_label"])
    hw = np.concatenate(hw_parts) if hw_parts else np.zeros(0, np.float32)
    it = np.concatenate(it_parts) if it_parts else np.zeros(0, np.int8)
    n = int(hw.size)
    labelled_hw = hw[np.isfinite(hw)].astype(np.float64)
    counts = {name: int((it == k).sum()) for k, name in enumerate(INTENTIONS)}
    n_int = sum(counts.values())
    stats = {
        "windows": n,
        "headway_label_rate": float(labelled_hw.size / n) if n else 0.0,
        "intention_label_rate": float(n_int / n) if n else 0.0,
        "intention_counts": counts,
        "intention_balance": {k: (v / n_int if n_int else 0.0) for k, v in counts.items()},
    }
    if labelled_hw.size:
        logs = np.log(labelled_hw[labelled_hw > 0])
        stats["headway_s"] = {
            "mean": float(labelled_hw.mean()),
            "median": float(np.median(labelled_hw)),
            "std": float(labelled_hw.std()),
            "p05": float(np.quantile(labelled_hw, 0.05)),
            "p95": float(np.quantile(labelled_hw, 0.95)),
            "lognormal_mu": float(logs.mean()),
            "lognormal_sigma": float(logs.std()),
        }
    return stats


def base_manifest(source: str, generator: dict, seed: int | None) -> dict:
    """The manifest fields every dataset has, before its shards are listed."""
    return {
        "format": "tae-stress-windows",
        "schema_version": SCHEMA_VERSION,
        "frequency_hz": 10,
        "history_steps": HISTORY_STEPS,
        "future_steps": FUTURE_STEPS,
        "max_neighbours": MAX_NEIGHBOURS,
        "max_lane_nodes": MAX_LANE_NODES,
        "state_features": list(STATE_FEATURES),
        "lane_features": list(LANE_FEATURES),
        "intentions": list(INTENTIONS),
        "units": UNITS,
        "frame": "x along the road, y lateral to the right of travel; positions relative to the target's present",
        "source": source,
        "generator": generator,
        "seed": seed,
    }


def finalize_dataset(root: Path, manifest: dict, scenes: list[dict], split_seed: int) -> dict:
    """Assign splits, compute statistics from the shards and write ``manifest.json`` atomically.

    Args:
        root: dataset directory.
        manifest: output of :func:`base_manifest` plus any extra fields (such as the headway fit).
        scenes: one dict per scene, in scene order, with at least ``file``, ``sha256`` and ``windows``.
        split_seed: seed of the scene-to-split assignment.
    """
    root = Path(root)
    splits = assign_splits(len(scenes), split_seed)
    shards = []
    for scene, split in zip(scenes, splits, strict=True):
        shards.append({**scene, "split": split})
    stats = dataset_statistics(read_shard(root / s["file"]) for s in shards)
    stats["per_split_windows"] = {sp: sum(s["windows"] for s in shards if s["split"] == sp) for sp in SPLITS}
    out = {**manifest, "shards": shards, "stats": stats}
    atomic_write_json(root / MANIFEST_NAME, out)
    return out


def load_manifest(root: Path) -> dict:
    """Read and check a dataset manifest; errors name the problem and the fix."""
    path = Path(root) / MANIFEST_NAME
    if not path.is_file():
        raise BadInput(
            f"{root} is not a tae-stress dataset: {MANIFEST_NAME} is missing (make one with "
            "`tae-stress data synth` or `tae-stress data import`, or finish an interrupted one with --resume)"
        )
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise BadInput(f"{path} is not valid JSON ({exc})") from exc
    if manifest.get("format") != "tae-stress-windows":
        raise BadInput(f"{path} is not a tae-stress dataset manifest (format={manifest.get('format')!r})")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        raise BadInput(
            f"{path} has schema version {manifest.get('schema_version')!r}, this tae-stress reads {SCHEMA_VERSION}; "
            "regenerate the dataset"
        )
    return manifest


def load_split(root: Path, split: str) -> dict[str, np.ndarray]:
    """All windows of one split concatenated: the arrays of the shard table, first axis = window."""
    if split not in SPLITS:
        raise BadInput(f"split must be one of {SPLITS}, got {split!r}")
    root = Path(root)
    manifest = load_manifest(root)
    parts = [read_shard(root / s["file"]) for s in manifest["shards"] if s["split"] == split]
    if not parts:
        raise BadInput(f"dataset {root} has no scenes in split {split!r}; make it with more scenes")
    keys = sorted(set.intersection(*(set(p) for p in parts)))
    return {k: np.concatenate([p[k] for p in parts]) for k in keys}


class WindowDataset(Dataset):
    """A torch ``Dataset`` over one split of a dataset directory; items are dicts of tensors (one window each).

    ``torch.utils.data.DataLoader`` with the default collate stacks the dicts into batches.
    """

    def __init__(self, root: str | os.PathLike, split: str = "train") -> None:
        import torch

        super().__init__()
        self.root = Path(root)
        self.split = split
        self.manifest = load_manifest(self.root)
        arrays = load_split(self.root, split)
        self.arrays = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
        self._n = int(next(iter(arrays.values())).shape[0])

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, index: int) -> dict:
        return {k: v[index] for k, v in self.arrays.items()}
