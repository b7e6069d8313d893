"""Command-line options declared once, on the fields of the dataclasses they set.

A dataclass field is an option when its ``metadata`` has ``"help"``. Optional keys: ``"flag"`` (default: ``--`` and
the field name with dashes), ``"choices"``, ``"metavar"``, ``"nargs"``, ``"type"`` (the argparse type of each value;
default: the field's ``int``, ``float`` or ``str``, also as ``X | None``), ``"parse"`` (``parse(text, flag)`` turns the
parsed text into the field's value, e.g. a JSON dict; the option then takes text) and, for a bool, ``"negatable"``
(``--x/--no-x``) or ``"action": "store_false"`` (a ``--no-x`` flag that turns the field off); otherwise ``--x`` turns
it on. The option's default is the field's; a field without one is a required option, one with a ``default_factory``
needs a ``"parse"`` that maps the absent option (None) to the value.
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


def _arg_type(f: dataclasses.Field) -> Any:
    """The argparse ``type`` of option field ``f`` (None: the text itself)."""
    if "type" in f.metadata:
        return f.metadata["type"]
    if "parse" in f.metadata:
        return None
    name = f.type if isinstance(f.type, str) else f.type.__name__
    name = name.removesuffix(" | None")
    if name not in _ARG_TYPES:
        raise ValueError(
            f"option field {f.name!r} has type {f.type!r}; expected int, float or str (or X | None), "
            "or give it a metadata 'type' or 'parse'"
        )
    return _ARG_TYPES[name]


def _arg_default(f: dataclasses.Field) -> dict[str, Any]:
    """The argparse ``default`` (or ``required``) keywords of option field ``f``."""
    if f.default is not dataclasses.MISSING:
        return {"default": f.default}
    if f.default_factory is dataclasses.MISSING:
        return {"required": True}
    if "parse" not in f.metadata:
        raise ValueError(
            f"option field {f.name!r} has a default_factory; give it a metadata 'parse' that maps None to the default"
        )
    return {"default": None}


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
            if f.metadata.get("negatable"):
                kwargs.update(action=argparse.BooleanOptionalAction, default=f.default)
            else:
                kwargs["action"] = f.metadata.get("action", "store_true")
        else:
            arg_type = _arg_type(f)
            if arg_type is not None:
                kwargs["type"] = arg_type
            kwargs.update(_arg_default(f))
            for key in ("choices", "metavar", "nargs"):
                if key in f.metadata:
                    kwargs[key] = list(f.metadata[key]) if key == "choices" else f.metadata[key]
        parser.add_argument(option_flag(f), **kwargs)


def option_values(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """Field name -> parsed value of every option of dataclass ``cls`` in ``args`` (a ``"parse"`` applied; a
    ``store_false`` bool's value is the field's, not the flag's)."""
    values = {}
    for f in option_fields(cls):
        value = getattr(args, option_dest(f))
        if "parse" in f.metadata:
            value = f.metadata["parse"](value, option_flag(f))
        values[f.name] = value
    return values
