"""Shared test setup: ``tests/`` on ``sys.path`` (so ``from factories import make_scenario`` works)
and every test starting and ending with the same global RNG state (tests must not leak seeds)."""

from __future__ import annotations

import random
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

_TESTS = str(Path(__file__).resolve().parent)
if _TESTS not in sys.path:
    sys.path.insert(0, _TESTS)


@pytest.fixture(autouse=True)
def _restore_rng_state():
    """Restore the torch / numpy / random global RNG state after each test."""
    torch_state = torch.random.get_rng_state()
    np_state = np.random.get_state()
    py_state = random.getstate()
    yield
    torch.random.set_rng_state(torch_state)
    np.random.set_state(np_state)
    random.setstate(py_state)


# A small prepared synthetic dataset shared by the collector and training tests (written once per session).
@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from factories import write_synthetic_dataset
    from rectify.scenarios.storage import open_dataset

    return open_dataset(write_synthetic_dataset(tmp_path_factory.mktemp("data") / "synthetic", seed=11,
                                                sizes=(24, 8, 8)))
