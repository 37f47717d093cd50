"""Session config: bad files name file, key and problem, and the CLI exits 2."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from fsd_common.config import Section, load_config, parse_config, redacted_text
from fsd_common.errors import ConfigError

ROOT = Path(__file__).resolve().parent.parent
MINIMAL = "session: s1\nzenoh:\n  router: tcp/127.0.0.1:7447\n"


def test_minimal_config_gets_defaults():
    cfg = parse_config(MINIMAL + "sensors:\n  drill:\n    address: 10.0.0.5:49152\n")
    d = cfg.sensors["drill"]
    assert (d.host, d.port, d.http_port, d.rate_hz, d.frame) == ("10.0.0.5", 49152, 80, 100.0, "drill")
    assert cfg.robot is None and cfg.section("recorder") is None
    assert str(cfg.data_dir) == "fsd-data"


@pytest.mark.parametrize("path", sorted((ROOT / "deploy" / "sessions").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_sessions_load(path):
    cfg = load_config(path)
    assert cfg.session and cfg.router


@pytest.mark.parametrize(
    ("text", "key", "reason"),
    [
        ("zenoh:\n  router: tcp/127.0.0.1:7447\n", "session", "required"),
        ("session: s\n", "zenoh", "required"),
        ("session: s\nzenoh: {}\n", "zenoh.router", "required"),
        ("session: 's/x'\nzenoh:\n  router: tcp/127.0.0.1:7447\n", "session", "must match"),
        (MINIMAL + "zenoh_typo: 1\n", "zenoh_typo", "unknown key"),
        ("session: s\nzenoh:\n  router: 127.0.0.1:7447\n", "zenoh.router", "endpoint"),
        (MINIMAL + "sensors:\n  drill: {}\n", "sensors.drill.address", "required"),
        (MINIMAL + "sensors:\n  drill:\n    address: nohost\n", "sensors.drill.address", "host:port"),
        (MINIMAL + "sensors:\n  drill:\n    address: h:1\n    rate_hz: fast\n", "sensors.drill.rate_hz", "expected a number"),
        (MINIMAL + "sensors:\n  drill:\n    address: h:1\n    rate_hz: -3\n", "sensors.drill.rate_hz", "between 1 and 7000"),
        (MINIMAL + "sensors:\n  drill:\n    address: h:1\n    counts_per_force: 5\n", "sensors.drill", "both"),
        (MINIMAL + "robot:\n  adapter: can\n", "robot.adapter", "one of"),
        (MINIMAL + "sensors:\n  1:\n    address: h:1\n", "sensors.1", "must be text"),
        (MINIMAL + "sensors:\n  drill:\n    address: h:1\nrig:\n  tip_offset_m: 0.12\n"
         "  drill_in_wrist_xyz_m: [0, 0, 0.05]\n  drill_in_wrist_rpy_deg: [0, 0, 0]\n  serials: {dril: FT1}\n",
         "rig.serials.dril", "no sensor 'dril'"),
        (MINIMAL + "robot:\n  adapter: udp\n", "robot.address", "required"),
        ("session: [\n", "line", "YAML"),
        (MINIMAL + "sensors:\n  drill:\n    address: h:1\n    rate_hz: 1" + "0" * 400 + "\n", "sensors.drill.rate_hz",
         "finite"),
        (MINIMAL + "sensors:\n  drill:\n    address: h:1\n    http_port: 1" + "0" * 5000 + "\n", "", "not a session file"),
        (MINIMAL + "notes: " + "[" * 5000 + "\n", "", "not a session file"),
        (MINIMAL + "simulator:\n  scenarios:\n    egg-point: {pointz: 3}\n", "simulator.scenarios.egg-point.pointz",
         "unknown key"),
        (MINIMAL + "simulator:\n  scenarios:\n    egg-point: {points: abc}\n", "simulator.scenarios.egg-point.points",
         "expected"),
        (MINIMAL + "simulator:\n  scenarios:\n    egg-path: {speed: 0}\n", "simulator.scenarios.egg-path.speed",
         "between"),
        (MINIMAL + "simulator:\n  scenarios:\n    egg-pont: {}\n", "simulator.scenarios.egg-pont", "unknown key"),
        (MINIMAL + "simulator:\n  boxes:\n    drill:\n      wrench: [1, 2, 3]\n", "simulator.boxes.drill.wrench", "six"),
        (MINIMAL + "simulator:\n  boxes:\n    drill:\n      wrench: [1, 2, 3, 4, 5, .nan]\n",
         "simulator.boxes.drill.wrench", "finite"),
    ],
)
def test_bad_configs_name_key_and_reason(text, key, reason):
    with pytest.raises(ConfigError) as err:
        parse_config(text, "x.yaml")
    assert err.value.file == "x.yaml"
    assert key in err.value.key
    assert reason in err.value.reason


def test_cli_exits_2_with_file_key_and_reason(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(MINIMAL + "sensors:\n  drill:\n    address: h:1\n    rate_hz: fast\n")
    r = subprocess.run([sys.executable, "-m", "fsd_common.cli", "run", "netft-bridge", "--config", str(bad),
                        "--name", "drill"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert f"{bad}: sensors.drill.rate_hz: expected a number" in r.stderr


def test_a_file_that_is_not_utf8_names_the_byte(tmp_path):
    p = tmp_path / "latin1.yaml"
    p.write_bytes(MINIMAL.replace("s1", "s\xe9").encode("latin-1"))
    with pytest.raises(ConfigError) as err:
        load_config(p)
    assert err.value.file == str(p) and "not UTF-8 text (byte 10)" in err.value.reason  # "session: s" is 10 bytes


def test_missing_file_exits_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "fsd_common.cli", "run", "router", "--config",
                        str(tmp_path / "nope.yaml")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "cannot read" in r.stderr


def test_unknown_sensor_name_exits_2(tmp_path):
    f = tmp_path / "s.yaml"
    f.write_text(MINIMAL + "sensors:\n  drill:\n    address: 127.0.0.1:1\n")
    r = subprocess.run([sys.executable, "-m", "fsd_common.cli", "run", "netft-bridge", "--config", str(f),
                        "--name", "wrist"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "sensors.wrist" in r.stderr


def test_redaction_blanks_credentials():
    cfg = parse_config(MINIMAL.replace("zenoh:\n", "zenoh:\n  config:\n    transport/auth/usrpwd/password: hunter2\n"))
    text = redacted_text(cfg)
    assert "hunter2" not in text and "<redacted>" in text


def _float_keys(spec: Section, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every float setting of a spec, with `drill` standing for the name in name-keyed sections."""
    if spec.each is not None:
        return _float_keys(spec.each, (*path, "drill"))
    out = []
    for name, sub in spec.fields.items():
        if isinstance(sub, Section):
            out += _float_keys(sub, (*path, name))
        elif sub.type is float:
            out.append((*path, name))
    return out


def _all_float_keys() -> list[tuple[str, ...]]:
    from fsd_common.config import session_spec
    from services.registry import REGISTRY

    return _float_keys(session_spec(REGISTRY.sections))


@pytest.mark.parametrize("bad", [".inf", "-.inf", ".nan", "1.0e+300"])
@pytest.mark.parametrize("key", _all_float_keys(), ids=".".join)
def test_no_float_setting_accepts_a_non_finite_or_absurd_value(key, bad):
    """Seen on c0a5c7e: rate_hz 1e300 or .inf crash-looped a bridge, reserve_mb .inf the recorder,
    counts_per_force .inf made every force 0.0. Every float key of every spec must refuse them."""
    doc: dict = {"session": "s", "zenoh": {"router": "tcp/127.0.0.1:7447"},
                 "sensors": {"drill": {"address": "127.0.0.1:49152"}}, "robot": {"address": "127.0.0.1:1"}}
    node = doc
    for part in key[:-1]:
        node = node.setdefault(part, {})
    node[key[-1]] = "BAD"
    text = yaml.safe_dump(doc).replace("BAD", bad)
    with pytest.raises(ConfigError) as err:
        parse_config(text, "x.yaml")
    assert err.value.key == ".".join(key), err.value


def test_a_key_given_twice_is_refused_with_both_lines():
    with pytest.raises(ConfigError) as err:
        parse_config(MINIMAL + "data_dir: a\ndata_dir: b\n", "x.yaml")
    assert "given twice" in err.value.reason and "line" in err.value.reason


def test_hysteresis_at_or_above_warn_is_refused_at_load_so_fsd_up_starts_nothing(tmp_path):
    """compensator.hysteresis_n >= warn_n passed the check, and the alarm never cleared (issue 30)."""
    bad = tmp_path / "bad.yaml"
    bad.write_text(MINIMAL + "compensator:\n  warn_n: 1.0\n  limit_n: 2.0\n  hysteresis_n: 1.0\n")
    with pytest.raises(ConfigError) as err:
        parse_config(bad.read_text(), str(bad))
    assert err.value.key == "compensator.hysteresis_n" and "warn_n" in err.value.reason
    r = subprocess.run([sys.executable, "-m", "fsd_common.cli", "up", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "compensator.hysteresis_n" in r.stderr


def test_warn_above_limit_is_refused_at_load_so_fsd_up_starts_nothing(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(MINIMAL + "compensator:\n  warn_n: 3\n  limit_n: 2\n")
    with pytest.raises(ConfigError) as err:
        parse_config(bad.read_text(), str(bad))
    assert err.value.key == "compensator.limit_n" and "warn_n" in err.value.reason
    r = subprocess.run([sys.executable, "-m", "fsd_common.cli", "up", str(bad)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2 and "compensator.limit_n" in r.stderr


@pytest.mark.parametrize(("section", "command"), [("monitor", ["monitor", "--once"]), ("dashboard", ["dashboard"])])
def test_a_typo_in_the_monitor_or_dashboard_section_is_refused_with_exit_2(tmp_path, section, command):
    """These sections had no spec, so `monitor: {rate: 3}` passed silently and did nothing."""
    bad = tmp_path / "bad.yaml"
    bad.write_text(MINIMAL + f"{section}:\n  rte_hz: 3\n")
    with pytest.raises(ConfigError) as err:
        parse_config(bad.read_text(), str(bad))
    assert err.value.key == f"{section}.rte_hz" and "unknown key" in err.value.reason
    r = subprocess.run([sys.executable, "-m", "services.main", *command, "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and str(bad) in r.stderr and f"{section}.rte_hz" in r.stderr, r.stderr


def test_the_monitor_and_dashboard_sections_give_their_commands_defaults():
    cfg = parse_config(MINIMAL + "monitor:\n  rate_hz: 2\ndashboard:\n  port: 8099\n")
    assert cfg.section("monitor") == {"rate_hz": 2.0, "wait_s": 2.0, "color": True}
    assert cfg.section("dashboard") == {"host": "127.0.0.1", "port": 8099, "push_hz": 20.0}
    with pytest.raises(ConfigError) as err:
        parse_config(MINIMAL + "dashboard:\n  push_hz: 5\n", "x.yaml")
    assert err.value.key == "dashboard.push_hz"
