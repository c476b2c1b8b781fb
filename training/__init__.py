"""Training: :class:`Trainer` / :class:`TrainConfig` — the three modes (``ol``, ``cl`` detached,
``cl-diff``) — and :func:`audit`, the gradient-leak measurement of both simulators.

``import rectify.training`` does not import torchrl: the trainer loads the collector engine
(:mod:`rectify.collectors.collector`) when a ``cl`` run with ``cl_engine="collector"`` needs it.
"""

from __future__ import annotations

from rectify.training.audit import audit
from rectify.training.trainer import TrainConfig, Trainer

__all__ = ["TrainConfig", "Trainer", "audit"]
