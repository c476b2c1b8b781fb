"""``rectify audit``: measure the gradient leak of a closed-loop rollout.

For a batch of rollouts the audit computes, for every pair of samples ``s' < s``, the norm of
``∂L_s / ∂Ŷ_{s'}`` — how much the loss of a later sample reaches back into an earlier prediction
— through each path the contract names:

* ``observation``: the later sample's observation is a function of the executed earlier
  trajectory (labels held fixed);
* ``labels``: the later sample's labels are expressed in the frame of its (simulated) pose
  (observation held fixed).

In the detached simulator (the paper's method) every leak is exactly zero — the graph is cut, so
autograd finds no path at all. In the differentiable simulator (CL+Diff) they are not. Each
sample's gradient with respect to its *own* prediction is reported too (it must be non-zero in
both, or nothing would be learned).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from rectify.envs import core
from rectify.envs.rollout import rollout
from rectify.losses import ClosedLoopNLL, loss_input

PATHS = ("observation", "labels")


def _grad_norm(loss: torch.Tensor, wrt: torch.Tensor) -> float:
    (g,) = torch.autograd.grad(loss, wrt, retain_graph=True, allow_unused=True)
    return 0.0 if g is None else float(torch.linalg.vector_norm(g))


def audit_rollout(predictor: torch.nn.Module, scenario: Any, config: core.SimConfig) -> dict[str, Any]:
    """Leak norms of one batch of rollouts under ``config`` (its ``detach`` decides the mode).

    Returns:
        ``{"max_leak": float, "paths": {path: max norm}, "pairs": [{"s": s, "s_prev": s', path: norm}],
        "own_gradient_min": float}``.
    """
    loss_fn = ClosedLoopNLL()
    predictions: list[torch.Tensor] = []
    pairs: list[dict] = []
    own: list[float] = []
    for step in rollout(predictor, scenario, config):
        s, obs, lab, out = step.sample_index, step.observation, step.labels, step.prediction
        # Path "observation": this sample's prediction from the live observation, labels fixed.
        loss_obs = loss_fn(_loss_input(out, {k: v.detach() for k, v in lab.items()}))["loss"]
        # Path "labels": a prediction from the observation cut off the graph, labels live.
        out_cut = predictor({k: v.detach() for k, v in obs.items()})
        loss_lab = loss_fn(_loss_input(out_cut, lab))["loss"]
        own.append(_grad_norm(loss_obs, out["loc"]))
        for s_prev, y_prev in enumerate(predictions):
            pairs.append({"s": s, "s_prev": s_prev, "observation": _grad_norm(loss_obs, y_prev),
                          "labels": _grad_norm(loss_lab, y_prev)})
        predictions.append(out["trajectories"])
    paths = {p: max((row[p] for row in pairs), default=0.0) for p in PATHS}
    return {"max_leak": max(paths.values(), default=0.0), "paths": paths, "pairs": pairs,
            "own_gradient_min": min(own) if own else 0.0}


def audit(predictor: torch.nn.Module, scenario: Any, *, h_step: float = 2.0, h_pred: float = 6.0) -> dict[str, Any]:
    """Both simulators on the same batch: ``{"detached": {...}, "differentiable": {...}}``."""
    was_training = predictor.training
    predictor.eval()  # no dropout: the two modes see identical forward passes
    try:
        return {"detached": audit_rollout(predictor, scenario, core.SimConfig.for_training(h_step, h_pred=h_pred)),
                "differentiable": audit_rollout(predictor, scenario,
                                                core.SimConfig.for_training(h_step, h_pred=h_pred, detach=False)),
                "h_step": h_step, "num_rollouts": len(scenario)}
    finally:
        predictor.train(was_training)


def _loss_input(out: Mapping[str, torch.Tensor], lab: Mapping[str, torch.Tensor]):
    """One sample ``[B]`` in the loss's layout (each rollout its own ``rollout_id``)."""
    return loss_input({k: out[k] for k in ("loc", "scale", "logits")}, lab)


def format_table(report: Mapping[str, Any]) -> str:
    """Markdown table: one row per (s, s') pair, the leak norm per path in both simulators."""
    lines = ["| s | s' | detached: observation | detached: labels | differentiable: observation | differentiable: labels |",
             "|---|---|---|---|---|---|"]
    for d, f in zip(report["detached"]["pairs"], report["differentiable"]["pairs"]):
        lines.append(f"| {d['s']} | {d['s_prev']} | {d['observation']:.3g} | {d['labels']:.3g} | "
                     f"{f['observation']:.3g} | {f['labels']:.3g} |")
    lines.append("")
    for mode in ("detached", "differentiable"):
        r = report[mode]
        lines.append(f"{mode}: max leak ‖∂L_s/∂Ŷ_s'‖ = {r['max_leak']:.3g}; "
                     f"min own gradient ‖∂L_s/∂Ŷ_s‖ = {r['own_gradient_min']:.3g}")
    return "\n".join(lines)
