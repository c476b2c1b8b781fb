"""``rectify audit``: detached leaks exactly zero, differentiable leaks, own gradients non-zero."""

from __future__ import annotations

import json

import pytest
import torch
from rectify.policies.lmformer import LMFormerD, preset
from rectify.training.audit import audit


@pytest.mark.parametrize("h_step", [2.0, 1.0])
def test_detached_leak_is_exactly_zero_and_differentiable_is_not(tiny_dataset, h_step):
    torch.manual_seed(0)
    model = LMFormerD(preset("tiny"))
    report = audit(model, tiny_dataset.split("train").batch([0, 1, 2, 3]), h_step=h_step)
    s = int(6.0 / h_step)
    assert len(report["detached"]["pairs"]) == s * (s - 1) // 2
    assert report["detached"]["max_leak"] == 0.0
    assert all(row["observation"] == 0.0 and row["labels"] == 0.0 for row in report["detached"]["pairs"])
    assert report["differentiable"]["max_leak"] > 0.0
    assert report["differentiable"]["paths"]["observation"] > 0.0
    assert report["differentiable"]["paths"]["labels"] > 0.0
    assert report["detached"]["own_gradient_min"] > 0.0 and report["differentiable"]["own_gradient_min"] > 0.0


def test_audit_cli_prints_json(tiny_dataset, capsys):
    from rectify.cli.main import main

    assert main(["audit", "--data", str(tiny_dataset.path), "--num-scenarios", "2", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["detached"]["max_leak"] == 0.0 and out["differentiable"]["max_leak"] > 0.0
