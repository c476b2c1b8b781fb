"""FLOP counting: hand calculations for a Linear and an attention block, and LMFormer costs."""

from __future__ import annotations

import dataclasses

import torch
from rectify.policies import TINY
from rectify.policies.flops import count_flops, lmformer_cost
from rectify.policies.layers import MultiHeadAttention
from torch import nn


def test_linear_counts_two_flops_per_multiply_add():
    layer = nn.Linear(8, 16)
    report = count_flops(layer, torch.zeros(3, 8))
    assert report.flops == 2 * 3 * 8 * 16
    assert report.macs == 3 * 8 * 16


def test_attention_block_matches_a_hand_count():
    b, q, k, d, h = 2, 3, 5, 8, 2
    attn = MultiHeadAttention(d, h, dropout=0.0).eval()
    report = count_flops(attn, torch.zeros(b, q, d), torch.zeros(b, k, d), None, batch_size=b)
    projections = 2 * b * (q * d * d + k * d * 2 * d + q * d * d)  # q, kv, out
    scores_and_values = 2 * (2 * b * h * q * k * (d // h))  # QK^T and AV
    assert report.flops == projections + scores_and_values
    assert report.flops_per_scene == report.flops / b


def test_lmformer_cost_is_linear_in_batch_and_grows_with_encoder_layers():
    cfg = dataclasses.replace(TINY, max_agents=4, max_lanes=6, points_per_lane=5)
    one, four = lmformer_cost(cfg, batch_size=1), lmformer_cost(cfg, batch_size=4)
    assert one["flops_per_scene"] > 0
    assert abs(four["flops_per_scene"] - one["flops_per_scene"]) < 1e-6 * one["flops_per_scene"]
    assert one["macs_per_scene"] * 2 == one["flops_per_scene"]
    full = lmformer_cost(dataclasses.replace(cfg, encoder_layers=2))
    assert full["flops_per_scene"] > one["flops_per_scene"] and full["params"] > one["params"]
    assert "bmm" in one["by_operator"]  # attention is counted (not lost in a fused kernel)
