"""Atomic file writes and the one JSON policy of every result the package writes.

Atomic: a reader sees either the old file or the complete new one, never a partial file.

Non-finite numbers (:func:`json_safe`): JSON has no NaN or infinity, so every result is written with

- an infinity as the string ``"inf"`` or ``"-inf"``: it carries a meaning that must survive a round trip (a minimum
  time-to-collision of ``inf`` says no vehicle ever closed in; an unbounded interval end says some resamples had a
  zero reference rate), and ``float("inf")`` / ``float("-inf")`` read it back (a resumed sweep recomputes its
  quantiles from such values);
- NaN as ``null``: NaN only ever means "undefined" here (a mean or interval over too few samples), the same as a
  missing value, and JSON readers already treat ``null`` as missing.

Numpy scalars become plain numbers, arrays and tuples lists, mapping keys strings.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

#: The JSON strings of the two infinities (see the module docstring).
POSITIVE_INFINITY = "inf"
NEGATIVE_INFINITY = "-inf"


def json_safe(obj: Any) -> Any:
    """A copy of ``obj`` that JSON can hold: infinities as ``"inf"`` / ``"-inf"``, NaN as None, numpy values plain."""
    if isinstance(obj, dict):
        return {_json_key(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, np.ndarray)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        if math.isnan(v):
            return None
        if math.isinf(v):
            return POSITIVE_INFINITY if v > 0 else NEGATIVE_INFINITY
        return v
    return obj


def _json_key(key: Any) -> str:
    """A mapping key as JSON spells it (``True`` -> ``"true"``, ``None`` -> ``"null"``, ``1.5`` -> ``"1.5"``)."""
    if isinstance(key, str):
        return key
    safe = json_safe(key)
    return safe if isinstance(safe, str) else json.dumps(safe)


def json_text(obj: Any, indent: int | None = 2) -> str:
    """``obj`` under :func:`json_safe` as key-sorted JSON (one line when ``indent`` is None), without a newline."""
    return json.dumps(json_safe(obj), indent=indent, sort_keys=True, allow_nan=False)


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[str]:
    """Yield a temporary file name beside ``path``; on success it is synced and renamed onto ``path``.

    ``suffix`` ends the temporary name (writers that pick the format from the extension need the real one).

    On an exception (or an interruption) the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def atomic_write_json(path: str | os.PathLike, obj: Any) -> None:
    """Write ``obj`` as indented, key-sorted JSON atomically, non-finite numbers as :func:`json_safe` encodes them."""
    atomic_write_bytes(path, (json_text(obj) + "\n").encode())
