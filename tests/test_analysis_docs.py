"""docs/python.md: its worked example runs, block after block, next to a real trial file."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.test_analysis_trials import write_trial

DOC = Path(__file__).resolve().parents[1] / "docs" / "python.md"


def test_python_doc_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                 capsys: pytest.CaptureFixture[str]) -> None:
    blocks = re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)
    assert len(blocks) >= 3
    write_trial(tmp_path / "egg-point-001.mcap", events=4)
    monkeypatch.chdir(tmp_path)
    ns: dict[str, object] = {"__name__": "docs_python_md"}
    for i, code in enumerate(blocks):
        exec(compile(code, f"docs/python.md block {i + 1}", "exec"), ns)  # noqa: S102 - our own doc
    out = capsys.readouterr().out
    assert "egg-point" in out
    assert "contact samples, RMSE" in out
    assert re.search(r"4 events; RMSE \d+\.\d mN", out)
