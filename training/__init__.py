"""Training: :class:`Trainer` / :class:`TrainConfig` — the three modes (``ol``, ``cl`` detached,
``cl-diff``) — and :func:`audit`, the gradient-leak measurement of both simulators.

Loaded lazily: the collector engine imports torchrl, which ``import rectify.training`` must not.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "Trainer": "rectify.training.trainer",
    "TrainConfig": "rectify.training.trainer",
    "audit": "rectify.training.audit",
}
__all__ = list(_LAZY)


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rectify.training' has no attribute {name!r}")
