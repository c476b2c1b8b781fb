"""Trajectory predictors: LMFormer-D (trainable) and, lazily, the protocol and the baselines.

``rectify.policies.LMFormerD(config)`` is the paper's predictor; ``Predictor`` (the protocol) and
the baselines (``ConstantVelocity``, ``LaneFollowing``, ``LogReplay``, ``make_predictor``) live in
``protocol.py`` / ``baselines.py`` and are resolved on first access, so importing this package
never fails because one of those modules is missing or broken.
"""

from __future__ import annotations

import importlib

from rectify.policies.lmformer import (
    DEFAULT,
    LMFORMER,
    PRESETS,
    TINY,
    LMFormerConfig,
    LMFormerD,
    count_parameters,
    preset,
    random_observation,
)

_LAZY = {
    "Predictor": "rectify.policies.protocol",
    "ConstantVelocity": "rectify.policies.baselines",
    "LaneFollowing": "rectify.policies.baselines",
    "LogReplay": "rectify.policies.baselines",
    "make_predictor": "rectify.policies.baselines",
}

__all__ = [
    "DEFAULT", "LMFORMER", "PRESETS", "TINY", "LMFormerConfig", "LMFormerD", "count_parameters",
    "preset", "random_observation", *_LAZY,
]


def __getattr__(name: str):
    if name in _LAZY:
        module = importlib.import_module(_LAZY[name])
        value = getattr(module, name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'rectify.policies' has no attribute {name!r}")
