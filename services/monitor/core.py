"""What every remote view shares: subscribe to a session read-only and keep a small, current picture.

`SessionWatch(session, keys)` declares only subscribers (plus one liveliness subscriber), so it
works with the `monitor` role of the router ACL. It never falls behind a 7 kHz stream:

- data streams (`*/measured_cf`, `robot/measured_js`) go into zenoh `RingChannel`s: zenoh keeps the
  newest samples, the rest are dropped *for this view only* (the recorder on the lab PC has its
  own lossless subscription);
- `poll()` (called by the view at its own steady rate) drains the rings without blocking, decodes
  only the newest sample of each key (decimation), and measures rates from the senders' own
  sequence counters, so dropped-for-the-view samples do not distort the rate;
- health, status, alarm and liveliness are low rate and come through a callback that only
  stores bytes under a lock (no decoding, no zenoh calls on zenoh's thread).

Status payloads of other services (compensator/status, recorder/status, ...) are decoded as plain
msgpack maps, so the view shows whatever fields exist without depending on their classes.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import msgpack
import zenoh

from fsd_common.keys import Keys, Topics
from fsd_common.load import live_overload
from fsd_common.messages import tip_disagreement

# fields of a WrenchSample / TipForce / JointState worth showing; anything else is left out
_SHOW = ("force", "torque", "magnitude", "flags", "calibration", "position", "name", "status", "frame")
CLOCK_SKEW_NS = 5_000_000_000  # a sender's stamp further than this from our clock is not taken as its time


def sender_time(stamp: Any, rx_ns: int) -> int | None:
    """`stamp` when it is a time within CLOCK_SKEW_NS of `rx_ns` (this host's clock at receipt),
    else None: the views then place the message at its receipt."""
    ok = isinstance(stamp, int) and not isinstance(stamp, bool) and abs(stamp - rx_ns) <= CLOCK_SKEW_NS
    return stamp if ok else None


LOSS_WORDS = ("lost", "drop", "miss", "overflow", "malformed", "gap", "stale", "error", "refused", "denied")


def _decode_map(payload: bytes) -> dict[str, Any] | None:
    """The payload's map; of a batch (an array of maps, oldest first), the newest."""
    try:
        v = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except Exception:
        return None
    if isinstance(v, list) and v:
        v = v[-1]
    return v if isinstance(v, dict) else None


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v) if math.isfinite(v) else None


def _vec(v: Any) -> list[float] | None:
    if isinstance(v, (list, tuple)) and v and all(_num(x) is not None for x in v):
        return [float(x) for x in v]
    return None


def _jsonable(v: Any) -> Any:
    """`v` as what json.dumps(allow_nan=False) takes: whatever a peer sent (bin keys, NaN, msgpack
    extension types such as Timestamp) must not stop a view."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, bytes):
        return f"<{len(v)} bytes>"
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if v is None or isinstance(v, (bool, int, float, str)):
        return v
    return f"<{type(v).__name__}>"


def _text(v: Any, default: str = "") -> str:
    """A field the views print as text (a state, an error), whatever its type on the wire."""
    if v is None:
        return default
    return v if isinstance(v, str) else str(_jsonable(v))


def _texts(v: Any) -> list[str] | None:
    return [_text(x) for x in v] if isinstance(v, (list, tuple)) else None


def _int(v: Any) -> int | None:
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def load_view(counters: dict[Any, Any]) -> tuple[dict[str, Any] | None, str]:
    """A service's load (fsd_common.load) from its health counters, for the views: CPU share (% of
    one core), lag p50/p99 (ms, None when it measured none), stalls (since its start) and the longest
    stall of the last period (ms); and why it is overloaded ("" when it is not). (None, "") for a
    service whose health has no load figures."""
    c = {k: v for k, v in counters.items() if isinstance(k, str) and _int(v) is not None}
    if "cpu_permille" not in c:
        return None, ""
    lag = c.get("lag_n", 0) > 0
    view = {"cpu_pct": round(c["cpu_permille"] / 10, 1),
            "lag_p50_ms": round(c.get("lag_p50_us", 0) / 1e3, 1) if lag else None,
            "lag_p99_ms": round(c.get("lag_p99_us", 0) / 1e3, 1) if lag else None,
            "stalls": c.get("stalls", 0), "stall_max_ms": c.get("stall_max_ms", 0)}
    return view, live_overload(c)


@dataclass
class Stream:
    """One data key as this view sees it."""

    topic: str
    latest: dict[str, Any] = field(default_factory=dict)
    last_rx: float = 0.0  # monotonic time of the newest sample
    received: int = 0  # samples this view decoded or drained
    malformed: int = 0  # samples whose fields contradict each other (a tip's magnitude not |force|)
    rate_hz: float = 0.0
    _win_t: float = 0.0
    _win_seq: int | None = None
    _win_n: int = 0
    history: deque[float] = field(default_factory=lambda: deque(maxlen=600))

    def update_rate(self, now: float, seq: int | None) -> None:
        if self._win_t == 0.0:
            self._win_t, self._win_seq, self._win_n = now, seq, self.received
            return
        dt = now - self._win_t
        if dt < 0.5:
            return
        if seq is not None and self._win_seq is not None and seq >= self._win_seq:
            self.rate_hz = (seq - self._win_seq) / dt
        else:
            self.rate_hz = (self.received - self._win_n) / dt
        self._win_t, self._win_seq, self._win_n = now, seq, self.received


class SessionWatch:
    """Read-only subscriptions to one session and the picture built from them (see module doc)."""

    def __init__(self, session: zenoh.Session, keys: Keys, *, ring: int = 2048, history: int = 600) -> None:
        self.session = session
        self.keys = keys
        self.started = time.monotonic()
        self.streams: dict[str, Stream] = {}
        self._history = history
        self._lock = threading.Lock()
        self._alive: dict[str, bool] = {}  # "service/name" -> alive
        self._alive_since: dict[str, float] = {}
        self._small: dict[str, tuple[float, bytes]] = {}  # key -> (monotonic rx, payload)
        # every trial event (not only the newest), for views that mark them: (wall rx ns, payload)
        self._events: deque[tuple[int, bytes]] = deque(maxlen=256)
        self._subs: list[Any] = []
        self.ever_connected = False
        p = keys.prefix
        for ke in (f"{p}/*/measured_cf", keys.measured_js):
            self._subs.append(session.declare_subscriber(ke, zenoh.handlers.RingChannel(ring)))
        self._rings = list(self._subs)
        for ke in (keys.health(), f"{p}/*/status", keys.tip_alarm, keys.trial_event):
            self._subs.append(session.declare_subscriber(ke, self._on_small))
        self._subs.append(session.liveliness().declare_subscriber(keys.alive(), self._on_alive, history=True))

    # --- zenoh threads: store and return ---------------------------------------------------------

    def _on_small(self, sample: zenoh.Sample) -> None:
        payload = sample.payload.to_bytes()
        key = str(sample.key_expr)
        with self._lock:
            self._small[key] = (time.monotonic(), payload)
            if key == self.keys.trial_event:
                self._events.append((time.time_ns(), payload))

    def _on_alive(self, sample: zenoh.Sample) -> None:
        rest = str(sample.key_expr)[len(self.keys.prefix) + len("/alive/"):]
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            self._alive[rest] = alive
            if alive:
                self._alive_since[rest] = time.monotonic()

    # --- the view's thread -----------------------------------------------------------------------

    def poll(self) -> None:
        """Drain the data rings (never blocks) and update streams; call at the redraw rate."""
        now = time.monotonic()
        for ring in self._rings:
            newest: dict[str, zenoh.Sample] = {}
            counts: dict[str, int] = {}
            while True:
                try:
                    s = ring.try_recv()
                except Exception:  # the subscriber is gone (session closing)
                    break
                if s is None:
                    break
                k = str(s.key_expr)
                newest[k] = s
                counts[k] = counts.get(k, 0) + 1
            for k, s in newest.items():
                self._take(k, s, counts[k], now)
        for st in self.streams.values():
            if now - st.last_rx > 2.0:
                st.rate_hz = 0.0

    def _take(self, key: str, sample: zenoh.Sample, n: int, now: float) -> None:
        topic = key[len(self.keys.prefix):]
        st = self.streams.get(topic)
        if st is None:
            st = self.streams[topic] = Stream(topic, history=deque(maxlen=self._history))
        st.received += n
        st.last_rx = now
        d = _decode_map(sample.payload.to_bytes())
        seq = None
        if d is not None and tip_disagreement(d.get("magnitude"), d.get("force", ()), d.get("wrench")):
            st.malformed += 1  # a tip whose magnitude is not |force|: some peer's mistake, not drawn
            d = None
        if d is not None:
            seq_v = d.get("seq")
            seq = seq_v if isinstance(seq_v, int) and not isinstance(seq_v, bool) else None
            st.latest = {k: _jsonable(d[k]) for k in _SHOW if k in d}
            if "flags" in st.latest:
                st.latest["flags"] = _texts(st.latest["flags"])
            st.latest["stamp"] = d.get("stamp") if isinstance(d.get("stamp"), int) else None
            mag = _num(d.get("magnitude"))
            if mag is None:
                f = _vec(d.get("force"))
                mag = _num(math.hypot(*f)) if f else None  # None when a huge force overflows
            if mag is not None:
                st.history.append(mag)
                st.latest["magnitude"] = mag
        st.update_rate(now, seq)

    # --- what the views show ---------------------------------------------------------------------

    def connected(self) -> bool:
        try:
            ok = bool(list(self.session.info.routers_zid()))
        except Exception:
            return False
        self.ever_connected = self.ever_connected or ok
        return ok

    def snapshot(self, sparkline: int = 60) -> dict[str, Any]:
        """Everything a view shows, JSON-ready (no NaN, no bytes)."""
        now = time.monotonic()
        with self._lock:
            alive = dict(self._alive)
            small = dict(self._small)
        p = self.keys.prefix
        services: dict[str, dict[str, Any]] = {}
        for who, is_alive in alive.items():
            services[who] = {"alive": is_alive}
        statuses: dict[str, dict[str, Any]] = {}
        alarm: dict[str, Any] | None = None
        last_event: dict[str, Any] | None = None
        for key, (rx, payload) in small.items():
            d = _decode_map(payload)
            if d is None:
                continue
            age = round(now - rx, 3)
            if key.startswith(f"{p}/health/"):
                who = key[len(p) + len("/health/"):]
                raw = d.get("counters")
                counters: dict[Any, Any] = raw if isinstance(raw, dict) else {}
                entry = services.setdefault(who, {"alive": False})
                load, overloaded = load_view(counters)
                entry.update({
                    "load": load, "overloaded": overloaded,
                    "state": _text(d.get("state"), "?"), "rate_hz": _num(d.get("rate_hz")),
                    "counters": _jsonable(counters),
                    "losses": {str(k): v for k, v in counters.items() if isinstance(v, int) and not isinstance(v, bool)
                               and any(w in str(k).lower() for w in LOSS_WORDS)},
                    "last_error": _text(d.get("last_error")), "health_age_s": age,
                })
            elif key == self.keys.tip_alarm:
                alarm = {k: _jsonable(d.get(k)) for k in ("state", "magnitude", "warn_level", "limit_level", "flags")
                         if k in d}
                alarm |= {k: f(alarm[k]) for k, f in (("state", _text), ("flags", _texts)) if k in alarm}
                alarm["age_s"] = age
                if age > 2.0:
                    alarm["state"] = "silent"
            elif key == self.keys.trial_event:
                last_event = {k: _jsonable(v) for k, v in d.items()}
            elif key.endswith("/status"):
                svc = key[len(p) + 1: -len("/status")]
                statuses[svc] = {**_jsonable(d), "age_s": age}
        streams = {}
        for topic, st in sorted(self.streams.items()):
            streams[topic] = {"rate_hz": round(st.rate_hz, 1), "age_s": round(now - st.last_rx, 3),
                              "received": st.received, "malformed": st.malformed, "latest": st.latest}
        tip_stream = self.streams.get(Topics.TIP)
        tip: dict[str, Any] = {"magnitude": None, "sparkline": [], "alarm": alarm}
        if tip_stream is not None:
            tip.update({"magnitude": tip_stream.latest.get("magnitude"), "force": tip_stream.latest.get("force"),
                        "flags": tip_stream.latest.get("flags"), "rate_hz": round(tip_stream.rate_hz, 1),
                        "sparkline": [round(x, 4) for x in list(tip_stream.history)[-sparkline:]]})
        comp = statuses.get("compensator", {})
        rec = statuses.get("recorder", {})
        calibration = {"id": comp.get("calibration") or (tip_stream.latest.get("calibration") if tip_stream else None),
                       "state": comp.get("state")}
        trial = {"state": rec.get("state"), "trial": rec.get("trial"), "label": rec.get("label"),
                 "elapsed_s": _num(rec.get("elapsed_s")), "messages": rec.get("messages"),
                 "last_status": _text(rec.get("last_status")), "last_event": last_event}
        # what the views warn about: services overloaded now, and a last trial marked so by the recorder
        overload = [f"{who}: {s['overloaded']}" for who, s in sorted(services.items())
                    if s.get("alive") and s.get("overloaded")]
        if trial["last_status"] == "overloaded":
            tid = _text(rec.get("trial"))
            overload.insert(0, f"last trial {tid} overloaded: `fsd trials show {tid}` has the figures"
                            if rec.get("state") == "idle" else "the last trial was overloaded (fsd trials list)")
        return {
            "session": self.keys.session,
            "connected": self.connected(),
            "stamp": time.time_ns(),
            "uptime_s": round(now - self.started, 3),
            "services": dict(sorted(services.items())),
            "streams": streams,
            "tip": tip,
            "calibration": calibration,
            "trial": trial,
            "statuses": statuses,
            "overload": overload,
        }

    def take_trial_events(self) -> list[dict[str, Any]]:
        """Trial events received since the last call, oldest first (at most the newest 256), each a
        JSON-ready map of the event's fields plus `rx_ns` (this host's wall clock at receipt)."""
        with self._lock:
            got = list(self._events)
            self._events.clear()
        out = []
        for rx_ns, payload in got:
            d = _decode_map(payload)
            if d is not None:
                out.append({**{str(k): _jsonable(v) for k, v in d.items()}, "rx_ns": rx_ns})
        return out

    def series(self, topic: str, n: int) -> list[float]:
        st = self.streams.get(topic)
        return [] if st is None else list(st.history)[-n:]

    def close(self) -> None:
        for s in reversed(self._subs):
            with contextlib.suppress(Exception):
                s.undeclare()
        self._subs.clear()
