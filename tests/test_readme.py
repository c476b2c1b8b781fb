"""The README's Python snippets run as written (so the documentation cannot rot)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

README = Path(__file__).resolve().parents[1] / "README.md"
SNIPPETS = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)


def test_readme_has_python_snippets():
    assert len(SNIPPETS) >= 2


@pytest.mark.parametrize("index", range(len(SNIPPETS)))
def test_readme_snippet_runs(index, capsys, monkeypatch):
    snippet = SNIPPETS[index]
    if "results/quick/" in snippet:  # reads `make demo`'s outputs (the drift analysis of its models)
        if not (README.parent / "results" / "quick" / "runs").is_dir():
            pytest.skip("needs the outputs of `make demo` (results/quick)")
        monkeypatch.chdir(README.parent)
    namespace: dict = {"__name__": "readme"}
    exec(compile(snippet, f"README.md snippet {index}", "exec"), namespace)
    if "metrics" in namespace:  # the own-predictor snippet: real metrics for every requested H_step
        m = namespace["metrics"]
        assert set(m) == {"6.0", "2.0", "0.5"} and m["0.5"]["num_scenarios"] == 32
        assert 0.0 <= m["0.5"]["collision_pct"] <= 100.0 and m["6.0"]["minADE_5"] > 0.0
