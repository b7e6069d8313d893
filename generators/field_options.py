"""Command-line options declared once, on the fields of the dataclasses they set.

A dataclass field is an option when its ``metadata`` has ``"help"``. Optional keys: ``"flag"`` (default: ``--`` and
the field name with dashes), ``"choices"``, ``"metavar"`` and, for a bool, ``"negatable"`` (``--x/--no-x``; without
it ``--x`` turns the field on). The option's type and default are the field's.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Sequence
from typing import Any

#: Field annotations (strings under ``from __future__ import annotations``) -> argparse ``type``; str takes none.
_ARG_TYPES = {"int": int, "float": float, "str": None}


def option_fields(cls: type) -> list[dataclasses.Field]:
    """The fields of dataclass ``cls`` that are command-line options, in field order."""
    return [f for f in dataclasses.fields(cls) if "help" in f.metadata]


def option_flag(f: dataclasses.Field) -> str:
    """The flag of option field ``f``, e.g. ``--batch-size``."""
    return f.metadata.get("flag", "--" + f.name.replace("_", "-"))


def option_dest(f: dataclasses.Field) -> str:
    """The attribute of the parsed arguments that holds option field ``f``."""
    return option_flag(f)[2:].replace("-", "_")


def add_options(parser: argparse.ArgumentParser, cls: type, names: Sequence[str] | None = None) -> None:
    """Add the options of dataclass ``cls`` to ``parser``: all in field order, or those named in ``names`` in that
    order."""
    by_name = {f.name: f for f in option_fields(cls)}
    unknown = sorted(set(names or ()) - set(by_name))
    if unknown:
        raise ValueError(f"{unknown} are not options of {cls.__name__}; give them a metadata 'help' or drop them")
    for f in [by_name[n] for n in names] if names is not None else list(by_name.values()):
        kwargs: dict[str, Any] = {"help": f.metadata["help"]}
        if f.type in ("bool", bool):
            kwargs["action"] = argparse.BooleanOptionalAction if f.metadata.get("negatable") else "store_true"
            if f.metadata.get("negatable"):
                kwargs["default"] = f.default
        else:
            arg_type = _ARG_TYPES[f.type if isinstance(f.type, str) else f.type.__name__]
            if arg_type is not None:
                kwargs["type"] = arg_type
            kwargs["default"] = f.default
            for key in ("choices", "metavar"):
                if key in f.metadata:
                    kwargs[key] = list(f.metadata[key]) if key == "choices" else f.metadata[key]
        parser.add_argument(option_flag(f), **kwargs)


def option_values(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """Field name -> parsed value of every option of dataclass ``cls`` in ``args``."""
    return {f.name: getattr(args, option_dest(f)) for f in option_fields(cls)}
