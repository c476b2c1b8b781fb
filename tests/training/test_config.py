"""TrainConfig imports no torch (tests/test_architecture.py), yet knows the LMFormer presets: its copy
of their names stays equal."""

from __future__ import annotations

from rectify.policies.lmformer import PRESETS
from rectify.training.config import MODEL_PRESETS


def test_model_presets_match_the_lmformer_presets():
    assert set(MODEL_PRESETS) == set(PRESETS)
