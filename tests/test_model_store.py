"""The package ships one checkpoint per env version; older defaults come out of git history."""

import hashlib
import shutil
import subprocess
from pathlib import Path

import pytest

from generators.checkpoint import load_checkpoint
from generators.model_store import (
    BUNDLED_CHECKPOINTS,
    bundled_checkpoint_shas,
    checkpoint_identity,
    default_checkpoint_path,
)

REPO = Path(__file__).resolve().parents[1]
# the commit that last held the earlier defaults, as the model_store docstring names it
HISTORY_COMMIT = "a90defe"


def test_only_the_env_versions_checkpoints_ship():
    """v1's checkpoint is the default; v0 keeps its own (package 0.3.0's), so its traffic stays frozen."""
    shipped = sorted(p.name for p in default_checkpoint_path().parent.glob("*.safetensors"))
    assert shipped == sorted(Path(p).name for p in BUNDLED_CHECKPOINTS.values())
    assert default_checkpoint_path() == default_checkpoint_path("v1")
    shas = bundled_checkpoint_shas()
    assert shas["v0"].startswith("37563401") and shas["v1"] != shas["v0"]
    for version in BUNDLED_CHECKPOINTS:
        assert default_checkpoint_path(version).stat().st_size <= 5 * 1024 * 1024


def test_checkpoint_identity_hashes_the_file_it_names(tmp_path):
    bundled = checkpoint_identity()
    assert bundled["path"] == str(default_checkpoint_path())
    assert bundled["sha256"] == hashlib.sha256(default_checkpoint_path().read_bytes()).hexdigest()
    copy = tmp_path / "copy.safetensors"
    shutil.copyfile(default_checkpoint_path(), copy)
    assert checkpoint_identity(copy) == {"path": str(copy), "sha256": bundled["sha256"]}
    with pytest.raises(ValueError, match="does not exist; pass an existing .safetensors file"):
        checkpoint_identity(tmp_path / "none.safetensors")


@pytest.mark.parametrize(("version", "sha_prefix"), [("0.1.0", "d0838090"), ("0.2.0", "db6be3c1")])
def test_earlier_default_checkpoints_come_out_of_git_history(tmp_path, version, sha_prefix):
    blob = f"{HISTORY_COMMIT}:generators/data/tae_{version}.safetensors"
    try:
        found = subprocess.run(["git", "cat-file", "-e", blob], cwd=REPO, capture_output=True).returncode == 0
    except FileNotFoundError:
        found = False
    if not found:
        pytest.skip(f"not a git checkout with commit {HISTORY_COMMIT} (a shallow clone or an installed package)")
    out = tmp_path / f"tae_{version}.safetensors"
    out.write_bytes(subprocess.run(["git", "show", blob], cwd=REPO, capture_output=True, check=True).stdout)
    assert checkpoint_identity(out)["sha256"].startswith(sha_prefix)
    model, meta = load_checkpoint(out)
    assert meta["package_version"] == "0.1.0" and model.cfg.variant == "tae"
