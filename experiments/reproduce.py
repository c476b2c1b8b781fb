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
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rectify import __version__
from rectify.config_file import config_dict, write_config
from rectify.errors import DatasetError, RunMismatchError
from rectify.eval import report as rep
from rectify.eval import stats
from rectify.eval.collisions import AT_FAULT_TYPES, COLLISION_TYPES
from rectify.eval.evaluate import EvalConfig, evaluate_accumulators, make_baseline
from rectify.eval.outcomes import (
    Outcomes,
    agents_suffix,
    field_values,
    metrics_from_outcomes,
    metrics_with_ci,
    outcomes_from_accumulators,
    write_outcomes,
)
from rectify.eval.report import (
    REFERENCE_MODELS,
    format_mean_std,
    plot_metric_vs_h_step,
    reduction_pct,
    write_qualitative_panels,
)
from rectify.experiments import curve
from rectify.experiments.config import PRESETS, ReproduceConfig
from rectify.experiments.schedule import Stage, default_jobs, run_stages, run_tasks
from rectify.horizons import h_step_key
from rectify.io import atomic_write_text
from rectify.policies.flops import lmformer_cost
from rectify.policies.lmformer import preset
from rectify.policies.registry import load_predictor_checkpoint
from rectify.progress import format_duration
from rectify.scenarios import load_scenarios, synthetic_code_digest, synthetic_default_prepared
from rectify.scenarios.sources.synthetic import SyntheticConfig
from rectify.scenarios.storage import MANIFEST, open_dataset, write_dataset
from rectify.training.config import TrainConfig

OL, CL, DIFF = "OL", "CL", "CL+Diff"
PRETRAIN = "OL-pretrain"
RUN_FILE = "run.json"  # the fingerprint of the run in OUT (see Reproduction.check_fingerprint)
# how a run is executed, not what it computes: changing them resumes the same run
_NOT_FINGERPRINTED = ("device", "threads", "jobs", "threads_per_job", "panels",
                      # stages added beside the existing ones, each cached under its own name
                      "eval_agents", "reactive_k", "curve_steps", "curve_seeds", "curve_h_steps")


# prior cost of a stage's units, seconds of one torch thread on the 2-core development machine
# (the quick preset's stages): they weight the ETA; the pace measured in the run scales them
_COST_S = {"scenario": 0.012,  # generating and writing one synthetic scenario (2 workers)
           "sample_step": 0.1,  # one training step per sample of a rollout (OL: 1, CL: S = H_pred / H_step)
           "evaluated_scenario_h": 0.0125,  # one scenario at one eval H_step, k = 5
           "report": 20.0}
_REACTIVE_EVAL = 2.5  # a reactive evaluation's time over a log-replay one (the demo's models, issue 15)


def _training_cost(stage: Stage) -> float:
    return _COST_S["sample_step"] * stage.weight


def model_name(kind: str, seed: int, h_step: float | None = None) -> str:
    return f"{kind}/s{seed}" if h_step is None else f"{kind}@{h_step:g}/s{seed}"


def _training(stage: Stage) -> str:
    """A training stage's ``stage i/N`` label."""
    return f"training {stage.name} ({stage.config.mode}, {stage.config.steps} steps)"


class Reproduction:
    """Runs the stages into ``out``; each stage's result is cached on disk."""

    def __init__(self, config: ReproduceConfig, out: str | Path, *, log=None) -> None:
        self.config = config
        self.out = Path(out)
        self.log = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
        self._stage_i = 0
        # the ETA (_announce): prior cost of all stages, of the cached ones, of those done; the clock
        self._total_cost: float | None = None
        self._num_stages = 0
        self._free_cost = 0.0
        self._worked_cost = 0.0
        self._work_t0: float | None = None

    # ------------------------------------------------------------------ stage counter
    def _planned_stages(self) -> tuple[list, int, list]:
        """The run's trainings, its evaluated models' count and the curve's trainings (stage data
        paths aside, what :meth:`train_all` and :meth:`learning_curve` will run)."""
        cfg = self.config
        trainings = self.plan(cfg.data)
        evaluated = len(trainings) - len(cfg.seeds) + 2  # not the pre-trainings; plus the two baselines
        curve_trainings = self._curve_stages(cfg.data)[3] if cfg.curve_steps else []
        return trainings, evaluated, curve_trainings

    def num_stages(self) -> int:
        """Data + every training run + every evaluation (models, constant velocity, lane following,
        under each agent mode) + the curve's trainings and evaluations + report."""
        trainings, evaluated, curve_trainings = self._planned_stages()
        return 1 + len(trainings) + evaluated * len(self.config.eval_agents) + 2 * len(curve_trainings) + 1

    def planned_cost(self) -> float:
        """Prior cost of every stage (:data:`_COST_S`, seconds of one thread): the ETA's weights."""
        cfg = self.config
        trainings, evaluated, curve_trainings = self._planned_stages()
        train, val, test = cfg.synthetic_sizes
        total = _COST_S["scenario"] * ((train + val + test) if cfg.data == "synthetic" else 0)
        total += _COST_S["scenario"] * (cfg.test_scenarios or 0)
        total += sum(_training_cost(stage) for stage in trainings + curve_trainings)
        total += evaluated * sum(self._eval_cost(agents, cfg.eval_h_steps, self._eval_k(agents)) for agents in cfg.eval_agents)
        total += len(curve_trainings) * self._eval_cost("log", cfg.curve_h_steps)
        return total + _COST_S["report"]

    def _eval_k(self, agents: str) -> int:
        """Per-mode rollouts of an evaluation under ``agents``: 5 under log replay, ``reactive_k`` else."""
        return 5 if agents == "log" else self.config.reactive_k

    def _eval_cost(self, agents: str, h_steps, k: int = 5) -> float:
        cfg = self.config
        n = cfg.test_scenarios or (cfg.synthetic_sizes[2] if cfg.data == "synthetic" else 1000)
        if cfg.eval_scenarios:
            n = min(n, cfg.eval_scenarios)
        rollouts = (1 + k) / 6  # the best-mode rollout and k per-mode ones, against the prior's k = 5
        return (_COST_S["evaluated_scenario_h"] * n * len(h_steps) * rollouts
                * (_REACTIVE_EVAL if agents == "reactive" else 1.0))

    def _work_begins(self) -> None:
        """Start the ETA's clock (if no stage has done work yet): parallel work is announced as it ends."""
        if self._work_t0 is None:
            self._work_t0 = time.perf_counter()

    def _announce(self, what: str, *, cached: bool = False, cost: float = 0.0, finished: bool = False) -> None:
        """Log ``stage i/N: what`` with an ETA: the prior cost of the stages left (:meth:`planned_cost`,
        less the cached ones) at the pace measured so far (wall seconds per unit of prior cost of the
        stages that did work). ``finished``: the stage is announced as it ends (parallel evaluations);
        otherwise as it starts, and the stages announced before it count as done."""
        if self._total_cost is None:  # the plan does not change during a run: counted once
            self._total_cost, self._num_stages = self.planned_cost(), self.num_stages()
        self._stage_i += 1
        n = self._num_stages
        eta = ""
        if cached:
            self._free_cost += cost
        else:
            self._work_begins()
            if finished:
                self._worked_cost += cost
            if self._worked_cost > 0:
                pace = (time.perf_counter() - self._work_t0) / self._worked_cost
                left = max(0.0, self._total_cost - self._free_cost - self._worked_cost)
                eta = f" (ETA {format_duration(left * pace)})"
            if not finished:
                self._worked_cost += cost
        self.log(f"stage {self._stage_i}/{n}: {what}{' (cached)' if cached else ''}{eta}")

    def written_files(self) -> list[str]:
        """The outputs in ``out``: every top-level file, and each folder with its file count."""
        lines = []
        for p in sorted(self.out.iterdir()):
            if p.is_file():
                lines.append(str(p))
            elif p.is_dir():
                n = sum(1 for f in p.rglob("*") if f.is_file())
                lines.append(f"{p}/ ({n} files)")
        return lines

    # ------------------------------------------------------------------ stages
    def run(self) -> dict[str, Any]:
        cfg = self.config
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.out.mkdir(parents=True, exist_ok=True)
        self.check_fingerprint()
        write_config(self.out, cfg)  # the resolved config: rectify reproduce --config OUT/config.json replays it
        t0 = time.perf_counter()
        data = self.prepare_data()
        checkpoints = self.train_all(data)
        results = self.evaluate_all(data, checkpoints)
        if cfg.curve_steps:
            self.learning_curve(data)
        summary = self.report(data, checkpoints, results)
        summary["wall_s"] = time.perf_counter() - t0
        self.log(f"reproduce: done in {summary['wall_s'] / 60:.1f} min → {self.out}; it holds:")
        for line in self.written_files():
            self.log(f"  {line}")
        return summary

    def fingerprint(self) -> dict[str, Any]:
        """What the cached stages depend on: the config (``config.json``'s dict less device, threads,
        jobs and panels), the rectify version and the data (the synthetic generator's code, or the
        dataset manifest)."""

        cfg = self.config
        fields = {k: v for k, v in config_dict(cfg).items() if k not in _NOT_FINGERPRINTED}
        if cfg.test_scenarios is None:  # runs from before the held-out test set keep their fingerprint
            fields.pop("test_scenarios")
            fields.pop("test_seed")
        fp: dict[str, Any] = {"config": fields, "rectify_version": __version__}
        if cfg.data == "synthetic":
            fp["synthetic_code"] = synthetic_code_digest()
        else:
            manifest = Path(cfg.data) / MANIFEST
            fp["data_manifest"] = hashlib.sha256(manifest.read_bytes()).hexdigest() if manifest.is_file() else None
        return fp

    def check_fingerprint(self) -> None:
        """Refuse to resume into a folder whose cached stages came from another config, rectify
        version or data (they would be reused as if current); record the fingerprint otherwise.

        Raises:
            RunMismatchError: ``out`` holds such a run, or stages without a ``run.json``.
        """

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
            self._announce(f"data: {cfg.data}", cached=True)
            return cfg.data

        path = self.out / "data"
        train, val, test = cfg.synthetic_sizes
        try:
            open_dataset(path)
            self._announce(f"data: {train}/{val}/{test} synthetic scenarios in {path}", cached=True,
                           cost=_COST_S["scenario"] * (train + val + test))
            return str(path)
        except DatasetError:
            pass
        self._announce(f"data: generating {train}/{val}/{test} synthetic scenarios → {path}",
                       cost=_COST_S["scenario"] * (train + val + test))
        prepared = synthetic_default_prepared({"train": train, "val": val, "test": test},
                                              workers=min(2, os.cpu_count() or 1))
        write_dataset(path, prepared, progress=True, overwrite=True)
        return str(path)

    def jobs(self) -> int:
        """Worker processes of the training stages (``config.jobs``, 0: one per physical core)."""
        return self.config.jobs or default_jobs(self.config.device)

    def threads_per_job(self) -> int:
        """Torch threads of each training (``config.threads_per_job``, 0: 1 per parallel job, else
        ``config.threads`` or torch's default)."""
        cfg = self.config
        if cfg.threads_per_job:
            return cfg.threads_per_job
        return 1 if self.jobs() > 1 else (cfg.threads or torch.get_num_threads())

    def _stage(self, data: str, name: str, run_dir: Path, after: str | None = None, **overrides):
        cfg = self.config
        settings = dict(data=data, model=cfg.model, batch_size=cfg.batch_size, lr=cfg.lr, device=cfg.device,
                        out=str(run_dir), name=name, val_scenarios=64, tensorboard=False, resume=True,
                        progress=self.jobs() == 1)  # parallel jobs: one line per finished stage instead of bars
        return Stage(name, TrainConfig(**{**settings, **overrides}), after)

    def plan(self, data: str) -> list:
        """The training stages in order (a :class:`~rectify.experiments.schedule.Stage` each): per seed
        the OL pre-training, then its fine-tunings (``after`` it); Table I's LMFormer independently."""
        cfg = self.config
        runs = self.out / "runs"
        stages = []
        common = dict(checkpoint_every=max(50, cfg.finetune_steps // 4), val_every=max(50, cfg.finetune_steps // 2))
        for i, seed in enumerate(cfg.seeds):
            pre = self._stage(data, model_name(PRETRAIN, seed), runs / f"pretrain-s{seed}", mode="ol",
                              steps=cfg.pretrain_steps, seed=seed, **common)
            stages.append(pre)
            ft = dict(after=pre.name, init=str(pre.checkpoint), steps=cfg.finetune_steps, seed=seed, warmup_steps=10,
                      lr=cfg.lr / 2, **common)
            stages.append(self._stage(data, model_name(OL, seed), runs / f"ol-s{seed}", mode="ol", **ft))
            for h in cfg.train_h_steps:
                stages.append(self._stage(data, model_name(CL, seed, h), runs / f"cl-h{h:g}-s{seed}", mode="cl",
                                          train_h_step=h, lambdas=cfg.lambdas, **ft))
                stages.append(self._stage(data, model_name(DIFF, seed, h), runs / f"cldiff-h{h:g}-s{seed}",
                                          mode="cl-diff", train_h_step=h, lambdas=cfg.lambdas, **ft))
            if cfg.table1 and i < cfg.table1_seeds:
                stages.append(self._stage(
                    data, model_name("LMFormer", seed), runs / f"lmformer-s{seed}", mode="ol",
                    model="lmformer" if cfg.model == "default" else f"{cfg.model}-lmformer",
                    steps=cfg.pretrain_steps + cfg.finetune_steps, seed=seed, **common))
        return stages

    def train_all(self, data: str) -> dict[str, Path]:
        """Train every stage of :meth:`plan` not yet done (:meth:`jobs` at a time,
        :meth:`threads_per_job` torch threads each); returns the checkpoints of the models to evaluate."""
        stages = self.plan(data)
        for stage in stages:
            if stage.is_done():
                self._announce(_training(stage), cached=True, cost=_training_cost(stage))
        ckpts = run_stages(stages, jobs=self.jobs(), threads=self.threads_per_job(), log=self.log,
                           started=lambda stage: self._announce(_training(stage), cost=_training_cost(stage)))
        return {name: path for name, path in ckpts.items() if not name.startswith(PRETRAIN + "/")}

    def evaluate_all(self, data: str, checkpoints: Mapping[str, Path]) -> dict[str, dict]:
        """Evaluate every model (and the two rule baselines) under each of ``eval_agents``.

        Each evaluation is cached as ``OUT/eval/<model>[_<agents>].json`` (its metrics with
        intervals) beside its ``.npz`` outcomes; missing ones run :meth:`jobs` at a time. Returns
        the ``log`` results (as before reactive agents existed); every mode's results and merged
        outcomes are kept in ``self.results_by_agents`` / ``self.outcomes_by_agents``.
        """
        cfg = self.config
        test_data = self.prepare_test_data(data)
        cache = self.out / "eval"
        cache.mkdir(exist_ok=True)
        models: dict[str, Path | None] = dict(checkpoints)
        models["constant-velocity"] = None
        models["lane-following"] = None
        files = {(name, agents): eval_file(cache, name, agents) for agents in cfg.eval_agents for name in models}
        todo = []
        for (name, agents), file in files.items():
            label = name if agents == "log" else f"{name} ({agents} agents)"
            k = self._eval_k(agents)
            if _evaluated_at(file, cfg.eval_h_steps, k):  # evaluations without outcomes are redone
                self._announce(f"evaluating {label}", cached=True, cost=self._eval_cost(agents, cfg.eval_h_steps, k))
            else:
                eval_cfg = EvalConfig(eval_h_steps=tuple(cfg.eval_h_steps), k=k, device=cfg.device,
                                      num_scenarios=cfg.eval_scenarios, agents=agents)
                path = models[name]
                todo.append((label, (name, None if path is None else str(path), test_data, eval_cfg, str(file),
                                     self.jobs() == 1)))
        self._run_evaluations(todo, "evaluating")
        self.results_by_agents: dict[str, dict[str, dict]] = {}
        self.outcomes_by_agents: dict[str, Outcomes] = {}
        for agents in cfg.eval_agents:
            self.results_by_agents[agents] = {name: json.loads(files[name, agents].read_text()) for name in models}
            self.outcomes_by_agents[agents] = Outcomes.merge(
                [Outcomes.load(files[name, agents].with_suffix(".npz")) for name in models])
        self.outcomes = self.outcomes_by_agents.get("log")
        return self.results_by_agents.get("log", {})

    def _curve_stages(self, data: str):
        """``(points, S, train H_step, stages)`` of the learning curve: the trainings it adds (the
        main run's models are reused), each from its seed's pre-trained checkpoint."""
        cfg = self.config
        h_tr = 2.0 if 2.0 in cfg.train_h_steps else cfg.train_h_steps[0]
        s = curve.samples_per_step(TrainConfig().h_pred, h_tr)
        points = curve.plan_points(cfg.curve_steps, cfg.seeds[: cfg.curve_seeds], cfg.finetune_steps, s, h_tr,
                                   model_name)
        wanted: dict[str, tuple[str, int, int]] = {}  # name -> (mode, steps, seed)
        for p in points:
            if p.steps != cfg.finetune_steps:
                wanted[p.cl] = ("cl", p.steps, p.seed)
                wanted[p.ol_steps] = ("ol", p.steps, p.seed)
            if s * p.steps != cfg.finetune_steps:
                wanted[p.ol_samples] = ("ol", s * p.steps, p.seed)
        pre_ckpt = {stage.name: stage.checkpoint for stage in self.plan(data)}
        stages = []
        for name, (mode, steps, seed) in wanted.items():
            folder = self.out / "runs" / "curve" / name.replace("/", "-").replace("@", "-h").replace("+", "")
            extra = dict(train_h_step=h_tr, lambdas=cfg.lambdas) if mode == "cl" else {}
            stages.append(self._stage(data, name, folder, mode=mode, steps=steps, seed=seed, warmup_steps=10,
                                      lr=cfg.lr / 2, init=str(pre_ckpt[model_name(PRETRAIN, seed)]),
                                      checkpoint_every=max(50, steps // 4), val_every=max(50, steps // 2), **extra))
        return points, s, h_tr, stages

    def _run_evaluations(self, todo: Sequence[tuple[str, tuple]], verb: str) -> None:
        """Run :func:`evaluate_model` for each ``(label, args)``: serially, each announced as it
        starts, or :meth:`jobs` at a time in workers, each announced as it ends."""
        cost = {label: self._eval_cost(args[3].agents, args[3].eval_h_steps, args[3].k) for label, args in todo}
        if self.jobs() == 1:
            for label, args in todo:
                self._announce(f"{verb} {label}", cost=cost[label])
                evaluate_model(*args)
            return
        self._work_begins()
        run_tasks(evaluate_model, todo, jobs=self.jobs(), threads=self.threads_per_job(),
                  finished=lambda label, seconds: self._announce(
                      f"{verb.replace('evaluating', 'evaluated')} {label} in {format_duration(seconds)}",
                      cost=cost[label], finished=True))

    def learning_curve(self, data: str) -> dict[str, Any]:
        """Issue 12's learning curve (:mod:`rectify.experiments.curve`): train and evaluate the
        extra budgets (cached like every stage), then write ``curve.md`` / ``.json`` / ``.png``."""
        cfg = self.config
        points, s, h_tr, stages = self._curve_stages(data)
        for stage in stages:
            if stage.is_done():
                self._announce(f"curve: {_training(stage)}", cached=True, cost=_training_cost(stage))
        ckpts = run_stages(stages, jobs=self.jobs(), threads=self.threads_per_job(), log=self.log,
                           started=lambda stage: self._announce(f"curve: {_training(stage)}",
                                                                cost=_training_cost(stage)))
        test_data = self.prepare_test_data(data)
        eval_cfg = curve.curve_eval_config(cfg.curve_h_steps, cfg.device, cfg.eval_scenarios)
        cache = self.out / "eval" / "curve"
        cache.mkdir(parents=True, exist_ok=True)
        todo = []
        for name, ckpt in ckpts.items():
            file = eval_file(cache, name)
            if _evaluated_at(file, eval_cfg.eval_h_steps, eval_cfg.k):
                self._announce(f"curve: evaluating {name}", cached=True,
                               cost=self._eval_cost("log", eval_cfg.eval_h_steps, eval_cfg.k))
            else:
                todo.append((name, (name, str(ckpt), test_data, eval_cfg, str(file), self.jobs() == 1)))
        self._run_evaluations(todo, "curve: evaluating")
        loaded = {"main": self.outcomes_by_agents["log"]}
        loaded.update({name: Outcomes.load(eval_file(cache, name).with_suffix(".npz")) for name in ckpts})
        return curve.curve_report(points, loaded, cfg.curve_h_steps, s=s, train_h_step=h_tr, out=self.out)

    def prepare_test_data(self, data: str) -> str:
        """The evaluation data: ``data``, or the held-out synthetic test set of ``test_scenarios``
        scenarios from generator seed ``test_seed`` (prepared once into ``OUT/test-data``)."""
        cfg = self.config
        if cfg.test_scenarios is None:
            return data

        path = self.out / "test-data"
        try:
            open_dataset(path)
            return str(path)
        except DatasetError:
            pass
        self.log(f"reproduce: generating {cfg.test_scenarios} held-out test scenarios (generator seed "
                 f"{cfg.test_seed}) → {path}")
        prepared = synthetic_default_prepared({"test": cfg.test_scenarios}, SyntheticConfig(seed=cfg.test_seed),
                                              workers=min(2, os.cpu_count() or 1))
        write_dataset(path, prepared, progress=True, overwrite=True)
        return str(path)

    # ------------------------------------------------------------------ report
    def report(self, data: str, checkpoints: Mapping[str, Path], results: Mapping[str, dict]) -> dict[str, Any]:
        cfg = self.config
        self._announce("report: tables, claims, plots and panels", cost=_COST_S["report"])
        rep.write_metrics_json(results, self.out / "metrics.json")
        agg = {}
        groups = {OL: [model_name(OL, s) for s in cfg.seeds]}
        for h in cfg.train_h_steps:
            groups[f"{CL}@{h:g}"] = [model_name(CL, s, h) for s in cfg.seeds]
            groups[f"{DIFF}@{h:g}"] = [model_name(DIFF, s, h) for s in cfg.seeds]
        for group, names in groups.items():
            agg[group] = rep.aggregate_runs([results[n] for n in names if n in results])
            agg[group]["ci95"] = _group_intervals(self.outcomes, group)
        tables = build_tables(cfg, agg, results, self._table1_cost() if cfg.table1 else None)
        claims = assess_claims(cfg, self.outcomes, results)
        if "reactive" in cfg.eval_agents:
            reactive = self.results_by_agents["reactive"]
            rep.write_metrics_json(reactive, self.out / "metrics_reactive.json")
            section = reactive_section(cfg, self.outcomes, self.outcomes_by_agents["reactive"])
            tables += "\n\n" + section
            claims += "\n\n" + section
        atomic_write_text(self.out / "tables.md", tables + "\n")
        atomic_write_text(self.out / "claims.md", claims + "\n")
        _write_json(self.out / "results.json", {"config": dataclasses.asdict(cfg), "aggregated": agg,
                                                "runs": results, "data": data})
        self._plots(agg, results)
        self._panels(data, checkpoints)
        return {"tables": str(self.out / "tables.md"), "claims": str(self.out / "claims.md")}

    def _table1_cost(self) -> dict[str, dict]:
        names = {"LMFormer-D": self.config.model,
                 "LMFormer": "lmformer" if self.config.model == "default" else f"{self.config.model}-lmformer"}
        out = {}
        for label, p in names.items():
            c = lmformer_cost(preset(p))
            out[label] = {"params": c["params"], "gflops": c["gflops"], "gmacs": c["gmacs"]}
        return out

    def _plots(self, agg: Mapping[str, Mapping[str, Any]], runs: Mapping[str, dict] | None = None) -> None:
        """Collisions against eval H_step: group means with their 95% intervals (seeds, then
        scenarios), constant velocity and lane following as reference lines."""
        means = {g: {h: {**m, **a.get("ci95", {}).get(h, {})} for h, m in a["mean"].items()} for g, a in agg.items()}
        for ref in REFERENCE_MODELS:
            if runs and ref in runs:
                means[ref] = runs[ref]
        plot_metric_vs_h_step(means, self.out / "collisions.png")

    def _panels(self, data: str, checkpoints: Mapping[str, Path]) -> None:
        cfg = self.config
        if cfg.panels <= 0:
            return

        seed, h = cfg.seeds[0], 2.0 if 2.0 in cfg.train_h_steps else cfg.train_h_steps[0]
        pair = [(f"OL (s{seed})", model_name(OL, seed)), (f"CL H_step={h:g} (s{seed})", model_name(CL, seed, h))]
        models = [(label, load_predictor_checkpoint(checkpoints[name], device=cfg.device)[0]) for label, name in pair]
        write_qualitative_panels(models, load_scenarios(data), EvalConfig(device=cfg.device), self.out, cfg.panels)


# ---------------------------------------------------------------------------- one evaluation
def _evaluated_at(file: Path, h_steps: Sequence[float], k: int = 5) -> bool:
    """An evaluation cached in ``file`` (with its outcomes) at exactly these H_steps, with at least
    ``k`` per-mode rollouts (one of more rollouts holds everything a smaller ``k`` reports)."""
    if not (file.is_file() and file.with_suffix(".npz").is_file()):
        return False
    try:
        if set(json.loads(file.read_text())) != {h_step_key(h) for h in h_steps}:
            return False
        with np.load(file.with_suffix(".npz"), allow_pickle=False) as z:
            return int(z["k"]) >= k
    except (OSError, ValueError, KeyError):
        return False


def eval_file(cache: Path, name: str, agents: str = "log") -> Path:
    """``cache/<model>.json`` (``log`` agents, the layout before reactive agents) or
    ``cache/<model>_<agents>.json``; the outcomes lie beside it as ``.npz``."""
    stem = name.replace("/", "_").replace("@", "_h").replace("+", "")
    return cache / (stem + agents_suffix(agents) + ".json")


def evaluate_model(name: str, checkpoint: str | None, data: str, eval_cfg: EvalConfig, file: str,
                   progress: bool = True) -> None:
    """Evaluate one model (a checkpoint, or the rule baseline ``name`` when ``checkpoint`` is None)
    on ``data`` and write its outcomes (``.npz``) and metrics with intervals (``file``).

    Module-level with picklable arguments: ``reproduce`` runs it in parallel workers.
    """
    scenarios = load_scenarios(data)
    if checkpoint is None:
        model = make_baseline(name, dt=scenarios.dt, num_modes=eval_cfg.k or 1)
    else:
        model, _ = load_predictor_checkpoint(checkpoint, device=eval_cfg.device)
    accs = evaluate_accumulators(model, scenarios, eval_cfg, progress=progress)
    per = outcomes_from_accumulators({name: accs})
    index = next(iter(per[name].values()))["index"]
    npz = Path(file).with_suffix(".npz")
    write_outcomes(npz, per, k=eval_cfg.k, scenario_ids=[scenarios.meta(int(i)).scenario_id for i in index])
    _write_json(Path(file), metrics_with_ci(Outcomes.load(npz))[name])


# ---------------------------------------------------------------------------- tables and claims
def _cell(agg: Mapping, h: float, metric: str, digits: int = 2) -> str:
    m = agg["mean"].get(h_step_key(h), {}).get(metric, math.nan)
    s = agg["std"].get(h_step_key(h), {}).get(metric, math.nan)
    return format_mean_std(m, s, digits)


def _mean(agg: Mapping, h: float, metric: str) -> float:
    return float(agg["mean"].get(h_step_key(h), {}).get(metric, math.nan))


def _red(base: float, ours: float) -> str:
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


def _group_intervals(outcomes, group: str) -> dict[str, dict[str, list[float]]]:
    """``{h: {"<metric>_ci95": [lo, hi]}}`` of a seed group (two-level bootstrap), ``{}`` if absent."""

    if outcomes is None:
        return {}
    try:
        outcomes.resolve(group)
    except KeyError:
        return {}
    out = {}
    for h in outcomes.h_steps:
        m = metrics_from_outcomes(outcomes.get(group, h), outcomes.k)
        out[h] = {k: v for k, v in m.items() if k.endswith("_ci95")}
    return out


def _combine(verdicts: Sequence[str]) -> str:
    """A claim over several cells: *contradicted* if any cell is, *supported* if every cell is."""
    if any(v == "contradicted" for v in verdicts):
        return "contradicted"
    if verdicts and all(v == "supported" for v in verdicts):
        return "supported"
    return "unresolved"


def _fmt_ci(value: float, ci: Sequence[float], unit: str = "%") -> str:
    lo, hi = ci
    if not (math.isfinite(value) and math.isfinite(lo) and math.isfinite(hi)):
        return "n/a"
    return f"{value:+.1f}{unit} [{lo:+.1f}, {hi:+.1f}]"


def assess_claims(cfg: ReproduceConfig, outcomes, runs: Mapping[str, dict] | None = None, *,
                  n_boot: int = 2000, seed: int = 0) -> str:
    """The paper's claims judged by paired 95% intervals (:mod:`rectify.eval.stats`).

    Each claim is *supported* when its interval excludes 0 in the claimed direction,
    *contradicted* when it excludes 0 in the other direction, *unresolved* otherwise; a claim over
    several eval ``H_step``s (or metrics) combines its cells (:func:`_combine`). Groups are the
    seeds of a model (``OL`` = ``OL/s0``, ``OL/s1``, …: two-level bootstrap, seeds then scenarios);
    reductions are ``100 · (baseline − model) / baseline``. ``outcomes``: the run's merged
    :class:`rectify.eval.outcomes.Outcomes`.
    """

    def get(name, h, field="collided", scale=100.0):
        return scale * field_values(outcomes.get(name, h_step_key(h)), field)

    def compare(base, model, h, field="collided", scale=100.0):
        return stats.paired_comparison(get(base, h, field, scale), get(model, h, field, scale),
                                       binary=field != "minADE_k" and field != "minFDE_k", n_boot=n_boot, seed=seed)

    hs = list(cfg.eval_h_steps)
    h_tr = 2.0 if 2.0 in cfg.train_h_steps else cfg.train_h_steps[0]
    ol, cl = OL, f"{CL}@{h_tr:g}"
    n = int(outcomes.scenario_index.size)
    seeds = len(outcomes.resolve(ol))
    lines = ["# The paper's claims against these measurements", "",
             f"Each claim is *supported* when its paired 95% interval excludes 0 in the claimed direction, "
             f"*contradicted* when it excludes 0 in the other direction, *unresolved* otherwise. Intervals: "
             f"bootstrap over {seeds} seed(s), then {n} test scenarios (the same scenarios for both models); "
             f"reductions 100 · (baseline − model) / baseline.", ""]
    # 1. CL collides less than OL at eval H_step <= train H_step
    red = {h: compare(ol, cl, h) for h in hs}
    fine = [h for h in hs if h <= h_tr]
    v1 = _combine([stats.verdict(red[h]["ci95"]) for h in fine])
    lines.append(f"1. *CL collides less than OL at eval H_step ≤ train H_step ({h_tr:g} s)*: **{v1}** — CL vs OL "
                 "collision reduction " + ", ".join(
                     f"{h:g} s: {_fmt_ci(red[h]['reduction_pct'], red[h]['ci95'])}" for h in hs) + ".")
    # 2. the advantage grows with the replanning frequency
    ordered = sorted(hs, reverse=True)
    h_hi, h_lo = ordered[0], ordered[-1]
    if h_hi != h_lo:
        a_hi, b_hi, a_lo, b_lo = stats.paired_replicates(
            [get(ol, h_hi), get(cl, h_hi), get(ol, h_lo), get(cl, h_lo)], n_boot=n_boot, seed=seed)
        with np.errstate(divide="ignore", invalid="ignore"):
            grow = 100 * (a_lo - b_lo) / a_lo - 100 * (a_hi - b_hi) / a_hi
        point = red[h_lo]["reduction_pct"] - red[h_hi]["reduction_pct"]
        ci = stats.interval(grow)
        lines.append(f"2. *CL's advantage grows with the replanning frequency*: **{stats.verdict(ci)}** — reduction at "
                     f"{h_lo:g} s minus at {h_hi:g} s: {_fmt_ci(point, ci, ' points')}.")
    # 3. CL+Diff degrades below its training H_step while CL stays stable
    for h_t in cfg.train_h_steps:
        d, c = f"{DIFF}@{h_t:g}", f"{CL}@{h_t:g}"
        below = [h for h in hs if h < h_t]
        if not below or h_t not in hs:
            continue
        lo = min(below)
        reps = stats.paired_replicates([get(d, h_t), get(d, lo), get(c, h_t), get(c, lo)], n_boot=n_boot, seed=seed)
        rise = (reps[1] - reps[0]) - (reps[3] - reps[2])
        point = (get(d, lo).mean() - get(d, h_t).mean()) - (get(c, lo).mean() - get(c, h_t).mean())
        ci_rise = stats.interval(rise)
        vs = {h: compare(d, c, h) for h in below}
        v3 = _combine([stats.verdict(ci_rise)] + [stats.verdict(vs[h]["ci95"]) for h in below])
        lines.append(f"3. *CL+Diff (train {h_t:g} s) degrades below its training H_step while CL stays stable*: "
                     f"**{v3}** — from {h_t:g} s to {lo:g} s CL+Diff's collisions rise by "
                     f"{_fmt_ci(point, ci_rise, ' points')} more than CL's; CL vs CL+Diff reduction "
                     + ", ".join(f"{h:g} s: {_fmt_ci(vs[h]['reduction_pct'], vs[h]['ci95'])}" for h in below) + ".")
    # 4. multi-modal metrics, 5. off-road
    mm = [h for h in hs if h <= 3.0]
    k = outcomes.k
    if k:
        cells = {(m, h): compare(ol, cl, h, f, 1.0) for h in mm
                 for m, f in ((f"minADE_{k}", "minADE_k"), (f"minFDE_{k}", "minFDE_k"), (f"MR_{k}", "miss_k"))}
        v4 = _combine([stats.verdict(r["ci95"]) for r in cells.values()])
        lines.append(f"4. *At eval H_step ≤ 3 s CL has lower minADE_{k} / minFDE_{k} / MR_{k} than OL*: **{v4}** — CL vs OL "
                     "reduction " + "; ".join(f"{m} {h:g} s: {_fmt_ci(r['reduction_pct'], r['ci95'])}"
                                              for (m, h), r in cells.items()) + ".")
    else:  # an evaluation with k = 0 ran no per-mode rollouts: there is nothing to judge
        lines.append("4. *At eval H_step ≤ 3 s CL has lower minADE_k / minFDE_k / MR_k than OL*: **not measured** — "
                     "this evaluation ran with k = 0 (no per-mode rollouts).")
    off = {h: compare(ol, cl, h, "offroad", 1.0) for h in mm}
    v5 = _combine([stats.verdict(r["ci95"]) for r in off.values()])
    lines.append(f"5. *…and lower OffRoad*: **{v5}** — " + "; ".join(
        f"{h:g} s: {r['model']:.3f} vs {r['baseline']:.3f}, {_fmt_ci(r['reduction_pct'], r['ci95'])}"
        for h, r in off.items()) + ".")
    # power
    lines += ["", "## Power", ""]
    for h in hs:
        mde = stats.measured_mde_pct(get(ol, h), get(cl, h), n_boot=n_boot, seed=seed)
        if not (math.isfinite(mde) and mde > 0):
            lines.append(f"- at eval H_step {h:g} s the minimum detectable effect cannot be measured: OL's and CL's "
                         "outcomes do not vary between the draws (or OL never collides).")
            continue
        lines.append(f"- this run can resolve a CL-vs-OL collision reduction of ≥ {mde:.0f}% at eval H_step {h:g} s "
                     f"(80% power, α = 0.05 two-sided; {seeds} seed(s) × {n} scenarios, measured seed and scenario "
                     "variance).")
    lines.append(f"- planned for this configuration (20% collision rate, discordance 0.2, 4-point seed spread): "
                 f"≥ {planned_mde_pct(cfg, n):.0f}%; from the scenarios alone ≥ "
                 f"{planned_mde_pct(cfg, n, seed_sd=0.0):.0f}%.")
    # at-fault share
    lines += ["", "## At-fault collisions (nuPlan's rule, rectify.eval.collisions)", ""]

    for name in (ol, cl):
        for h in (hs[0], hs[-1]):
            types = outcomes.get(name, h_step_key(h))["collision_type"]
            total = int((types != 0).sum())
            faulty = int(np.isin(types, AT_FAULT_TYPES).sum())
            share = 100 * faulty / total if total else math.nan
            counts = ", ".join(f"{COLLISION_TYPES[c]} {int((types == c).sum())}" for c in range(1, len(COLLISION_TYPES)))
            lines.append(f"- {name} at {h:g} s: {share:.0f}% of {total} collisions at fault ({counts}).")
    if runs and "constant-velocity" in runs and k:
        trained = [OL] + [f"{kind}@{h:g}" for h in cfg.train_h_steps for kind in (CL, DIFF)]
        trained = [g for g in trained if g in outcomes.groups()]
        cv = float(get("constant-velocity", 6.0, "minADE_k", 1.0).mean())
        vals = {g: float(get(g, 6.0, "minADE_k", 1.0).mean()) for g in trained}
        beat = all(v < cv for v in vals.values())
        lines.append(f"\nSanity check — every trained model beats constant velocity on minADE_{k} at H_step 6 s: "
                     f"{'yes' if beat else 'NO (training is broken)'} (CV {cv:.3f}; "
                     + ", ".join(f"{g} {v:.3f}" for g, v in vals.items()) + ").")
    return "\n".join(lines)


def reactive_section(cfg: ReproduceConfig, log, reactive, *, n_boot: int = 2000, seed: int = 0) -> str:
    """Issue 15's report: the collision tables under reactive surrounding agents, how much of
    each model's log-replay collision rate was the replay artefact (the paired reduction from
    ``log`` to ``reactive`` outcomes on the same scenarios, seeds then scenarios resampled), whether
    CL-vs-OL survives, and the at-fault share under both modes. ``log`` / ``reactive``: the merged
    :class:`~rectify.eval.outcomes.Outcomes` of the two evaluations; a reactive evaluation of fewer
    scenarios or H_steps is paired with the log outcomes of the same scenarios (by id) and H_steps."""

    hs = [h for h in cfg.eval_h_steps if h_step_key(h) in reactive.h_steps]
    keys = [h_step_key(h) for h in hs]
    log, reactive = log.subset(reactive.scenario_id, keys), reactive.subset(None, keys)
    h_tr = 2.0 if 2.0 in cfg.train_h_steps else cfg.train_h_steps[0]
    groups = [OL] + [f"{kind}@{h:g}" for h in cfg.train_h_steps for kind in (CL, DIFF)] + list(REFERENCE_MODELS)
    groups = [g for g in groups if g in log.groups() or g in log.models]

    def pct(o, name, h, field="collided"):
        return 100.0 * field_values(o.get(name, h_step_key(h)), field)

    def at_fault(o, name, h):
        return 100.0 * np.isin(o.get(name, h_step_key(h))["collision_type"], AT_FAULT_TYPES)

    head = "| " + " | ".join(f"{h:g} s" for h in hs) + " |"
    out = ["## Reactive surrounding agents (issue 15)", "",
           "The same models and scenarios, the surrounding vehicles following their logged paths with IDM "
           "braking for what deviates from the log ahead of them (`SimConfig(agents=\"reactive\")`). "
           "Collisions (%), mean over seeds with the paired 95% interval of the artefact share: "
           "100 · (log − reactive) / log on the same scenarios (bootstrap over seeds, then scenarios).", "",
           "| Model | Agents " + head, "|---" * (len(hs) + 2) + "|"]
    for g in groups:
        rows = {"log": [], "reactive": [], "share": []}
        for h in hs:
            a, b = pct(log, g, h), pct(reactive, g, h)
            r = stats.paired_comparison(a, b, n_boot=n_boot, seed=seed)
            rows["log"].append(f"{a.mean():.2f}")
            rows["reactive"].append(f"{b.mean():.2f}")
            rows["share"].append(_fmt_ci(r["reduction_pct"], r["ci95"]))
        out.append(f"| {g} | log | " + " | ".join(rows["log"]) + " |")
        out.append("| | reactive | " + " | ".join(rows["reactive"]) + " |")
        out.append("| | artefact share | " + " | ".join(rows["share"]) + " |")
    cl = f"{CL}@{h_tr:g}"
    out += ["", f"CL (train {h_tr:g} s) vs OL collision reduction, paired 95% interval, under each agent mode:", ""]
    for agents, o in (("log", log), ("reactive", reactive)):
        cells = []
        for h in hs:
            r = stats.paired_comparison(pct(o, OL, h), pct(o, cl, h), n_boot=n_boot, seed=seed)
            cells.append(f"{h:g} s: {_fmt_ci(r['reduction_pct'], r['ci95'])} ({stats.verdict(r['ci95'])})")
        out.append(f"- {agents}: " + "; ".join(cells) + ".")
    # does the advantage survive? the reduction under reactive agents minus under log replay, one
    # joint draw of seeds and scenarios for all four (the same models on the same scenarios)
    cells = []
    for h in hs:
        a_log, b_log, a_re, b_re = stats.paired_replicates(
            [pct(log, OL, h), pct(log, cl, h), pct(reactive, OL, h), pct(reactive, cl, h)], n_boot=n_boot, seed=seed)
        with np.errstate(divide="ignore", invalid="ignore"):
            change = 100 * (a_re - b_re) / a_re - 100 * (a_log - b_log) / a_log
            point = [100 * (x.mean() - y.mean()) / x.mean() for x, y in
                     ((pct(reactive, OL, h), pct(reactive, cl, h)), (pct(log, OL, h), pct(log, cl, h)))]
        cells.append(f"{h:g} s: {_fmt_ci(point[0] - point[1], stats.interval(change), ' points')}")
    out.append("- reactive minus log (change of the reduction): " + "; ".join(cells) + ".")
    out += ["", "At-fault collisions (%, nuPlan's rule), log → reactive:", ""]
    for g in groups:
        out.append(f"- {g}: " + "; ".join(
            f"{h:g} s: {at_fault(log, g, h).mean():.2f} → {at_fault(reactive, g, h).mean():.2f}" for h in hs) + ".")
    return "\n".join(out)


def planned_mde_pct(cfg: ReproduceConfig, num_scenarios: int | None = None, *, baseline_rate: float = 0.2,
                    discordance: float = 0.2, seed_sd: float = 0.04) -> float:
    """A-priori minimum detectable CL-vs-OL collision reduction (%) of a configuration: 80% power,
    α = 0.05 two-sided, its test-set size and seeds (with the Student-t widening of few seeds),
    assumed collision rate, discordance (share of scenarios where the two models differ) and
    seed-to-seed spread of the per-seed difference (issue 12 measured 4–7 points)."""

    if num_scenarios is None:
        num_scenarios = cfg.test_scenarios or cfg.synthetic_sizes[2]
        if cfg.eval_scenarios:
            num_scenarios = min(num_scenarios, cfg.eval_scenarios)
    s = len(cfg.seeds)
    se = math.sqrt(discordance / num_scenarios + (stats.seed_inflation(s) * seed_sd) ** 2 / s)
    return 100 * stats.minimum_detectable_effect(se) / baseline_rate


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
    atomic_write_text(path, json.dumps(obj, indent=2, default=lambda v: None if isinstance(v, float) and not math.isfinite(v) else str(v)))


__all__: Sequence[str] = ("PRESETS", "ReproduceConfig", "Reproduction", "assess_claims", "build_tables",
                          "planned_mde_pct")
