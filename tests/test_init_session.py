"""A session outside the repository: `fsd up` with no argument finds the simulated session that
ships with fsd (data under ~/fsd-data), and `fsd init` writes a session file to edit that loads,
runs the same services, and is never overwritten by accident."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from fsd_common.cli import main
from fsd_common.config import (
    DEFAULT_SESSION_FILE,
    default_session_file,
    load_config,
    packaged_session,
)
from services.launcher import plan
from tests.test_lifecycle import services_of

ROOT = Path(__file__).resolve().parent.parent
FSD = [sys.executable, "-m", "fsd_common.cli"]


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    """A working directory outside the repository and a home of its own."""
    home = tmp_path / "home"
    home.mkdir()
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.setenv("HOME", str(home))
    monkeypatch.chdir(work)
    return work, home


def test_the_packaged_sessions_are_the_repositorys():
    for name in ("sim", "lab"):
        assert packaged_session(name).read_text() == (ROOT / "deploy" / "sessions" / f"{name}.yaml").read_text()
    lab = load_config(packaged_session("lab"))
    ref = packaged_session("lab").parent / lab.zenoh["router_config"]
    assert ref.is_file(), "what the lab session references ships with it"


def test_without_a_file_outside_the_repository_the_packaged_session_is_used(elsewhere):
    work, home = elsewhere
    assert default_session_file() == str(packaged_session("sim"))
    cfg = load_config(DEFAULT_SESSION_FILE)
    assert cfg.path == str(packaged_session("sim")) and cfg.session == "sim"
    assert cfg.data_dir == home / "fsd-data"  # not next to the installed file, not the working directory
    from services.compensator.config import Settings

    assert Settings.from_config(cfg).artifact == home / "fsd-data" / "sim" / "calibration" / "current.fsdcal"


def test_in_the_repository_the_default_is_unchanged(monkeypatch):
    monkeypatch.chdir(ROOT)
    cfg = load_config(DEFAULT_SESSION_FILE)
    assert cfg.path == DEFAULT_SESSION_FILE and cfg.data_dir == Path("fsd-data")  # ./fsd-data, as before
    assert load_config(ROOT / "deploy" / "sessions" / "sim.yaml").data_dir == Path("fsd-data")


def _ports_free() -> bool:
    cfg = load_config(packaged_session("sim"))
    tcp = [int(cfg.router.rsplit(":", 1)[1])] + [s.http_port for s in cfg.sensors.values()]
    udp = [s.port for s in cfg.sensors.values()] + [int(cfg.robot["address"].rsplit(":", 1)[1])]
    for kind, ports in ((socket.SOCK_STREAM, tcp), (socket.SOCK_DGRAM, udp)):
        for port in ports:
            with socket.socket(socket.AF_INET, kind) as s:
                if kind == socket.SOCK_STREAM:  # as servers do: a port in TIME_WAIT is free to listen on
                    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                try:
                    s.bind(("127.0.0.1", port))
                except OSError:
                    return False
    return True


def test_fsd_up_without_a_file_runs_the_packaged_session_from_anywhere(tmp_path):
    if not _ports_free():
        pytest.skip("the simulated session's fixed ports are in use here (someone runs `fsd up`)")
    home, work, run = tmp_path / "home", tmp_path / "work", tmp_path / "run"
    for d in (home, work, run):
        d.mkdir()
    env = dict(os.environ, HOME=str(home), XDG_RUNTIME_DIR=str(run), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([*FSD, "up", "--status-every", "0"], cwd=work, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    out: list[str] = []
    try:
        deadline = time.monotonic() + 40
        for line in proc.stdout:  # type: ignore[union-attr]
            out.append(line)
            if "all services alive" in line or line.startswith("fsd up: refused") or time.monotonic() > deadline:
                break
        text = "".join(out)
        assert "all services alive" in text, text
        assert f"from {packaged_session('sim')}" in text and f"data under {home / 'fsd-data'}" in text
        assert services_of(str(packaged_session("sim"))), "its services run with the packaged file"
    finally:
        proc.send_signal(signal.SIGTERM)
        rest, _ = proc.communicate(timeout=15)
    assert proc.returncode == 0, "".join(out) + rest
    assert not services_of(str(packaged_session("sim"))), "nothing is left running"
    assert not (work / "fsd-data").exists()


def test_init_writes_a_session_that_loads_and_is_never_overwritten(elsewhere, capsys):
    work, home = elsewhere
    assert main(["init"]) == 0
    written = work / "session.yaml"
    assert "fsd up session.yaml" in capsys.readouterr().out
    cfg = load_config(written)
    assert cfg.session == "sim" and cfg.data_dir == home / "fsd-data"
    text = written.read_text()
    assert text.startswith("# A session file written by `fsd init`")
    assert "# ATI Nano43 on the drill" in text, "the template's comments stay"
    # the same session as the packaged one: the same services and settings, data in the same place
    packaged = load_config(packaged_session("sim"))
    assert [s.label for s in plan(cfg)] == [s.label for s in plan(packaged)]
    assert cfg.data_dir == packaged.data_dir
    assert {**cfg.raw, "data_dir": None} == {**packaged.raw, "data_dir": None}

    written.write_text(text + "# my edit\n")
    assert main(["init"]) == 1
    err = capsys.readouterr().err
    assert "exists" in err and "--force" in err and len(err.strip().splitlines()) == 1
    assert written.read_text().endswith("# my edit\n"), "an existing file is left alone"
    assert main(["init", "--force"]) == 0
    assert not written.read_text().endswith("# my edit\n")
    assert not list(work.glob(".*.tmp"))


def test_init_lab_and_other_paths(elsewhere, capsys):
    work, _ = elsewhere
    assert main(["init", "rigs/lab-2.yaml", "--lab"]) == 0
    cfg = load_config(work / "rigs" / "lab-2.yaml")
    assert cfg.session == "lab" and cfg.robot is not None and cfg.robot["adapter"] == "rosbridge"
    router_config = Path(cfg.zenoh["router_config"])
    assert router_config.is_absolute() and router_config.is_file()  # still names the file lab.yaml meant
    (work / "exp").mkdir()
    assert main(["init", "exp"]) == 0  # a directory: session.yaml in it
    assert load_config(work / "exp" / "session.yaml").session == "sim"
    p = subprocess.run([*FSD, "init", "--help"], capture_output=True, text=True, timeout=60)
    for option in ("--lab", "--force", "path"):
        assert option in p.stdout


def test_the_wheel_takes_the_sessions_and_router_configs_but_no_credentials():
    """What pyproject's package discovery makes of services/launcher/deploy (the symlink to deploy/)."""
    import tomllib

    from setuptools import find_namespace_packages

    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]["find"]
    found = set(find_namespace_packages(str(ROOT), include=find["include"], exclude=find.get("exclude", ())))
    assert {"services.launcher.deploy.sessions", "services.launcher.deploy.router"} <= found
    assert not {p for p in found if "credentials" in p or "systemd" in p}
    assert (ROOT / "services" / "launcher" / "deploy").resolve() == (ROOT / "deploy").resolve()
