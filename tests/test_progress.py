"""Issue 29 item 6: long steps say what they do (fsd_common.progress, on stderr), and Ctrl-C in a
long command stops at once and says what it left."""

from __future__ import annotations

import io
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fsd_common.progress import Progress

SESSION = Path(__file__).resolve().parent.parent / "deploy" / "sessions" / "sim.yaml"
FSD = [sys.executable, "-m", "fsd_common.cli"]


def test_a_log_gets_a_line_every_few_seconds_and_the_end():
    buf = io.StringIO()
    with Progress("fitting", total=40, stream=buf, every_s=0.2) as p:
        for i in range(40):
            time.sleep(0.02)
            p.step(f"model {i}")
    lines = buf.getvalue().splitlines()
    assert lines[0] == "fsd: fitting: 0/40 (0.0 s)"
    assert lines[-1].startswith("fsd: fitting: 40/40 model 39 (") and lines[-1].endswith(" done")
    assert 3 <= len(lines) <= 8, lines  # ~0.8 s at one line per 0.2 s, not one per step
    assert "\r" not in buf.getvalue()


def test_a_terminal_line_is_redrawn_in_place_and_notes_go_above_it():
    buf = io.StringIO()
    with Progress("fitting", stream=buf, tty=True) as p:
        p.note("[hand-force 1/6] linear")
        p.update(3)
    text = buf.getvalue()
    assert text.startswith("\rfsd: fitting: (0.0 s)")
    assert "[hand-force 1/6] linear\n" in text
    assert text.endswith(" done\n") and text.count("\n") == 2  # the note and the final line


def test_a_step_that_stays_quick_shows_nothing_and_a_silent_long_one_is_still_seen():
    quick = io.StringIO()
    with Progress("exporting", stream=quick, delay_s=1.0) as p:
        p.step("a table")
    assert quick.getvalue() == ""
    slow = io.StringIO()
    with Progress("one long fit()", stream=slow, every_s=0.3, heartbeat=True):
        time.sleep(1.0)  # no update at all: the heartbeat shows the time going on
    assert len(slow.getvalue().splitlines()) >= 3, slow.getvalue()


def test_an_interrupted_step_says_so_and_fsd_progress_0_silences_it(monkeypatch):
    buf = io.StringIO()
    with pytest.raises(KeyboardInterrupt), Progress("analysing", total=3, stream=buf) as p:
        p.step("a.mcap")
        raise KeyboardInterrupt
    assert buf.getvalue().splitlines()[-1].endswith(" interrupted")
    monkeypatch.setenv("FSD_PROGRESS", "0")
    quiet = io.StringIO()
    with Progress("analysing", stream=quiet) as p:
        p.step("x")
        p.note("y")
    assert quiet.getvalue() == ""


@pytest.fixture(scope="module")
def sweeps(tmp_path_factory: pytest.TempPathFactory) -> list[str]:
    d = tmp_path_factory.mktemp("sweeps")
    tw = []
    for seed in (1, 2):
        p = d / f"tw{seed}.mcap"
        subprocess.run([*FSD, "sim", "record", "tool-weight-sweep", "-o", str(p), "--seed", str(seed), "-c",
                        str(SESSION), "--set", "grid=4"], check=True, capture_output=True, timeout=120)
        tw.append(str(p))
    return tw


def test_a_calibration_fit_shows_its_progress_on_stderr(sweeps, tmp_path):
    tw = sweeps
    r = subprocess.run([*FSD, "calibrate", "tool-weight", *tw, "-o", str(tmp_path / "tw.fsdcal"), "--degrees",
                        "2-3", "--no-figures"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    err = r.stderr.splitlines()
    assert err[0].startswith("fsd: fitting the tool-weight models: ("), err
    assert any(line.startswith("read tw1.mcap") or "read " in line for line in err), err
    assert err[-1].startswith("fsd: fitting the tool-weight models: ") and err[-1].endswith(" done"), err
    assert "fsd: fitting" not in r.stdout  # results stay clean on stdout


def test_ctrl_c_of_a_fit_stops_at_once_and_says_no_artifact_was_written(sweeps, tmp_path):
    out = tmp_path / "tw.fsdcal"
    p = subprocess.Popen([*FSD, "calibrate", "tool-weight", *sweeps, "-o", str(out)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    assert p.stderr.readline().startswith("fsd: fitting the tool-weight models: (")  # type: ignore[union-attr]
    time.sleep(0.5)  # inside the fits (degrees 1..8 of both sensors: seconds)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=20)
    assert p.returncode == 130, err
    assert time.monotonic() - t0 < 2.0
    assert err.splitlines()[-1] == "fsd calibrate: interrupted while fitting the tool-weight models: no artifact written"
    assert not out.exists()


def test_ctrl_c_of_fsd_analyze_stops_at_once_and_leaves_the_report_it_names(tmp_path):
    from tests.test_analysis_trials import write_trial

    paths = [str(write_trial(tmp_path / "t" / f"egg-point-{i:03d}.mcap", seed=i, events=6)) for i in range(1, 25)]
    out = tmp_path / "report"
    p = subprocess.Popen([*FSD, "analyze", *paths, "--out", str(out), "--no-catalog"], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    first = p.stderr.readline()  # type: ignore[union-attr]  # a second in: an analysis quicker says nothing
    assert re.match(r"fsd: analysing: \d+/24 egg-point-0\d\d\.mcap \(\d+\.\d s\)$", first), first
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=20)
    took = time.monotonic() - t0
    assert p.returncode == 130, err
    assert took < 2.0, took
    said = [line for line in err.splitlines() if line.startswith("fsd analyze: interrupted")]
    assert said and f"wrote {out / 'report.md'}, {out / 'results.json'}" in said[0], err
    report = (out / "report.md").read_text()
    assert "**interrupted after " in report and " of 24 trial(s)" in report
    import json

    results = json.loads((out / "results.json").read_text())
    assert results["note"].startswith("interrupted after") and len(results["trials"]) < 24
    assert not list(out.glob("*.tmp"))


def test_an_interrupted_export_names_the_whole_files_it_left(tmp_path, monkeypatch):
    import services.recorder.export as export
    from fsd_common.trialfile import read_trial
    from tests.test_analysis_trials import write_trial

    trial = read_trial(write_trial(tmp_path / "egg-point-001.mcap", events=2))
    calls = []
    real = export._write_parquet

    def flaky(frame, path, docs, about):  # type: ignore[no-untyped-def]
        calls.append(path)
        if len(calls) == 2:
            real(frame, path, docs, about)  # half a file, then Ctrl-C
            raise KeyboardInterrupt
        real(frame, path, docs, about)

    monkeypatch.setattr(export, "_write_parquet", flaky)
    with pytest.raises(export.ExportInterrupted) as info:
        export.export_trial(trial, "parquet", tmp_path / "out", progress=False)
    assert info.value.written == [tmp_path / "out" / calls[0].name.removeprefix(".").removesuffix(".tmp")]
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [info.value.written[0].name]
