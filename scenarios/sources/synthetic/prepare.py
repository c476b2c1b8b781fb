"""Built-in procedural scenarios (maps + rule-based traffic): `rectify prepare synthetic --num N`.

Splits: train 80 %, val 10 %, test 10 % of ``--num`` (evaluation split: test). Each split is a
range of generator indices; the ranges start on scene-group boundaries, so no two splits share a
simulated scene.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math

from rectify.cli.args import add_dataclass_options, dataclass_from_args
from rectify.scenarios.sources.synthetic.generator import GROUP_SIZE, SyntheticConfig, generate

MAX_NUM = 100_000_000  # scenario indices are seeds of int64 generators; 1e8 scenarios are ~TBs already


def add_prepare_arguments(parser: argparse.ArgumentParser) -> None:
    """``--num``, ``--workers`` and every :class:`SyntheticConfig` knob (``--seed``, ``--dt``, ...)."""
    parser.add_argument("--num", type=int, default=1000, help="total number of scenarios (default: 1000)")
    parser.add_argument("--workers", type=int, default=2, help="generator processes (default: 2)")
    add_dataclass_options(parser, SyntheticConfig)


def split_ranges(num: int) -> dict[str, range]:
    """Generator index ranges of the train / val / test splits for ``num`` scenarios in total."""
    if num < 3:
        raise ValueError(f"--num must be at least 3 (one scenario per split), got {num}")
    if num > MAX_NUM:
        raise ValueError(f"--num {num} is more than this generator writes ({MAX_NUM:,} scenarios at most)")
    n_val = max(1, round(0.1 * num))
    n_test = max(1, round(0.1 * num))
    n_train = num - n_val - n_test
    out, start = {}, 0
    for name, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        out[name] = range(start, start + n)
        start = math.ceil((start + n) / GROUP_SIZE) * GROUP_SIZE
    return out


def prepare_splits(args: argparse.Namespace):
    """The synthetic dataset for ``args`` as ``PreparedSplits`` (lazy generators)."""
    cfg = dataclass_from_args(SyntheticConfig, args)
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    ranges = split_ranges(args.num)
    splits = {name: generate(cfg, len(r), start=r.start, workers=args.workers,
                             progress=bool(getattr(args, "progress", False)))
              for name, r in ranges.items()}
    config = json.loads(json.dumps({
        "generator": dataclasses.asdict(cfg),
        "num": args.num,
        "index_ranges": {k: [r.start, r.stop] for k, r in ranges.items()},
    }))
    try:
        from rectify.scenarios.storage import PreparedSplits
    except ImportError:  # storage not built: the same content as a plain dict
        return {"source": "synthetic", "splits": splits, "eval_split": "test", "config": config}
    return PreparedSplits("synthetic", splits, "test", config)
