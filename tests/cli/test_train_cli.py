"""``rectify train`` / ``rectify audit`` / ``rectify reproduce`` from the command line."""

from __future__ import annotations

import json

import torch
from rectify.cli.main import main


def test_train_writes_checkpoint_and_csv(tmp_path, tiny_dataset_path, capsys):
    out = tmp_path / "run"
    rc = main(["train", "--mode", "cl", "--data", str(tiny_dataset_path), "--steps", "2", "--batch-size", "2",
               "--out", str(out), "--val-every", "2", "--val-scenarios", "2", "--no-progress", "--no-tensorboard"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["step"] == 2 and summary["run"] == "cl-h2-s0"
    ckpt = torch.load(out / "last.pt", weights_only=True)
    assert ckpt["step"] == 2 and ckpt["train_config"]["mode"] == "cl"
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,loss") and len(rows) == 3


def test_train_user_errors_are_one_line(tmp_path, tiny_dataset_path, capsys):
    assert main(["train", "--data", str(tiny_dataset_path), "--train-h-step", "0.7", "--steps", "1",
                 "--out", str(tmp_path / "x"), "--no-progress"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "H_step=0.7" in err[0]
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    assert main(["train", "--data", str(tiny_dataset_path), "--init", str(bad), "--steps", "1",
                 "--out", str(tmp_path / "y"), "--no-progress"]) == 1
    assert "corrupt" in capsys.readouterr().err


def test_audit_table_output(tiny_dataset_path, capsys):
    assert main(["audit", "--data", str(tiny_dataset_path), "--num-scenarios", "2"]) == 0
    out = capsys.readouterr().out
    assert "detached: max leak ‖∂L_s/∂Ŷ_s'‖ = 0;" in out and "| 2 | 1 |" in out
