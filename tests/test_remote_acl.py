"""The router as the only way in: user/password, roles (service / operator / monitor), denied puts
dropped and counted, advanced pub/sub through the ACL, TLS and mTLS, clients that never listen."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh
import zenoh.ext

from fsd_common.config import load_config
from fsd_common.control import call
from fsd_common.errors import ConfigError, ControlError, FsdError
from fsd_common.keys import Keys
from fsd_common.messages import ControlReply, Health, WrenchSample
from fsd_common.zsession import MSGPACK, load_client_security, open_session, zenoh_config
from tests.helpers import free_port, wait_until
from tests.test_remote_fakerig import REPO, fsd_cmd, stop_proc, sub_env, wait_tcp

DEPLOY = REPO / "deploy" / "router"
PASSWORDS = {"service": "svc-Secret-1", "operator": "op-Secret-2", "monitor": "mon-Secret-3"}


def write_security(d: Path, router_file: str = "router-acl.json5") -> None:
    """A router config from deploy/ plus its users file and one credentials file per role."""
    d.mkdir(parents=True, exist_ok=True)
    shutil.copy(DEPLOY / router_file, d / router_file)
    (d / "users.txt").write_text("".join(f"fsd-{r}:{pw}\n" for r, pw in PASSWORDS.items()))
    for role, pw in PASSWORDS.items():
        (d / f"{role}.yaml").write_text(f"user: fsd-{role}\npassword: {pw}\n")
    (d / "wrong.yaml").write_text("user: fsd-monitor\npassword: not-the-password\n")
    (d / "stranger.yaml").write_text("user: mallory\npassword: whatever\n")


def write_session(d: Path, router_file: str, port: int, extra: str = "") -> Any:
    (d / "s.yaml").write_text(f"session: t\ndata_dir: {d / 'data'}\nzenoh:\n  router: tcp/127.0.0.1:{port}\n"
                              f"  lease_ms: 1000\n  router_config: {router_file}\n{extra}")
    return load_config(d / "s.yaml")


@pytest.fixture(scope="module")
def acl_router(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Any, Path, subprocess.Popen[str]]]:
    """`fsd run router` with deploy/router/router-acl.json5, in its own process (it counts denials)."""
    d = tmp_path_factory.mktemp("acl")
    write_security(d)
    port = free_port()
    cfg = write_session(d, "router-acl.json5", port)
    log = open(d / "router.log", "w")  # noqa: SIM115 (closed below)
    p = subprocess.Popen(fsd_cmd("run", "router", "-c", str(d / "s.yaml")), stdout=log, stderr=subprocess.STDOUT,
                         text=True, env=sub_env(), cwd=d)
    try:
        wait_tcp("127.0.0.1", port, 20, p)
        yield cfg, d, p
    finally:
        stop_proc(p)
        log.close()


def _open(cfg: Any, d: Path, role: str) -> zenoh.Session:
    return open_session(cfg, credentials=str(d / f"{role}.yaml"), timeout_s=3.0)


@pytest.mark.parametrize("who", [None, "wrong", "stranger"])
def test_no_or_wrong_credentials_are_refused(acl_router, who):
    cfg, d, _ = acl_router
    with pytest.raises(FsdError) as exc:
        open_session(cfg, credentials=str(d / f"{who}.yaml") if who else None, timeout_s=1.0).close()
    assert "cannot reach the session router" in str(exc.value)
    assert "not-the-password" not in str(exc.value)


def test_roles_and_denied_puts_are_dropped_and_counted(acl_router):
    cfg, d, proc = acl_router
    keys = Keys("t")
    seen_by_rig: list[bytes] = []
    seen_by_monitor: list[int] = []
    health: list[Health] = []
    with _open(cfg, d, "service") as svc, _open(cfg, d, "monitor") as mon, _open(cfg, d, "operator") as op:
        svc.declare_subscriber(keys.measured_cf("drill"), lambda s: seen_by_rig.append(s.payload.to_bytes()))
        svc.declare_subscriber(keys.health("router", "router"),
                               lambda s: health.append(Health.decode(s.payload.to_bytes())))
        mon.declare_subscriber(keys.measured_cf("drill"), lambda s: seen_by_monitor.append(1))

        def answer(q: zenoh.Query) -> None:
            q.reply(q.key_expr, ControlReply(ok=True, error="", result={"started": True}).encode(), encoding=MSGPACK)

        svc.declare_queryable(keys.control("recorder"), answer)
        pub = svc.declare_publisher(keys.measured_cf("drill"), encoding=MSGPACK)
        real = WrenchSample(stamp=1, seq=1, rdt_seq=1, ft_seq=1, status=0, force=(1.0, 2.0, 3.0),
                            torque=(0.0, 0.0, 0.0), frame="drill").encode()
        fake = WrenchSample(stamp=2, seq=666, rdt_seq=666, ft_seq=666, status=0, force=(99.0, 99.0, 99.0),
                            torque=(0.0, 0.0, 0.0), frame="drill").encode()
        # the monitor sees the services' data
        wait_until(lambda: pub.put(real) or seen_by_monitor, 5, 0.05, "service data at the monitor")
        n_rig = len(seen_by_rig)
        # neither the monitor nor the operator may publish a measurement
        for _ in range(5):
            mon.put(keys.measured_cf("drill"), fake, encoding=MSGPACK)
            op.put(keys.measured_cf("drill"), fake, encoding=MSGPACK)
        # the monitor and the service may not call control; the operator may
        with pytest.raises(ControlError, match="no reply"):
            call(mon, keys, "recorder", "start", {"label": "x"}, timeout_s=1.0)
        assert call(op, keys, "recorder", "start", {"label": "x"}, timeout_s=3.0) == {"started": True}
        # the monitor may query clocks (read-only)
        svc.declare_queryable(keys.clock("x", "y"), lambda q: q.reply(q.key_expr, b"t"))
        wait_until(lambda: [r.ok.payload.to_bytes() for r in mon.get(keys.clock("x", "y"), timeout=0.5) if r.ok]
                   == [b"t"], 5, 0.05, "the monitor's clock query answered")
        pub.put(real)
        wait_until(lambda: len(seen_by_rig) > n_rig, 5, 0.02, "the next real sample")
        assert fake not in seen_by_rig, "a denied put reached the rig"
        def denied_and_counted():
            # keep being denied while waiting: the count comes from zenoh's log lines, which lag
            mon.put(keys.measured_cf("drill"), fake, encoding=MSGPACK)
            op.put(keys.measured_cf("drill"), fake, encoding=MSGPACK)
            list(mon.get(keys.control("recorder"), timeout=0.05))  # and a denied query
            c = health[-1].counters if health else {}
            # both in one health message: it is published once a second and the counts lag the denials
            return c.get("denied_put", 0) >= 10 and c.get("denied_query", 0) >= 1

        wait_until(denied_and_counted, 20, 0.1, "denied puts and the denied query counted in the router's health")
        assert fake not in seen_by_rig, "a denied put reached the rig"
    text = (d / "router.log").read_text()
    assert "denied put (ingress) by user 'fsd-monitor' on fsd/t/drill/measured_cf" in text
    assert "denied put (ingress) by user 'fsd-operator'" in text
    for pw in PASSWORDS.values():
        assert pw not in text, "a password reached the log"


def _adv_history(cfg: Any, d: Path, key: str) -> list[bytes]:
    """Publish 5 cached samples as the service role; a monitor joining late asks for the history."""
    got: list[bytes] = []
    live: list[bytes] = []
    with _open(cfg, d, "service") as svc, _open(cfg, d, "monitor") as mon:
        pub = zenoh.ext.declare_advanced_publisher(
            svc, key, encoding=MSGPACK, cache=zenoh.ext.CacheConfig(100),
            sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=0.5), publisher_detection=True)
        # a barrier: a plain subscriber sees the 5 samples go through the router before the late
        # subscriber exists, so whatever that one gets can only be history, never a put still in flight
        plain = mon.declare_subscriber(key, lambda s: live.append(s.payload.to_bytes()))
        probe = svc.declare_publisher(key)
        wait_until(lambda: probe.matching_status.matching, what="the plain subscriber at the router")
        probe.undeclare()
        for i in range(5):
            pub.put(bytes([i]))
        wait_until(lambda: len(live) == 5, what="the 5 samples through the router")
        plain.undeclare()
        sub = zenoh.ext.declare_advanced_subscriber(
            mon, key, lambda s: got.append(s.payload.to_bytes()),
            history=zenoh.ext.HistoryConfig(detect_late_publishers=True),
            recovery=zenoh.ext.RecoveryConfig(heartbeat=True), subscriber_detection=True)
        deadline = time.monotonic() + 3
        while time.monotonic() < deadline and len(got) < 5:
            time.sleep(0.05)
        sub.undeclare()
        pub.undeclare()
    return got


def test_advanced_pubsub_history_passes_the_acl_only_with_adv_keys(acl_router, tmp_path):
    cfg, d, _ = acl_router
    assert _adv_history(cfg, d, "fsd/t/tip/measured_cf") == [bytes([i]) for i in range(5)]
    # the trap: the same ACL without the @adv key expressions drops the history silently
    write_security(tmp_path)
    text = (tmp_path / "router-acl.json5").read_text().replace('"fsd/**/@adv/**"', '"fsd/nothing"')
    text = text.replace('"fsd/**/@adv/sub/**"', '"fsd/nothing"')
    (tmp_path / "router-acl.json5").write_text(text)
    cfg2 = write_session(tmp_path, "router-acl.json5", free_port())
    with open_session(cfg2, mode="router"):
        wait_tcp("127.0.0.1", int(cfg2.router.rsplit(":", 1)[1]))
        assert _adv_history(cfg2, tmp_path, "fsd/t/tip/measured_cf") == []


def test_the_three_router_configs_share_one_acl():
    def acl(name: str) -> dict[str, Any]:
        return json.loads(zenoh.Config.from_file(str(DEPLOY / name)).get_json("access_control"))

    base, tls, mtls = acl("router-acl.json5"), acl("router-tls.json5"), acl("router-mtls.json5")
    assert base["enabled"] and base["default_permission"] == "deny"
    assert base == tls
    for k in ("rules", "policies", "enabled", "default_permission"):
        assert base[k] == mtls[k]
    by_id = {s["id"]: s for s in mtls["subjects"]}
    assert by_id["monitor"]["cert_common_names"] == ["fsd-monitor"]
    assert by_id["operator"]["cert_common_names"] == ["fsd-operator"]
    for rule in base["rules"]:  # every rule that lists fsd/** also lists its @adv keys
        if "fsd/**" in rule["key_exprs"]:
            assert "fsd/**/@adv/**" in rule["key_exprs"], rule["id"]
    publish = next(r for r in base["rules"] if r["id"] == "service-publish")
    for key in publish["key_exprs"]:  # "publishes only its own keys": never a control key
        for control in ("fsd/t/recorder/control", "fsd/t/compensator/control", "fsd/t/robot/control"):
            assert not zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(control)), (key, control)
    roles = {p["id"]: set(p["rules"]) for p in base["policies"]}
    assert "control-call" in roles["operator"] and "control-call" not in roles["monitor"]
    assert "control-call" not in roles["service"]
    assert not any(r.startswith("service-") for r in roles["monitor"] | roles["operator"])


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (needed to make test certificates)")
    d = tmp_path_factory.mktemp("certs")
    subprocess.run(["sh", str(DEPLOY / "make-certs.sh"), str(d / "certs"), "127.0.0.1"], check=True,
                   capture_output=True, timeout=60)
    assert (os.stat(d / "certs" / "router.key").st_mode & 0o077) == 0, "private keys are 0600"
    return d / "certs"


@pytest.mark.parametrize("variant", ["router-tls.json5", "router-mtls.json5"])
def test_tls_and_mtls(variant, certs, tmp_path):
    write_security(tmp_path, variant)
    shutil.copytree(certs, tmp_path / "certs")
    tls_port = free_port()
    cfg = write_session(tmp_path, variant, free_port(), f"  listen: [tls/127.0.0.1:{tls_port}]\n")
    mtls = variant == "router-mtls.json5"

    def creds(name: str, cert: str | None) -> str:
        lines = [f"user: fsd-monitor\npassword: {PASSWORDS['monitor']}\ntls:\n  root_ca_certificate: certs/ca.pem\n"]
        if cert:
            lines.append(f"  enable_mtls: true\n  connect_certificate: certs/{cert}.pem\n"
                         f"  connect_private_key: certs/{cert}.key\n")
        (tmp_path / name).write_text("".join(lines))
        return str(tmp_path / name)

    endpoint = f"tls/127.0.0.1:{tls_port}"
    good = creds("tls-mon.yaml", "fsd-monitor" if mtls else None)
    with open_session(cfg, mode="router"):
        wait_tcp("127.0.0.1", tls_port)
        got: list[int] = []
        with open_session(cfg, credentials=str(tmp_path / "service.yaml")) as svc, \
                open_session(None, connect=endpoint, credentials=good) as mon:
            mon.declare_subscriber("fsd/t/**", lambda s: got.append(1))
            wait_until(lambda: svc.put("fsd/t/drill/measured_cf", b"x") or got, 5, 0.05, "data over TLS")
            # a TLS client that does not trust the CA is refused
            (tmp_path / "noca.yaml").write_text(f"user: fsd-monitor\npassword: {PASSWORDS['monitor']}\n")
            with pytest.raises(FsdError):
                open_session(None, connect=endpoint, credentials=str(tmp_path / "noca.yaml"), timeout_s=1.0).close()
            if mtls:
                # no client certificate: refused
                with pytest.raises(FsdError):
                    open_session(None, connect=endpoint, credentials=creds("nocert.yaml", None), timeout_s=1.0).close()
                # another role's certificate with the monitor's password: connected, but matches no
                # subject, so the default deny gives it nothing
                seen: list[int] = []
                with open_session(None, connect=endpoint, credentials=creds("cn.yaml", "fsd-operator")) as odd:
                    odd.declare_subscriber("fsd/t/**", lambda s: seen.append(1))
                    n = len(got)
                    wait_until(lambda: svc.put("fsd/t/drill/measured_cf", b"y") or len(got) > n + 3, 5, 0.05)
                    assert seen == []


def _listening_inodes() -> set[str]:
    mine = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            mine.add(target[8:-1])
    out = set()
    for table in ("/proc/self/net/tcp", "/proc/self/net/tcp6"):
        with open(table) as f:
            for line in f.readlines()[1:]:
                parts = line.split()
                if parts[3] == "0A" and parts[9] in mine:  # LISTEN
                    out.add(parts[9])
    return out


def test_service_sessions_never_listen(make_session, router):
    cfg = make_session()
    assert json.loads(zenoh_config(cfg).get_json("listen/endpoints")) == []
    router(cfg)
    before = _listening_inodes()
    with open_session(cfg):
        time.sleep(0.3)
        assert _listening_inodes() == before, "a client session opened a listening socket"


def test_credentials_and_router_config_errors(tmp_path):
    (tmp_path / "c.yaml").write_text("user: fsd-monitor\npassword: s3cret-value\npasswd: typo\n")
    with pytest.raises(ConfigError) as exc:
        load_client_security(str(tmp_path / "c.yaml"))
    assert "passwd" in str(exc.value) and "s3cret-value" not in str(exc.value)
    (tmp_path / "c.yaml").write_text("user: fsd-monitor\npassword: s3cret-value\ntls: {root_ca_certificate: no.pem}\n")
    with pytest.raises(ConfigError, match="tls.root_ca_certificate"):
        load_client_security(str(tmp_path / "c.yaml"))
    (tmp_path / "c.yaml").write_text("user: fsd-monitor\npassword: s3cret-value\n")
    sec = load_client_security(str(tmp_path / "c.yaml"))
    assert "s3cret-value" not in repr(sec)
    # a router config whose users file is missing names the key, before zenoh starts
    shutil.copy(DEPLOY / "router-acl.json5", tmp_path / "r.json5")
    cfg = write_session(tmp_path, "r.json5", free_port())
    with pytest.raises(ConfigError, match="dictionary_file"):
        zenoh_config(cfg, mode="router")


def test_fsd_credentials_env_is_used(acl_router, monkeypatch):
    cfg, d, _ = acl_router
    monkeypatch.setenv("FSD_CREDENTIALS", str(d / "monitor.yaml"))
    done = threading.Event()
    with open_session(None, connect=cfg.router, timeout_s=3.0):
        done.set()
    assert done.is_set()
