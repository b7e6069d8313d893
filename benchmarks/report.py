"""What every benchmark records beside its figures: the command that made them and the machine."""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from generators.atomic_io import atomic_write_json, json_safe


def header(name: str, argv: list[str] | None) -> dict:
    """``benchmark``, ``command``, ``machine``, ``package_version`` and ``date`` (UTC, when the run began) fields
    of a result."""
    from datetime import datetime, timezone

    from generators import __version__

    args = sys.argv[1:] if argv is None else argv
    return {
        "benchmark": name,
        "command": f"python -m benchmarks.{name} " + " ".join(args),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
        "package_version": __version__,
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
    }


def provenance(result: dict) -> dict | None:
    """The ``provenance`` block of ``benchmarks/README.md`` ("What a result file records") from a result's own
    fields (:func:`header`, and ``checkpoint`` where TAE drove the traffic); None when they are not all there."""
    facts = ("command", "package_version", "machine", "date")
    if not all(result.get(k) for k in facts):
        return None
    checkpoint = result.get("checkpoint")
    block = {k: result[k] for k in facts}
    block["checkpoint_sha256"] = checkpoint.get("sha256") if isinstance(checkpoint, dict) else None
    block["basis"] = {k: f"recorded by the run (field {k})" for k in facts}
    block["basis"]["checkpoint_sha256"] = (
        "recorded by the run (field checkpoint)" if block["checkpoint_sha256"] else "the run used no TAE checkpoint"
    )
    return block


def publish(result: dict, json_path: str | None) -> None:
    """Print the result as JSON and, if asked, write it atomically to ``json_path`` (both under the JSON policy
    of :mod:`generators.atomic_io`), with its :func:`provenance` block."""
    block = provenance(result)
    if block is not None:
        result = {**result, "provenance": block}
    print(json.dumps(json_safe(result), indent=2, allow_nan=False))
    if json_path:
        atomic_write_json(Path(json_path), result)


def command_main(
    doc: str,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    run: Callable[[argparse.Namespace, list[str] | None], Any],
    argv: list[str] | None = None,
) -> None:
    """``python -m benchmarks.NAME``: parse ``argv`` with the options of ``add_arguments`` (the module docstring
    ``doc`` as the description, verbatim) and call ``run(args, argv)``."""
    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    run(parser.parse_args(argv), argv)
