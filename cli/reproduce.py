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
"""

from __future__ import annotations

import argparse

from rectify.cli.args import (
    add_list_option,
    check_output_path,
    flatten,
    float_list,
    int_list,
    str_list,
)


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("reproduce", help="the paper's experiment in one command", description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=("quick", "cpu", "paper"), default="quick",
                   help="sizes and budgets (default: quick; cpu: 3 seeds, 6,400 fine-tuning steps, 4,000 held-out test scenarios)")
    p.add_argument("--data", default=None, help="'synthetic' (default) or a prepared dataset folder")
    add_list_option(p, "--seeds", int_list, help="training seeds, e.g. 0,1,2 (default: the preset's)")
    add_list_option(p, "--train-h-steps", float_list, help="training H_steps in s (default: the preset's)")
    add_list_option(p, "--eval-h-steps", float_list, help="evaluation H_steps in s (default: 6,3,2,1.5,1,0.5)")
    p.add_argument("--model", default=None, help="LMFormer-D preset (quick: tiny, paper: default)")
    p.add_argument("--pretrain-steps", type=int, default=None,
                   help="open-loop pre-training steps per seed (quick: 800, paper: 20000)")
    p.add_argument("--finetune-steps", type=int, default=None,
                   help="fine-tuning steps of each of OL, CL and CL+Diff (quick: 400, paper: 20000)")
    p.add_argument("--batch-size", type=int, default=None, help="rollouts per training step (quick: 32, paper: 64)")
    p.add_argument("--lambdas", choices=("uniform", "linear-decay"), default=None,
                   help="λ_s schedule of the closed-loop models (default: uniform, as the paper)")
    p.add_argument("--eval-scenarios", type=int, default=None, help="evaluation scenarios (default: the whole split)")
    p.add_argument("--test-scenarios", type=int, default=None, metavar="N",
                   help="evaluate on N held-out synthetic scenarios from generator seed --test-seed (default: the preset's)")
    p.add_argument("--test-seed", type=int, default=None, help="generator seed of the held-out test set (default: 1)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: the preset's)")
    p.add_argument("--threads", type=int, default=None,
                   help="torch CPU threads of this process: data, evaluation (default: the preset's)")
    p.add_argument("--jobs", type=int, default=None,
                   help="trainings in parallel worker processes (default 0: one per physical core; 1: serial)")
    p.add_argument("--threads-per-job", type=int, default=None, help="torch CPU threads per training (default 0: 1 with parallel jobs, --threads when serial)")
    add_list_option(p, "--eval-agents", str_list, metavar="MODE",
                    help="surrounding agents of the evaluations: log (default) or log,reactive (adds every "
                         "model under reactive agents; resumes an existing run)")
    add_list_option(p, "--curve-steps", int_list, metavar="N",
                    help="learning curve: extra CL fine-tuning budgets, e.g. 400,1600,3200, each with OL at equal "
                         "steps and at equal samples (the run's --finetune-steps is the last point; resumes a run)")
    p.add_argument("--curve-seeds", type=int, default=None, help="seeds of the learning curve (default: 2)")
    p.add_argument("--no-table1", action="store_true", help="skip training the full LMFormer for Table I")
    p.add_argument("--out", default="results/reproduce", help="results folder (default: results/reproduce)")
    return p


def run(args: argparse.Namespace) -> int:
    import dataclasses

    from rectify.devices import check_device
    from rectify.errors import RectifyError
    from rectify.experiments.reproduce import PRESETS, Reproduction

    overrides = {k: v for k, v in {
        "data": args.data, "model": args.model, "pretrain_steps": args.pretrain_steps,
        "finetune_steps": args.finetune_steps, "batch_size": args.batch_size, "lambdas": args.lambdas,
        "device": args.device,
        "eval_scenarios": args.eval_scenarios, "threads": args.threads, "jobs": args.jobs,
        "threads_per_job": args.threads_per_job,
        "test_scenarios": args.test_scenarios, "test_seed": args.test_seed,
        "seeds": tuple(flatten(args.seeds)) if args.seeds else None,
        "train_h_steps": tuple(flatten(args.train_h_steps)) if args.train_h_steps else None,
        "eval_h_steps": tuple(flatten(args.eval_h_steps)) if args.eval_h_steps else None,
        "eval_agents": tuple(flatten(args.eval_agents)) if args.eval_agents else None,
        "curve_steps": tuple(flatten(args.curve_steps)) if args.curve_steps else None,
        "curve_seeds": args.curve_seeds,
    }.items() if v is not None}
    if args.no_table1:
        overrides["table1"] = False
    check_output_path(args.out)  # before any work
    try:
        config = dataclasses.replace(PRESETS[args.preset], **overrides)
    except ValueError as e:
        raise RectifyError(str(e)) from e
    check_device(config.device, name="--device")
    summary = Reproduction(config, args.out).run()
    print(open(summary["tables"]).read())
    print(open(summary["claims"]).read())
    return 0
