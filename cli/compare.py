"""``rectify compare``: a paired comparison of two models of one ``rectify eval`` run.

    rectify compare EVAL_DIR --baseline NAME --model NAME [--metric collision_pct,at_fault_collision_pct]
                    [--agents log] [--out FILE] [--overwrite] [--bootstrap 2000] [--seed 0]

Reads ``EVAL_DIR/outcomes.npz`` (``outcomes_reactive.npz`` with ``--agents reactive``), or, in
``rectify reproduce``'s ``OUT/eval``, its per-model outcome files, and prints, per metric and eval ``H_step``, the relative reduction
``100 · (baseline − model) / baseline``, its paired 95% bootstrap interval (the same scenarios
resampled for both models) and a paired test's p-value (exact McNemar for binary outcomes of one
run each, a sign-flip permutation test otherwise). ``NAME`` is a model of the run, or a group of
seeds: ``OL`` stands for ``OL/s0``, ``OL/s1``, … (two-level bootstrap: seeds, then scenarios).
Writes ``compare.json`` (default ``EVAL_DIR/compare.json``; an existing file is kept unless
``--overwrite``).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from rectify.cli.args import add_list_option, flatten, str_list
from rectify.errors import RectifyError
from rectify.io import atomic_write_json

DEFAULT_METRICS = ("collision_pct", "at_fault_collision_pct")


class CompareError(RectifyError, ValueError):
    """Bad ``rectify compare`` input (missing run, unknown model or metric, existing output)."""


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "compare", help="paired comparison of two evaluated models (reduction, 95%% CI, p-value)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("eval_dir", type=Path, metavar="EVAL_DIR",
                   help="an output folder of rectify eval, or OUT/eval of rectify reproduce")
    p.add_argument("--baseline", required=True, metavar="NAME", help="the reference model or seed group")
    p.add_argument("--model", required=True, metavar="NAME", help="the model or seed group compared with it")
    add_list_option(p, "--metric", str_list, default=None, metavar="M",
                    help=f"metrics (default: {','.join(DEFAULT_METRICS)}; 'all': every metric)")
    p.add_argument("--agents", choices=("log", "reactive"), default="log",
                   help="the surrounding agents of the evaluations to compare (default: log)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE", help="output JSON (default: EVAL_DIR/compare.json)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    p.add_argument("--bootstrap", type=int, default=2000, metavar="B", help="bootstrap replicates (default: 2000)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap and permutation draws (default: 0)")
    return p


def compare(outcomes, baseline: str, model: str, metrics, *, n_boot: int = 2000, seed: int = 0) -> dict:
    """``{metric: {h_step: paired_comparison}}`` of two names of a loaded :class:`Outcomes`."""
    from rectify.eval import stats
    from rectify.eval.outcomes import field_values, metric_fields

    fields = metric_fields(outcomes.k)
    out: dict[str, dict] = {}
    for metric in metrics:
        name, scale = fields[metric]
        out[metric] = {}
        for h in outcomes.h_steps:
            a = scale * field_values(outcomes.get(baseline, h), name)
            b = scale * field_values(outcomes.get(model, h), name)
            binary = name in ("collided", "offroad", "miss_1", "miss_k", "at_fault")
            out[metric][h] = stats.paired_comparison(a, b, binary=binary, n_boot=n_boot, seed=seed)
    return out


def format_comparison(result: dict, baseline: str, model: str) -> str:
    lines = [f"{model} vs {baseline}: reduction = 100 · (baseline − model) / baseline, paired 95% CI", "",
             "| Metric | eval H_step | baseline | model | reduction | 95% CI | p | test |",
             "|:--|--:|--:|--:|--:|:--|--:|:--|"]
    for metric, per_h in result.items():
        for h in sorted(per_h, key=lambda k: -float(k)):
            r = per_h[h]
            lo, hi = r["ci95"]
            red = r["reduction_pct"]
            cell = "n/a" if not math.isfinite(red) else f"{red:+.1f}%"
            ci = "n/a" if not (math.isfinite(lo) and math.isfinite(hi)) else f"[{lo:+.1f}, {hi:+.1f}]"
            lines.append(f"| {metric} | {float(h):g} s | {r['baseline']:.3f} | {r['model']:.3f} | {cell} | {ci} "
                         f"| {r['p_value']:.3g} | {r['test']} |")
    return "\n".join(lines) + "\n"


def _clean(x):
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run(args: argparse.Namespace) -> int:
    from rectify.eval.outcomes import load_eval_dir, metric_fields

    eval_dir = Path(args.eval_dir)
    if not eval_dir.is_dir():
        raise CompareError(f"{eval_dir} is not a folder (give an output folder of rectify eval)")
    try:
        outcomes = load_eval_dir(eval_dir, args.agents)
    except FileNotFoundError as e:
        raise CompareError(f"{e} (written by rectify eval or reproduce of this version)") from None
    except (OSError, ValueError, KeyError) as e:
        raise CompareError(f"outcomes in {eval_dir} are unreadable: {e}") from e
    available = outcomes.names()
    for role, name in (("--baseline", args.baseline), ("--model", args.model)):
        try:
            outcomes.resolve(name)
        except KeyError:
            raise CompareError(f"{role} {name!r} is not in {eval_dir}; available: {', '.join(available)}") from None
    known = list(metric_fields(outcomes.k))
    metrics = flatten(args.metric) or list(DEFAULT_METRICS)
    if metrics == ["all"]:
        metrics = known
    unknown = [m for m in metrics if m not in known]
    if unknown:
        raise CompareError(f"unknown --metric {', '.join(unknown)}; choose from {', '.join(known)} or 'all'")
    if args.bootstrap < 100:
        raise CompareError(f"--bootstrap must be >= 100, got {args.bootstrap}")
    out = args.out or eval_dir / "compare.json"
    if out.exists() and not args.overwrite:
        raise CompareError(f"{out} exists; pass --overwrite to replace it or --out another file")
    result = compare(outcomes, args.baseline, args.model, metrics, n_boot=args.bootstrap, seed=args.seed)
    doc = {"eval_dir": str(eval_dir), "agents": args.agents, "baseline": args.baseline, "model": args.model,
           "baseline_runs": outcomes.resolve(args.baseline), "model_runs": outcomes.resolve(args.model),
           "reduction": "100 * (baseline - model) / baseline", "ci": "paired percentile bootstrap, 95%",
           "bootstrap": args.bootstrap, "seed": args.seed, "num_scenarios": int(outcomes.scenario_index.size),
           "metrics": result}
    atomic_write_json(out, _clean(doc), indent=2)
    sys.stdout.write(format_comparison(result, args.baseline, args.model))
    print(f"  compare: {out}", file=sys.stderr)
    return 0
