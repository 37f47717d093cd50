"""`fsd calibrate push` makes an accepted artifact the session's current calibration (so a restarted
compensator starts with it), keeps every install in history, installs nothing refused or unsent;
`fsd calibrate current` says what is installed, what the live compensator uses and whether they
agree. Real router, real compensator (in-process, restarted), real drill/wrist/robot streams."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from fsd_common.cli import main
from fsd_common.control import call
from fsd_common.keys import Keys
from fsd_common.service import ServiceRuntime
from fsd_common.zsession import open_session
from services import compensator
from services.calibration.push import history_of, install_artifact
from tests.helpers import ServiceThread, wait_until
from tests.test_compensator_service import Feeder, make_art, reading

WATCH_S = 0.05


class Live:
    """The session's router, a feeder of drill/wrist/robot streams and a compensator that can be
    stopped and started again (a restart, as `fsd up` after `fsd calibrate push`)."""

    def __init__(self, cfg: Any, feeder: Feeder) -> None:
        self.cfg = cfg
        self.feeder = feeder
        self.svc: ServiceThread | None = None
        self.session = open_session(cfg)
        # the default of compensator.artifact: what `fsd up` loads at start
        self.current = cfg.session_dir() / "calibration" / "current.fsdcal"

    def start(self) -> Live:
        self.svc = ServiceThread(compensator.run, self.cfg, "compensator").start()
        wait_until(self._answers, timeout=10.0, what="the compensator's control")
        return self

    def stop(self) -> None:
        if self.svc is not None:
            self.svc.stop()
            self.svc = None

    def _answers(self) -> bool:
        try:
            self.status()
        except Exception:
            return False
        return True

    def status(self) -> dict[str, Any]:
        return call(self.session, Keys(self.cfg.session), "compensator", "status", timeout_s=2.0)

    def uses(self) -> str:
        return self.status()["calibration"]


@pytest.fixture
def live(make_session, router):
    cfg = make_session(f"compensator:\n  watch_period_s: {WATCH_S}\n  rezero_samples: 50\n")
    router(cfg)
    rt = ServiceRuntime(cfg, "test-feeder", "feeder").__enter__()
    feeder = Feeder(rt, rate_hz=200.0).start()
    lv = Live(cfg, feeder)
    yield lv
    lv.stop()
    feeder.stop()
    lv.session.close()
    rt.__exit__(None, None, None)


def push(cfg: Any, path: Path, *extra: str) -> int:
    return main(["calibrate", "push", str(path), "--config", cfg.path, *extra])


def saved(tmp_path: Path, art: Any, name: str) -> Path:
    p = tmp_path / name
    p.write_bytes(art.raw)
    return p


def test_a_pushed_artifact_is_current_after_a_restart_and_history_keeps_every_push(live, tmp_path, capsys):
    a, b = make_art(0.3, 0.12), make_art(0.32, 0.11)
    live.start()
    assert live.uses() == ""  # nothing installed yet: the session starts uncalibrated
    assert push(live.cfg, saved(tmp_path, a, "a.fsdcal")) == 0
    out = capsys.readouterr().out
    assert f"compensator now uses {a.id}" in out and "installed" in out and str(live.current) in out
    assert live.current.read_bytes() == a.raw
    assert main(["calibrate", "current", "--config", live.cfg.path, "--timeout", "10"]) == 0
    out = capsys.readouterr().out
    assert f"calibration {a.id}" in out and f"compensator uses {a.id}" in out and "they agree" in out
    assert "tool weight drill: physics" in out

    live.stop()
    live.start()  # what the next `fsd up` does: load the session's current calibration
    assert live.uses() == a.id

    assert push(live.cfg, saved(tmp_path, b, "b.fsdcal")) == 0
    assert live.uses() == b.id and live.current.read_bytes() == b.raw
    assert push(live.cfg, saved(tmp_path, a, "a-again.fsdcal")) == 0  # the same artifact again: a new entry
    hist = history_of(live.current)
    assert [p.read_bytes() for p in hist] == [a.raw, b.raw, a.raw]
    assert len({p.name for p in hist}) == 3 and all(p.name.endswith(f"-{art.id}.fsdcal")
                                                    for p, art in zip(hist, (a, b, a), strict=True))
    live.stop()
    live.start()
    assert live.uses() == a.id
    assert not list(live.current.parent.glob(".*.tmp")), "no temporary file is left behind"


def test_a_refused_artifact_is_not_installed(live, tmp_path, capsys):
    a = make_art(0.3, 0.12)
    far = make_art(0.3, 1.5)  # loads (tip offset < 2 m) but the compensator refuses it (< 1 m)
    live.start()
    assert push(live.cfg, saved(tmp_path, a, "a.fsdcal")) == 0
    before = history_of(live.current)
    capsys.readouterr()

    assert push(live.cfg, saved(tmp_path, far, "far.fsdcal")) == 1
    assert "refused" in capsys.readouterr().err
    truncated = tmp_path / "truncated.fsdcal"
    truncated.write_bytes(a.raw[:-10])
    assert push(live.cfg, truncated, "--no-local-check") == 1  # refused by the compensator itself
    assert "truncated" in capsys.readouterr().err
    assert push(live.cfg, saved(tmp_path, far, "far2.fsdcal"), "--install-only") == 1  # the same checks here
    assert "not installed" in capsys.readouterr().err

    assert live.current.read_bytes() == a.raw and history_of(live.current) == before
    assert live.uses() == a.id


def test_without_the_compensator_push_installs_nothing_unless_install_only(live, tmp_path, capsys):
    a = make_art(0.3, 0.12)
    assert main(["calibrate", "current", "--config", live.cfg.path, "--timeout", "1"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].startswith("installed: nothing at ") and str(live.current) in out[0]
    assert out[1].startswith("live: compensator not reachable (no reply from ")
    assert len(out) == 2

    assert push(live.cfg, saved(tmp_path, a, "a.fsdcal"), "--timeout", "1") == 1
    err = capsys.readouterr().err
    assert "not installed" in err and "--install-only" in err and len(err.strip().splitlines()) == 1
    assert not live.current.exists() and history_of(live.current) == []

    assert push(live.cfg, saved(tmp_path, a, "a.fsdcal"), "--install-only") == 0
    assert "not contacted" in capsys.readouterr().out
    assert live.current.read_bytes() == a.raw and len(history_of(live.current)) == 1
    live.start()
    assert live.uses() == a.id
    assert main(["calibrate", "current", "--config", live.cfg.path, "--timeout", "10"]) == 0
    assert "they agree" in capsys.readouterr().out


def test_replacing_the_file_with_the_artifact_in_use_changes_nothing(live, tmp_path, capsys, monkeypatch):
    """What the compensator's watcher sees after each push: a new file with the artifact it already
    uses. It must keep it as it is: no swap, so the re-zero offset stays and no reload is counted."""
    from services.compensator.reload import Reloader

    loads: list[str] = []
    install = Reloader.install

    def spy(self, data, source, *args, **kwargs):
        loads.append(source)
        return install(self, data, source, *args, **kwargs)

    monkeypatch.setattr(Reloader, "install", spy)
    a = make_art(0.3, 0.12)
    drift = (0.05, -0.04, 0.03, 0.002, -0.001, 0.0005)
    live.feeder.drill = reading(a, (0.0, 0.0, 0.0), drift=drift)
    live.start()
    assert push(live.cfg, saved(tmp_path, a, "a.fsdcal")) == 0
    res = call(live.session, Keys(live.cfg.session), "compensator", "rezero", timeout_s=8.0)
    assert res["offset"] == pytest.approx(drift, abs=1e-9)
    before = live.status()
    watched = sum(s.startswith("file:") for s in loads)
    for n in range(1, 4):
        install_artifact(a.raw, a.id, live.current)  # a new inode each time: the watcher loads it again
        wait_until(lambda n=n: sum(s.startswith("file:") for s in loads) >= watched + n, what="the watcher")
        time.sleep(WATCH_S * 2)
    after = live.status()
    assert after["calibration"] == a.id and after["rezero_stamp"] == before["rezero_stamp"]
    assert after["offset"] == pytest.approx(drift, abs=1e-9)
    assert after["counters"]["reloads"] == before["counters"]["reloads"]
    assert after["counters"]["refused"] == before["counters"]["refused"] == 0


def test_current_without_a_session_file_names_the_compensators_file(live, tmp_path, capsys):
    a = make_art(0.3, 0.12)
    live.start()
    assert push(live.cfg, saved(tmp_path, a, "a.fsdcal")) == 0
    capsys.readouterr()
    assert main(["calibrate", "current", "--connect", live.cfg.router, "--session", live.cfg.session,
                 "--timeout", "10"]) == 0
    out = capsys.readouterr().out
    assert "installed: unknown here" in out and f"compensator uses {a.id}" in out
    # --connect without --config cannot find the session's file: it is pushed, not installed
    b = make_art(0.32, 0.11)
    assert main(["calibrate", "push", str(saved(tmp_path, b, "b.fsdcal")), "--connect", live.cfg.router,
                 "--session", live.cfg.session]) == 0
    assert "not installed" in capsys.readouterr().out
    assert live.current.read_bytes() == a.raw
