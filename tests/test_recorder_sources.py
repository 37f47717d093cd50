"""The recorder attaches the calibration artifact whose path `compensator/status` names. That path
comes off the network: only a regular `history/<id>.fsdcal` file is read; a FIFO, a device, a
symlink or any other file named there is not (it would stall the recorder's main loop, flood its
memory, or copy that file into every trial)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import pytest

from fsd_common.calibration.artifact import MAX_BYTES
from services.compensator.messages import CompensatorStatus
from services.recorder.sources import CalibrationInForce


def _status(calibration: str, path: str) -> bytes:
    return CompensatorStatus(stamp=time.time_ns(), name="compensator", state="ok", calibration=calibration,
                             source="push", loaded_at=1, artifact_path=path, watch_path="", info={},
                             offset=(0.0,) * 6, rezero_stamp=0, rezero_pose=(0.0, 0.0), last_refusal="",
                             refused_at=0, send_tip=False, scheduling="other", counters={}, latency={}, motion_model={}, in_domain=1.0).encode()


def _attached(calibration: str, path: Path | str) -> tuple[str, bytes] | None:
    c = CalibrationInForce(CompensatorStatus)
    c.note(_status(calibration, str(path)))
    t0 = time.monotonic()
    got = c.artifact()
    assert time.monotonic() - t0 < 2.0, "reading the artifact must never block"
    return got


@pytest.fixture
def history(tmp_path: Path) -> Path:
    d = tmp_path / "history"
    d.mkdir()
    return d


def test_the_compensators_history_file_is_attached(history):
    (history / "cal-1.fsdcal").write_bytes(b"FSDCAL\x00 bytes")
    assert _attached("cal-1", history / "cal-1.fsdcal") == ("calibration/cal-1.fsdcal", b"FSDCAL\x00 bytes")


def test_a_file_not_named_for_the_calibration_in_force_is_not_read(tmp_path, history):
    secret = tmp_path / "id_rsa"
    secret.write_bytes(b"-----BEGIN PRIVATE KEY-----")
    assert _attached("cal-1", secret) is None
    (history / "cal-2.fsdcal").write_bytes(b"another artifact")
    assert _attached("cal-1", history / "cal-2.fsdcal") is None  # not the one in force
    (tmp_path / "cal-1.fsdcal").write_bytes(b"outside history/")
    assert _attached("cal-1", tmp_path / "cal-1.fsdcal") is None
    assert _attached("", history / ".fsdcal") is None


def test_a_fifo_a_device_a_symlink_or_a_directory_named_there_is_not_read(tmp_path, history):
    os.mkfifo(history / "cal-f.fsdcal")  # no writer: a blocking open would wait forever
    assert _attached("cal-f", history / "cal-f.fsdcal") is None
    dev = history / "cal-z.fsdcal"
    dev.symlink_to("/dev/zero")  # endless bytes
    assert _attached("cal-z", dev) is None
    target = tmp_path / "secret"
    target.write_bytes(b"not an artifact")
    (history / "cal-s.fsdcal").symlink_to(target)
    assert _attached("cal-s", history / "cal-s.fsdcal") is None
    (history / "cal-d.fsdcal").mkdir()
    assert _attached("cal-d", history / "cal-d.fsdcal") is None
    assert _attached("cal-x", history / "cal-x.fsdcal") is None  # missing


def test_a_file_larger_than_the_loader_takes_is_not_read(history):
    big = history / "cal-big.fsdcal"
    with big.open("wb") as f:
        f.truncate(MAX_BYTES + 1)  # sparse: no disk used
    assert _attached("cal-big", big) is None
