"""The default TAE checkpoint shipped inside the package, and ``load()``.

Only the default checkpoint ships. The defaults of earlier packages stay in git history; to rerun a result made
with one, write it out of a commit that still holds it, for example
``git show a90defe:generators/data/tae_0.2.0.safetensors > tae_0.2.0.safetensors`` (or ``tae_0.1.0``), and pass
that file as the env config key ``checkpoint``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from generators.errors import BadInput

DEFAULT_CHECKPOINT = "data/tae_default.safetensors"


def default_checkpoint_path() -> Path:
    """Path of the bundled default checkpoint."""
    return Path(str(resources.files("generators").joinpath(DEFAULT_CHECKPOINT)))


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
