"""Helpers shared by the subcommands: config dataclasses as argparse options, list options."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import inspect
import re
import typing
from collections.abc import Callable

_ROLE = re.compile(r":[a-z]+(?::[a-z]+)?:`~?([^`<]*?)(?:\s*<[^>]*>)?`")  # :class:`~a.B` → a.B
_LITERAL = re.compile(r"``(.+?)``")


def plain(text: str) -> str:
    """Sphinx/reST markup → plain text: ``:func:`~x.f``` → ``x.f``, double backticks dropped,
    ``Examples::`` → ``Examples:``."""
    text = _ROLE.sub(lambda m: m.group(1), text)
    text = _LITERAL.sub(lambda m: m.group(1), text)
    return re.sub(r"(\w)::(\s*\n)", r"\1:\2", text)


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """One plain line per field from the ``Attributes:`` section of a dataclass's docstring.

    An entry ``a / b: text`` or ``a, b: text`` documents several fields; continuation lines
    (indented deeper) are joined into the same line. Base classes' entries are inherited.
    """
    out: dict[str, str] = {}
    for base in reversed(cls.__mro__[1:]):
        if dataclasses.is_dataclass(base):
            out.update(field_docs(base))
    out.update(_own_field_docs(cls.__dict__.get("__doc__") or ""))
    return out


def _own_field_docs(doc: str) -> dict[str, str]:
    doc = inspect.cleandoc(doc)
    lines = doc.splitlines()
    try:
        start = next(i for i, line in enumerate(lines) if line.strip() == "Attributes:") + 1
    except StopIteration:
        return {}
    entries: list[tuple[list[str], list[str]]] = []
    indent = None
    for line in lines[start:]:
        if not line.strip():
            continue
        depth = len(line) - len(line.lstrip())
        if indent is None:
            indent = depth
        if depth < indent:
            break  # the next section
        m = re.match(r"([A-Za-z_][\w ,/]*?):\s+(.*)$", line.strip()) if depth == indent else None
        if m:
            names = [n.strip() for n in re.split(r"[,/]", m.group(1)) if n.strip()]
            entries.append((names, [m.group(2)]))
        elif entries:
            entries[-1][1].append(line.strip())
    out: dict[str, str] = {}
    for names, text in entries:
        for name in names:
            out[name] = plain(" ".join(text))
    return out


def float_list(text: str) -> list[float]:
    """``"6,2,0.5"`` → ``[6.0, 2.0, 0.5]`` (use with ``nargs="+"`` so ``6 2 0.5`` works too)."""
    try:
        return [float(x) for x in text.replace(",", " ").split()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected numbers separated by commas or spaces, got {text!r}") from e


def int_list(text: str) -> list[int]:
    try:
        return [int(x) for x in text.replace(",", " ").split()]
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected integers separated by commas or spaces, got {text!r}") from e


def str_list(text: str) -> list[str]:
    return [x for x in text.replace(",", " ").split() if x]


def flatten(values: list[list] | None) -> list | None:
    """Flatten what ``nargs="+"`` with a list ``type`` produces: ``[[6, 2], [0.5]] → [6, 2, 0.5]``."""
    if values is None:
        return None
    return [v for group in values for v in (group if isinstance(group, list) else [group])]


def add_list_option(parser: argparse.ArgumentParser, flag: str, parse: Callable[[str], list], **kwargs) -> None:
    """An option accepting ``--flag 6,2,0.5`` and ``--flag 6 2 0.5`` (read it back with :func:`flatten`)."""
    parser.add_argument(flag, type=parse, nargs="+", action="extend", **kwargs)


def add_dataclass_options(parser: argparse.ArgumentParser, cls: type, *, prefix: str = "",
                          skip: tuple[str, ...] = ()) -> None:
    """Expose the scalar fields of a config dataclass as ``--field-name`` options.

    Defaults come from the dataclass; help text from ``field(metadata={"help": ...})`` or else the
    field's entry in the docstring's ``Attributes:`` section (:func:`field_docs`). Booleans
    become ``--x/--no-x`` (``BooleanOptionalAction``), so ``--x False`` can't silently mean True.
    """
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    for f in dataclasses.fields(cls):
        if f.name in skip or f.name.startswith("_"):
            continue
        typ = hints[f.name]
        origin = typing.get_origin(typ)
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)) and len(args) == 1:
            typ = args[0]
        flag = "--" + prefix + f.name.replace("_", "-")
        default = f.default if f.default is not dataclasses.MISSING else (
            f.default_factory() if f.default_factory is not dataclasses.MISSING else None)
        help_text = (f.metadata.get("help") or docs.get(f.name, "")).replace("%", "%%")  # argparse formats help
        help_text = f"{help_text} (default: {default})" if help_text else f"(default: {default})"
        dest = prefix.replace("-", "_") + f.name
        if typ is bool:
            parser.add_argument(flag, dest=dest, action=argparse.BooleanOptionalAction, default=default, help=help_text)
        elif typ in (int, float, str):
            parser.add_argument(flag, dest=dest, type=typ, default=default, help=help_text)
        elif typing.get_origin(typ) is typing.Literal:
            choices = typing.get_args(typ)
            parser.add_argument(flag, dest=dest, choices=choices, default=default, help=help_text)
        elif typing.get_origin(typ) in (tuple, list):
            inner = typing.get_args(typ)[0]
            parse = float_list if inner is float else int_list if inner is int else str_list
            parser.add_argument(flag, dest=dest, type=parse, nargs="+", action="extend", default=None,
                                help=help_text)
        # other types (nested configs) are not exposed


def dataclass_from_args(cls: type, args: argparse.Namespace, *, prefix: str = "", **overrides):
    """Build ``cls`` from the options :func:`add_dataclass_options` added (plus ``overrides``)."""
    values = {}
    for f in dataclasses.fields(cls):
        dest = prefix.replace("-", "_") + f.name
        if hasattr(args, dest):
            v = getattr(args, dest)
            if v is None:
                continue
            if isinstance(v, list):
                v = tuple(flatten(v))
            values[f.name] = v
    values.update(overrides)
    return cls(**values)
