"""fsd_common type-checks clean with mypy (settings: [tool.mypy] in pyproject.toml), so the README's
test command (what .ci/run runs) checks the types too."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_fsd_common_type_checks_clean(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / "mypy-cache")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"mypy found problems (run `.venv/bin/mypy` at the repository root):\n{r.stdout}{r.stderr}"
    assert re.search(r"no issues found in [1-9]\d* source files", r.stdout), r.stdout + r.stderr
