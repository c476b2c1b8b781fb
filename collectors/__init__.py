"""Closed-loop sample collection and training.

- :class:`Trainer` / :class:`TrainConfig` — the three training modes (``ol``, ``cl``, ``cl-diff``);
- :class:`ClosedLoopCollector` / :class:`CollectorConfig` — torchrl ``Collector`` → replay buffer
  of detached closed-loop samples (imports torchrl, so it is loaded on first access);
- :func:`unroll` — the in-graph rollout; :func:`audit` — the gradient-leak measurement.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "Trainer": "rectify.collectors.trainer",
    "TrainConfig": "rectify.collectors.trainer",
    "ClosedLoopCollector": "rectify.collectors.collector",
    "CollectorConfig": "rectify.collectors.collector",
    "make_replay_buffer": "rectify.collectors.collector",
    "unroll": "rectify.collectors.rollout",
    "audit": "rectify.collectors.audit",
    "save_checkpoint": "rectify.collectors.checkpoint",
    "load_checkpoint": "rectify.collectors.checkpoint",
}
__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rectify.collectors' has no attribute {name!r}")
