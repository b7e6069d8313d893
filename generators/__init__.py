"""TAE and its data: the synthetic driver population, real-data importers, the dataset format and the model.

- :mod:`generators.synth` rolls out highway-env scenes with an NGSIM-calibrated driver population;
- :mod:`generators.real_data` imports NGSIM, highD and car-following pair files;
- :mod:`generators.dataset` is the versioned on-disk format (safetensors shards + JSON manifest) and torch Dataset;
- :mod:`generators.tae` is the model, :mod:`generators.training` Algorithm 1, :mod:`generators.api` the knobs.

``generators.load()`` returns the bundled default TAE (model, metadata), offline.
"""

from __future__ import annotations

from importlib import metadata as _metadata

try:
    #: The installed distribution's version; ``pyproject.toml`` is its one source.
    __version__ = _metadata.version("tae-stress")
except _metadata.PackageNotFoundError as _exc:
    raise ImportError(
        "the tae-stress distribution is not installed; run `pip install -e .` in the repository"
    ) from _exc


def load(path=None):
    """Load a TAE checkpoint, the bundled default if ``path`` is None; returns (model in eval mode, metadata)."""
    from generators.model_store import load as _load

    return _load(path)
