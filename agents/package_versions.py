"""The versions of Python and of the installed packages a run depends on, for the records a run writes."""

from __future__ import annotations

import importlib.metadata
import platform
from collections.abc import Iterable

#: The distributions every ego or adversary training run records.
TRAINING_DISTRIBUTIONS = ("tae-stress", "stable-baselines3", "gymnasium", "highway-env", "torch", "numpy")


def installed_versions(distributions: Iterable[str] = TRAINING_DISTRIBUTIONS) -> dict[str, str]:
    """``{"python": version, dist: version or "not installed", ...}`` for the named distributions."""
    out = {"python": platform.python_version()}
    for dist in distributions:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out
