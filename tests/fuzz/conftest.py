"""A tiny prepared synthetic dataset for the CLI fuzz tests (as tests/cli/conftest.py)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_dataset_path(tmp_path_factory):
    from rectify.scenarios.sources.synthetic import SyntheticConfig, generate_scenario
    from rectify.scenarios.storage import PreparedSplits, write_dataset

    cfg = SyntheticConfig(seed=5)
    splits = {"train": range(0, 4), "val": range(4, 6), "test": range(6, 8)}
    prepared = PreparedSplits(source="synthetic", eval_split="test", config={"seed": 5},
                              splits={k: (generate_scenario(cfg, i) for i in r) for k, r in splits.items()})
    return write_dataset(tmp_path_factory.mktemp("fuzz-data") / "synthetic", prepared, progress=False)
