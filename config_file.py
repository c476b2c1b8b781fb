"""Configs as files: a config dataclass ⇄ the JSON object of a run's ``config.json``.

``rectify train``, ``eval`` and ``reproduce`` write their fully resolved config into their output
folder (:func:`write_config`) and accept it back with ``--config FILE`` (:func:`read_config`), in the
style of Lightning CLI's ``config.yaml`` or Hydra's ``.hydra/config.yaml``. One dict is the source of
everything that records a config: :func:`config_dict` gives ``config.json``, the checkpoint's
``train_config`` and ``rectify reproduce``'s fingerprint.

A field whose ``metadata["config_file"]`` is False says *where a run goes* (``out``, ``overwrite``,
``resume``): it is left out of the file, and a file that names it is refused, so a replayed file
never writes over the run it came from. Reading checks every key and value against the dataclass's
type hints; a problem is one :class:`~rectify.errors.ConfigError` line naming the file and the key.
Torch-free (layer 0): the command line reads files before anything heavy is imported.
"""

from __future__ import annotations

import dataclasses
import difflib
import json
import math
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from rectify.errors import ConfigError
from rectify.io import atomic_write_json

CONFIG_FILE = "config.json"


def location_fields(cls: type) -> tuple[str, ...]:
    """The fields of ``cls`` that say where a run goes (``metadata["config_file"]`` False)."""
    return tuple(f.name for f in dataclasses.fields(cls) if f.metadata.get("config_file", True) is False)


def config_dict(config: Any) -> dict[str, Any]:
    """``config``'s fields as JSON values (tuples → lists, nested dataclasses → objects), in declaration
    order, less :func:`location_fields`."""
    leave_out = set(location_fields(type(config)))
    fields = {k: v for k, v in dataclasses.asdict(config).items() if k not in leave_out}
    # the JSON round trip is the conversion rule: what is written is what a later read compares with
    return json.loads(json.dumps(fields))


def write_config(folder: str | Path, config: Any) -> Path:
    """Write :func:`config_dict` of ``config`` to ``folder/config.json`` atomically.

    Raises:
        ConfigError: ``folder`` holds a ``config.json`` that is not a config of this kind (another
            command's run is there; it is not replaced).
    """
    path = Path(folder) / CONFIG_FILE
    if path.is_file():
        try:
            read_config(path, type(config))
        except ConfigError as e:
            raise ConfigError(f"{path} holds another kind of config, not replacing it ({e}); "
                              f"choose another output folder") from None
    return atomic_write_json(path, config_dict(config), indent=2)


def read_config(path: str | Path, cls: type) -> dict[str, Any]:
    """The field values a config file gives (checked against ``cls``; only the keys it holds).

    Raises:
        ConfigError: the file is missing or unreadable, not a JSON object, names an unknown field or
            a location field, or holds a value of the wrong type.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file {path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {path} cannot be read: {getattr(e, 'strerror', None) or e}") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {path} is not JSON: {e.msg} at line {e.lineno} column {e.colno}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a JSON object of {cls.__name__} fields, "
                          f"got a {type(data).__name__}")
    return values_from_dict(cls, data, source=f"config file {path}")


def values_from_dict(cls: type, data: Mapping[str, Any], *, source: str) -> dict[str, Any]:
    """Check ``data``'s keys and values against the fields of ``cls``; returns them as field values
    (lists → tuples, objects → nested dataclasses)."""
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.name.startswith("_")}
    hints = typing.get_type_hints(cls)
    located = set(location_fields(cls))
    out: dict[str, Any] = {}
    for key, value in data.items():
        if key in located:
            flag = "--" + key.replace("_", "-")
            raise ConfigError(f"{source}: {key!r} says where the run goes and is not read from a file; "
                              f"give {flag} on the command line")
        if key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"{source}: unknown key {key!r}{hint}; {cls.__name__} has no such field")
        out[key] = _value(value, hints[key], key, source)
    return out


def build_config(cls: type, values: Mapping[str, Any], *, source: str | None = None):
    """``cls(**values)``; its validation error (``ValueError``) becomes one :class:`ConfigError`
    line, prefixed with ``source`` when given."""
    try:
        return cls(**values)
    except ValueError as e:
        if source is None and isinstance(e, ConfigError):
            raise
        raise ConfigError(f"{source}: {e}" if source else str(e)) from None
    except TypeError as e:  # a required field is missing
        raise ConfigError(f"{source}: {e}" if source else str(e)) from None


def _value(value: Any, typ: Any, key: str, source: str) -> Any:
    """``value`` as a ``typ`` (JSON lists → tuples), or a ConfigError naming ``key``."""
    def bad(what: str) -> ConfigError:
        return ConfigError(f"{source}: {key} must be {what}, got {json.dumps(value)}")

    origin = typing.get_origin(typ)
    args = typing.get_args(typ)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _value(value, option, key, source)
            except ConfigError as e:
                errors.append(e)
        if len(options) == 1:
            raise errors[0] from None
        raise bad(" or ".join(_describe(a) for a in args))
    if origin is typing.Literal:
        if not any(value == a and type(value) is type(a) for a in args):  # 1 is not True, "1" is not 1
            raise bad("one of " + ", ".join(json.dumps(a) for a in args))
        return value
    if origin in (tuple, list):
        if not isinstance(value, list):
            raise bad(_describe(typ))
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise bad(_describe(typ))
            return tuple(_value(v, t, f"{key}[{i}]", source) for i, (v, t) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        items = [_value(v, inner, f"{key}[{i}]", source) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(typ):
        if not isinstance(value, dict):
            raise bad(f"an object of {typ.__name__} fields")
        return build_config(typ, values_from_dict(typ, value, source=source), source=source)
    if typ is bool:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if typ is int:
        if not isinstance(value, int) or isinstance(value, bool):
            raise bad("an integer")
        return value
    if typ is float:
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise bad("a finite number")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise bad("a string")
        return value
    return value  # a type the files do not constrain further (the dataclass validates it)


def _describe(typ: Any) -> str:
    if typ is type(None):
        return "null"
    origin = typing.get_origin(typ)
    if origin in (tuple, list):
        args = typing.get_args(typ)
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} {_describe(args[0]).removeprefix('a ').removeprefix('an ')}s"
        return f"a list of {_describe(args[0]).removeprefix('a ').removeprefix('an ')}s" if args else "a list"
    return {bool: "true or false", int: "an integer", float: "a finite number", str: "a string"}.get(
        typ, getattr(typ, "__name__", str(typ)))


__all__ = ["CONFIG_FILE", "build_config", "config_dict", "location_fields", "read_config", "values_from_dict",
           "write_config"]
