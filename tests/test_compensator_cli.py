"""`fsd calibrate push ARTIFACT` and `fsd rezero` against a running compensator (exit status and output)."""

from __future__ import annotations

import pytest

from fsd_common.cli import build_parser, main
from tests.helpers import wait_until
from tests.test_compensator_service import make_art, reading, rig  # noqa: F401  (rig is a fixture)


def test_push_swaps_and_refusals_exit_nonzero(rig, tmp_path, capsys):  # noqa: F811
    a, b = make_art(0.3, 0.12), make_art(0.32, 0.11)
    r = rig(artifact=a)
    r.feeder.drill = reading(a, (0.0, 0.0, 0.2))
    good = tmp_path / "b.fsdcal"
    good.write_bytes(b.raw)
    assert main(["calibrate", "push", str(good), "--config", r.cfg.path]) == 0
    assert b.id in capsys.readouterr().out
    wait_until(lambda: r.tips()[-1].calibration == b.id, what="pushed artifact in use")
    bad = tmp_path / "bad.fsdcal"
    bad.write_bytes(b.raw[:-10])
    assert main(["calibrate", "push", str(bad), "--config", r.cfg.path]) == 1
    assert "truncated" in capsys.readouterr().err  # refused here, before sending
    assert main(["calibrate", "push", str(bad), "--no-local-check", "--config", r.cfg.path]) == 1
    err = capsys.readouterr().err
    assert "refused" in err and "truncated" in err  # refused by the compensator, with its reason
    assert main(["calibrate", "push", str(tmp_path / "missing.fsdcal"), "--config", r.cfg.path]) == 1
    r.wait_tips(20)
    assert r.tips()[-1].calibration == b.id


def test_rezero_command(rig, capsys):  # noqa: F811
    a = make_art(0.3, 0.12)
    r = rig(artifact=a)
    r.feeder.drill = reading(a, (0.0, 0.0, 0.0), drift=(0.01, 0.0, 0.02, 0.0, 0.0, 0.0))
    assert main(["rezero", "--samples", "20", "--config", r.cfg.path]) == 0
    assert '"samples": 20' in capsys.readouterr().out
    r.wait_tips(10)
    assert r.tips()[-1].magnitude == pytest.approx(0.0, abs=1e-9)


def test_rezero_without_a_compensator_exits_1(make_session, router, capsys):
    cfg = make_session()
    router(cfg)
    assert main(["rezero", "--timeout", "1", "--config", cfg.path]) == 1
    assert "no reply" in capsys.readouterr().err


def test_push_is_offered_under_calibrate():
    p = build_parser()
    args = p.parse_args(["calibrate", "push", "x.fsdcal", "--connect", "tcp/127.0.0.1:1", "--session", "s"])
    assert args.artifact == "x.fsdcal" and args.func.__name__ == "cmd_push"
