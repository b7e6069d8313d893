"""The default TAE checkpoint shipped inside the package, and ``load()``."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

DEFAULT_CHECKPOINT = "data/tae_default.safetensors"


def default_checkpoint_path() -> Path:
    """Path of the bundled default checkpoint."""
    return Path(str(resources.files("generators").joinpath(DEFAULT_CHECKPOINT)))


def load(path: str | Path | None = None):
    """Load a TAE checkpoint (the bundled default if ``path`` is None); returns (model in eval mode, metadata)."""
    from generators.checkpoint import load_checkpoint

    return load_checkpoint(path or default_checkpoint_path())
