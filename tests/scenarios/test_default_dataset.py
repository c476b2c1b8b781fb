"""The default synthetic dataset says, in one stderr line, that it is being built and where."""

from __future__ import annotations

import pytest
from rectify import scenarios


def test_first_build_prints_one_line_then_nothing(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("RECTIFY_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr(scenarios, "SYNTHETIC_DEFAULT_SPLITS", {"train": 3, "val": 2, "test": 2})
    path = scenarios.synthetic_default_dataset(progress=False)
    assert path.parent == tmp_path / "cache"
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "default synthetic dataset" in err[0] and str(path) in err[0], err
    assert "RECTIFY_CACHE" in err[0]
    assert scenarios.synthetic_default_dataset(progress=False) == path
    assert capsys.readouterr().err == ""
    assert len(scenarios.load_scenarios("synthetic", "val")) == 2


@pytest.mark.parametrize("name", ["train", "val", "test"])
def test_the_documented_sizes(name):
    assert scenarios.SYNTHETIC_DEFAULT_SPLITS[name] == {"train": 512, "val": 128, "test": 128}[name]
