"""`fsd dashboard`: served by fsd itself (no CDN, uPlot vendored), read-only, pushes >= 10 Hz, keeps
the last 30 s (plot points and trial marks) for a page that loads, and works in a real headless
Chromium: history shown at once, legend and units, trial marks, a tip plot whose y range holds the
warn/limit lines and never lets noise fill it, and a screenshot that is not blank."""

from __future__ import annotations

import base64
import contextlib
import io
import json
import math
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from importlib import resources
from typing import Any

import msgpack
import pytest

from fsd_common.cli import Target
from fsd_common.keys import Keys
from fsd_common.messages import Health, TipAlarm, TipForce, TrialEvent, WrenchSample
from fsd_common.zsession import MSGPACK, open_session
from services.monitor.dashboard import serve_dashboard
from services.monitor.wsclient import WebSocket
from tests.helpers import free_port, wait_until
from tests.test_remote_fakerig import FakeRig, RigThread, chromium, stop_proc, wait_tcp

UPLOT_VERSION = "1.6.32"


class SteadyRig(RigThread):
    """A session whose tip force is constant up to `noise` N (what a resting drill looks like), with
    the tip alarm's levels (or no tip/alarm at all: no compensator running)."""

    name = "steady-rig"

    def __init__(self, cfg: Any, *, tip_n: float, noise: float = 0.01, alarm: tuple[float, float] | None,
                 rate_hz: float = 100.0) -> None:
        self.cfg, self.keys = cfg, Keys(cfg.session)
        self.tip_n, self.noise, self.alarm, self.rate_hz = tip_n, noise, alarm, rate_hz
        super().__init__()

    def _publish(self, s: Any) -> None:
        k = self.keys
        pubs = {name: s.declare_publisher(key, encoding=MSGPACK) for name, key in (
            ("drill", k.measured_cf("drill")), ("tip", k.tip), ("alarm", k.tip_alarm),
            ("health", k.health("netft-bridge", "drill")), ("rec", k.status("recorder")))}
        self._ready.set()
        seq, slow_due, period = 0, 0.0, 1.0 / self.rate_hz
        try:
            while not self._stop.is_set():
                seq += 1
                now_ns = time.time_ns()
                wobble = self.noise * math.sin(seq * 0.7)
                f = (0.0, 0.0, self.tip_n + wobble)
                pubs["drill"].put(WrenchSample(stamp=now_ns, seq=seq, rdt_seq=seq, ft_seq=seq, status=0, force=f,
                                               torque=(0.0, 0.0, 0.0), frame="drill").encode())
                pubs["tip"].put(TipForce(stamp=now_ns, seq=seq, force=f, magnitude=abs(f[2]),
                                         wrench=(*f, 0.0, 0.0, 0.0), tool_weight=(0.0,) * 6, hand_force=(0.0,) * 6,
                                         calibration="cal-steady", flags=[], latency_ns=1000).encode())
                if time.monotonic() >= slow_due:
                    slow_due = time.monotonic() + 0.1
                    if self.alarm is not None:
                        pubs["alarm"].put(TipAlarm(stamp=now_ns, state="ok", magnitude=abs(f[2]),
                                                   warn_level=self.alarm[0], limit_level=self.alarm[1],
                                                   flags=[]).encode())
                    pubs["health"].put(Health(stamp=now_ns, service="netft-bridge", name="drill", state="ok",
                                              rate_hz=self.rate_hz, counters={"samples": seq},
                                              last_error="").encode())
                    pubs["rec"].put(msgpack.packb({"stamp": now_ns, "state": "idle", "trial": "", "label": "",
                                                   "elapsed_s": 0.0, "messages": 0}))
                self._stop.wait(period)
        finally:
            for p in pubs.values():
                p.undeclare()


class EventSender:
    """Trial events as the recorder publishes them, on trial/event, from a session of its own."""

    def __init__(self, cfg: Any) -> None:
        self.keys = Keys(cfg.session)
        self.session = open_session(cfg)
        self.pub = self.session.declare_publisher(self.keys.trial_event, encoding=MSGPACK)
        wait_until(lambda: self.pub.matching_status.matching, 10, 0.05, "the dashboard subscribed to trial/event")

    def send(self, event: str, trial: str = "T0008", label: str = "egg-point", text: str = "",
             stamp: int | None = None) -> TrialEvent:
        ev = TrialEvent(stamp=stamp if stamp is not None else time.time_ns(), session=self.keys.session,
                        trial=trial, label=label, event=event, text=text)
        self.pub.put(ev.encode())
        return ev

    def close(self) -> None:
        self.pub.undeclare()
        self.session.close()


@pytest.fixture
def start_dashboard() -> Iterator[Callable[..., str]]:
    """`start_dashboard(cfg, **kwargs)` serves a dashboard of cfg's session and returns its URL;
    `start_dashboard.stop(url)` stops it; all are stopped at teardown."""
    running: dict[str, tuple[threading.Event, threading.Thread]] = {}

    def start(cfg: Any, port: int | None = None, **kw: Any) -> str:
        port = port or free_port()
        stop, ready = threading.Event(), threading.Event()
        target = Target(cfg, Keys(cfg.session), None, None)
        kwargs = {"host": "127.0.0.1", "port": port, "push_hz": 20.0, "stop": stop, "ready": ready, **kw}
        t = threading.Thread(target=serve_dashboard, args=(target,), kwargs=kwargs, daemon=True)
        t.start()
        url = f"http://127.0.0.1:{port}"
        running[url] = (stop, t)
        assert ready.wait(10), "dashboard did not start"
        return url

    def stop(url: str) -> None:
        ev, t = running.pop(url)
        ev.set()
        t.join(10)
        assert not t.is_alive(), "dashboard did not stop"

    start.stop = stop  # type: ignore[attr-defined]
    yield start
    for url in list(running):
        stop(url)


@pytest.fixture
def live(make_session, router, start_dashboard) -> Iterator[tuple[Any, Callable[..., str]]]:
    """A FakeRig session (router, rig): `(cfg, start_dashboard)`."""
    cfg = make_session()
    router(cfg)
    rig = FakeRig(cfg, rate_hz=200).start()
    try:
        yield cfg, start_dashboard
    finally:
        rig.stop()


@pytest.fixture
def dashboard(live) -> str:
    cfg, start = live
    return start(cfg)


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read()


def _history(url: str) -> dict:
    return json.loads(_get(url + "/history.json"))


def _status(req: urllib.request.Request) -> int:
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status
    except urllib.error.HTTPError as exc:
        exc.close()
        return exc.code


def test_page_script_and_library_are_local_and_read_only(dashboard):
    html = _get(dashboard + "/").decode()
    js = _get(dashboard + "/app.js").decode()
    assert '<script src="/app.js">' in html
    assert '<script src="/vendor/uplot/uPlot.iife.min.js">' in html
    assert '<link rel="stylesheet" href="/vendor/uplot/uPlot.min.css">' in html
    for text in (html, js):
        assert not re.search(r"(src|href)=\"https?://", text), "nothing loaded from elsewhere (no CDN)"
        assert not re.search(r"https?://", text), "no absolute URL at all"
    assert "EventSource" in js and "/history.json" in js
    # the vendored library is served byte for byte from the package, with its version and licence beside it
    vendor = resources.files("services.monitor").joinpath("static", "vendor", "uplot")
    with urllib.request.urlopen(dashboard + "/vendor/uplot/uPlot.iife.min.js", timeout=10) as r:
        assert r.headers["Content-Type"].startswith("text/javascript")
        lib = r.read()
    assert lib == vendor.joinpath("uPlot.iife.min.js").read_bytes()
    assert lib.startswith(f"/*! https://github.com/leeoniya/uPlot (v{UPLOT_VERSION}) */".encode())
    with urllib.request.urlopen(dashboard + "/vendor/uplot/uPlot.min.css", timeout=10) as r:
        assert r.headers["Content-Type"].startswith("text/css")
        assert b".u-legend" in r.read()
    assert "MIT License" in vendor.joinpath("LICENSE").read_text()
    assert f"uPlot {UPLOT_VERSION}" in vendor.joinpath("README.md").read_text()
    # only the listed files: no directory walk
    for path in ("/vendor/uplot/LICENSE", "/vendor/uplot/../../dashboard.py", "/vendor/", "/static/app.js"):
        assert _status(urllib.request.Request(dashboard + path)) == 404, path
    # read-only: every endpoint refuses anything but GET/HEAD
    for path in ("/events", "/history.json", "/", "/snapshot.json"):
        for method in ("POST", "PUT", "DELETE", "PATCH"):
            assert _status(urllib.request.Request(dashboard + path, data=b"x", method=method)) == 405, (method, path)
    head = urllib.request.Request(dashboard + "/history.json", method="HEAD")
    with urllib.request.urlopen(head, timeout=10) as r:
        assert r.status == 200 and r.read() == b"" and int(r.headers["Content-Length"]) > 0


def test_events_are_pushed_at_10_hz_or_more(dashboard):
    frames: list[dict] = []
    with urllib.request.urlopen(dashboard + "/events", timeout=10) as r:
        assert r.headers["Content-Type"] == "text/event-stream"
        t0 = None
        for raw in r:
            line = raw.decode().strip()
            if not line.startswith("data: "):
                continue
            frames.append(json.loads(line[6:]))
            if t0 is None:
                t0 = time.monotonic()
            if len(frames) >= 31:
                break
        span = time.monotonic() - t0
    assert 30 / span >= 10.0, f"{30 / span:.1f} pushes/s"
    last = frames[-1]
    assert last["session"] == "t"
    assert last["tip"]["magnitude"] is not None
    assert last["streams"]["/drill/measured_cf"]["force"]
    assert last["trial"]["state"] == "recording"
    assert last["calibration"]["id"] == FakeRig.CALIBRATION
    # each frame carries its plot point, the alarm's levels and the window's trial marks
    seqs = [f["point"]["seq"] for f in frames]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    p = last["point"]
    assert p["tip"] == pytest.approx(last["tip"]["magnitude"], abs=1e-3)
    assert len(p["drill"]) == 3 and p["wrist"] == [2.0, 0.0, 0.0] and p["phantom"] is None
    assert last["levels"] == {"warn": 2.0, "limit": 3.0, "source": "tip/alarm"}
    assert last["marks"] == [] and last["window_s"] == 30.0
    snap = json.loads(_get(dashboard + "/snapshot.json"))
    assert snap["services"]["netft-bridge/drill"]["alive"] is True
    assert _history(dashboard)["window_s"] == 30.0


def test_history_is_the_last_window_with_its_trial_marks(live):
    cfg, start = live
    url = start(cfg, history_s=3.0, push_hz=20.0)
    sender = EventSender(cfg)
    try:
        t_start = time.time_ns()
        sender.send("start", stamp=t_start)
        sender.send("mark", text="burr touches", stamp=t_start + 1_000_000)
        skewed = sender.send("stop", text="ok", stamp=t_start - 3600 * 10**9)  # a sender clock an hour off
        rx = time.time_ns()
        wait_until(lambda: len(_history(url)["marks"]) == 3, 10, 0.1, "three marks in /history.json")
        time.sleep(1.0)
        h = _history(url)
        starts = [m for m in h["marks"] if m["event"] == "start"]
        assert starts[0]["t"] == pytest.approx(t_start / 1e9, abs=0.002) and starts[0]["clock"] == "sender"
        assert starts[0]["trial"] == "T0008" and starts[0]["label"] == "egg-point"
        assert [m["text"] for m in h["marks"] if m["event"] == "mark"] == ["burr touches"]
        stop = [m for m in h["marks"] if m["event"] == "stop"][0]
        assert stop["clock"] == "receipt" and abs(stop["t"] - rx / 1e9) < 1.0, (stop, skewed.stamp)
        # the marks are in the window and ordered like the points
        assert all(h["points"][0]["t"] <= m["t"] <= h["points"][-1]["t"] for m in h["marks"])

        time.sleep(3.5)  # the window has moved on: 3 s of points, the marks are older than that
        h = _history(url)
        pts = h["points"]
        ts = [p["t"] for p in pts]
        assert h["window_s"] == 3.0 and h["push_hz"] == 20.0
        assert ts == sorted(ts) and len(set(ts)) == len(ts)
        assert 2.5 <= ts[-1] - ts[0] <= 3.0, f"history spans {ts[-1] - ts[0]:.2f} s, window 3 s"
        assert 0.6 * 60 <= len(pts) <= 3 * 20 + 2, f"{len(pts)} points for 3 s at 20 Hz"
        assert abs(ts[-1] - time.time()) < 1.0, "the newest point is current"
        assert all(p["tip"] is not None and len(p["drill"]) == 3 for p in pts)
        assert h["marks"] == [], "marks older than the window are dropped"
        assert h["levels"]["source"] == "tip/alarm" and h["session"] == "t"
    finally:
        sender.close()


class DevTools:
    """Just enough of the Chrome DevTools protocol: evaluate JS and take a screenshot."""

    def __init__(self, ws_url: str) -> None:
        self.ws = WebSocket(ws_url, timeout=20)
        self.n = 0

    def call(self, method: str, **params: object) -> dict:
        self.n += 1
        self.ws.send_json({"id": self.n, "method": method, "params": params})
        while True:
            _, data = self.ws.recv()
            msg = json.loads(data)
            if msg.get("id") == self.n:
                if "error" in msg:
                    raise AssertionError(f"{method}: {msg['error']}")
                return msg["result"]

    def eval(self, expr: str) -> Any:
        res = self.call("Runtime.evaluate", expression=expr, returnByValue=True)
        if "exceptionDetails" in res:
            raise AssertionError(f"{expr}: {res['exceptionDetails']}")
        return res["result"].get("value")


@contextlib.contextmanager
def page(url: str) -> Iterator[DevTools]:
    """`url` in a real headless Chromium (skips the test when chromium is not installed)."""
    exe = chromium()
    if exe is None:
        pytest.skip("chromium is not installed here (CI installs Debian's chromium: apt-get install chromium)")
    cdp_port = free_port()
    profile = tempfile.mkdtemp(prefix="fsd-chromium-")
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", f"--user-data-dir={profile}", f"--remote-debugging-port={cdp_port}",
           "--remote-allow-origins=*", "--window-size=1280,900", url + "/"]
    browser = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    dev = None
    try:
        wait_tcp("127.0.0.1", cdp_port, 30, browser)

        def page_ws() -> str | None:
            targets = json.loads(_get(f"http://127.0.0.1:{cdp_port}/json"))
            pages = [t for t in targets if t.get("type") == "page" and t.get("url", "").startswith(url)]
            return pages[0]["webSocketDebuggerUrl"] if pages else None

        dev = DevTools(wait_until(page_ws, 20, 0.2, "the dashboard page in chromium"))
        wait_until(lambda: dev.eval("window.fsdDash && window.fsdDash.history !== null"), 20, 0.1,
                   "the page to load /history.json")
        yield dev
    finally:
        if dev is not None:
            dev.ws.close()
        stop_proc(browser)
        shutil.rmtree(profile, ignore_errors=True)


# the colour (r, g, b) found near canvas pixel (x, y) of plot `name` (CSS px; headless dpr is 1)
_PIXELS = """((name, x, y, r) => { const u = window.fsdDash.plots[name]; const px = uPlot.pxRatio;
  const d = u.ctx.getImageData(Math.round(x * px) - r, Math.round(y * px) - r, 2 * r + 1, 2 * r + 1).data;
  const out = []; for (let i = 0; i < d.length; i += 4) out.push([d[i], d[i + 1], d[i + 2]]); return out; })"""


def _colours(dev: DevTools, name: str, x: float, y: float, r: int = 2) -> list[tuple[int, int, int]]:
    """The colours of the (2r+1)² canvas pixels of plot `name` around CSS px (x, y)."""
    return sorted({tuple(p) for p in dev.eval(f"{_PIXELS}({json.dumps(name)}, {x}, {y}, {r})")})


def _near(colours: list[tuple[int, int, int]], rgb: tuple[int, int, int], tol: int = 40) -> bool:
    return any(all(abs(a - b) <= tol for a, b in zip(c, rgb, strict=True)) for c in colours)


def _mark_x(dev: DevTools, name: str, t: float) -> tuple[float, float]:
    """CSS px in the plot's canvas of time t, and of the plot area's vertical middle."""
    return tuple(dev.eval(f"""(() => {{ const u = window.fsdDash.plots[{json.dumps(name)}];
        return [u.valToPos({t}, 'x', false) + u.bbox.left / uPlot.pxRatio,
                (u.bbox.top + u.bbox.height * 0.6) / uPlot.pxRatio]; }})()"""))


MARK_RGB = (0xE5, 0x99, 0xF7)  # app.js: the colours of trial marks, the limit and the warn line
LIMIT_RGB = (0xFF, 0x40, 0x40)
WARN_RGB = (0xF0, 0x8C, 0x00)


def test_headless_chromium_shows_history_legend_marks_and_live_plots(live, tmp_path):
    cfg, start = live
    url = start(cfg)
    sender = EventSender(cfg)
    try:
        time.sleep(2.0)
        started = sender.send("start", text="fixture")
        time.sleep(1.5)  # the dashboard has ~3.5 s of points and the start mark when the page loads
        server_points = len(_history(url)["points"])
        assert server_points >= 50
        with page(url) as dev:
            # history: the plots held the recent past before the first live frame arrived
            hist = dev.eval("window.fsdDash.history")
            assert "error" not in hist, hist
            assert hist["points"] >= 0.9 * server_points and hist["span"] >= 3.0, hist
            wait_until(lambda: dev.eval("window.fsdDash.atFirstFrame") is not None, 10, 0.1, "a live frame")
            first = dev.eval("window.fsdDash.atFirstFrame")
            assert first["points"] >= hist["points"] and first["span"] >= 3.0, first
            assert dev.eval("window.fsdDash.plots.tip.data[0].length") >= hist["points"]
            # live pushes keep coming at >= 10 Hz (more than 8 in a second)
            wait_until(lambda: (dev.eval("window.fsdDash.updates") or 0) >= 5, 20, 0.2, "the page to receive pushes")
            n1 = dev.eval("window.fsdDash.updates")
            time.sleep(1.0)
            n2 = dev.eval("window.fsdDash.updates")
            assert n2 - n1 >= 8, f"plots updated {n2 - n1} times in 1 s"
            assert dev.eval("document.getElementById('conn').textContent") == "connected"
            assert dev.eval("document.getElementById('trialstate').textContent") == "recording"
            # legend (uPlot's DOM) with x/y/z and units on every sensor plot; tip, warn, limit on the tip plot
            # uPlot's legend DOM, {label: value} per plot
            legends = dev.eval("""Object.fromEntries(['tip', 'drill', 'wrist', 'phantom'].map((n) =>
                [n, Object.fromEntries([...document.querySelectorAll('#plot-' + n + ' .u-legend .u-series')].map(
                    (e) => [e.querySelector('.u-label').textContent, e.querySelector('.u-value').textContent]))]))""")
            value = re.compile(r"-?\d+\.\d{3} N")
            for name in ("drill", "wrist", "phantom"):
                assert list(legends[name])[1:] == ["Fx", "Fy", "Fz"], legends[name]
                for axis in "xyz":  # phantom has no data: "-- N"
                    assert value.fullmatch(legends[name][f"F{axis}"]) or legends[name][f"F{axis}"] == "-- N"
            assert list(legends["tip"]) == ["time", "|F| tip", "warn", "limit"], legends["tip"]
            assert value.fullmatch(legends["tip"]["|F| tip"]), legends["tip"]
            assert legends["tip"]["warn"] == "2.000 N" and legends["tip"]["limit"] == "3.000 N", legends["tip"]
            assert re.fullmatch(r"\d\d:\d\d:\d\d\.\d", legends["tip"]["time"]), legends["tip"]
            # the legend shows the newest values while the cursor is elsewhere: wrist Fx is 2.0 N
            assert legends["wrist"]["Fx"] == "2.000 N" and value.fullmatch(legends["drill"]["Fz"]), legends
            assert all(v == "-- N" for k, v in legends["phantom"].items() if k != "time"), legends["phantom"]
            # and every legend is on the page: the sensor plots' time entry alone is hidden (it is in the tip's)
            shown = dev.eval("""[...document.querySelectorAll('.u-legend .u-series')].filter((e) =>
                e.offsetParent !== null).map((e) => e.querySelector('.u-label').textContent)""")
            assert shown == ["time", "|F| tip", "warn", "limit"] + ["Fx", "Fy", "Fz"] * 3, shown
            axes = dev.eval("""Object.fromEntries(Object.entries(window.fsdDash.plots).map(([n, u]) =>
                [n, [u.axes[0].label, u.axes[1].label, u.scales.x.time]]))""")
            for name, (xlabel, ylabel, is_time) in axes.items():
                assert "time" in xlabel and is_time is True, (name, xlabel)
                assert "(N)" in ylabel, (name, ylabel)
            xspan = dev.eval("(() => { const s = window.fsdDash.plots.drill.scales.x; return s.max - s.min; })()")
            assert xspan == pytest.approx(30.0, abs=0.01), "the time axis shows the last 30 s"
            # the trial start (published before the page loaded) is a labelled mark on every plot
            assert dev.eval("window.fsdDash.drawn") == {"tip": 1, "drill": 1, "wrist": 1, "phantom": 1}
            x, y = _mark_x(dev, "tip", started.stamp / 1e9)
            assert _near(c := _colours(dev, "tip", x, y), MARK_RGB), f"no mark line at the trial start: {c}"
            assert not _near(c := _colours(dev, "tip", x - 40, y), MARK_RGB), f"mark colour off the mark: {c}"
            assert "start T0008 egg-point" in dev.eval("document.getElementById('marklist').innerText")
            # a live event becomes a mark too, and both survive a page reload (they are in the server's history)
            stopped = sender.send("stop", text="ok")
            wait_until(lambda: dev.eval("window.fsdDash.drawn.tip") == 2, 10, 0.1, "the live stop mark")
            dev.eval("window.fsdBeforeReload = true")
            dev.call("Page.reload", ignoreCache=True)
            wait_until(lambda: dev.eval("!window.fsdBeforeReload && !!window.fsdDash && window.fsdDash.history !== null"
                                        " && window.fsdDash.updates > 2"), 20, 0.1, "the page to reload")
            assert dev.eval("window.fsdDash.history.marks") == 2
            assert dev.eval("window.fsdDash.drawn.tip") == 2
            x, y = _mark_x(dev, "drill", stopped.stamp / 1e9)
            assert _near(c := _colours(dev, "drill", x, y), MARK_RGB), f"no mark at the trial stop after reload: {c}"
            marks = dev.eval("document.getElementById('marklist').innerText")
            assert "stop T0008 (ok)" in marks and "start T0008 egg-point" in marks, marks
            time.sleep(0.5)
            assert dev.eval("window.fsdDash.errors") == []
            png = base64.b64decode(dev.call("Page.captureScreenshot", format="png")["data"])
        (tmp_path / "dashboard.png").write_bytes(png)
        from PIL import Image

        img = Image.open(io.BytesIO(png)).convert("L")
        lo, hi = img.getextrema()
        assert img.size[0] >= 800 and hi - lo > 100, "screenshot is blank"
        assert sum(1 for v in img.histogram() if v) > 20, "screenshot is nearly flat"
    finally:
        sender.close()


def _eval_or_none(dev: DevTools, expr: str) -> Any:
    try:
        return dev.eval(expr)
    except AssertionError:  # the page is navigating: no context to evaluate in
        return None


def test_a_restarted_dashboard_reloads_the_page_with_its_history(live):
    cfg, start = live
    url = start(cfg)
    with page(url) as dev:
        wait_until(lambda: (dev.eval("window.fsdDash.updates") or 0) >= 3, 20, 0.1, "pushes")
        boot1 = dev.eval("window.fsdDash.boot")
        assert boot1 == _history(url)["boot"]
        port = int(url.rsplit(":", 1)[1])
        dev.eval("window.fsdBeforeRestart = true")
        start.stop(url)
        wait_until(lambda: "reconnecting" in dev.eval("document.getElementById('conn').textContent"), 10, 0.1,
                   "the page to notice the dashboard is gone")
        start(cfg, port=port)
        boot2 = _history(url)["boot"]
        assert boot2 != boot1
        # the next frame tells the page the server restarted: it reloads and starts from the new history
        wait_until(lambda: _eval_or_none(dev, "window.fsdDash && window.fsdDash.boot === " + json.dumps(boot2)
                                         + " && window.fsdDash.history !== null && window.fsdDash.updates > 3"),
                   20, 0.1, "the page to reload from the restarted dashboard")
        assert dev.eval("window.fsdBeforeRestart") is None, "the page was reloaded"
        assert dev.eval("document.getElementById('conn').textContent") == "connected"
        assert dev.eval("window.fsdDash.errors") == []
        ts = dev.eval("window.fsdDash.plots.tip.data[0]")
        assert ts == sorted(ts) and len(ts) > 3 and abs(ts[-1] - time.time()) < 1.0, "plots go on after the restart"


@pytest.mark.parametrize(("alarm", "config", "tip_n", "lo_max", "hi_min"), [
    # the compensator's levels from tip/alarm; the tip rests at 0.59 +- 0.01 N
    ((2.0, 3.0), "", 0.59, 0.0, 3.0),
    # no compensator running: the session config's levels, and the plot spans at least 0..1 N
    (None, "compensator:\n  warn_n: 0.3\n  limit_n: 0.6\n", 0.05, 0.0, 1.0),
], ids=["alarm-levels", "config-levels"])
def test_tip_plot_shows_levels_and_noise_never_fills_it(make_session, router, start_dashboard, alarm, config,
                                                        tip_n, lo_max, hi_min, tmp_path):
    cfg = make_session(config)
    router(cfg)
    rig = SteadyRig(cfg, tip_n=tip_n, noise=0.01, alarm=alarm).start()
    try:
        url = start_dashboard(cfg)
        time.sleep(1.5)
        warn, limit = alarm or (0.3, 0.6)
        with page(url) as dev:
            wait_until(lambda: (dev.eval("window.fsdDash.updates") or 0) >= 10, 20, 0.1, "pushes")
            lv = dev.eval("window.fsdDash.levels")
            assert (lv["warn"], lv["limit"]) == (warn, limit)
            assert lv["source"] == ("tip/alarm" if alarm else "session config")
            assert f"limit {limit:.2f} N" in dev.eval("document.getElementById('levels').textContent")
            got = dev.eval("""(() => { const u = window.fsdDash.plots.tip; const d = u.data;
                const tip = d[1].filter((v) => v !== null);
                return {min: u.scales.y.min, max: u.scales.y.max, tipMin: Math.min(...tip), tipMax: Math.max(...tip),
                        warn: [...new Set(d[2])], limit: [...new Set(d[3])], n: d[0].length,
                        top: u.bbox.top / uPlot.pxRatio, bottom: (u.bbox.top + u.bbox.height) / uPlot.pxRatio,
                        yWarn: u.valToPos(d[2][0], 'y', false) + u.bbox.top / uPlot.pxRatio,
                        yLimit: u.valToPos(d[3][0], 'y', false) + u.bbox.top / uPlot.pxRatio,
                        xMid: (u.bbox.left + u.bbox.width / 2) / uPlot.pxRatio, xLeft: u.bbox.left / uPlot.pxRatio,
                        span: d[0][d[0].length - 1] - d[0][0]}; })()""")
            assert got["span"] < 15, "the window is not full: the left half of the plot has no points"
            assert got["tipMax"] - got["tipMin"] <= 0.03, got  # the tip really is constant
            assert got["warn"] == [warn] and got["limit"] == [limit], got  # the legend's values
            assert got["min"] <= lo_max and got["max"] >= max(hi_min, limit), got
            # noise of 0.02 N takes a sliver of the plot, not its height
            assert (got["tipMax"] - got["tipMin"]) / (got["max"] - got["min"]) < 0.05, got
            # the level lines are drawn inside the plot area, limit above warn
            assert got["top"] < got["yLimit"] < got["yWarn"] < got["bottom"], got
            png = base64.b64decode(dev.call("Page.captureScreenshot", format="png")["data"])
            (tmp_path / "dashboard-steady.png").write_bytes(png)
            assert dev.eval("window.fsdDash.errors") == []
            # the lines span the whole window, also the part before the first point (a 9 px square always
            # holds part of a dash: 8 px dashes, 5 px gaps)
            for x in (got["xLeft"] + 10, got["xMid"]):
                c = _colours(dev, "tip", x, got["yLimit"], 4)
                assert _near(c, LIMIT_RGB) and not _near(c, WARN_RGB), f"no limit line at x={x}: {c}"
                c = _colours(dev, "tip", x, got["yWarn"], 4)
                assert _near(c, WARN_RGB) and not _near(c, LIMIT_RGB), f"no warn line at x={x}: {c}"
    finally:
        rig.stop()
