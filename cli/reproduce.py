"""``rectify reproduce``: train OL, CL+Diff and CL, evaluate all at six H_steps, write the paper's tables.

Examples::

    rectify reproduce --preset quick --out results/quick            # ≤ 30 min on a 2-core CPU
    rectify reproduce --preset cpu --out results/cpu                # 3 seeds × 4,000 held-out scenarios (aimed at ≈ 2 h, 2 cores)
    rectify reproduce --preset paper --device cuda --out results/paper
    rectify reproduce --preset quick --data DIR --seeds 0,1,2 --out results/mine
    rectify reproduce --preset quick --jobs 2 --threads-per-job 1 --out results/quick   # 2 trainings at once
    rectify reproduce --preset cpu --out results/cpu --curve-steps 400,1600,3200        # + the learning curve
    rectify reproduce --preset cpu --out results/cpu --eval-agents log,reactive         # + reactive agents

A run that is interrupted resumes where it stopped when started again with the same --out; a
different setup (config, rectify version, generator code or dataset) in that --out is refused.
--out receives ``config.json``, the run's resolved config (every ReproduceConfig field, the
preset's values included); ``rectify reproduce --config results/quick/config.json --out other``
replays it. Precedence: the preset < --config FILE < the options given here.
"""

from __future__ import annotations

import argparse

from rectify.cli.args import (
    add_config_option,
    add_list_option,
    check_output_path,
    dataclass_from_args,
    float_list,
    int_list,
    str_list,
)


def register(subparsers) -> argparse.ArgumentParser:
    # every option but --preset, --config and --out is a ReproduceConfig field of the same name, with no
    # argparse default: only the options given override the preset and the --config file
    # (rectify.cli.args.dataclass_from_args); ReproduceConfig itself imports torch, so they are listed here
    p = subparsers.add_parser("reproduce", help="the paper's experiment in one command", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter,
                              argument_default=argparse.SUPPRESS)
    p.add_argument("--preset", choices=("quick", "cpu", "paper"), default="quick",
                   help="sizes and budgets (default: quick; cpu: 3 seeds, 6,400 fine-tuning steps, 4,000 held-out test scenarios)")
    add_config_option(p)
    p.add_argument("--data", help="'synthetic' (default) or a prepared dataset folder")
    add_list_option(p, "--seeds", int_list, help="training seeds, e.g. 0,1,2 (default: the preset's)")
    add_list_option(p, "--train-h-steps", float_list, help="training H_steps in s (default: the preset's)")
    add_list_option(p, "--eval-h-steps", float_list, help="evaluation H_steps in s (default: 6,3,2,1.5,1,0.5)")
    p.add_argument("--model", help="LMFormer-D preset (quick: tiny, paper: default)")
    p.add_argument("--pretrain-steps", type=int,
                   help="open-loop pre-training steps per seed (quick: 800, paper: 20000)")
    p.add_argument("--finetune-steps", type=int,
                   help="fine-tuning steps of each of OL, CL and CL+Diff (quick: 400, paper: 20000)")
    p.add_argument("--batch-size", type=int, help="rollouts per training step (quick: 32, paper: 64)")
    p.add_argument("--lambdas", choices=("uniform", "linear-decay"),
                   help="λ_s schedule of the closed-loop models (default: uniform, as the paper)")
    p.add_argument("--eval-scenarios", type=int, help="evaluation scenarios (default: the whole split)")
    p.add_argument("--test-scenarios", type=int, metavar="N",
                   help="evaluate on N held-out synthetic scenarios from generator seed --test-seed (default: the preset's)")
    p.add_argument("--test-seed", type=int, help="generator seed of the held-out test set (default: 1)")
    p.add_argument("--device", help="cpu or cuda (default: the preset's)")
    p.add_argument("--threads", type=int,
                   help="torch CPU threads of this process: data, evaluation (default: the preset's)")
    p.add_argument("--jobs", type=int,
                   help="trainings in parallel worker processes (default 0: one per physical core; 1: serial)")
    p.add_argument("--threads-per-job", type=int, help="torch CPU threads per training (default 0: 1 with parallel jobs, --threads when serial)")
    add_list_option(p, "--eval-agents", str_list, metavar="MODE",
                    help="surrounding agents of the evaluations: log (default) or log,reactive (adds every "
                         "model under reactive agents; resumes an existing run)")
    add_list_option(p, "--curve-steps", int_list, metavar="N",
                    help="learning curve: extra CL fine-tuning budgets, e.g. 400,1600,3200, each with OL at equal "
                         "steps and at equal samples (the run's --finetune-steps is the last point; resumes a run)")
    p.add_argument("--curve-seeds", type=int, help="seeds of the learning curve (default: 2)")
    p.add_argument("--table1", action=argparse.BooleanOptionalAction,
                   help="train the full LMFormer for Table I (default: the preset's; --no-table1 skips it)")
    p.add_argument("--out", default="results/reproduce", help="results folder (default: results/reproduce)")
    return p


def config_from_args(args: argparse.Namespace):
    """The run's ReproduceConfig: the preset < ``--config FILE`` < the options given."""
    from rectify.experiments.reproduce import PRESETS, ReproduceConfig

    return dataclass_from_args(ReproduceConfig, args, base=PRESETS[args.preset])


def run(args: argparse.Namespace) -> int:
    from rectify.devices import check_device
    from rectify.experiments.reproduce import Reproduction

    check_output_path(args.out)  # before any work
    config = config_from_args(args)
    check_device(config.device, name="--device")
    summary = Reproduction(config, args.out).run()
    print(open(summary["tables"]).read())
    print(open(summary["claims"]).read())
    return 0
