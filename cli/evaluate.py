"""``rectify eval``: closed-loop evaluation of one or more predictors across replanning horizons.

    rectify eval (--checkpoint C [C ...] | --predictor constant-velocity|lane-following|log-replay [...])
                 [--data synthetic|DIR] [--split S] [--eval-h-steps 6,3,2,1.5,1,0.5] [--k 5]
                 --out DIR [--name N ...] [--num-scenarios N] [--device cpu] [--batch-size 64]
                 [--mode-matching slot|nearest] [--panels 2] [--drift H] [--agents log,reactive]
                 [--no-progress]

Checkpoints and built-in predictors may be mixed; all models are evaluated on the same scenarios
and reported side by side. ``DIR`` receives ``metrics.json`` (contract schema), ``metrics.md``,
``metrics.csv``, ``collisions.png`` and ``qualitative_<i>.png`` panels (rows: models, columns:
``H_step`` 6 / 2 / 0.5 s) of the scenarios on which the models disagree most, and
``outcomes.npz``: every model × H_step × scenario outcome behind the metrics (read by
``rectify compare``); ``metrics.json`` is derived from it, each metric with a 95% bootstrap
interval ``<metric>_ci95`` and ``at_fault_collision_pct`` / ``collision_types`` beside the paper's
``collision_pct``. ``--drift H``
also writes ``drift.md`` and ``drift.png``: per model and closed-loop sample of training
``H_step = H``, the drift from the log and how far the sample's first label lies from the
current motion (:func:`rectify.eval.closed_loop_drift`). ``--agents log,reactive`` evaluates
every model with the surrounding agents replaying their logs (``log``, the default: the files
above) and reacting (``reactive``: IDM braking for deviations ahead, :mod:`rectify.envs.agents`),
whose results go to ``metrics_reactive.json`` / ``.md`` / ``.csv`` in the same layout; panels
and drift use the first mode listed.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rectify.cli.args import add_list_option, check_output_path, flatten, float_list, str_list
from rectify.errors import RectifyError
from rectify.io import atomic_write_text

# the names of rectify.eval.evaluate.BASELINES (not imported here: it imports torch; a test keeps both equal)
BASELINES = ("constant-velocity", "lane-following", "log-replay")


class EvalUsageError(RectifyError, ValueError):
    """Inconsistent ``rectify eval`` options (kept local: a usage error of this command only)."""


def register(subparsers) -> argparse.ArgumentParser:
    from rectify.horizons import EVAL_H_STEPS

    p = subparsers.add_parser(
        "eval", help="closed-loop evaluation across replanning horizons",
        description="Roll every scenario out for 6 s in closed loop, re-predicting every eval H_step, "
                    "and report collisions, off-road rate, ADE/FDE/MR (k=1) and minADE/minFDE/MR (k=K).")
    add_list_option(p, "--checkpoint", str_list, default=None, metavar="C",
                    help="LMFormerD checkpoint(s) written by rectify train")
    add_list_option(p, "--predictor", str_list, default=None, metavar="NAME",
                    help=f"built-in predictor(s): {', '.join(BASELINES)}")
    p.add_argument("--data", default="synthetic", help="'synthetic' or a prepared dataset folder (default: synthetic)")
    p.add_argument("--split", default=None, help="split to evaluate (default: the dataset's eval split)")
    p.add_argument("--verify", choices=("size", "full"), default="size",
                   help="dataset check before reading: file sizes and small files' hashes, or every hash (default: size)")
    add_list_option(p, "--eval-h-steps", float_list, default=None, metavar="H",
                    help=f"evaluation H_step values in seconds (default: {','.join(f'{h:g}' for h in EVAL_H_STEPS)})")
    p.add_argument("--k", type=int, default=5, help="per-mode rollouts for minADE_k/minFDE_k/MR_k (default: 5)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the evaluation already in DIR (without it, a DIR holding metrics.json is refused)")
    add_list_option(p, "--name", str_list, default=None, metavar="N",
                    help="display names, one per model (checkpoints first, then predictors)")
    p.add_argument("--num-scenarios", type=int, default=None, metavar="N", help="evaluate the first N scenarios")
    p.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    p.add_argument("--batch-size", type=int, default=64, help="scenarios per core batch (default: 64)")
    p.add_argument("--mode-matching", choices=("slot", "nearest"), default="slot",
                   help="how the k per-mode rollouts pick a mode at each replan (default: slot)")
    p.add_argument("--panels", type=int, default=2, help="qualitative panel figures to draw (default: 2; 0: none)")
    p.add_argument("--drift", type=float, default=None, metavar="H",
                   help="also measure the closed-loop training drift at training H_step H s (drift.md, drift.png)")
    add_list_option(p, "--agents", str_list, default=None, metavar="MODE",
                    help="surrounding agents: log (replay, default), reactive, or both: log,reactive "
                         "(reactive results in metrics_reactive.json)")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    return p


def _models(args: argparse.Namespace, dt: float, k: int) -> list[tuple[str, object]]:
    from rectify.eval.evaluate import BASELINES, make_baseline
    from rectify.policies.registry import load_predictor_checkpoint

    checkpoints = flatten(args.checkpoint) or []
    predictors = flatten(args.predictor) or []
    if not checkpoints and not predictors:
        raise EvalUsageError("give at least one --checkpoint or --predictor")
    unknown = [p for p in predictors if p not in BASELINES]
    if unknown:
        raise EvalUsageError(f"unknown --predictor {', '.join(unknown)}; choose from {', '.join(BASELINES)}")
    models: list[tuple[str, object]] = []
    for c in checkpoints:
        model, name = load_predictor_checkpoint(c, device=args.device)
        models.append((name, model))
    for p in predictors:
        models.append((p, make_baseline(p, dt=dt, num_modes=max(k, 1))))
    names = flatten(args.name)
    if names is not None:
        if len(names) != len(models):
            raise EvalUsageError(f"--name gives {len(names)} names for {len(models)} models")
        models = [(n, m) for n, (_, m) in zip(names, models)]
    seen: dict[str, int] = {}
    unique = []
    for name, model in models:  # two checkpoints with the same stored name stay distinguishable
        seen[name] = seen.get(name, 0) + 1
        unique.append((name if seen[name] == 1 else f"{name}-{seen[name]}", model))
    return unique


def _write_outcomes(accumulators, scenarios, config, out: Path, name: str | None = None) -> dict:
    """Write ``outcomes.npz`` (per model × H_step × scenario; ``name`` overrides the file name) and
    return the results derived from it (the metrics with their ``_ci95`` intervals, collision
    types) for ``metrics.json``."""
    from rectify.eval.outcomes import (
        OUTCOMES_FILE,
        Outcomes,
        metrics_with_ci,
        outcomes_from_accumulators,
        write_outcomes,
    )

    per = outcomes_from_accumulators(accumulators)
    first = next(iter(next(iter(per.values())).values()))
    ids = _scenario_ids(scenarios, first["index"])
    path = write_outcomes(out / (name or OUTCOMES_FILE), per, k=config.k, scenario_ids=ids)
    return metrics_with_ci(Outcomes.load(path))


def _scenario_ids(scenarios, index) -> list[str]:
    ids = []
    for i in index:
        try:
            meta = scenarios.meta(int(i)) if callable(getattr(scenarios, "meta", None)) else scenarios[int(i)].meta[0]
            ids.append(str(meta.scenario_id))
        except Exception:  # noqa: BLE001 - an id is a label only
            ids.append(str(int(i)))
    return ids


def _write_mode(report, results, out: Path, mode: str, data: str) -> dict[str, Path]:
    """``metrics_<mode>.json`` / ``.md`` / ``.csv``: the layout of ``metrics.json`` for agents=mode."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {f"json_{mode}": report.write_metrics_json(results, out / f"metrics_{mode}.json"),
             f"csv_{mode}": report.write_csv(results, out / f"metrics_{mode}.csv")}
    paths[f"markdown_{mode}"] = out / f"metrics_{mode}.md"
    atomic_write_text(paths[f"markdown_{mode}"], report.markdown_table(
        results, title=f"Closed-loop evaluation on {data}, {mode} surrounding agents"))
    return paths


#: What ``rectify eval`` writes into ``--out`` (globs); ``--overwrite`` removes these first.
EVAL_FILES = ("metrics.json", "metrics.md", "metrics.csv", "metrics_*.json", "metrics_*.md", "metrics_*.csv",
              "outcomes.npz", "outcomes_*.npz", "collisions.png", "qualitative_*.png", "drift.md", "drift.png")


def check_eval_out(out: Path, overwrite: bool) -> Path:
    """``--out`` must not lie under a file nor hold another evaluation (unless ``overwrite``)."""
    out = check_output_path(out)
    old = sorted({p.name for pattern in EVAL_FILES for p in out.glob(pattern)}) if out.is_dir() else []
    if old and not overwrite:
        raise EvalUsageError(f"--out {out} already holds an evaluation ({', '.join(old[:3])}{' …' if len(old) > 3 else ''}); "
                             f"pass --overwrite to replace it or choose another folder")
    return out


def _remove_old_evaluation(out: Path) -> None:
    for pattern in EVAL_FILES:
        for p in out.glob(pattern):
            if p.is_file():
                p.unlink()


def run(args: argparse.Namespace) -> int:

    from rectify.devices import check_device
    from rectify.eval import report
    from rectify.eval.evaluate import EvalConfig, check_predictor_fits, evaluate_accumulators
    from rectify.eval.outcomes import OUTCOMES_FILE
    from rectify.horizons import EVAL_H_STEPS, Horizons
    from rectify.scenarios import load_scenarios

    out = check_output_path(args.out)  # before any work
    check_device(args.device, name="--device")
    h_steps = tuple(flatten(args.eval_h_steps) or EVAL_H_STEPS)
    agent_modes = list(dict.fromkeys(flatten(getattr(args, "agents", None)) or ["log"]))
    try:
        configs = {mode: EvalConfig(eval_h_steps=h_steps, k=args.k, batch_size=args.batch_size, device=args.device,
                                    mode_matching=args.mode_matching, num_scenarios=args.num_scenarios,
                                    agents=mode) for mode in agent_modes}
        config = configs[agent_modes[0]]
    except ValueError as e:
        raise EvalUsageError(str(e)) from e
    if args.panels < 0:
        raise EvalUsageError(f"--panels must be >= 0, got {args.panels}")
    scenarios = load_scenarios(args.data, args.split, verify=args.verify)
    if len(scenarios) == 0:
        raise EvalUsageError(f"{args.data} split {scenarios.name!r} has no scenarios")
    dt = getattr(scenarios, "dt", None) or scenarios[0].dt
    for h in (*h_steps, *(() if args.drift is None else (args.drift,))):
        Horizons.create(h, dt, config.h_pred)  # HorizonError (one line) before any work
    models = _models(args, dt, config.k)
    for name, model in models:
        check_predictor_fits(model, scenarios, h_pred=config.h_pred, name=name)
    check_eval_out(out, args.overwrite)  # after the usage checks, before the evaluation runs
    n = min(len(scenarios), config.num_scenarios or len(scenarios))
    print(f"rectify eval: {len(models)} model(s) × {n} scenarios of {args.data} "
          f"[{getattr(scenarios, 'name', args.split)}] × H_step {', '.join(f'{h:g}' for h in h_steps)} s, k={config.k}",
          file=sys.stderr)

    accumulators_by_mode = {mode: {name: evaluate_accumulators(model, scenarios, cfg, progress=args.progress)
                                   for name, model in models} for mode, cfg in configs.items()}
    if args.overwrite:  # only once the evaluation has succeeded
        _remove_old_evaluation(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {}
    for mode, cfg in configs.items():
        accumulators = accumulators_by_mode[mode]
        if mode == "log":  # today's layout: outcomes.npz, metrics.json
            res = _write_outcomes(accumulators, scenarios, cfg, out)
            paths.update(report.write_report(res, out, title=f"Closed-loop evaluation on {args.data}"))
            paths["outcomes"] = out / OUTCOMES_FILE
            results = res
        else:  # outcomes_<mode>.npz, metrics_<mode>.json in the same layout
            res = _write_outcomes(accumulators, scenarios, cfg, out, name=f"outcomes_{mode}.npz")
            paths.update(_write_mode(report, res, out, mode, args.data))
            paths[f"outcomes_{mode}"] = out / f"outcomes_{mode}.npz"
            if mode == agent_modes[0]:
                results = res

    if args.panels:
        paths.update(report.write_qualitative_panels(models, scenarios, config, out, args.panels))
    sys.stdout.write(report.markdown_table(results))
    if args.drift is not None:
        from rectify.eval.drift import closed_loop_drift, drift_table

        drift = {name: closed_loop_drift(model, scenarios, args.drift, h_pred=config.h_pred,
                                         num_scenarios=config.num_scenarios, batch_size=config.batch_size,
                                         device=config.device)
                 for name, model in models}
        table = drift_table(drift)
        paths["drift_plot"] = report.plot_drift(drift, out / "drift.png")
        paths["drift"] = out / "drift.md"
        paths["drift"].write_text(f"Closed-loop drift at training H_step {args.drift:g} s\n\n{table}\n")
        sys.stdout.write("\n" + table + "\n")
    for key, path in paths.items():
        print(f"  {key}: {path}", file=sys.stderr)
    return 0
