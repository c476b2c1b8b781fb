"""``rectify prepare <source> [source options] --out DIR [--overwrite]``: write a prepared dataset.

Each source module exposes a config dataclass and ``prepare(config, progress=...) ->
PreparedSplits``; this command builds the source's options from the dataclass
(:func:`rectify.cli.args.add_dataclass_options`), adds ``--out``, ``--overwrite`` and
``--no-progress``, writes the dataset atomically (:func:`rectify.scenarios.storage.write_dataset`)
and prints a summary. A source whose optional dependencies are missing still appears and says
which extra to install.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

from rectify.cli.args import add_dataclass_options, check_output_path, dataclass_from_args
from rectify.errors import DependencyNotInstalled, RectifyError

# source name -> (module, name of its config dataclass); the module has prepare(config, progress=...)
SOURCES: dict[str, tuple[str, str]] = {
    "synthetic": ("rectify.scenarios.sources.synthetic.prepare", "SyntheticPrepareConfig"),
    "nuscenes": ("rectify.scenarios.sources.nuscenes", "NuScenesPrepareConfig"),
    "scenarionet": ("rectify.scenarios.sources.scenarionet", "ScenarioNetPrepareConfig"),
    "av2": ("rectify.scenarios.sources.av2", "AV2PrepareConfig"),
    "deepscenario": ("rectify.scenarios.sources.deepscenario", "DeepScenarioPrepareConfig"),
}
EXTRAS = {"nuscenes": "nuscenes", "av2": "av2", "deepscenario": "deepscenario"}


def _import_source(name: str):
    """The source's module, or the ImportError it raised (a missing optional extra)."""
    try:
        return importlib.import_module(SOURCES[name][0])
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
            add_dataclass_options(sp, getattr(mod, SOURCES[name][1]))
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
    module, config_name = SOURCES[args.source]
    mod = importlib.import_module(module)
    try:
        config = dataclass_from_args(getattr(mod, config_name), args)
        prepared = mod.prepare(config, progress=args.progress)
    except ValueError as e:  # config validation: a user error, one line
        if isinstance(e, RectifyError):
            raise
        sys.stderr.write(f"rectify prepare: error: {e}\n")
        return 2
    if not isinstance(prepared, PreparedSplits):
        raise TypeError(f"{module}.prepare returned {type(prepared).__name__}, expected PreparedSplits")
    path = write_dataset(out, prepared, progress=args.progress, overwrite=args.overwrite)
    ds = open_dataset(path)
    total = sum(f["size"] for f in ds.manifest["files"].values())
    counts = ", ".join(f"{name} {n}" for name, n in ds.splits.items())
    print(f"wrote {path} ({prepared.source}: {counts} scenarios; eval split {ds.eval_split}; {_human(total)})")
    return 0
