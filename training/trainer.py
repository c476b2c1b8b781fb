"""The trainer: open-loop (``ol``), closed-loop detached (``cl``, the paper's method) and
closed-loop differentiable (``cl-diff``, the CL+Diff baseline), in one loop.

Reading order (a cleanrl-style loop, top to bottom in :meth:`Trainer.fit`):

1. every step draws ``batch_size`` training scenarios from a generator seeded by ``(seed, step)``
   — so an interrupted run resumed from a checkpoint sees exactly the batches it would have seen;
2. it builds the step's samples:

   - ``ol``: the open-loop sample ``s = 0`` of each scenario;
   - ``cl`` with ``cl_engine="collector"`` (default): torchrl's ``Collector`` rolls the *current*
     weights out on those scenarios in the detached simulator and writes the ``B · S`` frames into
     the replay buffer; the loss re-runs the predictor (with grad) on the buffer's frames. With
     ``cl_engine="unroll"`` the same detached rollout runs in-graph instead (the same scenarios,
     loss and gradient for a predictor without dropout — ``tests/collectors/test_equivalence.py``
     runs both through the Trainer — without the second forward pass);
   - ``cl-diff``: the in-graph rollout with ``detach=False``: the loss of later samples also flows
     back through the executed states into earlier predictions;

3. :class:`~rectify.losses.ClosedLoopNLL` (a TorchRL ``LossModule``: λ_s-weighted, mean over
   rollouts; the step back-propagates the sum of its ``loss_*`` entries), AdamW, gradient
   clipping, a warm-up + cosine schedule;
4. logs (CSV, TensorBoard when installed, a progress bar); every ``val_every`` steps ("epoch") a
   validation loss and a quick closed-loop collision rate on the validation split; atomic
   checkpoints every ``checkpoint_every`` steps (``last.pt``) and the best on validation
   (``best.pt``).

Distributed: under ``torchrun --nproc_per_node=N`` (``WORLD_SIZE > 1``) each rank takes a shard of
the step's scenarios and DDP averages gradients (gloo on CPU, nccl on CUDA: the backend follows the
device, and ``--device cuda`` is each rank's ``cuda:LOCAL_RANK``); rank 0 logs and saves.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rectify.losses
import torch
import torch.distributed as dist
from rectify.collectors.rollout import unroll
from rectify.config_file import CONFIG_FILE, config_dict, read_config, write_config
from rectify.devices import check_device
from rectify.envs import core
from rectify.errors import (
    CheckpointError,
    DatasetError,
    RectifyError,
    RunMismatchError,
    TrainingDivergedError,
)
from rectify.eval.evaluate import EvalConfig, evaluate
from rectify.io import atomic_write, write_error
from rectify.losses import total_loss
from rectify.policies.checkpoint import (
    check_finite_weights,
    check_model_config,
    check_state_dict_dtypes,
    load_checkpoint,
    save_checkpoint,
)
from rectify.policies.registry import build_predictor
from rectify.progress import Progress
from rectify.scenarios import load_scenarios
from rectify.seeding import derive_seed, rng_scope
from rectify.training.config import MODES, RESUME_MAY_CHANGE, RUN_FILES, TrainConfig
from tensordict import TensorDict
from torch.nn.parallel import DistributedDataParallel

# set (to anything) to print one line per rank and step with the SHA-256 of the rank's weights
DIGEST_ENV = "RECTIFY_WEIGHTS_DIGEST"
CSV_FIELDS = ("step", "loss", "loss_regression", "loss_classification", "lr", "grad_norm", "samples",
              "samples_per_s", "val_loss", "val_collision_pct", "val_minADE_5")


def _lr_lambda(warmup: int, total: int, min_ratio: float) -> Callable[[int], float]:
    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = min(1.0, (step - warmup) / max(1, total - warmup))
        return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))

    return f


class Trainer:
    """Trains a predictor in one of the three modes; resumable and deterministic per seed.

    Args:
        config: :class:`TrainConfig`.
        predictor: a trainable predictor module to train instead of building one from the config
            (any ``nn.Module`` following the contract: batched observation → ``loc``, ``scale``,
            ``logits``, ``trajectories``, ``scores``).
        train_scenarios / val_scenarios: ScenarioSets to use instead of loading ``config.data``.
    """

    def __init__(self, config: TrainConfig, *, predictor: torch.nn.Module | None = None,
                 train_scenarios: Any = None, val_scenarios: Any = None) -> None:
        self.config = config
        # under torchrun with --device cuda every rank takes its own GPU (cuda:LOCAL_RANK)
        self.device = _rank_device(check_device(config.device, name="TrainConfig.device (--device)"))
        self.out = Path(config.out)
        # the run folder is checked (and a resumed run's setup compared) before any data is loaded
        resume_from = self._prepare_run_folder()
        config = self.config  # a resume without model_config has taken the run's own (_adopt_model_config)
        self.train_set = train_scenarios if train_scenarios is not None else load_scenarios(config.data, config.split)
        if len(self.train_set) == 0:
            raise DatasetError(f"the training split {config.split!r} of {config.data} has no scenarios")
        self.val_set = val_scenarios
        if self.val_set is None and config.val_scenarios > 0:
            try:
                self.val_set = load_scenarios(config.data, config.val_split)
            except DatasetError as e:
                # a dataset without the default "val" split (one split "all") trains without validation;
                # a split the run names that the dataset lacks is refused (it names the dataset's splits)
                if config.val_split != TrainConfig.val_split or "no split" not in str(e):
                    raise DatasetError(f"--val-split: {e}") from None
                self.val_set = None
        dt = _dt(self.train_set)
        self.sim_config = core.SimConfig.for_training(config.train_h_step, h_pred=config.h_pred,
                                                      detach=config.mode != "cl-diff", agents=config.agents)
        self.horizons = self.sim_config.horizons(dt)
        if predictor is None:
            # one observation of the data sizes the model (history length, agent/lane slots)
            probe = core.reset(self.train_set.batch([0]), self.sim_config)
            obs, _ = core.observe(probe, self.sim_config)
            # the initial weights are a function of the seed alone, never of the caller's global RNG
            with rng_scope(derive_seed(config.seed, "init")):
                predictor, self.model_config = build_predictor(config.model, config.predictor, pred_steps=self.horizons.pred_steps, dt=dt,
                                                               observation=obs, model_config=config.model_config)
        else:
            self.model_config = predictor.config.to_dict() if hasattr(getattr(predictor, "config", None), "to_dict") else {}
        self.model = predictor.to(self.device)
        self.num_modes = int(getattr(self.model, "num_modes", 5))
        # a torchrl LossModule: loaded here, so that importing the trainer does not import torchrl
        self.loss_fn = rectify.losses.ClosedLoopNLL(lambdas=config.lambdas, num_samples=self.horizons.num_samples,
                                                    classification=config.classification)
        # fused: one kernel per step instead of a loop over parameters (~5x faster on CPU here)
        self.optimizer = torch.optim.AdamW(self.model.parameters(), lr=config.lr, weight_decay=config.weight_decay,
                                           fused=self.device.type in ("cpu", "cuda"))
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, _lr_lambda(config.warmup_steps, config.steps, config.min_lr_ratio))
        self.step = 0
        self.best_val = math.inf
        # process CPU and wall seconds of the training loop up to self.step (rectify reproduce's
        # training-cost table); NaN once resumed from a checkpoint that does not record them
        self.cpu_s = self.wall_s = 0.0
        self.rank, self.world = _dist_rank_world(self.device)
        self.ddp = None
        if self.world > 1:
            self.ddp = DistributedDataParallel(self.model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
        # the forward whose loss is optimised (rollouts and validation run self.model eagerly):
        # compiled once per batch shape, which is constant over a run's steps
        self._loss_forward = self.ddp or self.model
        if config.compile:
            self._loss_forward = torch.compile(self._loss_forward)
        self._collector = None
        if config.init:
            self._load_weights(config.init)
        if resume_from is not None:
            self._resume(self.out / "last.pt", resume_from)
        elif config.resume and self.rank == 0:
            self._truncate_csv(0)  # a run stopped before its first checkpoint starts again from step 0

    def _prepare_run_folder(self) -> dict | None:
        """Refuse an ``out`` under a file or holding another run; with ``resume``, load ``last.pt`` and
        check its setup; with ``overwrite``, remove the old run's files. Returns the checkpoint to resume."""
        cfg, out = self.config, self.out
        for parent in (out, *out.parents):
            if parent.exists() and not parent.is_dir():
                raise RectifyError(f"--out {out}: {parent} is a file, not a folder")
        entries = sorted(p.name for p in out.iterdir()) if out.is_dir() else []
        if not entries:
            return None
        if cfg.resume:
            if (out / CONFIG_FILE).is_file():  # a run stopped before its first checkpoint has only this
                read_config(out / CONFIG_FILE, TrainConfig)  # one line naming a bad key or value
                stored = json.loads((out / CONFIG_FILE).read_text())
                self._adopt_model_config(stored)
                self._check_same_setup(out / CONFIG_FILE, stored)
            last = out / "last.pt"
            if not os.path.lexists(last):  # a FIFO, a device or a dangling link is refused by load_checkpoint
                return None
            ckpt = load_checkpoint(last, map_location="cpu")
            check_model_config(ckpt["config"], last)
            self._check_resume_config(last, ckpt)
            return ckpt
        if not cfg.overwrite:
            raise RunMismatchError(f"--out {out} is not empty (holds {', '.join(entries[:4])}"
                                   f"{' …' if len(entries) > 4 else ''}); pass --resume to continue that run or "
                                   f"--overwrite to replace it")
        foreign = [e for e in entries if e not in RUN_FILES and not (e.startswith(".") and e.endswith(".tmp"))]
        if foreign:
            raise RunMismatchError(f"--overwrite: {out} is not a run folder (it holds {foreign[0]!r}, which "
                                   f"rectify train never writes); not deleting it")
        if os.environ.get("RANK", "0") == "0":
            for e in entries:
                path = out / e
                shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
        return None

    def _check_resume_config(self, path: Path, ckpt: dict) -> None:
        """The stored ``train_config`` must equal this one apart from :data:`RESUME_MAY_CHANGE`."""
        if "step" not in ckpt:
            raise CheckpointError(f"cannot resume from {path}: it has no 'step' entry (not written by rectify train)")
        stored = ckpt.get("train_config")
        if not isinstance(stored, dict):
            raise RunMismatchError(f"cannot resume from {path}: it records no train_config, so its setup cannot be "
                                   f"checked; use another --out or --overwrite")
        self._adopt_model_config(stored)
        self._check_same_setup(path, stored)

    def _adopt_model_config(self, stored: dict) -> None:
        """A resume that gives no ``model_config`` continues with the run's own (``stored``: its
        ``config.json`` or checkpoint ``train_config``); one that gives other values is refused by
        :meth:`_check_same_setup`."""
        if not self.config.model_config and isinstance(stored.get("model_config"), dict):
            self.config = dataclasses.replace(self.config, model_config=dict(stored["model_config"]))

    def _check_same_setup(self, path: Path, stored: dict) -> None:
        """``stored`` (a checkpoint's ``train_config`` or the run's ``config.json``) must equal this
        run's :func:`~rectify.config_file.config_dict` apart from :data:`RESUME_MAY_CHANGE`; a key
        only one side has (a checkpoint from before ``out`` was left out, a field added since) is
        not compared."""
        current = config_dict(self.config)
        differ = [k for k in current if k in stored and k not in RESUME_MAY_CHANGE
                  and _plain(stored[k]) != _plain(current[k])]
        if differ:
            detail = ", ".join(f"{k} {stored[k]!r} → {current[k]!r}" for k in differ[:6])
            raise RunMismatchError(f"cannot resume {path}: it was trained with another setup ({detail}); only "
                                   f"{', '.join(sorted(RESUME_MAY_CHANGE - {'out', 'resume', 'overwrite'}))} may "
                                   f"change on --resume (use another --out or --overwrite)")

    # ------------------------------------------------------------------ the loop
    def fit(self) -> list[dict]:
        """Train until ``config.steps``; returns the logged rows (one per step)."""
        cfg = self.config
        if self.rank == 0:  # the resolved config, replayable with rectify train --config (checked on resume)
            write_config(self.out, cfg)
        history: list[dict] = []
        bar = None
        last_val = ""
        if cfg.progress and self.rank == 0:
            bar = Progress(cfg.steps, f"train {cfg.run_name}", "step", initial=self.step)
        writer = self._tensorboard()
        self.model.train()
        try:
            while self.step < cfg.steps:
                t0, cpu0 = time.perf_counter(), time.process_time()
                # every step's random draws (dropout, anything torchrl draws while collecting) come
                # from a stream of (seed, step): the same seed gives the same run, and a resumed run
                # continues exactly as the uninterrupted one would have
                with rng_scope(derive_seed(cfg.seed, "step", self.step), self.device):
                    row = self.train_step()
                self._check_finite(row)  # before anything is logged or saved: last.pt stays the last good one
                if os.environ.get(DIGEST_ENV):  # a debug line per rank: DDP keeps every rank's weights equal
                    print(f"rectify-weights rank={self.rank} step={self.step} sha256={weights_digest(self.model)}",
                          file=sys.stderr, flush=True)
                row["samples_per_s"] = row["samples"] / max(time.perf_counter() - t0, 1e-9)
                if self.step % cfg.val_every == 0 or self.step == cfg.steps:
                    with rng_scope(derive_seed(cfg.seed, "validate", self.step), self.device):
                        row.update(self.validate())
                    if row.get("val_loss", math.inf) < self.best_val and self.rank == 0:
                        self.best_val = row["val_loss"]
                        self.save(self.out / "best.pt")
                self.cpu_s += time.process_time() - cpu0
                self.wall_s += time.perf_counter() - t0
                if self.rank == 0:
                    self._log(row, writer)
                    if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps:
                        self.save(self.out / "last.pt")
                history.append(row)
                if bar is not None:
                    if "val_loss" in row:  # the bar keeps showing the latest validation metrics
                        last_val = f" · val {self.val_step_label(row)}"
                    bar.set_postfix_str(f"loss={float(row['loss']):.3f}{last_val}")
                    bar.update(1)
        finally:
            if bar is not None:
                bar.close()
            if writer is not None:
                writer.close()
            if self._collector is not None:
                self._collector.shutdown()
                self._collector = None
        return history

    def _check_finite(self, row: dict) -> None:
        """Stop with :class:`TrainingDivergedError` when the loss, the gradient norm or a weight is NaN/inf."""
        what = next((k for k in ("loss", "grad_norm") if not math.isfinite(row.get(k, 0.0))), None)
        if what is None:
            bad = [n for n, p in self.model.named_parameters() if not bool(torch.isfinite(p).all())]
            if bad:
                what = f"weight {bad[0]!r}"
        if what is None:
            return
        last = self.out / "last.pt"
        kept = (f"the last good checkpoint {last} (step {int(load_checkpoint(last)['step'])}) is kept"
                if self.rank == 0 and last.is_file() else "no checkpoint was written")
        raise TrainingDivergedError(
            f"training diverged at step {row.get('step', self.step)}: {what} is not finite (lr {self.config.lr:g}, "
            f"grad_clip {self.config.grad_clip:g}); {kept}")

    def batch_indices(self, step: int) -> list[int]:
        """The training scenarios of ``step`` (this rank's shard): a pure function of (seed, step)."""
        gen = torch.Generator().manual_seed(self.config.seed * 1_000_003 + step)
        idx = torch.randint(len(self.train_set), (self.config.batch_size,), generator=gen).tolist()
        return idx[self.rank::self.world]

    def train_step(self) -> dict:
        cfg = self.config
        losses = None
        samples = 0
        for _ in range(cfg.reuse if cfg.mode == "cl" and cfg.cl_engine == "collector" else 1):
            data = self.step_samples(self.step) if losses is None else self._replay()
            samples += data.batch_size[0]  # the one loss layout: flat samples
            losses = self.loss_fn(data)
            loss = total_loss(losses)  # the sum of the loss_* entries (w_cls is in loss_classification)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            grad_norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
            self.optimizer.step()
        lr = self.scheduler.get_last_lr()[0]
        self.scheduler.step()
        self.step += 1
        return {"step": self.step, "loss": float(loss.detach()), "loss_regression": float(losses["loss_regression"].detach()),
                "loss_classification": float(losses["loss_classification"].detach()), "lr": lr,
                "grad_norm": float(grad_norm), "samples": samples}

    def step_samples(self, step: int) -> TensorDict:
        """The loss input of ``step`` (with grad through the current weights): flat samples with
        ``rollout_id`` and ``("labels", …)`` (:mod:`rectify.envs.schema`), whichever the engine."""
        cfg = self.config
        if cfg.mode == "cl" and cfg.cl_engine == "collector":
            return self._collect(step)
        idx = self.batch_indices(step)
        scenario = self.train_set.batch(idx).to(self.device)
        return unroll(self._loss_forward, scenario, self.sim_config, max_samples=1 if cfg.mode == "ol" else None)

    def _collect(self, step: int) -> TensorDict:
        """Collect iteration ``step`` with the current weights on the step's scenarios
        (:meth:`batch_indices`, as the unroll engine; multi-process collection draws them from a
        seed of ``(seed, rank, step)`` instead) and build the loss input from the buffer."""
        from rectify.collectors.collector import frames_as_loss_input

        index = self.batch_indices(step)
        if self._collector is None:
            per_rank = len(index)  # this rank's shard of the batch (constant over steps)
            # Building the collector draws from the global RNG (torchrl probes the env and policy);
            # its own scope keeps the step's stream the same whether or not the collector is new.
            with rng_scope(derive_seed(self.config.seed, "collector")):
                self._collector = self._make_collector(per_rank)
        frames = self._collector.collect(step)  # in-process: the scenarios of scenario_plan=batch_indices
        return frames_as_loss_input(frames.to(self.device), self._loss_forward)

    def _make_collector(self, per_rank: int):
        from rectify.collectors.collector import ClosedLoopCollector, CollectorConfig

        return ClosedLoopCollector(
                self.model, self.train_set,
                CollectorConfig(rollouts_per_iteration=per_rank, h_step=self.config.train_h_step,
                                h_pred=self.config.h_pred, num_modes=self.num_modes,
                                workers=self.config.collector_workers, storage=self.config.storage,
                                device=str(self.device), observation=self.sim_config.observation,
                                agents=self.config.agents),
                seed=self.config.seed * 7_717 + self.rank,
                scenario_plan=None if self.config.collector_workers else self.batch_indices)

    def _replay(self) -> TensorDict:
        from rectify.collectors.collector import frames_as_loss_input

        frames = self._collector.buffer.sample(len(self._collector.buffer))
        return frames_as_loss_input(frames.to(self.device), self._loss_forward)

    # ------------------------------------------------------------------ validation
    def val_step_label(self, row: dict) -> str:
        """``"@step 100: loss 1.234, collisions 12.5%, minADE_5 2.10 m"`` (the bar's postfix)."""
        parts = [f"loss {row['val_loss']:.3f}"]
        if row.get("val_collision_pct") is not None:
            parts.append(f"collisions {row['val_collision_pct']:.1f}%")
        if row.get("val_minADE_5") is not None:
            parts.append(f"minADE_{self.num_modes} {row['val_minADE_5']:.2f} m")
        return f"@{row.get('step', self.step)}: " + ", ".join(parts)

    @torch.no_grad()
    def validate(self) -> dict:
        """Validation loss (detached closed-loop rollout at the training H_step, all S samples)
        and a quick closed-loop collision rate / minADE_5 on ``val_scenarios`` scenarios."""
        cfg = self.config
        if self.val_set is None or cfg.val_scenarios == 0 or len(self.val_set) == 0:
            return {}

        n = min(cfg.val_scenarios, len(self.val_set))
        was_training = self.model.training
        self.model.eval()
        try:
            scenario = self.val_set.batch(list(range(n))).to(self.device)
            detached = core.SimConfig.for_training(cfg.train_h_step, h_pred=cfg.h_pred, detach=True)
            val_loss = float(total_loss(self.loss_fn(unroll(self.model, scenario, detached))))
            metrics = evaluate(self.model, self.val_set, EvalConfig(eval_h_steps=(cfg.train_h_step,), k=self.num_modes,
                                                                    batch_size=n, device=str(self.device), num_scenarios=n,
                                                                    agents=cfg.agents),
                               progress=False)
        finally:
            self.model.train(was_training)
        m = next(iter(metrics.values()))
        return {"val_loss": val_loss, "val_collision_pct": m["collision_pct"], "val_minADE_5": m.get(f"minADE_{self.num_modes}", m.get("minADE_5"))}

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict:
        return {"model": self.model.state_dict(), "config": self.model_config, "name": self.config.run_name,
                "train_config": config_dict(self.config), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "step": self.step, "best_val": self.best_val,
                "cpu_s": self.cpu_s, "wall_s": self.wall_s}

    def save(self, path: Path) -> Path:
        return save_checkpoint(path, self.state_dict())

    def _load_weights(self, path: str | Path) -> None:
        ckpt = load_checkpoint(path, map_location=self.device)
        check_model_config(ckpt["config"], path)  # like a --config file: one line naming the field
        check_state_dict_dtypes(self.model, ckpt["model"], path)
        check_finite_weights(ckpt["model"], path)
        try:
            self.model.load_state_dict(ckpt["model"])
        except RuntimeError as e:
            raise CheckpointError(f"--init {path}: weights do not fit this model ({str(e).splitlines()[0]})") from None

    def _resume(self, path: Path, ckpt: dict) -> None:
        ckpt = {**ckpt, "model": {k: v.to(self.device) for k, v in ckpt["model"].items()}}
        check_state_dict_dtypes(self.model, ckpt["model"], path)
        check_finite_weights(ckpt["model"], path)
        try:
            self.model.load_state_dict(ckpt["model"])
            self.optimizer.load_state_dict(ckpt["optimizer"])
            self.scheduler.load_state_dict(ckpt["scheduler"])
        except (RuntimeError, KeyError, ValueError) as e:
            raise CheckpointError(f"cannot resume from {path}: {str(e).splitlines()[0]}") from e
        self.step = int(ckpt["step"])
        if not 0 <= self.step:
            raise CheckpointError(f"cannot resume from {path}: step {self.step} is negative")
        self.best_val = float(ckpt.get("best_val", math.inf))
        self.cpu_s, self.wall_s = float(ckpt.get("cpu_s", math.nan)), float(ckpt.get("wall_s", math.nan))
        # no RNG state to restore: every step's draws derive from (seed, step) (rectify.seeding)
        if self.rank == 0:  # rank 0 alone writes metrics.csv (another rank's rewrite could drop its new rows)
            self._truncate_csv(self.step)

    # ------------------------------------------------------------------ logging
    def _log(self, row: dict, writer) -> None:
        path = self.out / "metrics.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        new = not path.exists()
        size = 0 if new else path.stat().st_size
        try:
            with path.open("a", newline="") as f:
                w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
                if new:
                    w.writeheader()
                w.writerow(row)
        except OSError as e:  # a full disk mid-row: the file keeps its complete rows only
            with contextlib.suppress(OSError):
                os.truncate(path, size) if not new else path.unlink()
            raise write_error(e, path) from None
        if writer is not None:
            for k, v in row.items():
                if k != "step" and v is not None:
                    writer.add_scalar(f"train/{k}" if not k.startswith("val_") else f"val/{k[4:]}", v, row["step"])

    def _truncate_csv(self, step: int) -> None:
        path = self.out / "metrics.csv"
        if not path.exists():
            return
        with path.open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
        with atomic_write(path, newline="") as f:
            w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
            w.writeheader()
            w.writerows(rows)

    def _tensorboard(self):
        if not self.config.tensorboard or self.rank != 0:
            return None
        try:
            from torch.utils.tensorboard import SummaryWriter
        except ImportError:
            return None
        return SummaryWriter(str(self.out / "tensorboard"))


def _plain(value: Any) -> Any:
    """Lists and tuples compare equal (a checkpoint stores config tuples as lists)."""
    return [_plain(v) for v in value] if isinstance(value, (list, tuple)) else value


def _dt(scenarios: Any) -> float:
    return float(scenarios.dt) if hasattr(scenarios, "dt") else float(scenarios[0].dt)


def weights_digest(model: torch.nn.Module) -> str:
    """SHA-256 of ``model``'s state dict (names, dtypes, shapes and bytes): equal iff bit-identical."""
    h = hashlib.sha256()
    for name, t in model.state_dict().items():
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def _rank_device(device: torch.device) -> torch.device:
    """Under torchrun (``WORLD_SIZE > 1``) a ``cuda`` without an index is this rank's GPU,
    ``cuda:LOCAL_RANK`` (made the current device, as NCCL needs); any other device is kept."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or device.type != "cuda" or device.index is not None:
        return device
    device = check_device(torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0"))),
                          name="TrainConfig.device (--device) under torchrun: LOCAL_RANK")
    torch.cuda.set_device(device)
    return device


def _backend(device: torch.device) -> str:
    """The process group's backend follows the training device: nccl for CUDA tensors, gloo otherwise."""
    return "nccl" if device.type == "cuda" else "gloo"


def _dist_rank_world(device: torch.device) -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1

    if not dist.is_initialized():
        dist.init_process_group(_backend(device))
    return dist.get_rank(), dist.get_world_size()


__all__ = ["MODES", "TrainConfig", "Trainer"]
