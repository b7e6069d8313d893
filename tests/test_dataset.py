"""The dataset format: determinism, resumption, splits, reading and clear errors."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from generators import dataset as ds
from generators.synth import SynthConfig, synthesize
from tests.conftest import TINY


def _shard_bytes(root):
    return {p.name: p.read_bytes() for p in sorted((root / ds.SHARD_DIR).glob("*.safetensors"))}


def test_same_seed_same_bytes_and_different_seed_differs(tmp_path, tiny_dataset):
    root, manifest = tiny_dataset
    again = tmp_path / "again"
    synthesize(again, SynthConfig(scenes=3, seed=0, scenario="mixed", **TINY), workers=2, progress=False)
    assert _shard_bytes(root) == _shard_bytes(again)
    assert (root / ds.MANIFEST_NAME).read_bytes() == (again / ds.MANIFEST_NAME).read_bytes()
    other = tmp_path / "other"
    synthesize(other, SynthConfig(scenes=3, seed=1, scenario="mixed", **TINY), progress=False)
    a, b = _shard_bytes(root), _shard_bytes(other)
    assert all(a[k] != b[k] for k in a)


def test_resume_after_interruption_gives_identical_dataset(tmp_path, tiny_dataset):
    root, _ = tiny_dataset
    broken = tmp_path / "broken"
    shutil.copytree(root, broken)
    (broken / ds.MANIFEST_NAME).unlink()
    (broken / ds.shard_name(1)).unlink()  # a scene in flight when the job was killed
    (broken / ds.SHARD_DIR / ".scene_00001.safetensors.abc.tmp").write_bytes(b"partial")
    (broken / ds.shard_name(2)).write_bytes(b"truncated")  # a corrupt shard is redone
    with pytest.raises(ValueError, match="--resume"):
        synthesize(broken, SynthConfig(scenes=3, seed=0, scenario="mixed", **TINY), progress=False)
    with pytest.raises(ValueError, match="seed"):
        synthesize(broken, SynthConfig(scenes=3, seed=5, scenario="mixed", **TINY), resume=True, progress=False)
    synthesize(broken, SynthConfig(scenes=3, seed=0, scenario="mixed", **TINY), resume=True, progress=False)
    assert _shard_bytes(root) == _shard_bytes(broken)
    assert (root / ds.MANIFEST_NAME).read_bytes() == (broken / ds.MANIFEST_NAME).read_bytes()


def test_manifest_contents(tiny_dataset):
    _, manifest = tiny_dataset
    assert manifest["schema_version"] == ds.SCHEMA_VERSION
    assert manifest["frequency_hz"] == 10
    assert manifest["units"]["position"] == "m"
    assert manifest["generator"]["seed"] == 0
    prior = manifest["headway_prior"]
    assert prior["best"] == "lognormal"
    assert prior["lognormal"]["kl"] < prior["normal"]["kl"]
    stats = manifest["stats"]
    assert stats["windows"] == sum(s["windows"] for s in manifest["shards"])
    assert 0.0 < stats["headway_label_rate"] < 1.0
    assert 0.0 < stats["intention_label_rate"] < 1.0
    assert sorted(s["split"] for s in manifest["shards"]) == ["test", "train", "val"]


def test_torch_dataset_and_splits_by_scene(tiny_dataset):
    root, manifest = tiny_dataset
    seen = {}
    for split in ds.SPLITS:
        data = ds.WindowDataset(root, split)
        item = data[0]
        assert item["target_hist"].shape == (20, 5) and item["target_hist"].dtype == torch.float32
        assert item["nbr_hist"].shape == (8, 20, 5)
        assert item["lane_nodes"].shape == (64, 5)
        assert item["intention_label"].dtype == torch.int8
        seen[split] = set(data.arrays["scene_id"].tolist())
        batch = next(iter(DataLoader(data, batch_size=4)))
        assert batch["target_fut"].shape == (4, 30, 2)
    assert not (seen["train"] & seen["val"]) and not (seen["train"] & seen["test"]) and not (seen["val"] & seen["test"])
    assert len(ds.WindowDataset(root, "train")) == manifest["stats"]["per_split_windows"]["train"]


def test_ground_truth_is_kept_apart_from_labels(tiny_dataset):
    root, _ = tiny_dataset
    arrays = ds.load_split(root, "train")
    assert "gt_time_headway" in arrays and "gt_style" in arrays
    labelled = np.isfinite(arrays["headway_label"])
    assert not np.array_equal(arrays["headway_label"][labelled], arrays["gt_time_headway"][labelled])


def test_clear_errors(tmp_path, tiny_dataset):
    root, _ = tiny_dataset
    with pytest.raises(ValueError, match="manifest.json is missing"):
        ds.load_manifest(tmp_path)
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    manifest = json.loads((bad / ds.MANIFEST_NAME).read_text())
    manifest["schema_version"] = 99
    (bad / ds.MANIFEST_NAME).write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="schema version 99"):
        ds.load_manifest(bad)
    shard = bad / ds.shard_name(0)
    shard.write_bytes(shard.read_bytes()[:100])
    with pytest.raises(ValueError, match="scene_00000.safetensors is not a readable"):
        ds.read_shard(shard)
    with pytest.raises(ValueError, match="split must be one of"):
        ds.load_split(root, "training")


def test_config_validation():
    with pytest.raises(ValueError, match="scenario must be one of"):
        SynthConfig(scenes=1, seed=0, scenario="roundabout")
    with pytest.raises(ValueError, match="scenes must be"):
        SynthConfig(scenes=0, seed=0)
    with pytest.raises(ValueError, match="stride_steps"):
        SynthConfig(scenes=1, seed=0, stride_steps=0)
