"""TrainConfig imports no torch, yet knows the LMFormer presets: its copy of their names stays equal."""

from __future__ import annotations

import subprocess
import sys

from rectify.policies.lmformer import PRESETS
from rectify.training.config import MODEL_PRESETS


def test_model_presets_match_the_lmformer_presets():
    assert set(MODEL_PRESETS) == set(PRESETS)


def test_config_module_imports_no_torch():
    code = "import sys, rectify.training.config; assert 'torch' not in sys.modules, 'torch imported'"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
