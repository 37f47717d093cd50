"""Issue 29 item 8: a command imports only the heavy libraries it needs (the start time itself is
measured by benchmarks/cli_start.py, not here: timing tests fail on a loaded machine).

Each command runs in a fresh interpreter, which then reports which of the heavy libraries were
imported. pandas, scipy, pyarrow, sklearn and matplotlib cost 0.3-0.8 s each to import on the lab
PC's two cores; none of them may load for `fsd --help`, `fsd trial start`, `fsd info`, and an
export loads only its own writer."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
HEAVY = ("pandas", "scipy", "pyarrow", "sklearn", "matplotlib")
RUN = (
    "import json, sys\n"
    "from services.main import main\n"
    "try:\n"
    "    rc = main(sys.argv[1:])\n"
    "except SystemExit as exc:\n"
    "    rc = exc.code\n"
    f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)), file=sys.stderr)\n"
)


def heavy_imports(*argv: str) -> list[str]:
    r = subprocess.run([sys.executable, "-c", RUN, *argv], capture_output=True, text=True, cwd=ROOT, timeout=120)
    return json.loads(r.stderr.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def trial(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.test_analysis_trials import write_trial

    return write_trial(tmp_path_factory.mktemp("cli") / "egg-point-001.mcap", events=2)


def test_help_trial_start_and_info_load_none_of_the_heavy_libraries(trial: Path) -> None:
    assert heavy_imports("--help") == []
    assert heavy_imports("trial", "start", "--help") == []
    # a start that is refused before it connects still went through the whole command's imports
    assert heavy_imports("trial", "start", "Not A Label") == []
    assert heavy_imports("info", str(trial)) == []
    assert heavy_imports("info", str(trial), "--json") == []


@pytest.mark.parametrize(("fmt", "needs"), [("parquet", ["pyarrow"]), ("mat", ["scipy"]), ("csv", ["pandas"])])
def test_an_export_loads_only_its_own_writer(trial: Path, tmp_path: Path, fmt: str, needs: list[str]) -> None:
    got = heavy_imports("export", str(trial), "--format", fmt, "--out", str(tmp_path / fmt))
    assert list((tmp_path / fmt).iterdir()), "nothing exported"
    # pandas itself imports pyarrow when it is installed: csv may bring both
    assert [m for m in got if m not in ("pyarrow" if fmt == "csv" else ())] == needs, got
