"""Data-parallel training under ``torchrun --nproc_per_node=2`` (gloo on CPU)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch


@pytest.mark.slow
def test_torchrun_two_processes_train_and_rank0_checkpoints(tmp_path, tiny_dataset):
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
           "-m", "rectify.cli.main", "train", "--mode", "cl", "--cl-engine", "unroll", "--data", str(tiny_dataset.path),
           "--steps", "2", "--batch-size", "4", "--out", str(out), "--val-scenarios", "0", "--no-progress",
           "--no-tensorboard"]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert ckpt["step"] == 2
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 3  # header + one row per step, written by rank 0 only
    # each rank trained on its half of the 4 rollouts: 2 rollouts × S = 3 samples
    assert rows[1].split(",")[6] == "6"
