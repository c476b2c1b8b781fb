"""A small prepared synthetic dataset shared by the training tests (written once per session)."""

from __future__ import annotations

import pytest


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    from rectify.envs.sources.storage import PreparedSplits, open_dataset, write_dataset
    from rectify.envs.sources.synthetic import SyntheticConfig, generate_scenario

    cfg = SyntheticConfig(seed=11)
    splits = {"train": range(0, 24), "val": range(24, 32), "test": range(32, 40)}
    prepared = PreparedSplits(source="synthetic",
                              splits={k: (generate_scenario(cfg, i) for i in r) for k, r in splits.items()},
                              eval_split="test", config={"seed": 11})
    path = write_dataset(tmp_path_factory.mktemp("data") / "synthetic", prepared, progress=False)
    return open_dataset(path)
