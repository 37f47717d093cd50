"""Bad input on the command line gets one line naming the path or key, and exit 2 for a config or
usage error, 1 for a path that cannot be used; never a Python traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from fsd_common.cli import main

ROOT = Path(__file__).resolve().parent.parent
SIM = str(ROOT / "deploy" / "sessions" / "sim.yaml")


def _run(capsys, *argv: str) -> tuple[int, str]:
    rc = main(list(argv))
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    return rc, err.strip()


def test_an_output_path_that_is_a_file_or_cannot_be_made_is_one_line(capsys, tmp_path):
    existing = tmp_path / "session.yaml"
    existing.write_text("x")
    rc, err = _run(capsys, "schemas", "--out", str(existing))
    assert rc == 1 and err == f"fsd: error: {existing}: File exists"
    rc, err = _run(capsys, "trials", "list", "--data-dir", str(existing / "data"))
    assert rc == 1 and err == f"fsd: error: --data-dir {existing / 'data'}: no such directory"


def test_a_corrupt_trial_catalog_is_named_with_what_to_do(capsys, tmp_path):
    (tmp_path / "catalog.sqlite").write_bytes(bytes(range(256)) * 12)
    rc, err = _run(capsys, "trials", "list", "--data-dir", str(tmp_path))
    assert rc == 1 and f"{tmp_path / 'catalog.sqlite'}: not a usable trial catalog" in err
    assert "fsd trials reindex" in err


def test_a_session_file_that_is_not_utf8_exits_2(capsys, tmp_path):
    bad = tmp_path / "latin1.yaml"
    bad.write_bytes(Path(SIM).read_bytes().replace(b"session: sim", b"session: sim\xe9", 1))
    rc, err = _run(capsys, "trials", "list", "--config", str(bad))
    assert rc == 2 and f"{bad}: not UTF-8 text" in err


@pytest.mark.parametrize(("options", "says"), [
    (["--set", "pointz=3"], "unknown option(s) ['pointz']"),
    (["--set", "points=abc"], "invalid literal"),
    (["--speed", "-1"], "speed must be a finite number > 0"),
    (["--speed", "nan"], "speed must be a finite number > 0"),
    (["--set", "points"], "--set: wants key=value"),
])
def test_sim_record_refuses_a_bad_scenario_option_with_exit_2_and_writes_nothing(capsys, tmp_path, options, says):
    out = tmp_path / "o.mcap"
    rc, err = _run(capsys, "sim", "record", "egg-point", "-o", str(out), "--config", SIM, *options)
    assert rc == 2 and says in err, err
    assert not out.exists()


@pytest.mark.parametrize(("options", "says"), [
    (["--session", "a b"], "--session: session name 'a b'"),
    (["--rate", "nan"], "--rate: must be a finite number > 0"),
    (["--rate", "-2"], "--rate: must be a finite number > 0"),
])
def test_replay_refuses_a_bad_session_or_rate_with_exit_2(capsys, tmp_path, options, says):
    from tests.test_recorder_files import make_trial

    src = make_trial(tmp_path / "egg-point-001.mcap", seconds=0.2)
    rc, err = _run(capsys, "replay", str(src), "--config", SIM, *options)
    assert rc == 2 and says in err, err


def test_replay_without_a_router_gives_up_with_a_clear_error(capsys, tmp_path, make_session):
    """A command, not a service: it must not wait for a router for ever (it did)."""
    import time

    from tests.test_recorder_files import make_trial

    src = make_trial(tmp_path / "egg-point-001.mcap", seconds=0.2)
    cfg = make_session()  # a router address on a free port, and no router started there
    t0 = time.monotonic()
    rc, err = _run(capsys, "replay", str(src), "--config", cfg.path)
    assert rc == 1 and "router" in err.lower(), err
    assert time.monotonic() - t0 < 30


@pytest.mark.parametrize("argv", [
    ["calibrate", "hand-force", "--max-samples", "-1", "x.mcap"],
    ["calibrate", "hand-force", "--jobs", "0", "x.mcap"],
    ["calibrate", "tool-weight", "--max-samples", "0", "x.mcap"],
    ["calibrate", "tool-weight", "--tip-offset", "nan", "x.mcap"],
    ["calibrate", "tool-weight", "--pose-latency", "-1", "x.mcap"],
])
def test_a_calibration_flag_out_of_range_is_a_usage_error_before_any_fit(capsys, argv):
    """These were taken and failed after the fit (a manifest that is not JSON) or inside numpy."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2 and f"argument {argv[2]}: must be a number from" in err, err


def test_a_refused_artifact_is_named(capsys, tmp_path):
    from tests.test_recorder_files import make_trial

    src = make_trial(tmp_path / "egg-point-001.mcap", seconds=0.2)
    bad = tmp_path / "cut.fsdcal"
    bad.write_bytes(b"FSDCAL\x00" + bytes(40))
    rc, err = _run(capsys, "analyze", str(src), "--calibration", str(bad), "--out", str(tmp_path / "report"))
    assert rc == 1 and err.startswith(f"fsd: error: {bad}: "), err


@pytest.mark.parametrize(("argv", "says"), [
    (["trials", "list", "--status", "complet"], "invalid choice: 'complet'"),
    (["--log-level", "LOUD", "trials", "list"], "invalid choice: 'LOUD'"),
])
def test_a_value_not_among_the_choices_is_a_usage_error(capsys, argv, says):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2 and says in capsys.readouterr().err


def test_since_that_is_not_a_date_exits_2(capsys, tmp_path):
    rc, err = _run(capsys, "trials", "list", "--data-dir", str(tmp_path), "--since", "yesterday")
    assert rc == 2 and "--since" in err and "2026-12-13" in err


def test_run_netft_bridge_without_a_name_says_to_give_one():
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "fsd_common.cli", "run", "netft-bridge", "--config", SIM],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--name drill" in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_a_closed_pipe_ends_a_command_quietly(tmp_path):
    """`fsd trial status | head -1`: the reader closes early; fsd says nothing and exits 0 (it
    printed `fsd: error: Broken pipe`)."""
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "services.main", "schemas", "--out", str(tmp_path)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert proc.stdout is not None
    proc.stdout.close()  # the reader is gone before the first line
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert b"Broken pipe" not in err and b"Traceback" not in err, err


def test_a_data_dir_that_does_not_exist_is_named_not_made(capsys, tmp_path):
    """A mistyped --data-dir was created and answered "no trials"."""
    typo = tmp_path / "fsd-dtaa"
    assert main(["trials", "list", "--data-dir", str(typo)]) == 1
    assert f"--data-dir {typo}: no such directory" in capsys.readouterr().err
    assert not typo.exists()


def test_an_empty_catalog_is_named(capsys, tmp_path):
    """`fsd trials list` outside the repository said "no trials" without saying whose."""
    data = tmp_path / "data"
    data.mkdir()
    assert main(["trials", "list", "--data-dir", str(data)]) == 0
    assert capsys.readouterr().out.strip() == f"no trials in the catalog at {data}"
