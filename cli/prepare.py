"""``rectify prepare <source> [source options] --out DIR [--overwrite]``: write a prepared dataset.

Each source module exposes ``add_prepare_arguments(parser)`` (its own options) and
``prepare_splits(args) -> PreparedSplits``; this command adds ``--out``, ``--overwrite`` and
``--no-progress``, writes the dataset atomically (:func:`rectify.scenarios.storage.write_dataset`)
and prints a summary. Sources whose module does not exist yet are left out; a source whose
optional dependencies are missing still appears and says which extra to install.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from rectify.cli.args import check_output_path
from rectify.errors import DependencyNotInstalled, RectifyError

# source name -> module exposing add_prepare_arguments(parser) and prepare_splits(args)
SOURCES: dict[str, str] = {
    "synthetic": "rectify.scenarios.sources.synthetic.prepare",
    "nuscenes": "rectify.scenarios.sources.nuscenes",
    "scenarionet": "rectify.scenarios.sources.scenarionet",
    "av2": "rectify.scenarios.sources.av2",
    "deepscenario": "rectify.scenarios.sources.deepscenario",
}
EXTRAS = {"nuscenes": "nuscenes", "av2": "av2", "deepscenario": "deepscenario"}


def _import_source(name: str):
    """The source's module, None when it does not exist, or the ImportError it raised."""
    module = SOURCES[name]
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as e:
        if e.name is not None and module.startswith(e.name):
            return None  # not built yet
        return e
    except ImportError as e:
        return e


def register(subparsers) -> argparse.ArgumentParser:
    parser = subparsers.add_parser(
        "prepare", help="convert a data source into a prepared dataset folder",
        description="Write a versioned dataset of memory-mapped tensors (one folder per split plus "
                    "manifest.json), atomically: an interrupted run leaves nothing that loads.")
    sources = parser.add_subparsers(dest="source", metavar="SOURCE", parser_class=type(parser))
    sources.required = True
    for name in SOURCES:
        mod = _import_source(name)
        if mod is None:
            continue
        doc = (getattr(mod, "__doc__", None) or "").strip().splitlines() if not isinstance(mod, Exception) else []
        sp = sources.add_parser(name, help=doc[0] if doc else f"the {name} data source",
                                description=(mod.__doc__ if not isinstance(mod, Exception) else None),
                                formatter_class=argparse.RawDescriptionHelpFormatter)
        sp.add_argument("--out", type=Path, required=True, metavar="DIR", help="dataset folder to write")
        sp.add_argument("--overwrite", action="store_true", help="replace DIR if it is a prepared dataset")
        sp.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
        if isinstance(mod, Exception):
            sp.set_defaults(_prepare_error=mod)
            sp.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
        else:
            mod.add_prepare_arguments(sp)
    return parser


def _human(nbytes: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if nbytes < 1024 or unit == "GiB":
            return f"{nbytes:.0f} {unit}" if unit == "B" else f"{nbytes:.1f} {unit}"
        nbytes /= 1024
    return f"{nbytes} B"


def run(args: argparse.Namespace) -> int:
    from rectify.scenarios.storage import PreparedSplits, open_dataset, write_dataset

    err = getattr(args, "_prepare_error", None)
    if err is not None:
        extra = EXTRAS.get(args.source)
        hint = f" (install the extra: pip install 'rectify[{extra}]')" if extra else ""
        raise DependencyNotInstalled(f"source {args.source!r} cannot be loaded: {err}{hint}")
    out = check_output_path(args.out)
    if out.exists() and not args.overwrite:  # fail before spending time on the source
        raise RectifyError(f"{out} already exists (pass --overwrite to replace it)")
    mod = importlib.import_module(SOURCES[args.source])
    try:
        prepared = mod.prepare_splits(args)
    except ValueError as e:  # config validation: a user error, one line
        if isinstance(e, RectifyError):
            raise
        sys.stderr.write(f"rectify prepare: error: {e}\n")
        return 2
    if not isinstance(prepared, PreparedSplits):
        raise TypeError(f"{SOURCES[args.source]}.prepare_splits returned {type(prepared).__name__}, "
                        f"expected PreparedSplits")
    path = write_dataset(out, prepared, progress=args.progress, overwrite=args.overwrite)
    ds = open_dataset(path)
    total = sum(f["size"] for f in ds.manifest["files"].values())
    counts = ", ".join(f"{name} {n}" for name, n in ds.splits.items())
    print(f"wrote {path} ({prepared.source}: {counts} scenarios; eval split {ds.eval_split}; {_human(total)})")
    return 0
