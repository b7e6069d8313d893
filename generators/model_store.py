"""The TAE checkpoints shipped inside the package, and ``load()``.

Two ship: the default (``tae_v1.safetensors``, which TAE-Stress-v1 drives its traffic with) and the one
TAE-Stress-v0 keeps (``tae_default.safetensors``, package 0.3.0's), so v0's traffic stays as it was. The
defaults of earlier packages stay in git history; to rerun a result made with one, write it out of a commit that
still holds it, for example ``git show a90defe:generators/data/tae_0.2.0.safetensors > tae_0.2.0.safetensors`` (or
``tae_0.1.0``), and pass that file as the env config key ``checkpoint``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from generators.errors import BadInput

#: The bundled checkpoint of each env version (package data).
BUNDLED_CHECKPOINTS = {"v0": "data/tae_default.safetensors", "v1": "data/tae_v1.safetensors"}
#: The env version whose checkpoint is the default everywhere a checkpoint is optional.
DEFAULT_VERSION = "v1"


def default_checkpoint_path(version: str = DEFAULT_VERSION) -> Path:
    """Path of the bundled checkpoint of env ``version`` (default: the current one)."""
    if version not in BUNDLED_CHECKPOINTS:
        raise BadInput(f"no bundled checkpoint for env version {version!r}; use one of {list(BUNDLED_CHECKPOINTS)}")
    return Path(str(resources.files("generators").joinpath(BUNDLED_CHECKPOINTS[version])))


def bundled_checkpoint_shas() -> dict[str, str]:
    """sha256 of each bundled checkpoint, by env version."""
    return {v: checkpoint_identity(default_checkpoint_path(v))["sha256"] for v in BUNDLED_CHECKPOINTS}


def checkpoint_identity(path: str | Path | None = None) -> dict[str, str]:
    """``{"path", "sha256"}`` of a checkpoint file (the bundled default if ``path`` is None), for result files."""
    from generators.dataset import file_sha256

    path = Path(path or default_checkpoint_path())
    if not path.is_file():
        raise BadInput(
            f"checkpoint {str(path)!r} does not exist; pass an existing .safetensors file, or None for the bundled one"
        )
    return {"path": str(path), "sha256": file_sha256(path)}


def load(path: str | Path | None = None):
    """Load a TAE checkpoint (the bundled default if ``path`` is None); returns (model in eval mode, metadata)."""
    from generators.checkpoint import load_checkpoint

    return load_checkpoint(path or default_checkpoint_path())
