"""Overload that says so (issue 30, docs/overload.md): every service's health carries its CPU share,
input lag and stalls; a trial whose required stream runs well below its rate, or arrives too late,
is `overloaded` with the figures, never `complete`; the live views show it."""

from __future__ import annotations

import json
import threading
import time

from hypothesis import given, settings
from hypothesis import strategies as st

from fsd_common.catalog import Catalog
from fsd_common.cli import main as fsd_main
from fsd_common.control import call
from fsd_common.errors import ControlError
from fsd_common.keys import Keys
from fsd_common.load import (
    LATE_NS,
    LOAD_COUNTERS,
    OVERLOAD_LAG_P99_S,
    STALL_S,
    LagHistogram,
    LagWindow,
    LoadMeter,
    live_overload,
)
from fsd_common.messages import Health, WrenchSample
from fsd_common.service import HealthSnapshot, ServiceRuntime
from fsd_common.trialfile import read_trial
from fsd_common.zsession import open_session
from services import recorder
from services.monitor.core import SessionWatch, load_view
from services.monitor.dashboard import frame
from services.monitor.render import render
from services.recorder.streams import OVERLOAD_MIN_SAMPLES, overload_problems
from tests.helpers import ServiceThread, wait_until

# --- the figures ------------------------------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(st.lists(st.integers(0, 10**12), min_size=1, max_size=400))
def test_lag_quantiles_are_the_upper_edge_of_their_bucket(lags_ns):
    """A quantile is never below the true one, and at most 12.5 % (and 1 us) above it."""
    h = LagHistogram()
    h.add_many(lags_ns)
    us = sorted(x // 1000 for x in lags_ns)
    for q in (0.5, 0.99):
        true = us[max(1, -(-int(q * len(us) * 1e6) // 10**6)) - 1]  # the ceil(q n)-th smallest
        got = h.quantile_us(q)
        assert true <= got <= max(true * 1.125, true + 1), (q, true, got)
    f = h.figures()
    assert (f.n, f.max_us) == (len(lags_ns), us[-1])
    assert f.late == sum(1 for x in lags_ns if x > LATE_NS)


def test_a_lag_window_hands_over_one_period_at_a_time():
    w = LagWindow()
    w.add_many([1_000_000] * 99 + [400_000_000])
    first = w.take()
    assert (first.n, first.late) == (100, 1) and first.p50_us <= 1_125 and first.max_us == 400_000
    assert w.take().n == 0  # the next period starts empty


def test_the_load_meter_counts_cpu_and_stalls():
    """CPU share from process time over wall time; a stall from the meter's own thread: a busy loop
    holding the GIL far longer than STALL_S (sys.setswitchinterval) makes its wake-up that late."""
    import sys

    stop = threading.Event()
    meter = LoadMeter(stop)
    meter.start()
    try:
        meter.figures()
        cpu0, wall0 = time.process_time(), time.monotonic()
        old = sys.getswitchinterval()
        sys.setswitchinterval(STALL_S * 4)  # no thread switch for 200 ms: the watcher cannot wake
        try:
            t_end = time.monotonic() + 0.6
            while time.monotonic() < t_end:
                pass
        finally:
            sys.setswitchinterval(old)
        wait_until(lambda: meter.stall.stalls >= 1, timeout=5, what="a stall counted")
        expected = 1000 * (time.process_time() - cpu0) / (time.monotonic() - wall0)
        c = meter.figures()
    finally:
        stop.set()
        meter.join(1.0)
    assert set(LOAD_COUNTERS) <= set(c)
    # the process's own CPU time over the period, whatever share of a core this host gave it
    assert c["cpu_permille"] > 0 and abs(c["cpu_permille"] - expected) <= 50 + 0.2 * expected
    assert c["stalls"] >= 1 and c["stall_max_ms"] > STALL_S * 1000
    assert live_overload(c).startswith("stalled")
    assert live_overload({"stall_max_ms": 0, "lag_p99_us": 10_000}) == ""
    assert "lag p99" in live_overload({"lag_p99_us": int(OVERLOAD_LAG_P99_S * 2e6)})


# --- the rule -------------------------------------------------------------------------------------------


def _summary(rate: float, lag_p99_ms: float = 5.0, n: int = 300) -> dict:
    return {"count": n, "streaming_rate_hz": rate, "lag_n": n, "lag_p99_ms": lag_p99_ms}


def test_the_overload_rule():
    req = [("/drill/measured_cf", 100.0, "netft-bridge/drill"), ("/robot/measured_js", 200.0, "robot-bridge/rb")]
    at_rate = {"/drill/measured_cf": _summary(99.0), "/robot/measured_js": _summary(195.0)}
    assert overload_problems(req, at_rate) == []
    # a stream at 60 % of its rate: named, with its rate, its share and its lag
    slow = {**at_rate, "/drill/measured_cf": _summary(60.0)}
    (p,) = overload_problems(req, slow)
    assert p.startswith("/drill/measured_cf 60.0 Hz of 100 (0.60x)") and "rate below 0.9x" in p
    assert "lag p99 5 ms" in p
    # just under and just over 0.9x
    assert overload_problems(req, {**at_rate, "/drill/measured_cf": _summary(89.0)})
    assert not overload_problems(req, {**at_rate, "/drill/measured_cf": _summary(91.0)})
    # late at the recorder
    (p,) = overload_problems(req, {**at_rate, "/robot/measured_js": _summary(200.0, lag_p99_ms=400.0)})
    assert p.startswith("/robot/measured_js") and "lag p99 above 250 ms" in p
    # ... but only on a host that shows it: late at rate with nothing stalled and the load below the
    # cores is a router restart's or a link cut's recovered samples, not an overload
    late = {**at_rate, "/robot/measured_js": _summary(200.0, lag_p99_ms=2000.0)}
    quiet = {"services": {"recorder/recorder": {"stalls": 0}}, "host_load1": 1.6, "host_cores": 2}
    assert overload_problems(req, late, quiet) == []
    assert overload_problems(req, late, quiet | {"host_load1": 2.5})
    assert overload_problems(req, late, quiet | {"services": {"recorder/recorder": {"stalls": 3}}})
    # late at the source: more than 1 % of the bridge's samples over 250 ms (its health, summed)
    load = {"services": {"netft-bridge/drill": {"lag_n": 2000, "lag_late_pct": 3.0}}}
    (p,) = overload_problems(req, at_rate, load)
    assert "3.00 % of netft-bridge/drill's samples over 250 ms late" in p
    assert not overload_problems(req, at_rate, {"services": {"netft-bridge/drill": {"lag_n": 2000,
                                                                                    "lag_late_pct": 0.5}}})
    # too few samples say nothing; a stream without data is the gaps rule's; no nominal rate: lag only
    few = {**at_rate, "/drill/measured_cf": _summary(10.0, n=OVERLOAD_MIN_SAMPLES - 1)}
    assert overload_problems(req, few) == []
    assert overload_problems(req, {"/robot/measured_js": _summary(195.0)}) == []
    assert overload_problems([("/x", None, "")], {"/x": _summary(1.0)}) == []


# --- health carries the figures, over Zenoh -----------------------------------------------------------


def test_every_health_carries_cpu_lag_and_stalls(make_session, router):
    """ServiceRuntime adds the load figures to every health message, without code per service; a
    service that measures lag (here through the runtime's window) gets its p50/p99."""
    cfg = make_session()
    router(cfg)
    keys = Keys(cfg.session)
    got: list[Health] = []
    with open_session(cfg) as s:
        sub = s.declare_subscriber(keys.health("svc", "one"), lambda smp: got.append(Health.decode(smp.payload.to_bytes())))
        with ServiceRuntime(cfg, "svc", "one") as rt:
            def snap() -> HealthSnapshot:
                rt.load.lag.add_many([2_000_000] * 50 + [300_000_000])  # 2 ms, one at 300 ms
                return HealthSnapshot(counters={"samples": 1})
            rt.start_health(snap, period_s=0.2)
            wait_until(lambda: len(got) >= 3, timeout=10, what="health messages")
        sub.undeclare()
    c = got[-1].counters
    assert set(LOAD_COUNTERS) <= set(c) and c["samples"] == 1
    assert 0 <= c["cpu_permille"] <= 1000 * 64
    assert c["lag_n"] >= 51 and 2_000 <= c["lag_p50_us"] <= 2_250 and c["lag_max_us"] == 300_000
    assert c["lag_late"] >= 1 and c["stalls"] >= 0


# --- a trial at 60 % of its rate ---------------------------------------------------------------------


def _status(s, keys):
    try:
        return call(s, keys, "recorder", "status", timeout_s=1.0)
    except ControlError:
        return None


def _publish(rt, keys, sensor: str, hz: float, stop: threading.Event) -> threading.Thread:
    """WrenchSamples at `hz` (paced on the monotonic clock, catching up after a late wake-up)."""
    pub = rt.publisher(keys.measured_cf(sensor), rate_hz=100)

    def run() -> None:
        t0 = time.monotonic()
        n = 0
        while not stop.is_set():
            due = int((time.monotonic() - t0) * hz) + 1
            while n < due:
                n += 1
                pub.put(WrenchSample(stamp=time.time_ns(), seq=n, rdt_seq=n, ft_seq=n * 70, status=0,
                                     force=(0.0, 0.0, 1.0), torque=(0.0, 0.0, 0.0), frame=sensor))
            stop.wait(max(0.0, t0 + n / hz - time.monotonic()))

    th = threading.Thread(target=run, daemon=True)
    th.start()
    return th


def test_a_trial_with_a_stream_at_60_percent_is_overloaded_with_figures(make_session, router, capsys):
    """drill at its 100 Hz, wrist at 60 Hz of its configured 100 Hz, both required: the trial is
    `overloaded` (catalog, trial_end, the stop's status, `fsd trials list`, `fsd info`) naming the
    wrist with its rate, not `complete`; the drill is not named."""
    cfg = make_session("recorder:\n  pretrigger_s: 0.5\n  postroll_s: 0.2\n  reserve_mb: 1\n"
                       "  required:\n    default: [drill, wrist]\n", sensors=("drill", "wrist"))
    router(cfg)
    rec = ServiceThread(recorder.run, cfg, "recorder").start()
    keys = Keys(cfg.session)
    stop = threading.Event()
    with ServiceRuntime(cfg, "test-bridges", "both") as rt, open_session(cfg) as s:
        threads = [_publish(rt, keys, "drill", 100.0, stop), _publish(rt, keys, "wrist", 60.0, stop)]
        try:
            wait_until(lambda: (x := _status(s, keys)) and x["streams"].get("/wrist/measured_cf", {}).get("received", 0)
                       > 60, timeout=15, what="both streams in the recorder")
            # the pre-flight refuses a stream below rate_tolerance x its rate; --force records anyway
            try:
                call(s, keys, "recorder", "start", {"label": "egg-point"})
                raise AssertionError("the pre-flight took a stream at 60 % of its rate")
            except ControlError as exc:
                assert "/wrist/measured_cf" in str(exc) and "below rate" in str(exc)
            r = call(s, keys, "recorder", "start", {"label": "egg-point", "force": True})
            # long enough for a few hundred samples: the 0.6 stays 0.6 whatever this host's speed
            wait_until(lambda: (x := _status(s, keys)) and x.get("elapsed_s", 0) >= 3.0, timeout=20,
                       what="3 s of trial")
            capsys.readouterr()
            # `fsd trial stop` waits for the file and says how it went; a whole file: exit 0, as for gaps
            assert fsd_main(["trial", "stop", "--config", str(cfg.path)]) == 0
            assert "(overloaded: required stream(s) overloaded: /wrist/measured_cf" in capsys.readouterr().out
            last = wait_until(lambda: (x := _status(s, keys)) and x["state"] == "idle" and x["last"], timeout=10,
                              what="the trial finished")
        finally:
            stop.set()
            for th in threads:
                th.join(2)
            rec.stop()
    assert last["status"] == "overloaded", last
    assert "/wrist/measured_cf" in last["reason"] and "/drill/measured_cf" not in last["reason"]
    # the file says it too, with the figures
    t = read_trial(r["path"])
    end = t.metadata["trial_end"]
    assert end["status"] == "overloaded" and end["reason"] == last["reason"]
    wrist = json.loads(end["streams"])["/wrist/measured_cf"]
    assert 0.5 < wrist["streaming_rate_hz"] / 100 < 0.7 and wrist["lag_n"] == wrist["count"]
    assert f"{wrist['streaming_rate_hz']:.1f} Hz of 100" in end["reason"] and "rate below 0.9x" in end["reason"]
    load = json.loads(end["load"])
    assert "recorder/recorder" in load["services"] and load["host_cores"] >= 1  # the services whose health it heard
    assert "host load" in end["reason"]
    # the catalog, `fsd trials list --status overloaded`, `fsd info`
    with Catalog(cfg.data_dir) as cat:
        (row,) = cat.list(status="overloaded")
    assert row["id"] == r["trial"] and row["reason"] == end["reason"]
    capsys.readouterr()
    assert fsd_main(["trials", "list", "--status", "overloaded", "--data-dir", str(cfg.data_dir)]) == 0
    assert r["trial"] in capsys.readouterr().out
    assert fsd_main(["info", r["path"]]) == 0
    out = capsys.readouterr().out
    assert "overloaded (required stream(s) overloaded: /wrist/measured_cf" in out


def test_a_gaps_trial_says_it_was_overloaded_too():
    """The gaps rule comes first (data is missing); an overload beside it is in the reason."""
    from pathlib import Path

    from services.recorder.streams import TrialStream
    from services.recorder.trial import ActiveTrial

    class Writer:
        part = Path("/nonexistent/x.mcap.part")

        def add_metadata(self, name, data):
            self.meta = getattr(self, "meta", {}) | {name: data}

        def finish(self):
            return Path("/nonexistent/x.mcap")

    w = Writer()
    t = ActiveTrial("t-1", "egg-point", 1, Path("/nonexistent/x.mcap"), w, 0, {}, False, None, None)  # type: ignore[arg-type]
    ts = t.streams["/drill/measured_cf"] = TrialStream("k", "fsd.WrenchSample")
    for i in range(200):  # 60 Hz, with a 1 s hole
        ts.stamped(int(i * 1e9 / 60) + (1_000_000_000 if i > 100 else 0))
        ts.count += 1
    done = t.finish("complete", "", overflow_by_key={}, overflow=0, missed=0, source={}, clock_offsets={},
                    gaps=lambda *_: ["/drill/measured_cf: 1.0 s without data (1 gap(s))"],
                    overload=lambda label, s, load: overload_problems([("/drill/measured_cf", 100.0, "")], s, load))
    assert done.status == "gaps"
    assert done.reason.startswith("required stream(s) with gaps: /drill/measured_cf: 1.0 s")
    assert "; also overloaded: /drill/measured_cf 60.0 Hz of 100 (0.60x)" in done.reason


# --- the live views -------------------------------------------------------------------------------------


def test_monitor_and_dashboard_show_cpu_lag_stalls_and_the_overload(make_session, router):
    """`fsd monitor` and the dashboard show each service's CPU, lag p99 and stalls, and warn about a
    stalled service and about a last trial the recorder marked overloaded."""
    import msgpack

    cfg = make_session()
    router(cfg)
    keys = Keys(cfg.session)
    with open_session(cfg) as s:
        watch = SessionWatch(s, keys)
        try:
            with open_session(cfg) as peer:
                busy = {"cpu_permille": 930, "lag_n": 100, "lag_p50_us": 20_000, "lag_p99_us": 380_000,
                        "lag_max_us": 400_000, "lag_late": 5, "stalls": 12, "stall_max_ms": 180, "lost": 0}
                idle = {"cpu_permille": 120, "lag_n": 0, "stalls": 0, "stall_max_ms": 0}
                token = peer.liveliness().declare_token(keys.alive("netft-bridge", "drill"))

                def publish() -> None:  # again until the view has it (its subscriptions take a moment)
                    for name, svc, c in (("drill", "netft-bridge", busy), ("recorder", "recorder", idle)):
                        peer.put(keys.health(svc, name), msgpack.packb(
                            {"stamp": time.time_ns(), "service": svc, "name": name, "state": "ok",
                             "rate_hz": 61.0, "counters": c, "last_error": ""}))
                    peer.put(keys.status("recorder"), msgpack.packb(
                        {"state": "idle", "trial": "t-20261225-egg-point-004", "last_status": "overloaded"}))

                def seen() -> bool:
                    publish()
                    time.sleep(0.05)
                    x = watch.snapshot()
                    return bool(x["services"].get("netft-bridge/drill", {}).get("alive") and "recorder" in x["statuses"]
                                and "recorder/recorder" in x["services"] and "load" in x["services"]["netft-bridge/drill"])

                wait_until(seen, timeout=10, what="the health seen")
                snap = watch.snapshot()
                token.undeclare()
        finally:
            watch.close()
    drill = snap["services"]["netft-bridge/drill"]
    assert drill["load"] == {"cpu_pct": 93.0, "lag_p50_ms": 20.0, "lag_p99_ms": 380.0, "stalls": 12,
                             "stall_max_ms": 180}
    assert drill["overloaded"] == "stalled 180 ms, lag p99 380 ms"
    assert snap["services"]["recorder/recorder"]["load"]["lag_p99_ms"] is None  # measured none
    assert snap["overload"][0].startswith("last trial t-20261225-egg-point-004 overloaded")
    assert "netft-bridge/drill: stalled 180 ms" in snap["overload"][1]
    lines = render(snap, color=False, width=100)
    (row,) = [ln for ln in lines if ln.startswith("netft-bridge/drill")]
    assert row.split()[4:7] == ["93", "380", "12"]  # CPU %, lag p99 ms, stalls
    assert any(ln.startswith("OVERLOAD last trial t-20261225-egg-point-004") for ln in lines)
    assert any("last overloaded" in ln for ln in lines if ln.startswith("TRIAL"))
    f = frame(snap, 1)
    assert f["overload"] == snap["overload"]
    assert f["services"]["netft-bridge/drill"]["load"]["stalls"] == 12
    assert f["services"]["netft-bridge/drill"]["overloaded"]
    json.dumps(f, allow_nan=False)


def test_load_view_takes_only_what_it_understands():
    assert load_view({"lost": 3}) == (None, "")
    view, why = load_view({"cpu_permille": True, b"x": 1})
    assert view is None
    view, why = load_view({"cpu_permille": 5, "lag_n": 0, "lag_p99_us": "x", "stalls": 1, "stall_max_ms": 0})
    assert view == {"cpu_pct": 0.5, "lag_p50_ms": None, "lag_p99_ms": None, "stalls": 1, "stall_max_ms": 0}
    assert why == ""


def test_a_netft_bridge_reports_its_input_lag_against_the_box_counter(make_session, router):
    """The bridge's health carries the lag of its records (publish time minus the acquisition time
    the box's counter gives) besides its CPU share and stalls: what a starved box or bridge shows."""
    from tests.test_bridge import rig

    with rig(make_session, router, rate=200) as (_box, cap, _bridge):
        wait_until(lambda: cap.health is not None and cap.health.counters.get("lag_n", 0) > 50, timeout=15,
                   what="a health with measured lag")
        c = cap.health.counters  # type: ignore[union-attr]
    assert set(LOAD_COUNTERS) <= set(c)
    assert 0 <= c["lag_p50_us"] <= c["lag_p99_us"] <= c["lag_max_us"]
    assert c["lag_max_us"] < 60_000_000  # a lag, not a clock a minute off
