"""Parameters from a TOML file and from command-line flags, one to one.

Each pipeline part declares its parameters as a frozen dataclass with
documented defaults (units in the names).  A config file holds one table per
part (``[frontend]``, ``[backend]``, ...) whose keys are the field names;
:func:`add_dataclass_flags` exposes the same fields as ``--field-name`` flags,
and flags given on the command line win over the file.
"""

from __future__ import annotations

import argparse
import dataclasses
import tomllib
import typing
from pathlib import Path

from dtrack.errors import ConfigError


def read_config(path) -> dict:
    """Parse a TOML config file; errors name the file."""
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(path, "(file)", "config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(path, "(toml)", f"invalid TOML: {exc}") from None


def _coerce(path, where, kind, value):
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(path, where, f"expected true or false, got {value!r}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(path, where, f"expected an integer, got {value!r}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(path, where, f"expected a number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(path, where, f"expected a string, got {value!r}")
        return value
    return value


def _field_types(cls) -> dict:
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        kind = hints[f.name]
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        out[f.name] = args[0] if args else kind
    return out


def section_to_dataclass(cls, table: dict, path="config", section=""):
    """Build ``cls`` from a TOML table; unknown keys and wrong types are errors."""
    types = _field_types(cls)
    values = {}
    for key, value in table.items():
        where = f"{section}.{key}" if section else key
        if key not in types:
            raise ConfigError(path, where, f"unknown parameter (known: {', '.join(sorted(types))})")
        values[key] = _coerce(path, where, types[key], value)
    return cls(**values)


def add_dataclass_flags(parser: argparse.ArgumentParser, cls, title: str | None = None,
                        prefix: str = ""):
    """Add one ``--[prefix-]field-name`` flag per dataclass field (default: not given).

    ``prefix`` keeps two parts' flags apart in one script (``--frontend-window-s``
    beside the back end's ``--window-s``); pass the same prefix to :func:`resolve`.
    """
    group = parser.add_argument_group(title or cls.__name__)
    types = _field_types(cls)
    doc_defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    dest_prefix = prefix.replace("-", "_")
    for name, kind in types.items():
        flag = "--" + (prefix + name).replace("_", "-")
        default = doc_defaults[name]
        if kind is bool:
            group.add_argument(flag, dest=dest_prefix + name, default=None,
                               action=argparse.BooleanOptionalAction, help=f"(default {default})")
        else:
            group.add_argument(flag, dest=dest_prefix + name, default=None,
                               type=kind if kind in (int, float, str) else str,
                               help=f"(default {default})")
    return group


def resolve(cls, args: argparse.Namespace, config: dict | None = None, section: str = "",
            config_path="config", prefix: str = ""):
    """Dataclass from defaults, then the config file's table, then given flags."""
    table = dict((config or {}).get(section, {})) if section else dict(config or {})
    obj = section_to_dataclass(cls, table, config_path, section)
    dest_prefix = prefix.replace("-", "_")
    given = {f.name: getattr(args, dest_prefix + f.name) for f in dataclasses.fields(cls)
             if getattr(args, dest_prefix + f.name, None) is not None}
    return dataclasses.replace(obj, **given)
