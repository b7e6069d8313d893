"""The sweep's results file: a header line (config, seeds, package version, checkpoint, machine), then one JSON line
per finished episode, appended with one write each; read back to resume (see :mod:`benchmarks.sweep`).

Lines are JSON under the package's policy for non-finite numbers (:mod:`generators.atomic_io`: infinities as
``"inf"`` / ``"-inf"``, NaN as null), the encoding format ``tae-stress-sweep/1`` always had.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

from benchmarks.sweep_config import SweepConfig
from generators import __version__
from generators.atomic_io import atomic_write_bytes, json_safe, json_text
from generators.errors import BadInput

FORMAT = "tae-stress-sweep/1"
#: Header fields that must match for a results file to be resumed (the machine may differ).
IDENTITY_KEYS = ("format", "config", "settings", "seeds", "package_version", "checkpoint", "policy_sha256")


def make_header(config: SweepConfig) -> dict[str, Any]:
    """The first line of the results file."""
    import platform

    from generators.dataset import file_sha256
    from tae_env.config import env_checkpoint_identity

    checkpoint = env_checkpoint_identity(config.env, config.env_config.get("checkpoint"))
    return {
        "format": FORMAT,
        "config": config.to_dict(),
        "settings": [{**asdict(s), "behavior": s.behavior()} for s in config.settings()],
        "seeds": config.seeds(),
        "package_version": __version__,
        "checkpoint": checkpoint,
        "policy_sha256": file_sha256(Path(config.policy)) if Path(config.policy).is_file() else None,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
    }


def _line(obj: Any) -> bytes:
    return (json_text(obj, indent=None) + "\n").encode()


def read_results(path: str | os.PathLike) -> tuple[dict, list[dict], int | None]:
    """Parse a results file: (header, episode lines, byte length of the complete lines if the last one is torn).

    The third item is None when the file ends with a complete line.
    """
    data = Path(path).read_bytes()
    end = data.rfind(b"\n") + 1
    torn = end if end < len(data) else None
    lines = data[:end].split(b"\n")[:-1]
    if not lines:
        raise BadInput(f"{path} has no header line: it is not a sweep results file; pass --overwrite to replace it")
    try:
        header = json.loads(lines[0])["header"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise BadInput(f"{path} is not a sweep results file; pass another --out / --results or --overwrite") from exc
    episodes = []
    for i, line in enumerate(lines[1:], start=2):
        try:
            episodes.append(json.loads(line))
        except json.JSONDecodeError as exc:
            raise BadInput(f"{path} line {i} is corrupt; pass --overwrite to start the sweep again") from exc
    return header, episodes, torn


def _header_diff(old: dict, new: dict) -> list[str]:
    diff = []
    for key in IDENTITY_KEYS:
        a, b = old.get(key), new.get(key)
        if key == "checkpoint":  # the file's content counts, not where it lies
            a, b = (a or {}).get("sha256"), (b or {}).get("sha256")
        if key == "config" and isinstance(a, dict) and isinstance(b, dict):
            diff += [f"config.{k}" for k in sorted(set(a) | set(b)) if json_safe(a.get(k)) != json_safe(b.get(k))]
        elif json_safe(a) != json_safe(b):
            diff.append(key)
    return diff


def open_results(path: Path, header: dict, overwrite: bool = False) -> dict[tuple[str, int], dict]:
    """Create the results file, or check and repair an existing one; returns its finished episodes by key."""
    if overwrite and path.exists():
        path.unlink()
    if not path.exists():
        atomic_write_bytes(path, _line({"header": header}))
        return {}
    old, episodes, torn = read_results(path)
    diff = _header_diff(old, header)
    if diff:
        raise BadInput(
            f"{path} holds a sweep with another config (differs in: {', '.join(diff)}); pass a different --out "
            "(or --results) path, or --overwrite to discard it"
        )
    if torn is not None:
        print(f"sweep: dropped a torn last line of {path} (an interrupted write)", file=sys.stderr)
        os.truncate(path, torn)
    done: dict[tuple[str, int], dict] = {}
    for e in episodes:
        done.setdefault((e["setting"], int(e["seed"])), e)
    return done


class Appender:
    """Appends one JSON line per call with a single write on an O_APPEND descriptor, then fsync."""

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_APPEND)

    def append(self, obj: dict) -> None:
        data = _line(obj)
        written = os.write(self.fd, data)
        while written < len(data):  # a short write (a full disk, a signal): finish the line
            written += os.write(self.fd, data[written:])
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)
