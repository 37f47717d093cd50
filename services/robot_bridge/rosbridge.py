"""`rosbridge` adapter: the REMS robot's CRTK topics over rosbridge (ROS 1) with roslibpy (docs/robot.md).

Reads `<namespace>/measured_cp` (geometry_msgs/PoseStamped, or TransformStamped in older CRTK; position
in pose units, scaled by `position_scale` to m), and when published `measured_js` (sensor_msgs/JointState
with joints named `roll` and `tilt`) and `operating_state` (crtk_msgs/OperatingState, or
crtk_msgs/operating_state before CRTK 1.1). Every valid `measured_cp` gives one state
x, y, z (m), roll, tilt (rad) in the session's `rig.roll_tilt_convention` (fsd_common/kinematics.py;
roll-tilt R = Rx(roll) Ry(tilt) without a rig section): from `measured_js` when it carries roll and
tilt and is fresh, otherwise from the pose's quaternion (quat -> matrix -> roll_tilt in that
convention). A pose whose orientation is not of the convention's form (R[0,1] for roll-tilt, R[1,0]
for tilt-roll beyond OFF_CONVENTION_TOL: a yaw, or a robot composing its joints the other way) is
counted `off_convention` and logged once; roll/tilt are then a projection.
A pose takes the joint state nearest its own header.stamp (both are the robot's clock), so a burst of
held messages pairs each pose with its own joints, not the burst's last; without stamps, the newest.
A pose that is more than half a joint-state period newer than the newest joint state waits (at most
JS_WAIT_S) for the next one, which will be nearer, unless joint states have stopped.
`enabled` is `operating_state.state == "ENABLED"` (True when `operating_state` is configured as '').
The stamp is the pose's `header.stamp` moved onto the host clock by the least-delayed message of the
last 10 s (`timebase.ClockPin`, as the `udp` adapter does): a burst that a stalled network, rosbridge or
reactor delivers at once keeps the robot's spacing. Only the robot clock's rate is trusted, not its
setting. A pose without a usable header stamp (zero, missing, not numbers) is stamped with its
receive time, taken in the roslibpy callback, and counted `unstamped`.

roslibpy (Twisted transport) has one reactor per process that cannot be restarted: run one adapter per
process (`fsd run robot-bridge`), and it calls `terminate()` once at exit. Callbacks run on the single
reactor thread, so they only queue the message; parsing and publishing happen on the adapter's thread.
ROS 1 rosbridge sends no error for a subscription with a wrong type, so topic types are checked with
rosapi (`/rosapi/topic_type`) on every (re)connection, re-checked while data is missing, and a
staleness watchdog reports missing data in `last_error`.
"""

from __future__ import annotations

import itertools
import logging
import math
import statistics
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from fsd_common import kinematics
from fsd_common.errors import ConfigError
from fsd_common.robot_udp import JOINT_NAMES
from fsd_common.timebase import ClockPin

log = logging.getLogger(__name__)

POSE_STAMPED = "geometry_msgs/PoseStamped"
TRANSFORM_STAMPED = "geometry_msgs/TransformStamped"
JOINT_STATE = "sensor_msgs/JointState"
OPERATING_STATE = "crtk_msgs/OperatingState"
OPERATING_STATE_OLD = "crtk_msgs/operating_state"

# accepted types per role; the first is what we subscribe with when rosapi cannot tell
ACCEPTED_TYPES: dict[str, tuple[str, ...]] = {
    "measured_cp": (POSE_STAMPED, TRANSFORM_STAMPED),
    "measured_js": (JOINT_STATE,),
    "operating_state": (OPERATING_STATE, OPERATING_STATE_OLD),
}

RECONNECT_INITIAL_S = 0.5  # roslibpy default 1 s, growing x e up to 3600 s
RECONNECT_MAX_S = 2.0
CONNECT_WAIT_S = 1.0  # how long run() waits for the first connection before entering its loop
TYPE_LOOKUP_TIMEOUT_S = 2.0
RECHECK_S = 5.0  # re-ask topic types this often while a type is unknown or data is missing
QUEUE_LENGTH = 1000  # messages buffered between the reactor thread and ours (overflow is counted)
JS_HISTORY = 256  # joint states kept for pairing with poses by header.stamp (> 1 s at the REMS' 100 Hz)
JS_WAIT_S = 0.05  # how long a pose waits for the joint state sent after it (covers a stalled reactor)
# |R[0,1]| (roll-tilt) or |R[1,0]| (tilt-roll) above this: the orientation is not of the session's form
OFF_CONVENTION_TOL = 1e-3
_FORMS = {"roll-tilt": "Rx(roll) @ Ry(tilt)", "tilt-roll": "Ry(tilt) @ Rx(roll)"}
_ZERO_ELEMENT = {"roll-tilt": "R[0,1]", "tilt-roll": "R[1,0]"}


@dataclass
class _Stream:
    """One subscribed ROS topic: its role, full name, subscription and the queue its callback fills."""

    role: str
    name: str
    accepted: tuple[str, ...]
    queue: deque[tuple[int, Any]] = field(default_factory=lambda: deque(maxlen=QUEUE_LENGTH))
    topic: Any = None  # roslibpy.Topic while subscribed
    type: str = ""  # the type we subscribed with
    resolved: bool = False  # rosapi confirmed `type`
    lookup_at: float = -math.inf  # monotonic time of the last type request
    lookup_pending: bool = False
    problem: str = ""  # why the type is not confirmed (for last_error)


class Adapter:
    def __init__(self, robot: dict[str, Any], sink: Any, stop: threading.Event) -> None:
        self.host: str = robot["host"]
        self.port: int = int(robot["port"])
        self.url = f"ws://{self.host}:{self.port}"
        self.sink = sink
        self.stop = stop
        self.scale = float(robot["position_scale"])
        # the session's rig.roll_tilt_convention (run() passes it in the robot mapping): the form the
        # pose's orientation is checked against and roll/tilt are read in when measured_js lacks them
        self.convention = str(robot.get("roll_tilt_convention") or kinematics.ROLL_TILT)
        if self.convention not in _FORMS:
            raise ConfigError("session config", "rig.roll_tilt_convention",
                              f"must be one of {', '.join(_FORMS)}, got {self.convention!r}")
        self.stale_after_s = float(robot["stale_after_s"])
        ns = "/" + str(robot["namespace"]).strip("/")
        self.streams: dict[str, _Stream] = {}
        for role in ("measured_cp", "measured_js", "operating_state"):
            rel = str(robot.get(role) or "").strip()
            if rel:
                name = rel if rel.startswith("/") else f"{ns.rstrip('/')}/{rel}"
                self.streams[role] = _Stream(role, name, ACCEPTED_TYPES[role])
        if "measured_cp" not in self.streams:
            raise ConfigError("session config", "robot.measured_cp", "adapter rosbridge needs the pose topic")
        self._wake = threading.Event()
        self._lookups: deque[tuple[str, str | None, str]] = deque()  # (role, type or None, error)
        # connection bookkeeping: written on the reactor thread, read on ours
        self._connects = 0
        self._losses = 0
        self._connected = False
        # latest derived state (our thread only)
        # recent joint states (header.stamp or 0, time.time_ns() of arrival, roll, tilt), oldest first
        self._js: deque[tuple[int, int, float, float]] = deque(maxlen=JS_HISTORY)
        self._enabled = "operating_state" not in self.streams
        self._last_cp = time.monotonic()
        self._stale = False
        self._own_error = ""
        self._warned_convention = False
        self._pin = ClockPin()  # header.stamp (the robot's clock) -> host clock
        extra = sink.counters.extra
        for k in ("connects", "disconnects", "stale_events", "type_lookup_failures", "wrong_type",
                  "off_convention", "js_samples", "js_without_roll_tilt", "state_samples", "unstamped",
                  "clock_resets"):
            extra.setdefault(k, 0)

    # --- the adapter thread ----------------------------------------------------------------------

    def run(self) -> None:
        import roslibpy
        from roslibpy.comm import select_factory
        from twisted.internet import reactor

        if getattr(reactor, "_startedBefore", False) and not reactor.running:
            raise RuntimeError("the Twisted reactor of this process was already stopped (roslibpy allows one "
                               "per process): run the rosbridge robot bridge in its own process")
        factory_cls = select_factory("twisted")
        factory_cls.set_initial_delay(RECONNECT_INITIAL_S)
        factory_cls.set_max_delay(RECONNECT_MAX_S)
        ros = roslibpy.Ros(self.host, self.port, transport="twisted")
        ros.factory.noisy = False  # no "Starting factory" / "Will retry" lines every 2 s during an outage
        ros.on("ready", self._on_ready)
        ros.on("close", self._on_close)
        log.info("robot-bridge: rosbridge %s, %s", self.url,
                 ", ".join(f"{s.role}={s.name}" for s in self.streams.values()))
        try:
            try:
                ros.run(timeout=CONNECT_WAIT_S)
            except roslibpy.core.RosTimeoutError:
                log.warning("robot-bridge: rosbridge %s not reachable yet; retrying", self.url)
            handled_connects = 0
            while not self.stop.is_set():
                self._wake.wait(0.005 if self.streams["measured_cp"].queue else 0.05)  # a pose may wait
                self._wake.clear()
                now = time.monotonic()
                if self._connects != handled_connects and self._connected:
                    handled_connects = self._connects
                    for s in self.streams.values():  # a new connection: the robot may have restarted
                        s.resolved, s.lookup_pending, s.lookup_at = False, False, -math.inf
                self._types(ros, now)
                self._drain()
                self._watchdog(time.monotonic())
        finally:
            for s in self.streams.values():
                if s.topic is not None and self._connected:
                    s.topic.unsubscribe()
            ros.terminate()

    def _types(self, ros: Any, now: float) -> None:
        """Ask rosapi for topic types; subscribe with the confirmed type (or the default if it cannot say)."""
        c = self.sink.counters
        while self._lookups:
            role, typ, err = self._lookups.popleft()
            s = self.streams[role]
            s.lookup_pending = False
            if typ is None:
                c.extra["type_lookup_failures"] += 1
                s.problem = f"type of {s.name} unknown ({err}); assuming {s.accepted[0]}"
                if s.topic is None:
                    self._subscribe(ros, s, s.accepted[0])
            elif typ in s.accepted:
                s.resolved, s.problem = True, ""
                if typ != s.type:
                    self._subscribe(ros, s, typ)
            elif typ == "":
                s.problem = f"{s.name} is not published (yet)"
                if s.topic is None:
                    self._subscribe(ros, s, s.accepted[0])
            else:
                c.extra["wrong_type"] += 1
                s.problem = f"{s.name} has type {typ}, expected {' or '.join(s.accepted)}"
                c.last_error = s.problem
                log.warning("robot-bridge: %s", s.problem)
                self._unsubscribe(s)
        if not self._connected:
            return
        for s in self.streams.values():
            if s.lookup_pending:
                if now - s.lookup_at > TYPE_LOOKUP_TIMEOUT_S:
                    s.lookup_pending = False
                    self._lookups.append((s.role, None, "rosapi did not answer"))
                    self._wake.set()
                continue
            never = s.lookup_at == -math.inf
            recheck = not s.resolved or (s.role == "measured_cp" and self._stale)
            if never or (recheck and now - s.lookup_at >= RECHECK_S):
                self._lookup(ros, s, now)

    def _lookup(self, ros: Any, s: _Stream, now: float) -> None:
        import roslibpy

        s.lookup_at, s.lookup_pending = now, True
        role = s.role

        def ok(resp: Any) -> None:  # reactor thread
            typ = resp.get("type") if hasattr(resp, "get") else None
            self._lookups.append((role, typ if isinstance(typ, str) else None, "bad rosapi answer"))
            self._wake.set()

        def failed(err: Any) -> None:  # reactor thread
            self._lookups.append((role, None, f"rosapi: {err}"[:200]))
            self._wake.set()

        svc = roslibpy.Service(ros, "/rosapi/topic_type", "rosapi/TopicType")
        svc.call(roslibpy.ServiceRequest({"topic": s.name}), ok, failed)

    def _subscribe(self, ros: Any, s: _Stream, typ: str) -> None:
        import roslibpy

        self._unsubscribe(s)  # before the new one: unsubscribe drops every listener of the topic name
        # poses and joint states keep every message (each pose is paired with its own joints);
        # for operating_state only the newest matters
        s.topic = roslibpy.Topic(ros, s.name, typ, queue_length=1 if s.role == "operating_state" else 0)
        s.type = typ
        s.topic.subscribe(self._callback(s))
        log.info("robot-bridge: subscribed %s [%s]", s.name, typ)

    @staticmethod
    def _unsubscribe(s: _Stream) -> None:
        if s.topic is not None:
            s.topic.unsubscribe()
        s.topic, s.type = None, ""

    def _callback(self, s: _Stream) -> Callable[[Any], None]:
        q, wake, counters = s.queue, self._wake, self.sink.counters

        def on_message(msg: Any) -> None:  # reactor thread: queue and return
            if len(q) == q.maxlen:
                counters.overflow += 1
            q.append((time.time_ns(), msg))
            wake.set()

        return on_message

    def _drain(self) -> None:
        c = self.sink.counters
        st = self.streams.get("operating_state")
        if st is not None:
            while st.queue:
                _, msg = st.queue.popleft()
                try:
                    state = msg["state"]
                    if not isinstance(state, str):
                        raise TypeError(f"state is {type(state).__name__}")
                except (KeyError, TypeError) as exc:
                    self._malformed(st, exc)
                    continue
                c.extra["state_samples"] += 1
                self._enabled = state == "ENABLED"
        js = self.streams.get("measured_js")
        if js is not None:
            while js.queue:
                js_received_ns, msg = js.queue.popleft()
                try:
                    names = list(msg["name"])
                    pos = msg["position"]
                    if "roll" not in names or "tilt" not in names:
                        c.extra["js_without_roll_tilt"] += 1
                        continue
                    roll, tilt = _num(pos[names.index("roll")]), _num(pos[names.index("tilt")])
                except (KeyError, TypeError, ValueError, IndexError) as exc:
                    self._malformed(js, exc)
                    continue
                c.extra["js_samples"] += 1
                self._js.append((header_ns(msg), js_received_ns, roll, tilt))
        cp = self.streams["measured_cp"]
        while cp.queue:
            received_ns, msg = cp.queue[0]
            robot_ns = header_ns(msg)
            if self._awaits_joints(received_ns, robot_ns):
                break
            cp.queue.popleft()
            try:
                position, orientation = _pose(msg)
                xyz = tuple(_num(position[k]) * self.scale for k in "xyz")
                R = kinematics.quat_to_matrix(*(_num(orientation[k]) for k in "xyzw"))
            except (KeyError, TypeError, ValueError, AttributeError) as exc:
                self._malformed(cp, exc)
                continue
            off = kinematics.off_convention(R, self.convention)
            if abs(off) > OFF_CONVENTION_TOL:
                c.extra["off_convention"] += 1
                if not self._warned_convention:
                    self._warned_convention = True
                    log.warning("robot-bridge: %s orientation is not %s (%s = %.4f; rig.roll_tilt_convention "
                                "is %s): roll/tilt are a projection; check the robot's base and tool frames and "
                                "the session's convention (docs/robot.md)", cp.name, _FORMS[self.convention],
                                _ZERO_ELEMENT[self.convention], off, self.convention)
            roll, tilt = self._joints_for(robot_ns) or kinematics.roll_tilt(R, self.convention)
            self._last_cp = time.monotonic()
            stamp = self._pin.stamp(robot_ns, received_ns)  # receipt when unstamped or frozen
            c.extra["clock_resets"], c.extra["unstamped"] = self._pin.resets, self._pin.unstamped
            self.sink(JOINT_NAMES, (*xyz, roll, tilt), (), self._enabled, stamp=stamp)

    def _awaits_joints(self, received_ns: int, robot_ns: int) -> bool:
        """Whether a pose received at `received_ns`, stamped `robot_ns` (0: unstamped), should wait for the
        next joint state: only when that one will be nearer to it than the newest (which is more than half
        a joint-state period older than the pose), joint states still come (one within `stale_after_s`),
        and the pose has waited less than JS_WAIT_S. Clock: header.stamp when both carry one, else arrival."""
        if len(self._js) < 2:
            return False  # no period to judge by: take what there is
        now = time.time_ns()
        if now - self._js[-1][1] > self.stale_after_s * 1e9 or now - received_ns >= JS_WAIT_S * 1e9:
            return False
        col, ref = (0, robot_ns) if robot_ns and self._js[-1][0] else (1, received_ns)
        recent = [js[col] for js in itertools.islice(reversed(self._js), 9)][::-1]  # the newest nine
        period = statistics.median(b - a for a, b in itertools.pairwise(recent))
        return ref - recent[-1] > period / 2

    def _joints_for(self, robot_ns: int) -> tuple[float, float] | None:
        """(roll, tilt) of the joint state for a pose stamped `robot_ns` (0: unstamped): the one nearest
        in header.stamp when both are stamped, else the newest by arrival; None when that is more than
        `stale_after_s` away (the pose's own orientation is used then)."""
        if not self._js:
            return None
        stale_ns = self.stale_after_s * 1e9
        newest = self._js[-1]
        if robot_ns and newest[0]:
            best = None
            for js_ns, _, roll, tilt in reversed(self._js):  # newest first; stamps grow with arrival
                d = abs(js_ns - robot_ns)
                if best is None or d < best[0]:
                    best = (d, roll, tilt)
                if js_ns <= robot_ns:  # older ones are farther
                    break
            return (best[1], best[2]) if best is not None and best[0] <= stale_ns else None
        if time.time_ns() - newest[1] <= stale_ns:
            return newest[2], newest[3]
        return None

    def _malformed(self, s: _Stream, exc: BaseException) -> None:
        c = self.sink.counters
        c.malformed += 1
        c.last_error = f"malformed {s.name}: {type(exc).__name__}: {exc}"[:300]
        if c.malformed <= 3 or c.malformed % 1000 == 0:
            log.warning("robot-bridge: %s (%d so far)", c.last_error, c.malformed)

    def _watchdog(self, now: float) -> None:
        c = self.sink.counters
        c.reconnects = max(0, self._connects - 1)
        c.extra["connects"] = self._connects
        c.extra["disconnects"] = self._losses
        age = now - self._last_cp
        stale = age > self.stale_after_s
        if stale and not self._stale:
            c.extra["stale_events"] += 1
        self._stale = stale
        if stale:
            cp = self.streams["measured_cp"]
            if not self._connected:
                what = (f"connection to rosbridge {self.url} lost" if self._losses else
                        f"cannot connect to rosbridge {self.url}") + f"; retrying every <= {RECONNECT_MAX_S:g} s"
            else:
                hint = f": {cp.problem}" if cp.problem else (" (subscribed)" if cp.topic is not None else "")
                what = f"no {cp.name} [{cp.type or '?'}] for {age:.1f} s{hint}"
            c.last_error = self._own_error = what  # the current problem outranks an older one
        elif self._own_error and c.last_error == self._own_error:
            c.last_error = ""
            self._own_error = ""

    # --- reactor thread --------------------------------------------------------------------------

    def _on_ready(self, _proto: Any) -> None:
        self._connects += 1
        self._connected = True
        self._wake.set()

    def _on_close(self, _proto: Any) -> None:
        if self._connected:
            self._losses += 1
        self._connected = False
        self._wake.set()


def _num(v: Any) -> float:
    """A finite JSON number (rosbridge sends NaN/Inf as null)."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise TypeError(f"expected a number, got {v!r}")
    f = float(v)
    if not math.isfinite(f):
        raise ValueError(f"non-finite number {v!r}")
    return f


def header_ns(msg: Any) -> int:
    """`header.stamp` in ns (ROS 1 `secs`/`nsecs`, ROS 2 `sec`/`nanosec`); 0 when it is missing, zero
    or not a time: the caller then stamps on receipt."""
    try:
        st = msg["header"]["stamp"]
        secs, nsecs = (st["secs"], st["nsecs"]) if "secs" in st else (st["sec"], st["nanosec"])
    except (KeyError, TypeError):
        return 0
    if not all(type(v) is int for v in (secs, nsecs)) or secs < 0 or not 0 <= nsecs < 1_000_000_000:
        return 0
    return secs * 1_000_000_000 + nsecs


def _pose(msg: Any) -> tuple[Any, Any]:
    """(position, orientation) dicts of a PoseStamped or TransformStamped message."""
    if "pose" in msg:
        return msg["pose"]["position"], msg["pose"]["orientation"]
    if "transform" in msg:
        return msg["transform"]["translation"], msg["transform"]["rotation"]
    raise KeyError("neither pose nor transform")
