"""The ``Predictor`` protocol: what any trajectory predictor must look like to run in rectify.

A predictor maps a batched observation (``dict`` / ``TensorDict`` of ``[B, …]`` tensors laid out
as in :mod:`rectify.envs.observation`) to at least the contract's action:

- ``trajectories`` ``[B, M, T_pred, 2]`` float32 waypoints (metres, target-centric, at ``dt``),
- ``scores`` ``[B, M]`` float32 mode probabilities (non-negative, summing to 1);

trainable ones add ``loc``, ``scale`` ``[B, M, T_pred, 2]`` and ``logits`` ``[B, M]``.

Oracles (labels)
    The observation never contains the logged future. A predictor that needs it (the
    ``log-replay`` oracle) sets ``requires_labels = True`` and takes ``labels=`` (the dict of
    :func:`rectify.envs.core.labels`: ``gt_future``, ``gt_mask``, ``sample_index``, batched).
    Drivers (the eval loop, env adapters) call :func:`predict`, which passes the labels exactly
    when the predictor asks for them — in the Gymnasium env they are the ``info`` of the previous
    ``reset`` / ``step``. Every other predictor is called as ``predictor(observation)``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import torch
from rectify.envs.rollout import predict, requires_labels  # the one calling rule, beside the driver

Tensor = torch.Tensor


@runtime_checkable
class Predictor(Protocol):
    """Observation batch -> action (see the module docstring). ``num_modes`` is ``M``."""

    num_modes: int

    def __call__(self, observation: Mapping[str, Tensor]) -> Mapping[str, Tensor]: ...


__all__ = ["Predictor", "predict", "requires_labels"]
