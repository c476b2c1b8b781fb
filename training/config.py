"""``TrainConfig``: everything a training run needs. Imports nothing heavy (no torch), so the
command line can build ``rectify train --help`` from it in milliseconds."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

MODES = ("ol", "cl", "cl-diff")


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
        out: run folder (checkpoints, ``metrics.csv``, TensorBoard events).
        name: model name written into checkpoints (default: ``<mode>-h<train_h_step>-s<seed>``).
        checkpoint_every: write ``last.pt`` every this many steps.
        val_every: validate every this many steps (and at the last step).
        val_scenarios: validation scenarios of the quick closed-loop check (0: no validation).
        resume: continue from ``out/last.pt`` when it exists.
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
    out: str = "runs/train"
    name: str | None = None
    checkpoint_every: int = 100
    val_every: int = 100
    val_scenarios: int = 64
    resume: bool = False
    progress: bool = True
    tensorboard: bool = True

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"TrainConfig.mode must be one of {MODES}, got {self.mode!r}")
        for name in ("batch_size", "steps", "checkpoint_every", "val_every", "reuse"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"TrainConfig.{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("lr", "train_h_step", "h_pred"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.cl_engine not in ("collector", "unroll"):
            raise ValueError(f"TrainConfig.cl_engine must be 'collector' or 'unroll', got {self.cl_engine!r}")
        if self.agents not in ("log", "reactive"):
            raise ValueError(f"TrainConfig.agents must be 'log' or 'reactive', got {self.agents!r}")
        if self.val_scenarios < 0 or self.warmup_steps < 0 or self.grad_clip <= 0:
            raise ValueError("TrainConfig.val_scenarios/warmup_steps must be >= 0 and grad_clip > 0")

    @property
    def run_name(self) -> str:
        return self.name or f"{self.mode}-h{self.train_h_step:g}-s{self.seed}"
