"""``ReproduceConfig`` and its presets: everything ``rectify reproduce`` needs. Imports nothing heavy
(no torch), so the command line builds ``rectify reproduce --help`` from it in milliseconds;
:mod:`rectify.experiments.reproduce` runs it."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from rectify.errors import ConfigError
from rectify.horizons import EVAL_H_STEPS
from rectify.training.config import LAMBDAS, MODEL_PRESETS


@dataclass(frozen=True)
class ReproduceConfig:
    """One reproduction of the paper's experiment.

    Attributes:
        data: ``"synthetic"`` or a prepared dataset folder.
        synthetic_sizes: ``(train, val, test)`` scenarios generated when ``data == "synthetic"``.
        seeds: training seeds, e.g. 0,1,2 (σ is over these runs).
        train_h_steps: training ``H_step``s in s of the closed-loop models (paper: 3, 2, 1.5).
        eval_h_steps: evaluation ``H_step``s in s (paper: 6, 3, 2, 1.5, 1, 0.5).
        model: LMFormer-D preset (``tiny`` on a CPU, ``default`` ~1.2M as the paper).
        pretrain_steps: open-loop pre-training steps per seed.
        finetune_steps: fine-tuning steps of each of OL, CL and CL+Diff.
        batch_size: rollouts per training step.
        lr: peak learning rate.
        lambdas: the closed-loop models' λ_s schedule (``uniform`` as the paper, or ``linear-decay``).
        table1: also train the full LMFormer (encoder layers) open-loop for Table I (``--no-table1``
            skips it).
        table1_seeds: how many of ``seeds`` Table I trains for each model.
        eval_scenarios: evaluation scenarios (default: the whole evaluation split).
        test_scenarios: synthetic data only: evaluate on this many held-out scenarios from another
            generator seed (``test_seed``), prepared into ``OUT/test-data``, instead of the
            ``test`` split (None: the ``test`` split). Presets that draw conclusions use ≥ 4,000.
        test_seed: the generator seed of that held-out test set (the training data uses the
            generator's default seed, 0).
        panels: qualitative panels (OL vs CL on the same scenario at H_step 6, 2, 0.5).
        device: ``cpu`` or ``cuda``.
        threads: torch CPU threads of this process: data, evaluation, report (0: torch's default).
        jobs: trainings run in parallel worker processes (0: one per physical core on a CPU, 1 on
            a GPU; 1: one after another in this process). A seed's fine-tunings wait for its
            pre-training; the models are bit-identical to serial training with the same threads.
        threads_per_job: torch CPU threads of each training, serial or in a worker (0: one per
            job when ``jobs > 1``; ``threads`` when serial, as before parallel trainings existed).
        eval_agents: surrounding agents of the evaluations: ``log`` (replay, the paper's) or
            ``log,reactive``, which adds every model under reactive agents (``SimConfig.agents``;
            their tables in ``tables.md``, metrics in ``metrics_reactive.json``). Adding a mode to an
            existing run resumes it: the log-replay stages are unchanged.
        reactive_k: per-mode rollouts (minADE_k / minFDE_k / MR_k) of the reactive evaluations.
            0 runs the best-mode rollout only (collisions, at-fault, off-road, ADE/FDE_1: all that
            the reactive tables read), about a sixth of the cost of 5; the log-replay evaluations
            always use k = 5 (the paper's tables).
        curve_steps: extra CL fine-tuning budgets of the learning curve, e.g. 400,1600,3200, each with
            OL at equal steps and at equal samples (:mod:`rectify.experiments.curve`; empty: none).
            The run's ``finetune_steps`` is the curve's last point; adding a curve resumes a run.
        curve_seeds: the curve trains the first this many of ``seeds``.
        curve_h_steps: the curve's evaluation H_steps (a subset of ``eval_h_steps``).
    """

    data: str = "synthetic"
    synthetic_sizes: tuple[int, int, int] = field(default=(8000, 400, 400), metadata={"metavar": "N"})
    seeds: tuple[int, ...] = field(default=(0, 1), metadata={"metavar": "SEED"})
    train_h_steps: tuple[float, ...] = field(default=(2.0,), metadata={"metavar": "H"})
    eval_h_steps: tuple[float, ...] = field(default=EVAL_H_STEPS, metadata={"metavar": "H"})
    model: str = "tiny"
    pretrain_steps: int = 800
    finetune_steps: int = 400
    batch_size: int = 32
    lr: float = 2e-3
    lambdas: str = field(default="uniform", metadata={"choices": LAMBDAS})
    table1: bool = True
    table1_seeds: int = 1
    eval_scenarios: int | None = field(default=None, metadata={"metavar": "N"})
    test_scenarios: int | None = field(default=None, metadata={"metavar": "N"})
    test_seed: int = 1
    panels: int = 2
    device: str = "cpu"
    threads: int = 0
    jobs: int = 0
    threads_per_job: int = 0
    eval_agents: tuple[str, ...] = field(default=("log",), metadata={"metavar": "MODE"})
    reactive_k: int = 5
    curve_steps: tuple[int, ...] = field(default=(), metadata={"metavar": "N"})
    curve_seeds: int = 2
    curve_h_steps: tuple[float, ...] = field(default=(2.0, 0.5), metadata={"metavar": "H"})

    def __post_init__(self) -> None:
        """Refuse every invalid value before anything runs (:class:`ConfigError` naming the field)."""
        if any(not isinstance(n, int) or n < 1 for n in self.curve_steps):
            raise ConfigError(f"ReproduceConfig.curve_steps must be step counts >= 1, got {self.curve_steps}")
        if self.curve_steps and not 1 <= self.curve_seeds <= len(self.seeds):
            raise ConfigError(f"ReproduceConfig.curve_seeds must lie in [1, {len(self.seeds)}] (the number of seeds), "
                              f"got {self.curve_seeds}")
        if self.curve_steps and not set(self.curve_h_steps) <= set(self.eval_h_steps):
            raise ConfigError(f"ReproduceConfig.curve_h_steps {self.curve_h_steps} must be among eval_h_steps "
                              f"{self.eval_h_steps} (the curve's last point reuses the run's evaluations)")
        object.__setattr__(self, "eval_agents", tuple(dict.fromkeys(self.eval_agents)))
        if not self.eval_agents or set(self.eval_agents) - {"log", "reactive"} or self.eval_agents[0] != "log":
            raise ConfigError(f"ReproduceConfig.eval_agents must be 'log' or 'log,reactive' (log first: the paper's "
                              f"tables), got {','.join(self.eval_agents) or 'nothing'}")
        if not isinstance(self.reactive_k, int) or isinstance(self.reactive_k, bool) or self.reactive_k < 0:
            raise ConfigError(f"ReproduceConfig.reactive_k must be an int >= 0, got {self.reactive_k!r}")
        if not self.seeds:
            raise ConfigError("ReproduceConfig.seeds must name at least one seed")
        if not self.train_h_steps or not self.eval_h_steps:
            raise ConfigError("ReproduceConfig.train_h_steps and eval_h_steps must not be empty")
        if self.pretrain_steps < 1 or self.finetune_steps < 1 or self.batch_size < 1:
            raise ConfigError("ReproduceConfig.pretrain_steps, finetune_steps and batch_size must be >= 1")
        if self.lambdas not in LAMBDAS:
            raise ConfigError(f"ReproduceConfig.lambdas must be 'uniform' or 'linear-decay', got {self.lambdas!r}")
        if self.test_scenarios is not None and self.test_scenarios < 1:
            raise ConfigError(f"ReproduceConfig.test_scenarios must be >= 1 or None, got {self.test_scenarios}")
        if self.test_scenarios is not None and self.data != "synthetic":
            raise ConfigError("ReproduceConfig.test_scenarios draws a held-out synthetic test set: "
                              "data must be 'synthetic'")
        if self.jobs < 0 or self.threads_per_job < 0:
            raise ConfigError(f"ReproduceConfig.jobs and threads_per_job must be >= 0 (0: automatic), "
                              f"got {self.jobs} and {self.threads_per_job}")
        if self.model not in MODEL_PRESETS:
            raise ConfigError(f"ReproduceConfig.model (--model) must be an LMFormer preset, one of "
                              f"{sorted(MODEL_PRESETS)}, got {self.model!r}")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"ReproduceConfig.lr must be a finite number > 0, got {self.lr!r}")
        if len(self.synthetic_sizes) != 3 or min(self.synthetic_sizes) < 1:
            raise ConfigError(f"ReproduceConfig.synthetic_sizes must be (train, val, test) >= 1, "
                              f"got {self.synthetic_sizes}")


PRESETS: dict[str, ReproduceConfig] = {
    # ≤ 30 min on a 2-core CPU: training H_step 2 s, the tiny model, two seeds. One torch thread:
    # the tiny model's small ops gain little from a second thread and lose 10–40× when the two
    # cores are shared with anything else. A demonstration, not a verdict (planned_mde_pct): 400
    # test scenarios resolve a CL-vs-OL collision reduction of ≥ 31% relative at a 20% rate from
    # the scenarios alone; with a 4-point seed-to-seed spread of the difference, two seeds resolve
    # none (≈ 365%: a t interval with one degree of freedom). claims.md prints the measured figure.
    "quick": ReproduceConfig(threads=1),
    # The CPU preset that draws conclusions (≈ 2 h on 2 cores with parallel trainings; not yet run
    # end to end): three seeds, a fine-tuning budget where the answer settled in issue 12's
    # learning curve (6,400 steps; 1,600 did not), 4,000 held-out test scenarios from another
    # generator seed. planned_mde_pct: ≈ 10% relative from the scenarios alone at a 20% rate; a
    # 4-point seed-to-seed spread of the difference lifts it to ≈ 88% with three seeds (≈ 55% with
    # four): seeds, not scenarios, bound what it can resolve. claims.md prints the measured figure.
    "cpu": ReproduceConfig(seeds=(0, 1, 2), finetune_steps=6400, table1=False, test_scenarios=4000, test_seed=1,
                           threads=1),
    # The paper's setting, for a GPU (--device cuda): ~1.2M LMFormer-D, three training H_steps, three seeds.
    "paper": ReproduceConfig(synthetic_sizes=(20000, 2000, 2000), seeds=(0, 1, 2), train_h_steps=(3.0, 2.0, 1.5),
                             model="default", pretrain_steps=20000, finetune_steps=20000, batch_size=64, lr=1e-3,
                             table1_seeds=3, panels=4, device="cuda"),
}

__all__ = ["PRESETS", "ReproduceConfig"]
