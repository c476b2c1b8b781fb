"""``TrainConfig``: everything a training run needs. Imports nothing heavy at import time (no torch),
so the command line can build ``rectify train --help`` from it in milliseconds; validation of the
device (``rectify.devices``) loads torch only when a config is built."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

from rectify.devices import check_device
from rectify.errors import ConfigError

MODES = ("ol", "cl", "cl-diff")
#: the LMFormer presets by name (a copy of ``rectify.policies.lmformer.PRESETS``' keys, so that this
#: module needs no torch; tests/training/test_config.py keeps them equal)
MODEL_PRESETS = ("default", "tiny", "lmformer", "tiny-lmformer")
LAMBDAS = ("uniform", "linear-decay")
#: TrainConfig fields a resumed run may change: they do not change what the run computes.
RESUME_MAY_CHANGE = frozenset({"steps", "device", "progress", "tensorboard", "checkpoint_every", "val_every",
                               "out", "resume", "overwrite"})
#: What a run folder holds; ``overwrite`` removes these and refuses to delete anything else.
RUN_FILES = ("last.pt", "best.pt", "metrics.csv", "metrics.csv.tmp", "tensorboard", "config.json")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run needs; defaults run on the synthetic data on a CPU.

    Attributes:
        mode: ``ol`` (open-loop samples only), ``cl`` (open-loop + detached closed-loop samples,
            the paper's method) or ``cl-diff`` (differentiable closed-loop rollout baseline).
        train_h_step: the training ``H_step`` in seconds: how much of each prediction is executed
            before re-predicting (paper: 3, 2, 1.5).
        h_pred: prediction horizon in seconds.
        data: ``"synthetic"`` (the built-in default dataset) or a prepared dataset folder.
        split: dataset split to train on.
        val_split: dataset split to validate on.
        model: LMFormer-D preset (``tiny``, ``default``, ``lmformer``) when no predictor is given.
        predictor: ``package.module:Class`` of another trainable predictor (see the README's
            predictor contract and :func:`rectify.policies.registry.load_predictor_class`).
        init: a checkpoint to start from (e.g. closed-loop fine-tuning of an OL model).
        batch_size: rollouts (scenarios) per optimisation step.
        steps: optimisation steps in total.
        lr: peak AdamW learning rate.
        min_lr_ratio: the cosine schedule decays the learning rate to this fraction of lr.
        weight_decay: AdamW weight decay.
        warmup_steps: steps of linear learning-rate warm-up.
        grad_clip: gradient-norm clipping threshold.
        lambdas: λ_s weights of the closed-loop samples in the loss (``uniform`` or
            ``linear-decay``).
        classification: the loss's mode-classification term (``cross_entropy`` or ``mixture``).
        cl_engine: ``collector`` (torchrl Collector + replay buffer) or ``unroll`` (in-graph).
        agents: surrounding agents in the closed-loop rollouts: ``log`` (replay, the paper) or
            ``reactive`` (IDM braking for deviations ahead, :mod:`rectify.envs.agents`).
        collector_workers: collector processes: 0 = in-process; 2 or more = multi-process.
        storage: replay-buffer storage (``memory`` or ``memmap``).
        reuse: passes over each collected batch (1 = on-policy; more reuses samples: off-policy).
        seed: every random draw of the run derives from it.
        device: torch device (``cpu`` or ``cuda``).
        compile: run the loss's forward (and so its backward) through ``torch.compile``
            (inductor; needs a C++ compiler on a CPU). Measured on the 2-core CPU, B = 32: a
            training step 1.47x (tiny) to 1.51x (default) faster after about a minute of
            compiling. Repeatable for a seed, but not the eager run: rounding differs (gradients
            within ~2e-5) and compiled dropout draws other masks. Rollouts and validation stay eager.
        out: run folder (checkpoints, ``metrics.csv``, TensorBoard events).
        name: model name written into checkpoints (default: ``<mode>-h<train_h_step>-s<seed>``).
        checkpoint_every: write ``last.pt`` every this many steps.
        val_every: validate every this many steps (and at the last step).
        val_scenarios: validation scenarios of the quick closed-loop check (0: no validation).
        resume: continue from ``out/last.pt`` when it exists; the checkpoint's train config must
            match this one except for the fields that do not change the result (steps, device,
            progress, logging, checkpoint and validation cadence).
        overwrite: replace the run already in out (without resume or overwrite, a non-empty out
            is refused: two runs never mix in one folder).
        progress: show progress (a bar on a terminal, periodic lines in a log).
        tensorboard: also write TensorBoard events (when tensorboard is installed).
    """

    mode: Literal["ol", "cl", "cl-diff"] = "cl"
    train_h_step: float = 2.0
    h_pred: float = 6.0
    data: str = "synthetic"
    split: str = "train"
    val_split: str = "val"
    model: str = "tiny"
    predictor: str | None = None
    init: str | None = None
    batch_size: int = 32
    steps: int = 300
    lr: float = 1e-3
    min_lr_ratio: float = 0.05
    weight_decay: float = 1e-4
    warmup_steps: int = 20
    grad_clip: float = 5.0
    lambdas: str = "uniform"
    classification: Literal["cross_entropy", "mixture"] = "cross_entropy"
    cl_engine: Literal["collector", "unroll"] = "collector"
    agents: Literal["log", "reactive"] = "log"
    collector_workers: int = 0
    storage: Literal["memory", "memmap"] = "memory"
    reuse: int = 1
    seed: int = 0
    device: str = "cpu"
    compile: bool = False
    # where the run goes (metadata "config_file": False): not in config.json, never read from --config
    out: str = field(default="runs/train", metadata={"config_file": False})
    name: str | None = None
    checkpoint_every: int = 100
    val_every: int = 100
    val_scenarios: int = 64
    resume: bool = field(default=False, metadata={"config_file": False})
    overwrite: bool = field(default=False, metadata={"config_file": False})
    progress: bool = True
    tensorboard: bool = True

    def __post_init__(self) -> None:
        """Refuse every invalid value before anything runs (:class:`ConfigError` naming the field)."""
        def bad(name: str, why: str):
            return ConfigError(f"TrainConfig.{name} (--{name.replace('_', '-')}) {why}, got {getattr(self, name)!r}")

        if self.mode not in MODES:
            raise bad("mode", f"must be one of {MODES}")
        for name in ("batch_size", "steps", "checkpoint_every", "val_every", "reuse", "warmup_steps",
                     "val_scenarios", "collector_workers", "seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise bad(name, "must be an int")
        for name in ("batch_size", "steps", "checkpoint_every", "val_every", "reuse"):
            if getattr(self, name) < 1:
                raise bad(name, "must be >= 1")
        for name in ("warmup_steps", "val_scenarios", "seed"):
            if getattr(self, name) < 0:
                raise bad(name, "must be >= 0")
        for name in ("lr", "train_h_step", "h_pred", "grad_clip", "min_lr_ratio", "weight_decay"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise bad(name, "must be a finite number")
        for name in ("lr", "train_h_step", "h_pred", "grad_clip"):
            if not getattr(self, name) > 0:
                raise bad(name, "must be > 0")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise bad("min_lr_ratio", "must lie in [0, 1] (the cosine decays to min_lr_ratio * lr)")
        if self.weight_decay < 0:
            raise bad("weight_decay", "must be >= 0")
        if self.collector_workers == 1 or self.collector_workers < 0:
            raise bad("collector_workers", "must be 0 (in-process) or >= 2 (worker processes)")
        if not isinstance(self.compile, bool):
            raise bad("compile", "must be true or false")
        if self.cl_engine not in ("collector", "unroll"):
            raise bad("cl_engine", "must be 'collector' or 'unroll'")
        if self.classification not in ("cross_entropy", "mixture"):
            raise bad("classification", "must be 'cross_entropy' or 'mixture'")
        if self.storage not in ("memory", "memmap"):
            raise bad("storage", "must be 'memory' or 'memmap'")
        if self.lambdas not in LAMBDAS:
            raise bad("lambdas", f"must be one of {LAMBDAS}")
        if self.agents not in ("log", "reactive"):
            raise bad("agents", "must be 'log' or 'reactive'")
        if self.predictor is None:
            if self.model not in MODEL_PRESETS:
                raise bad("model", f"must be an LMFormer preset, one of {sorted(MODEL_PRESETS)}")
        elif not isinstance(self.predictor, str) or ":" not in self.predictor:
            raise bad("predictor", "must look like 'package.module:Class'")
        for name in ("data", "split", "val_split", "out"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise bad(name, "must be a non-empty string")
        if self.resume and self.overwrite:
            raise ConfigError("TrainConfig.resume and overwrite exclude each other: --resume continues the run "
                              "in --out, --overwrite replaces it")
        check_device(self.device, name="TrainConfig.device (--device)")

    @property
    def run_name(self) -> str:
        return self.name or f"{self.mode}-h{self.train_h_step:g}-s{self.seed}"
