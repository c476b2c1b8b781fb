"""Atomic writes: the one tmp-file-then-rename rule of the package.

Every file or folder rectify writes for later reading (checkpoints, prepared datasets, metrics,
reports, run fingerprints) is first written to a sibling temporary path and then renamed into
place (``os.replace``, atomic on POSIX within one file system). An interruption leaves the
previous version intact and at most a ``.<name>.<random>.tmp`` file or ``<name>.tmp-<random>``
folder behind, which nothing reads.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


def _sibling(path: Path, kind: str) -> Path:
    token = uuid.uuid4().hex[:10]
    return path.with_name(f".{path.name}.{token}.tmp" if kind == "file" else f"{path.name}.tmp-{token}")


@contextmanager
def atomic_write(path: str | Path, mode: str = "w", *, encoding: str | None = None,
                 newline: str | None = None, fsync: bool = True) -> Iterator[IO]:
    """Open a temporary sibling of ``path`` for writing; on success flush (and ``fsync``) it and
    rename it onto ``path``; on an error remove it and leave ``path`` as it was.

    ``mode`` is ``"w"`` (text, UTF-8 by default) or ``"wb"``. The parent folder is created.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_write mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(path, "file")
    binary = mode == "wb"
    f = open(tmp, "xb" if binary else "x", encoding=None if binary else (encoding or "utf-8"),  # noqa: SIM115
             newline=None if binary else newline)
    try:
        with f:
            yield f
            f.flush()
            if fsync:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str, **kwargs) -> Path:
    """Write ``text`` to ``path`` atomically (:func:`atomic_write`)."""
    with atomic_write(path, "w", **kwargs) as f:
        f.write(text)
    return Path(path)


def atomic_write_json(path: str | Path, obj: Any, **dumps_kwargs) -> Path:
    """Write ``json.dumps(obj, **dumps_kwargs)`` plus a newline to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, **dumps_kwargs) + "\n")


@contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """A fresh temporary sibling folder of ``path`` to fill; on success it replaces ``path`` (an
    existing ``path`` is moved aside first and deleted after the swap, or put back if the swap
    fails); on an error the temporary folder is deleted and ``path`` is left as it was.

    The caller decides whether an existing ``path`` may be replaced (check before and, for
    concurrent writers, again at the end of the ``with`` block).
    """
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = _sibling(out, "dir")
    tmp.mkdir()
    try:
        yield tmp
        if not out.exists():
            os.replace(tmp, out)
            return
        old = out.with_name(f"{out.name}.old-{uuid.uuid4().hex[:10]}")
        os.replace(out, old)
        try:
            os.replace(tmp, out)
        except BaseException:
            os.replace(old, out)
            raise
        shutil.rmtree(old, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


__all__ = ["atomic_dir", "atomic_write", "atomic_write_json", "atomic_write_text"]
