"""Checkpoints: atomic writes, ``torch.load(weights_only=True)`` reads.

A checkpoint is a dict of tensors and plain Python values only (config as a dict), so the safe
loader reads it and no pickled code ever runs. Writes go to a temporary file in the same folder
and are renamed into place: an interruption leaves the previous checkpoint intact.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from rectify.errors import CheckpointError
from rectify.io import atomic_write

FORMAT_VERSION = 1


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write ``payload`` (tensors and plain values) to ``path`` atomically."""
    path = Path(path)
    payload = {"format_version": FORMAT_VERSION, **payload}
    with atomic_write(path, "wb") as f:
        torch.save(payload, f)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True``; raise :class:`CheckpointError` if it is unusable."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types on truncated/corrupt/unsafe files
        first_line = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"checkpoint {path} is corrupt or not a rectify checkpoint ({first_line})") from e
    if not isinstance(payload, dict) or "model" not in payload or "config" not in payload:
        raise CheckpointError(f"checkpoint {path} is not a rectify checkpoint (needs 'model' and 'config' entries)")
    if payload.get("format_version", 0) > FORMAT_VERSION:
        raise CheckpointError(f"checkpoint {path} has format v{payload['format_version']}; this rectify reads ≤ v{FORMAT_VERSION}")
    return payload
