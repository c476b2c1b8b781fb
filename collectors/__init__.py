"""Closed-loop sample collection.

- :class:`ClosedLoopCollector` / :class:`CollectorConfig` — torchrl ``Collector`` → replay buffer
  of detached closed-loop samples (imports torchrl, so it is loaded on first access);
- :func:`unroll` — the in-graph rollout of the three training modes.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "ClosedLoopCollector": "rectify.collectors.collector",
    "CollectorConfig": "rectify.collectors.collector",
    "make_replay_buffer": "rectify.collectors.collector",
    "unroll": "rectify.collectors.rollout",
}
__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rectify.collectors' has no attribute {name!r}")
