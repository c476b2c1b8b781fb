"""Training: :class:`Trainer` / :class:`TrainConfig` — the three modes (``ol``, ``cl`` detached,
``cl-diff``) — and :func:`audit`, the gradient-leak measurement of both simulators.

The trainer's parts, one job each: :mod:`~rectify.training.run_folder` (what ``--out`` holds,
``--resume``/``--overwrite``, checkpoints in), :mod:`~rectify.training.loggers` (``metrics.csv``
and torchrl's loggers), :mod:`~rectify.training.validation`, :mod:`~rectify.training.distributed`
(torchrun ranks and DDP); :mod:`~rectify.training.trainer` holds the loop.

Loaded on first access (PEP 562): ``import rectify.training.config`` (the torch-free
:class:`TrainConfig` that ``rectify train --help`` is built from) must not import torch, and
``import rectify.training`` does not import torchrl: the trainer loads the collector engine
(:mod:`rectify.collectors.collector`) when a ``cl`` run with ``cl_engine="collector"`` needs it.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "Trainer": "rectify.training.trainer",
    "TrainConfig": "rectify.training.config",
    "audit": "rectify.training.audit",
}
__all__ = ["TrainConfig", "Trainer", "audit"]


def __getattr__(name: str):
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rectify.training' has no attribute {name!r}")
