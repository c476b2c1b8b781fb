"""The collector path's gradient equals the in-graph detached unroll's gradient (same scenarios).

This is the proof that the replay buffer holds exactly the paper's detached closed-loop samples:
training on the buffer is training through a rollout whose graph is cut between samples.
"""

from __future__ import annotations

import dataclasses

import torch
from rectify.collectors.collector import ClosedLoopCollector, CollectorConfig, frames_as_loss_input
from rectify.collectors.rollout import unroll
from rectify.envs import core
from rectify.losses import ClosedLoopNLL
from rectify.policies.lmformer import LMFormerD, preset


def _grads(model, loss):
    model.zero_grad(set_to_none=True)
    loss.backward()
    return {n: p.grad.clone() for n, p in model.named_parameters()}


def test_collector_gradient_equals_detached_unroll_gradient(tiny_dataset):
    torch.manual_seed(0)
    model = LMFormerD(dataclasses.replace(preset("tiny"), dropout=0.0))
    train = tiny_dataset.split("train")
    collector = ClosedLoopCollector(model, train, CollectorConfig(rollouts_per_iteration=4, h_step=1.5), seed=2)
    frames = collector.collect(0)
    collector.shutdown()
    loss_fn = ClosedLoopNLL(keys={"rollout_id": "rollout_id"})
    g_buffer = _grads(model, loss_fn(frames_as_loss_input(frames, model))["loss"])

    scenario = train.batch(frames.get("scenario_index")[::4].tolist())  # S = 4 frames per rollout
    sim = core.SimConfig(h_step=1.5, mode_selection="ground_truth", detach=True)
    g_unroll = _grads(model, ClosedLoopNLL()(unroll(model, scenario, sim))["loss"])
    assert g_buffer.keys() == g_unroll.keys()
    for name in g_buffer:
        torch.testing.assert_close(g_buffer[name], g_unroll[name], rtol=1e-4, atol=1e-5, msg=name)

    # ... and the differentiable rollout's gradient is a different one (the leak).
    sim_diff = dataclasses.replace(sim, detach=False)
    g_diff = _grads(model, ClosedLoopNLL()(unroll(model, scenario, sim_diff))["loss"])
    assert any(not torch.allclose(g_diff[n], g_unroll[n], rtol=1e-3, atol=1e-4) for n in g_unroll)
