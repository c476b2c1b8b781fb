"""Where the real-data samples lie: ``$RECTIFY_SAMPLE_DATA``, default the development layout's
``../shared/data`` beside the repository (docs/DATA.md). Tests that need a sample skip with a
reason when it is absent (a user's clone)."""

from __future__ import annotations

import os
from pathlib import Path

ENV = "RECTIFY_SAMPLE_DATA"
REPO = Path(__file__).resolve().parents[1]


def sample_data(*parts: str) -> Path:
    """``$RECTIFY_SAMPLE_DATA/<parts>`` (default ``<repo>/../shared/data/<parts>``)."""
    root = os.environ.get(ENV)
    base = Path(root).expanduser() if root else REPO.parent / "shared" / "data"
    return base.joinpath(*parts)


def missing_reason(path: Path) -> str:
    return f"sample data not found at {path} (set {ENV} to the folder holding it; see docs/DATA.md)"
