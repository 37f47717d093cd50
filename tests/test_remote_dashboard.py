"""`fsd dashboard`: served by fsd itself (no CDN), read-only, pushes >= 10 Hz, and works in a real
headless Chromium (the page loads, plots update, a screenshot is not blank)."""

from __future__ import annotations

import base64
import io
import json
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator

import pytest

from fsd_common.cli import Target
from fsd_common.keys import Keys
from services.monitor.dashboard import serve_dashboard
from services.monitor.wsclient import WebSocket
from tests.helpers import free_port, wait_until
from tests.test_remote_fakerig import FakeRig, chromium, stop_proc, wait_tcp


@pytest.fixture
def dashboard(make_session, router) -> Iterator[str]:
    cfg = make_session()
    router(cfg)
    rig = FakeRig(cfg, rate_hz=200).start()
    port = free_port()
    stop, ready = threading.Event(), threading.Event()
    target = Target(cfg, Keys(cfg.session), None, None)
    t = threading.Thread(target=serve_dashboard, args=(target,),
                         kwargs={"host": "127.0.0.1", "port": port, "push_hz": 20.0, "stop": stop, "ready": ready},
                         daemon=True)
    t.start()
    try:
        assert ready.wait(10), "dashboard did not start"
        yield f"http://127.0.0.1:{port}"
    finally:
        stop.set()
        t.join(10)
        rig.stop()
        assert not t.is_alive(), "dashboard did not stop"


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=10) as r:
        return r.read()


def test_page_and_script_are_local_and_read_only(dashboard):
    html = _get(dashboard + "/").decode()
    js = _get(dashboard + "/app.js").decode()
    assert '<script src="/app.js">' in html
    for text in (html, js):
        assert not re.search(r"(src|href)=\"https?://", text), "nothing loaded from elsewhere (no CDN)"
        assert not re.search(r"https?://", text), "no absolute URL at all"
    assert "EventSource" in js
    req = urllib.request.Request(dashboard + "/events", data=b"x", method="POST")
    with pytest.raises(urllib.error.HTTPError) as exc:
        urllib.request.urlopen(req, timeout=10)
    assert exc.value.code == 405
    exc.value.close()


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
    snap = json.loads(_get(dashboard + "/snapshot.json"))
    assert snap["services"]["netft-bridge/drill"]["alive"] is True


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

    def eval(self, expr: str) -> object:
        return self.call("Runtime.evaluate", expression=expr, returnByValue=True)["result"].get("value")


def test_headless_chromium_shows_live_plots(dashboard, tmp_path):
    exe = chromium()
    if exe is None:
        pytest.skip("chromium is not installed here (CI installs Debian's chromium: apt-get install chromium)")
    cdp_port = free_port()
    profile = tempfile.mkdtemp(prefix="fsd-chromium-")
    cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", f"--user-data-dir={profile}", f"--remote-debugging-port={cdp_port}",
           "--remote-allow-origins=*", "--window-size=1280,900", dashboard + "/"]
    browser = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_tcp("127.0.0.1", cdp_port, 30, browser)

        def page_ws() -> str | None:
            targets = json.loads(_get(f"http://127.0.0.1:{cdp_port}/json"))
            pages = [t for t in targets if t.get("type") == "page" and t.get("url", "").startswith(dashboard)]
            return pages[0]["webSocketDebuggerUrl"] if pages else None

        dev = DevTools(wait_until(page_ws, 20, 0.2, "the dashboard page in chromium"))
        wait_until(lambda: (dev.eval("window.fsdDash ? window.fsdDash.updates : 0") or 0) >= 5, 20, 0.2,
                   "the page to receive pushes")
        n1 = dev.eval("window.fsdDash.updates")
        time.sleep(1.0)
        n2 = dev.eval("window.fsdDash.updates")
        assert n2 - n1 >= 8, f"plots updated {n2 - n1} times in 1 s"
        assert dev.eval("document.getElementById('conn').textContent") == "connected"
        assert dev.eval("window.fsdDash.series.tip.t.length") >= 10
        assert dev.eval("document.getElementById('trialstate').textContent") == "recording"
        # the tip plot canvas has a drawn line: more than the background colours
        colours = dev.eval("""(() => { const c = document.getElementById('plot-tip');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; const s = new Set();
            for (let i = 0; i < d.length; i += 16) s.add(d[i] + ',' + d[i+1] + ',' + d[i+2]); return s.size; })()""")
        assert colours > 5, f"tip plot has only {colours} colours"
        png = base64.b64decode(dev.call("Page.captureScreenshot", format="png")["data"])
        (tmp_path / "dashboard.png").write_bytes(png)
        from PIL import Image

        img = Image.open(io.BytesIO(png)).convert("L")
        lo, hi = img.getextrema()
        assert img.size[0] >= 800 and hi - lo > 100, "screenshot is blank"
        assert len(img.histogram()) and sum(1 for v in img.histogram() if v) > 20, "screenshot is nearly flat"
        dev.ws.close()
    finally:
        stop_proc(browser)
        shutil.rmtree(profile, ignore_errors=True)
