"""rectify.io: the one atomic-write helper (files and folders)."""

from __future__ import annotations

import json

import pytest
from rectify.io import atomic_dir, atomic_write, atomic_write_json, atomic_write_text


def test_atomic_write_replaces_on_success_and_keeps_the_old_file_on_error(tmp_path):
    path = tmp_path / "sub" / "metrics.json"
    atomic_write_json(path, {"a": 1}, indent=1)
    assert json.loads(path.read_text()) == {"a": 1} and path.read_text().endswith("\n")
    with pytest.raises(RuntimeError), atomic_write(path) as f:
        f.write("half a file")
        raise RuntimeError("interrupted")
    assert json.loads(path.read_text()) == {"a": 1}
    assert sorted(p.name for p in path.parent.iterdir()) == ["metrics.json"]  # no temporary left
    with atomic_write(path, "wb") as f:
        f.write(b"\x00\x01")
    assert path.read_bytes() == b"\x00\x01"
    assert atomic_write_text(tmp_path / "t.md", "x\n").read_text() == "x\n"
    with pytest.raises(ValueError, match="mode"), atomic_write(path, "a"):
        pass


def test_atomic_dir_swaps_a_filled_folder_into_place(tmp_path):
    out = tmp_path / "ds"
    with atomic_dir(out) as tmp:
        assert tmp.parent == tmp_path and tmp.name.startswith("ds.tmp-") and not out.exists()
        (tmp / "a.txt").write_text("1")
    assert (out / "a.txt").read_text() == "1"
    with atomic_dir(out) as tmp:  # an existing folder is replaced
        (tmp / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]
    with pytest.raises(KeyboardInterrupt), atomic_dir(out) as tmp:
        (tmp / "c.txt").write_text("3")
        raise KeyboardInterrupt
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]  # nothing left behind
