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
    """``benchmark``, ``command`` and ``machine`` fields of a result."""
    args = sys.argv[1:] if argv is None else argv
    return {
        "benchmark": name,
        "command": f"python -m benchmarks.{name} " + " ".join(args),
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version()},
    }


def publish(result: dict, json_path: str | None) -> None:
    """Print the result as JSON and, if asked, write it atomically to ``json_path`` (both under the JSON policy
    of :mod:`generators.atomic_io`)."""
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
