"""``rectify reproduce``: the paper's experiment in one command.

Pipeline (every stage is skipped when its output already exists, so an interrupted run resumes;
``OUT/run.json`` records the config, rectify version and data it depends on, and a run whose
setup differs is refused rather than resumed onto stale stages):

1. **Data** — the synthetic default (prepared once into ``OUT/data``) or a prepared folder.
2. **Training**, per seed — an open-loop model is pre-trained for ``pretrain_steps``; from that
   checkpoint three models are fine-tuned for ``finetune_steps`` with identical optimiser
   settings, differing only in their samples: **OL** (open-loop samples), **CL** (open-loop +
   detached closed-loop samples, the paper's method) and **CL+Diff** (differentiable closed-loop
   rollout), the two closed-loop ones at every training ``H_step``. The full **LMFormer** (with
   encoder) is trained open-loop with the same budget for Table I.
3. **Evaluation** — every model (and the constant-velocity baseline) in closed loop at the six
   evaluation ``H_step``s on the evaluation split.
4. **Report** — ``OUT/tables.md`` (Tables I, III–IV, V–VI, VII as measured here, mean ± σ over
   seeds, reductions ``100 · (baseline − ours) / baseline``), ``OUT/results.json``,
   ``OUT/metrics.json`` (every run, contract schema), plots and qualitative panels, and
   ``OUT/claims.md``: which of the paper's claims these numbers support and which they do not.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from rectify.horizons import EVAL_H_STEPS, h_step_key

OL, CL, DIFF = "OL", "CL", "CL+Diff"
RUN_FILE = "run.json"  # the fingerprint of the run in OUT (see Reproduction.check_fingerprint)


@dataclass(frozen=True)
class ReproduceConfig:
    """One reproduction of the paper's experiment.

    Attributes:
        data: ``"synthetic"`` or a prepared dataset folder.
        synthetic_sizes: ``(train, val, test)`` scenarios generated when ``data == "synthetic"``.
        seeds: training seeds (σ is over these runs).
        train_h_steps: training ``H_step``s of the closed-loop models (paper: 3, 2, 1.5).
        eval_h_steps: evaluation ``H_step``s (paper: 6, 3, 2, 1.5, 1, 0.5).
        model: LMFormer-D preset (``tiny`` on a CPU, ``default`` ~1.2M as the paper).
        pretrain_steps / finetune_steps: open-loop pre-training, then fine-tuning per mode.
        batch_size / lr: rollouts per step and peak learning rate.
        lambdas: the closed-loop models' λ_s schedule (``uniform`` as the paper, or ``linear-decay``).
        table1: also train the full LMFormer (encoder layers) open-loop for Table I.
        table1_seeds: how many of ``seeds`` Table I trains for each model.
        eval_scenarios: evaluation scenarios (None: the whole evaluation split).
        panels: qualitative panels (OL vs CL on the same scenario at H_step 6, 2, 0.5).
        device: ``cpu`` or ``cuda``.
        threads: torch CPU threads (0: torch's default).
    """

    data: str = "synthetic"
    synthetic_sizes: tuple[int, int, int] = (8000, 400, 400)
    seeds: tuple[int, ...] = (0, 1)
    train_h_steps: tuple[float, ...] = (2.0,)
    eval_h_steps: tuple[float, ...] = EVAL_H_STEPS
    model: str = "tiny"
    pretrain_steps: int = 800
    finetune_steps: int = 400
    batch_size: int = 32
    lr: float = 2e-3
    lambdas: str = "uniform"
    table1: bool = True
    table1_seeds: int = 1
    eval_scenarios: int | None = None
    panels: int = 2
    device: str = "cpu"
    threads: int = 0

    def __post_init__(self) -> None:
        if not self.seeds:
            raise ValueError("ReproduceConfig.seeds must name at least one seed")
        if not self.train_h_steps or not self.eval_h_steps:
            raise ValueError("ReproduceConfig.train_h_steps and eval_h_steps must not be empty")
        if self.pretrain_steps < 1 or self.finetune_steps < 1 or self.batch_size < 1:
            raise ValueError("ReproduceConfig.pretrain_steps, finetune_steps and batch_size must be >= 1")
        if self.lambdas not in ("uniform", "linear-decay"):
            raise ValueError(f"ReproduceConfig.lambdas must be 'uniform' or 'linear-decay', got {self.lambdas!r}")
        from rectify.policies.lmformer import PRESETS as MODEL_PRESETS

        if self.model not in MODEL_PRESETS:
            raise ValueError(f"ReproduceConfig.model (--model) must be an LMFormer preset, one of "
                             f"{sorted(MODEL_PRESETS)}, got {self.model!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ValueError(f"ReproduceConfig.lr must be a finite number > 0, got {self.lr!r}")
        if len(self.synthetic_sizes) != 3 or min(self.synthetic_sizes) < 1:
            raise ValueError(f"ReproduceConfig.synthetic_sizes must be (train, val, test) >= 1, got {self.synthetic_sizes}")


PRESETS: dict[str, ReproduceConfig] = {
    # ≤ 30 min on a 2-core CPU: training H_step 2 s, the tiny model, two seeds. One torch thread:
    # the tiny model's small ops gain little from a second thread and lose 10–40× when the two
    # cores are shared with anything else.
    "quick": ReproduceConfig(threads=1),
    # The paper's setting, for a GPU (--device cuda): ~1.2M LMFormer-D, three training H_steps, three seeds.
    "paper": ReproduceConfig(synthetic_sizes=(20000, 2000, 2000), seeds=(0, 1, 2), train_h_steps=(3.0, 2.0, 1.5),
                             model="default", pretrain_steps=20000, finetune_steps=20000, batch_size=64, lr=1e-3,
                             table1_seeds=3, panels=4, device="cuda"),
}


def model_name(kind: str, seed: int, h_step: float | None = None) -> str:
    return f"{kind}/s{seed}" if h_step is None else f"{kind}@{h_step:g}/s{seed}"


class Reproduction:
    """Runs the stages into ``out``; each stage's result is cached on disk."""

    def __init__(self, config: ReproduceConfig, out: str | Path, *, log=None) -> None:
        self.config = config
        self.out = Path(out)
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))

    # ------------------------------------------------------------------ stages
    def run(self) -> dict[str, Any]:
        cfg = self.config
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.out.mkdir(parents=True, exist_ok=True)
        self.check_fingerprint()
        t0 = time.perf_counter()
        data = self.prepare_data()
        checkpoints = self.train_all(data)
        results = self.evaluate_all(data, checkpoints)
        summary = self.report(data, checkpoints, results)
        summary["wall_s"] = time.perf_counter() - t0
        self.log(f"reproduce: done in {summary['wall_s'] / 60:.1f} min → {self.out}")
        return summary

    def fingerprint(self) -> dict[str, Any]:
        """What the cached stages depend on: the config (less device, threads and panels), the
        rectify version and the data (the synthetic generator's code, or the dataset manifest)."""
        import hashlib

        from rectify import __version__

        cfg = self.config
        fields = {k: v for k, v in dataclasses.asdict(cfg).items() if k not in ("device", "threads", "panels")}
        fp: dict[str, Any] = {"config": json.loads(json.dumps(fields)), "rectify_version": __version__}
        if cfg.data == "synthetic":
            from rectify.scenarios import synthetic_code_digest

            fp["synthetic_code"] = synthetic_code_digest()
        else:
            from rectify.scenarios.storage import MANIFEST

            manifest = Path(cfg.data) / MANIFEST
            fp["data_manifest"] = hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None
        return fp

    def check_fingerprint(self) -> None:
        """Refuse to resume into a folder whose cached stages came from another config, rectify
        version or data (they would be reused as if current); record the fingerprint otherwise.

        Raises:
            RunMismatchError: ``out`` holds such a run, or stages without a ``run.json``.
        """
        from rectify.errors import RunMismatchError

        file = self.out / RUN_FILE
        now = self.fingerprint()
        if file.is_file():
            try:
                before = json.loads(file.read_text())
            except (OSError, ValueError) as e:
                raise RunMismatchError(f"{file} is unreadable ({e}); remove {self.out} or pass another --out") from e
            changed = _differing_keys(before, now)
            if changed:
                raise RunMismatchError(
                    f"{self.out} holds a run of a different setup (changed: {', '.join(changed)}); its cached "
                    f"data, checkpoints and evaluations would be reused as if current. Pass another --out, "
                    f"or remove {self.out} to start over")
            return
        stale = [name for name in ("data", "runs", "eval") if (self.out / name).exists()]
        if stale:
            raise RunMismatchError(
                f"{self.out} holds stages ({', '.join(stale)}) but no {RUN_FILE}: written by an older rectify "
                f"whose setup cannot be checked. Pass another --out, or remove {self.out} to start over")
        _write_json(file, now)

    def prepare_data(self) -> str:
        cfg = self.config
        if cfg.data != "synthetic":
            return cfg.data
        from rectify.errors import DatasetError
        from rectify.scenarios import synthetic_default_prepared
        from rectify.scenarios.storage import open_dataset, write_dataset

        path = self.out / "data"
        try:
            open_dataset(path)
            return str(path)
        except DatasetError:
            pass
        train, val, test = cfg.synthetic_sizes
        self.log(f"reproduce: generating {train}/{val}/{test} synthetic scenarios → {path}")
        prepared = synthetic_default_prepared({"train": train, "val": val, "test": test},
                                              workers=min(2, os.cpu_count() or 1))
        write_dataset(path, prepared, progress=True, overwrite=True)
        return str(path)

    def _train(self, data: str, name: str, run_dir: Path, **overrides) -> Path:
        from rectify.policies.checkpoint import load_checkpoint
        from rectify.training.trainer import TrainConfig, Trainer

        cfg = self.config
        settings = dict(data=data, model=cfg.model, batch_size=cfg.batch_size, lr=cfg.lr, device=cfg.device,
                        out=str(run_dir), name=name, val_scenarios=64, tensorboard=False, resume=True,
                        progress=True)
        train_cfg = TrainConfig(**{**settings, **overrides})
        final = run_dir / "last.pt"
        if final.is_file() and int(load_checkpoint(final)["step"]) >= train_cfg.steps:
            return final
        self.log(f"reproduce: training {name} ({train_cfg.mode}, {train_cfg.steps} steps)")
        trainer = Trainer(train_cfg)
        trainer.fit()
        return final

    def train_all(self, data: str) -> dict[str, Path]:
        cfg = self.config
        runs = self.out / "runs"
        ckpts: dict[str, Path] = {}
        common = dict(checkpoint_every=max(50, cfg.finetune_steps // 4), val_every=max(50, cfg.finetune_steps // 2))
        for i, seed in enumerate(cfg.seeds):
            pre = self._train(data, f"OL-pretrain/s{seed}", runs / f"pretrain-s{seed}", mode="ol",
                              steps=cfg.pretrain_steps, seed=seed, **common)
            ft = dict(init=str(pre), steps=cfg.finetune_steps, seed=seed, warmup_steps=10, lr=cfg.lr / 2, **common)
            ckpts[model_name(OL, seed)] = self._train(data, model_name(OL, seed), runs / f"ol-s{seed}", mode="ol", **ft)
            for h in cfg.train_h_steps:
                ckpts[model_name(CL, seed, h)] = self._train(
                    data, model_name(CL, seed, h), runs / f"cl-h{h:g}-s{seed}", mode="cl", train_h_step=h,
                    lambdas=cfg.lambdas, **ft)
                ckpts[model_name(DIFF, seed, h)] = self._train(
                    data, model_name(DIFF, seed, h), runs / f"cldiff-h{h:g}-s{seed}", mode="cl-diff", train_h_step=h,
                    lambdas=cfg.lambdas, **ft)
            if cfg.table1 and i < cfg.table1_seeds:
                ckpts[model_name("LMFormer", seed)] = self._train(
                    data, model_name("LMFormer", seed), runs / f"lmformer-s{seed}", mode="ol",
                    model="lmformer" if cfg.model == "default" else f"{cfg.model}-lmformer",
                    steps=cfg.pretrain_steps + cfg.finetune_steps, seed=seed, **common)
        return ckpts

    def evaluate_all(self, data: str, checkpoints: Mapping[str, Path]) -> dict[str, dict]:
        from rectify.eval.evaluate import (
            EvalConfig,
            evaluate,
            load_predictor_checkpoint,
            make_baseline,
        )
        from rectify.scenarios import load_scenarios

        cfg = self.config
        scenarios = load_scenarios(data)
        eval_cfg = EvalConfig(eval_h_steps=tuple(cfg.eval_h_steps), k=5, device=cfg.device,
                              num_scenarios=cfg.eval_scenarios)
        cache = self.out / "eval"
        cache.mkdir(exist_ok=True)
        results: dict[str, dict] = {}
        models = {name: path for name, path in checkpoints.items()}
        models["constant-velocity"] = None
        for name, path in models.items():
            file = cache / (name.replace("/", "_").replace("@", "_h").replace("+", "") + ".json")
            if file.is_file():
                results[name] = json.loads(file.read_text())
                continue
            self.log(f"reproduce: evaluating {name}")
            if path is None:
                model = make_baseline(name, dt=scenarios.dt, num_modes=5)
            else:
                model, _ = load_predictor_checkpoint(path, device=cfg.device)
            results[name] = evaluate(model, scenarios, eval_cfg, progress=True)
            _write_json(file, results[name])
        return results

    # ------------------------------------------------------------------ report
    def report(self, data: str, checkpoints: Mapping[str, Path], results: Mapping[str, dict]) -> dict[str, Any]:
        from rectify.eval import report as rep

        cfg = self.config
        rep.write_metrics_json(results, self.out / "metrics.json")
        agg = {}
        groups = {OL: [model_name(OL, s) for s in cfg.seeds]}
        for h in cfg.train_h_steps:
            groups[f"{CL}@{h:g}"] = [model_name(CL, s, h) for s in cfg.seeds]
            groups[f"{DIFF}@{h:g}"] = [model_name(DIFF, s, h) for s in cfg.seeds]
        for group, names in groups.items():
            agg[group] = rep.aggregate_runs([results[n] for n in names if n in results])
        tables = build_tables(cfg, agg, results, self._table1_cost() if cfg.table1 else None)
        claims = assess_claims(cfg, agg, results)
        (self.out / "tables.md").write_text(tables + "\n")
        (self.out / "claims.md").write_text(claims + "\n")
        _write_json(self.out / "results.json", {"config": dataclasses.asdict(cfg), "aggregated": agg,
                                                "runs": results, "data": data})
        self._plots(agg)
        self._panels(data, checkpoints)
        return {"tables": str(self.out / "tables.md"), "claims": str(self.out / "claims.md")}

    def _table1_cost(self) -> dict[str, dict]:
        from rectify.policies.flops import lmformer_cost
        from rectify.policies.lmformer import preset

        names = {"LMFormer-D": self.config.model,
                 "LMFormer": "lmformer" if self.config.model == "default" else f"{self.config.model}-lmformer"}
        out = {}
        for label, p in names.items():
            c = lmformer_cost(preset(p))
            out[label] = {"params": c["params"], "gflops": c["gflops"], "gmacs": c["gmacs"]}
        return out

    def _plots(self, agg: Mapping[str, Mapping[str, Any]]) -> None:
        from rectify.eval.report import plot_metric_vs_h_step

        means = {g: a["mean"] for g, a in agg.items()}
        plot_metric_vs_h_step(means, self.out / "collisions.png")

    def _panels(self, data: str, checkpoints: Mapping[str, Path]) -> None:
        cfg = self.config
        if cfg.panels <= 0:
            return
        from rectify.eval.evaluate import EvalConfig, load_predictor_checkpoint
        from rectify.eval.report import write_qualitative_panels
        from rectify.scenarios import load_scenarios

        seed, h = cfg.seeds[0], 2.0 if 2.0 in cfg.train_h_steps else cfg.train_h_steps[0]
        pair = [(f"OL (s{seed})", model_name(OL, seed)), (f"CL H_step={h:g} (s{seed})", model_name(CL, seed, h))]
        models = [(label, load_predictor_checkpoint(checkpoints[name], device=cfg.device)[0]) for label, name in pair]
        write_qualitative_panels(models, load_scenarios(data), EvalConfig(device=cfg.device), self.out, cfg.panels)


# ---------------------------------------------------------------------------- tables and claims
def _cell(agg: Mapping, h: float, metric: str, digits: int = 2) -> str:
    from rectify.eval.report import format_mean_std

    m = agg["mean"].get(h_step_key(h), {}).get(metric, math.nan)
    s = agg["std"].get(h_step_key(h), {}).get(metric, math.nan)
    return format_mean_std(m, s, digits)


def _mean(agg: Mapping, h: float, metric: str) -> float:
    return float(agg["mean"].get(h_step_key(h), {}).get(metric, math.nan))


def _red(base: float, ours: float) -> str:
    from rectify.eval.report import reduction_pct

    r = reduction_pct(base, ours)
    return "n/a" if not math.isfinite(r) else f"{r:.2f}%"


def build_tables(cfg: ReproduceConfig, agg: Mapping[str, Mapping], runs: Mapping[str, dict],
                 cost: Mapping[str, dict] | None) -> str:
    """The paper's tables as markdown, laid out as in the paper, from the measured numbers."""
    hs = list(cfg.eval_h_steps)
    head = "| " + " | ".join(f"{h:g} s" for h in hs) + " |"
    sep = "|---" * (len(hs) + 2) + "|"
    n_seeds = len(cfg.seeds)
    out = [f"# Reproduction ({n_seeds} seed(s): {', '.join(map(str, cfg.seeds))}; model preset `{cfg.model}`; data `{cfg.data}`)", ""]
    out += ["Values are mean (±1σ, ddof = 1) over the seeds; reductions are 100 · (baseline − ours) / baseline on the means.", ""]
    # Tables III–IV: CL+Diff vs CL per training H_step
    out += ["## Collisions (%) — CL+Diff vs CL (paper Tables III–IV)", "",
            "| Train H_step | Model " + head, sep]
    for h_tr in cfg.train_h_steps:
        d, c = agg[f"{DIFF}@{h_tr:g}"], agg[f"{CL}@{h_tr:g}"]
        out.append(f"| {h_tr:g} s | CL+Diff | " + " | ".join(_cell(d, h, "collision_pct") for h in hs) + " |")
        out.append("| | CL | " + " | ".join(_cell(c, h, "collision_pct") for h in hs) + " |")
        out.append("| | Col. reduction | " + " | ".join(
            _red(_mean(d, h, "collision_pct"), _mean(c, h, "collision_pct")) for h in hs) + " |")
    # Tables V–VI: OL vs CL at training H_step 2
    h_tr = 2.0 if 2.0 in cfg.train_h_steps else cfg.train_h_steps[0]
    o, c = agg[OL], agg[f"{CL}@{h_tr:g}"]
    out += ["", f"## Collisions (%) — OL vs CL (train H_step = {h_tr:g} s) (paper Tables V–VI)", "",
            "| Model " + head, "|---" * (len(hs) + 1) + "|",
            "| OL | " + " | ".join(_cell(o, h, "collision_pct") for h in hs) + " |",
            f"| CL (H_step = {h_tr:g} s) | " + " | ".join(_cell(c, h, "collision_pct") for h in hs) + " |",
            "| Col. reduction | " + " | ".join(_red(_mean(o, h, "collision_pct"), _mean(c, h, "collision_pct")) for h in hs) + " |"]
    if "constant-velocity" in runs:
        cv = runs["constant-velocity"]
        out.append("| constant velocity | " + " | ".join(f"{cv[h_step_key(h)]['collision_pct']:.2f}" for h in hs) + " |")
    # Table VII: multi-modal
    out += ["", f"## Multi-modal predictions — OL vs CL (train H_step = {h_tr:g} s) (paper Table VII)", "",
            "| Eval H_step | Model | minFDE_5 | minADE_5 | MR_5 | OffRoad (k=1) |", "|---|---|---|---|---|---|"]
    for h in hs:
        for label, a in ((OL, o), ("CL", c)):
            out.append(f"| {h:g} s | {label} | " + " | ".join(
                _cell(a, h, m, 3) for m in ("minFDE_5", "minADE_5", "MR_5", "offroad_rate")) + " |")
    # Table I
    if cost is not None:
        out += ["", "## LMFormer vs LMFormer-D, open-loop (eval H_step = 6 s) (paper Table I)", "",
                "| Model | minFDE_5 | minADE_5 | MR_5 | FDE_1 | ADE_1 | MR_1 | OffRoad | Params (M) | GFLOPs | GMACs |",
                "|---|---|---|---|---|---|---|---|---|---|---|"]
        seeds = cfg.seeds[: cfg.table1_seeds]
        for label, kind in (("LMFormer", "LMFormer"), ("LMFormer-D", OL)):
            names = [model_name(kind, s) for s in seeds if model_name(kind, s) in runs]
            if not names:
                continue
            key = h_step_key(6.0)
            vals = [sum(runs[n][key][m] for n in names) / len(names)
                    for m in ("minFDE_5", "minADE_5", "MR_5", "FDE_1", "ADE_1", "MR_1", "offroad_rate")]
            cst = cost[label]
            out.append(f"| {label} | " + " | ".join(f"{v:.3f}" for v in vals)
                       + f" | {cst['params'] / 1e6:.3f} | {cst['gflops']:.3f} | {cst['gmacs']:.3f} |")
        if {"LMFormer", "LMFormer-D"} <= set(cost):
            p = 100 * (cost["LMFormer-D"]["params"] / cost["LMFormer"]["params"] - 1)
            f = 100 * (cost["LMFormer-D"]["gflops"] / cost["LMFormer"]["gflops"] - 1)
            out.append(f"\nLMFormer-D vs LMFormer: parameters {p:+.0f}%, FLOPs {f:+.0f}% (paper: −45% / −62%). "
                       "FLOPs count 2 per multiply-add (MACs = FLOPs / 2).")
    return "\n".join(out)


def assess_claims(cfg: ReproduceConfig, agg: Mapping[str, Mapping], runs: Mapping[str, dict]) -> str:
    """The paper's claims, each marked *supported* or *not supported* by the measured means."""
    lines = ["# The paper's claims against these measurements", ""]
    hs = list(cfg.eval_h_steps)
    h_tr = 2.0 if 2.0 in cfg.train_h_steps else cfg.train_h_steps[0]
    o, c = agg[OL], agg[f"{CL}@{h_tr:g}"]
    red = {h: 100 * (_mean(o, h, "collision_pct") - _mean(c, h, "collision_pct")) / max(_mean(o, h, "collision_pct"), 1e-9)
           for h in hs}
    fine = [h for h in hs if h <= h_tr]
    ok1 = all(red[h] > 0 for h in fine)
    lines.append(f"1. *CL collides less than OL at eval H_step ≤ train H_step ({h_tr:g} s)*: "
                 f"{'supported' if ok1 else 'not supported'} — reductions "
                 + ", ".join(f"{h:g} s: {red[h]:+.1f}%" for h in hs) + ".")
    ordered = sorted(hs, reverse=True)
    grows = red[ordered[-1]] > red[ordered[0]]
    lines.append(f"2. *CL's advantage grows with the replanning frequency*: {'supported' if grows else 'not supported'} "
                 f"— {red[ordered[0]]:+.1f}% at {ordered[0]:g} s vs {red[ordered[-1]]:+.1f}% at {ordered[-1]:g} s.")
    for h_t in cfg.train_h_steps:
        d, cl = agg[f"{DIFF}@{h_t:g}"], agg[f"{CL}@{h_t:g}"]
        below = [h for h in hs if h < h_t]
        if not below:
            continue
        d_rise = _mean(d, min(below), "collision_pct") - _mean(d, h_t, "collision_pct")
        c_rise = _mean(cl, min(below), "collision_pct") - _mean(cl, h_t, "collision_pct")
        better = all(_mean(cl, h, "collision_pct") < _mean(d, h, "collision_pct") for h in below)
        lines.append(f"3. *CL+Diff (train {h_t:g} s) degrades below its training H_step while CL stays stable*: "
                     f"{'supported' if (d_rise > c_rise and better) else 'not supported'} — from {h_t:g} s to {min(below):g} s "
                     f"CL+Diff changes by {d_rise:+.2f} points, CL by {c_rise:+.2f}; CL below CL+Diff at every H_step < {h_t:g} s: {better}.")
    mm = [h for h in hs if h <= 3.0]
    mm_ok = all(_mean(c, h, m) < _mean(o, h, m) for h in mm for m in ("minADE_5", "minFDE_5", "MR_5"))
    lines.append(f"4. *At eval H_step ≤ 3 s CL has lower minADE_5 / minFDE_5 / MR_5 than OL*: {'supported' if mm_ok else 'not supported'} — "
                 + "; ".join(f"{h:g} s: minADE_5 {_mean(c, h, 'minADE_5'):.3f} vs {_mean(o, h, 'minADE_5'):.3f}" for h in mm) + ".")
    off_ok = all(_mean(c, h, "offroad_rate") <= _mean(o, h, "offroad_rate") for h in mm)
    lines.append(f"5. *…and lower OffRoad*: {'supported' if off_ok else 'not supported'} — "
                 + "; ".join(f"{h:g} s: {_mean(c, h, 'offroad_rate'):.3f} vs {_mean(o, h, 'offroad_rate'):.3f}" for h in mm) + ".")
    if "constant-velocity" in runs:
        cv = runs["constant-velocity"][h_step_key(6.0)]["minADE_5"]
        trained = {g: _mean(a, 6.0, "minADE_5") for g, a in agg.items()}
        beat = all(v < cv for v in trained.values())
        lines.append(f"\nSanity check — every trained model beats constant velocity on minADE_5 at H_step 6 s: "
                     f"{'yes' if beat else 'NO (training is broken)'} (CV {cv:.3f}; "
                     + ", ".join(f"{g} {v:.3f}" for g, v in trained.items()) + ").")
    return "\n".join(lines)


def _differing_keys(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Dotted keys whose values differ between two JSON-like dicts."""
    if not (isinstance(a, dict) and isinstance(b, dict)):
        return [prefix or "<root>"] if a != b else []
    out: list[str] = []
    for key in sorted(set(a) | set(b)):
        name = f"{prefix}.{key}" if prefix else str(key)
        out += _differing_keys(a.get(key), b.get(key), name) if key in a and key in b else [name]
    return out


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else str(v)))
    os.replace(tmp, path)


__all__: Sequence[str] = ("PRESETS", "ReproduceConfig", "Reproduction", "assess_claims", "build_tables")
