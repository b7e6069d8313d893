"""The default TAE checkpoint shipped inside the package, and ``load()``."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

DEFAULT_CHECKPOINT = "data/tae_default.safetensors"
# the default checkpoints of earlier packages, kept so that results stored with them can be rerun
# (``config={"checkpoint": str(previous_checkpoint_path("0.2.0"))}``)
PREVIOUS_CHECKPOINTS = {"0.1.0": "data/tae_0.1.0.safetensors", "0.2.0": "data/tae_0.2.0.safetensors"}


def default_checkpoint_path() -> Path:
    """Path of the bundled default checkpoint."""
    return Path(str(resources.files("generators").joinpath(DEFAULT_CHECKPOINT)))


def previous_checkpoint_path(version: str) -> Path:
    """Path of the default checkpoint that package ``version`` shipped (see ``PREVIOUS_CHECKPOINTS``)."""
    if version not in PREVIOUS_CHECKPOINTS:
        raise ValueError(f"no kept checkpoint of package version {version!r}; kept: {sorted(PREVIOUS_CHECKPOINTS)}")
    return Path(str(resources.files("generators").joinpath(PREVIOUS_CHECKPOINTS[version])))


def checkpoint_identity(path: str | Path | None = None) -> dict[str, str]:
    """``{"path", "sha256"}`` of a checkpoint file (the bundled default if ``path`` is None), for result files."""
    from generators.dataset import file_sha256

    path = Path(path or default_checkpoint_path())
    if not path.is_file():
        raise ValueError(f"checkpoint {str(path)!r} does not exist")
    return {"path": str(path), "sha256": file_sha256(path)}


def load(path: str | Path | None = None):
    """Load a TAE checkpoint (the bundled default if ``path`` is None); returns (model in eval mode, metadata)."""
    from generators.checkpoint import load_checkpoint

    return load_checkpoint(path or default_checkpoint_path())
