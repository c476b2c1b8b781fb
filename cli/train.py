"""``rectify train``: open-loop (ol), closed-loop detached (cl) or differentiable (cl-diff) training.

Examples::

    rectify train --mode ol --steps 300 --out runs/ol
    rectify train --mode cl --train-h-step 2 --init runs/ol/best.pt --out runs/cl-finetune
    rectify train --mode cl-diff --train-h-step 1.5 --model default --device cuda --out runs/cl-diff
    rectify train --mode cl --predictor mypkg.models:MyPredictor --out runs/mine
    rectify train --mode cl --out runs/cl --resume      # continue an interrupted run
    rectify train --config runs/cl/config.json --seed 1 --out runs/cl-s1   # replay a run, one setting changed

The run folder receives ``config.json``: every setting of the run (less --out, --resume and
--overwrite), which --config reads back; options given on the command line override the file.
"""

from __future__ import annotations

import argparse

from rectify.cli.args import (
    add_config_option,
    add_dataclass_options,
    check_output_path,
    dataclass_from_args,
)


def register(subparsers) -> argparse.ArgumentParser:
    from rectify.training.config import TrainConfig  # no torch: --help stays fast

    p = subparsers.add_parser("train", help="train a predictor (ol | cl | cl-diff)", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_config_option(p)
    add_dataclass_options(p, TrainConfig)
    return p


def run(args: argparse.Namespace) -> int:
    import json

    from rectify.training.trainer import TrainConfig, Trainer

    try:
        config = dataclass_from_args(TrainConfig, args)
    except ValueError as e:
        from rectify.errors import RectifyError

        raise RectifyError(str(e)) from e
    check_output_path(config.out)
    trainer = Trainer(config)
    history = trainer.fit()
    last = history[-1] if history else {}
    summary = {"run": config.run_name, "out": config.out, "step": trainer.step,
               "loss": _finite_or_none(last.get("loss")), "best_val_loss": _finite_or_none(trainer.best_val)}
    print(json.dumps(summary, allow_nan=False))  # NaN/Infinity are not JSON: they print as null
    return 0


def _finite_or_none(value):
    import math

    return value if isinstance(value, (int, float)) and math.isfinite(value) else None
