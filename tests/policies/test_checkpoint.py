"""Checkpoints are atomic and safe to load."""

from __future__ import annotations

import pytest
import torch
from rectify.errors import CheckpointError
from rectify.policies.checkpoint import load_checkpoint, save_checkpoint


def _payload():
    return {"model": {"w": torch.arange(6.0).reshape(2, 3)}, "config": {"hidden": 8, "name": "tiny"}, "step": 7}


def test_round_trip_with_weights_only(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt.pt", _payload())
    got = load_checkpoint(path)
    torch.testing.assert_close(got["model"]["w"], _payload()["model"]["w"])
    assert got["config"] == {"hidden": 8, "name": "tiny"} and got["step"] == 7


def test_truncated_checkpoint_is_a_clear_error(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt.pt", _payload())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(path)


def test_missing_and_foreign_files_are_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    torch.save({"weights": torch.zeros(1)}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a rectify checkpoint"):
        load_checkpoint(tmp_path / "other.pt")


def test_a_pickled_object_is_refused_by_the_safe_loader(tmp_path):
    class Evil:
        def __reduce__(self):
            return (open, (str(tmp_path / "pwned"), "w"))

    torch.save({"model": Evil(), "config": {}}, tmp_path / "evil.pt")
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "evil.pt")
    assert not (tmp_path / "pwned").exists()


def test_failed_write_keeps_the_previous_checkpoint(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt.pt", _payload())
    before = path.read_bytes()

    class Unsaveable:
        def __reduce__(self):
            raise RuntimeError("disk full (simulated)")

    with pytest.raises(RuntimeError, match="simulated"):
        save_checkpoint(path, {"model": Unsaveable(), "config": {}})
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["ckpt.pt"]  # no temporary left behind
