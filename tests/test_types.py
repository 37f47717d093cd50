"""fsd_common and every service type-check clean with mypy (settings: [tool.mypy] in pyproject.toml),
so the README's test command (what .ci/run runs) checks the types too."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_fsd_common_and_services_type_check_clean(tmp_path):
    r = subprocess.run([sys.executable, "-m", "mypy", "--cache-dir", str(tmp_path / "mypy-cache")],
                       cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, f"mypy found problems (run `.venv/bin/mypy` at the repository root):\n{r.stdout}{r.stderr}"
    m = re.search(r"no issues found in (\d+) source files", r.stdout)
    assert m, r.stdout + r.stderr
    ours = sum(1 for d in ("fsd_common", "services") for _ in (ROOT / d).rglob("*.py"))
    assert int(m.group(1)) == ours, f"mypy checked {m.group(1)} files, the packages have {ours}: see [tool.mypy] files"
