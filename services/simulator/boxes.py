"""Simulated hardware that speaks the real protocols: a Net F/T box (RDT over UDP + netftapi2.xml over
HTTP) and a robot controller (the `udp` robot protocol). Bridges under test cannot tell them from
the real thing, so tests exercise the production code path.

Both read the world from a `Scene` (services/simulator/scene.py), which owns the clock.
"""

from __future__ import annotations

import logging
import random
import socket
import threading
import time
from dataclasses import dataclass, field
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any, Protocol

from fsd_common import netft, robot_udp
from fsd_common.errors import ProtocolError
from services.simulator.forcelimit import ForceLimit, ForcePredictor, decide
from services.simulator.physics import SensorSpec

TICK_NS = -(-1_000_000_000 // netft.FT_RATE_HZ)  # one tick of the box's 7 kHz counter, rounded up

log = logging.getLogger(__name__)


class Scene(Protocol):
    """What the simulated hardware asks the world."""

    def now_ns(self) -> int: ...

    def wrench(self, sensor: str, t_ns: int) -> tuple[float, float, float, float, float, float]:
        """True wrench on `sensor` at t (N, N·m, sensor frame), before the box's noise and counts."""
        ...

    def robot_state(self, t_ns: int) -> tuple[bool, tuple[float, ...], tuple[float, ...]]:
        """(enabled, positions, velocities) in robot_udp.JOINT_NAMES order."""
        ...

    def on_record(self, sensor: str, rdt_seq: int, ft_seq: int, t_ns: int) -> None:
        """Called for every record a box emits (the simulator publishes ground truth from it)."""
        ...


class LimitedScene(Protocol):
    """What a scene offers the controller for force-limited drilling (optional: RigScene and
    ConstantScene have it; a scene without it never limits)."""

    def force_limit(self, t_ns: int) -> ForceLimit | None:
        """The wall in force at t_ns (None: no limiting, the controller ignores feedback)."""
        ...

    def feedback(self, t_ns: int, scale: float, hold: bool) -> None:
        """From t_ns on the admittance velocity along the tool axis is scaled by `scale`; `hold`: still."""
        ...


@dataclass
class BoxFaults:
    """Injected faults; all off by default. Changing them while running is safe."""

    loss: float = 0.0          # probability a record is generated but never sent (a lost datagram)
    junk_hz: float = 0.0       # junk datagrams per second, sent between records
    status_error: float = 0.0  # probability a record carries a nonzero status word
    status_word: int = netft.STATUS_ERROR_SUMMARY | netft.STATUS_SATURATION


@dataclass
class BoxCounters:
    generated: int = 0  # records the box produced (rdt_seq values), sent or dropped by `loss`
    sent: int = 0
    dropped: int = 0
    junk: int = 0
    unsent: int = 0  # records of a part-filled buffered datagram that a start or stop request discarded
    status_errors: int = 0
    commands: list[tuple[int, int]] = field(default_factory=list)  # (command, sample_count) received


class SimNetFTBox:
    """One Net F/T box: RDT UDP server at (host, port), HTTP calibration page at http_port.

    Ports may be 0 (tests): the bound ports are `self.port` and `self.http_port` after start().
    """

    def __init__(
        self,
        sensor: str,
        scene: Scene,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        http_port: int | None = 0,
        rate_hz: float = 100.0,
        calibration: netft.Calibration | None = None,
        product: str = "Nano43",
        noise_counts: float = 0.0,
        seed: int = 0,
        faults: BoxFaults | None = None,
        spec: SensorSpec | None = None,
        rdt_buffer_size: int = 1,
    ) -> None:
        """`spec` (optional): the transducer behind the box (rig simulator): Gaussian noise in N/N·m,
        quantisation to its resolution and saturation at its range (status word flags it), before the
        conversion to counts; `noise_counts` adds count noise on top. `rdt_buffer_size`: records per
        datagram after a buffered-mode start request (the box's "RDT buffer size", comrdtbsiz)."""
        if not 1 <= rate_hz <= 7000:
            raise ValueError(f"Net F/T output rate must be 1..7000 Hz, got {rate_hz}")
        if not 1 <= rdt_buffer_size <= netft.MAX_BUFFER:
            raise ValueError(f"RDT buffer size must be 1..{netft.MAX_BUFFER}, got {rdt_buffer_size}")
        self.rdt_buffer_size = rdt_buffer_size
        self._per_datagram = 1  # records per datagram of the current stream (k in buffered mode)
        self._pending: list[bytes] = []  # records of the datagram being filled
        self.sensor = sensor
        self.scene = scene
        self.host = host
        self.port = port
        self.http_port = http_port
        self.rate_hz = rate_hz
        self.calibration = calibration or netft.Calibration(1_000_000, 1_000, "N", "Nmm", product=product)
        self.product = product
        self.noise_counts = noise_counts
        self.faults = faults or BoxFaults()
        self.spec = spec
        self.counters = BoxCounters()
        self._rng = random.Random(f"{seed}:{sensor}")
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._client: tuple[str, int] | None = None
        self._remaining = 0  # records left for a finite sample_count; -1 = until stopped
        self._rdt_seq = 0
        self._power_on_ns = scene.now_ns()
        self._last_t_ns = 0  # the newest record's time: records never go back in time (see _emit)
        self._last_wrench: tuple[float, ...] = ()  # the last wrench converted to counts, and its counts
        self._last_counts: tuple[int, ...] = ()
        self._down_until = 0.0
        self._silent_until = 0.0
        self._threads: list[threading.Thread] = []
        self._http: ThreadingHTTPServer | None = None
        self._cmd_event = threading.Condition()

    # --- lifecycle --------------------------------------------------------------------------------

    def start(self) -> SimNetFTBox:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4 << 20)
        self._sock.bind((self.host, self.port))
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        if self.http_port is not None:
            self._http = ThreadingHTTPServer((self.host, self.http_port), _handler_for(self))
            self._http.daemon_threads = True
            self.http_port = self._http.server_address[1]
            self._threads.append(threading.Thread(target=self._http.serve_forever, kwargs={"poll_interval": 0.1},
                                                  name=f"box-http-{self.sensor}", daemon=True))
        self._threads.append(threading.Thread(target=self._loop, name=f"box-{self.sensor}", daemon=True))
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._http is not None:
            self._http.shutdown()
            self._http.server_close()
        for t in self._threads:
            t.join(timeout=2)
        self._sock.close()

    def __enter__(self) -> SimNetFTBox:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # --- fault injection --------------------------------------------------------------------------

    def silence(self, seconds: float) -> None:
        """Stop sending (but keep the client) for `seconds`: a cable pulled and plugged back."""
        self._silent_until = time.monotonic() + seconds

    def reboot(self, downtime_s: float = 0.3) -> None:
        """Power-cycle: forget the client, restart ft_sequence, ignore requests while down."""
        with self._lock:
            self._client = None
            self._down_until = time.monotonic() + downtime_s
            self._power_on_ns = self.scene.now_ns() + int(downtime_s * 1e9)

    def send_junk(self, data: bytes) -> None:
        """Send one arbitrary datagram to the current client (tests)."""
        with self._lock:
            client = self._client
        if client is not None:
            self._sock.sendto(data, client)
            self.counters.junk += 1

    @property
    def streaming(self) -> bool:
        return self._client is not None

    def wait_for_command(self, command: int, timeout: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout
        with self._cmd_event:
            while not any(c == command for c, _ in self.counters.commands):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cmd_event.wait(left)
        return True

    def wait_for_client(self, timeout: float = 2.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._client is not None:
                return True
            time.sleep(0.005)
        return False

    # --- the box ----------------------------------------------------------------------------------

    def _handle_requests(self) -> None:
        while True:
            try:
                data, addr = self._sock.recvfrom(64)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if time.monotonic() < self._down_until:
                continue
            try:
                command, count = netft.decode_request(data)
            except ProtocolError:
                continue  # a real box ignores what it does not understand
            with self._cmd_event:
                self.counters.commands.append((command, count))
                self._cmd_event.notify_all()
            with self._lock:
                if command in (netft.CMD_START_REALTIME, netft.CMD_START_BUFFERED, netft.CMD_START_MULTI):
                    self._client = addr
                    self._per_datagram = self.rdt_buffer_size if command == netft.CMD_START_BUFFERED else 1
                    self._discard_pending()
                    self._rdt_seq = 0  # restarts at 1 on every start request
                    self._remaining = count if count > 0 else -1
                    self._next_due = time.monotonic()
                elif command == netft.CMD_STOP:
                    self._client = None
                    self._discard_pending()
                elif command == netft.CMD_SET_BIAS:
                    # a real box re-tares and restarts the sequence; fsd must never send this
                    self._rdt_seq = 0

    def _discard_pending(self) -> None:
        self.counters.unsent += len(self._pending)
        self._pending = []

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        self._next_due = time.monotonic()
        next_junk = time.monotonic()
        while not self._stop.is_set():
            self._handle_requests()
            now = time.monotonic()
            if self._client is None or now < self._silent_until:
                self._next_due = now
                time.sleep(min(0.002, period))
                continue
            owed = int((now - self._next_due) / period) + 1
            if owed > max(10, int(0.2 * self.rate_hz)):  # fell far behind (a stall): skip ahead, like wall time
                self._next_due = now - period * 0.5
                owed = 1
            for _ in range(owed):
                self._emit(self._next_due)
                self._next_due += period
            if self.faults.junk_hz > 0 and now >= next_junk:
                self.send_junk(bytes(self._rng.randrange(256) for _ in range(self._rng.choice((7, 20, 35, 37)))))
                next_junk = now + 1.0 / self.faults.junk_hz
            # asleep until the record that completes the datagram is due: in buffered mode one
            # wake-up per datagram, not per record (each record still carries its own due time). A
            # wake-up per 7 kHz record in each box thread cost the process running three boxes more
            # CPU than the records themselves (docs/benchmarks.md, issue 17)
            due = self._next_due + max(0, self._per_datagram - 1 - len(self._pending)) * period
            sleep = due - time.monotonic()
            if sleep > 0:
                time.sleep(min(sleep, 0.002))

    def _emit(self, due_monotonic: float) -> None:
        with self._lock:
            client = self._client
            if client is None or self._remaining == 0:
                return
            if self._remaining > 0:
                self._remaining -= 1
        # the record's time is when it was due on the box's own clock, not when a late loop sends it,
        # so records sent in a catch-up burst still advance ft_sequence one 7 kHz tick at a time
        lag = time.monotonic() - due_monotonic
        # two clocks read one after the other: a thread preempted between them (tens of ms under
        # load) dated one record late and the next one earlier, so ft_sequence stepped back, which
        # a box's counter never does (and acquisition times then fell back to receive stamps)
        t_ns = max(self.scene.now_ns() - int(max(0.0, lag) * 1e9), self._last_t_ns + TICK_NS)
        self._last_t_ns = t_ns
        rec = self.next_record(t_ns)
        if rec is None:
            return
        self._pending.append(netft.encode_record(*rec))
        if len(self._pending) < self._per_datagram:
            return
        records, self._pending = self._pending, []
        try:
            self._sock.sendto(b"".join(records), client)
            self.counters.sent += len(records)
        except OSError:
            self.counters.dropped += len(records)

    def next_record(self, t_ns: int) -> tuple[int, int, int, tuple[int, ...]] | None:
        """Make the box's next record at scene time t_ns: (rdt_seq, ft_seq, status, counts), or None
        when the `loss` fault eats it. Advances rdt_seq and tells the scene (on_record) either way.

        The live box calls this per datagram; `fsd sim record` calls it on a virtual clock."""
        with self._lock:
            self._rdt_seq = (self._rdt_seq + 1) & 0xFFFFFFFF or 1
            rdt_seq = self._rdt_seq
            power_on = self._power_on_ns
        ft_seq = max(0, (t_ns - power_on) * netft.FT_RATE_HZ // 1_000_000_000)
        w: tuple[float, ...] = self.scene.wrench(self.sensor, t_ns)
        status = 0
        if self.spec is not None:
            w, saturated = _transduce(self.spec, w, self._rng)
            if saturated:
                status = netft.STATUS_ERROR_SUMMARY | netft.STATUS_SATURATION
        if w != self._last_wrench:  # a constant scene's wrench converts once (the conversion is ~7 µs)
            self._last_wrench, self._last_counts = w, tuple(netft.si_to_counts(self.calibration, w[:3], w[3:]))
        counts = self._last_counts
        if self.noise_counts > 0:
            counts = tuple(c + round(self._rng.gauss(0.0, self.noise_counts)) for c in counts)
        f = self.faults
        if f.status_error > 0 and self._rng.random() < f.status_error:
            status = f.status_word
            self.counters.status_errors += 1
        self.counters.generated += 1
        self.scene.on_record(self.sensor, rdt_seq, ft_seq & 0xFFFFFFFF, t_ns)
        if f.loss > 0 and self._rng.random() < f.loss:
            self.counters.dropped += 1
            return None
        return rdt_seq, ft_seq & 0xFFFFFFFF, status, counts

    def xml(self) -> str:
        return netft.netftapi2_xml(self.product, self.calibration, int(self.rate_hz), serial=f"SIM-{self.sensor}",
                                   buffer_size=self.rdt_buffer_size)


def _transduce(spec: SensorSpec, w: tuple[float, ...], rng: random.Random) -> tuple[tuple[float, ...], bool]:
    """SensorSpec.transduce for one record, in plain Python (this runs up to 7000 times a second)."""
    g = rng.gauss
    sf, rf, lf = spec.noise_force, spec.resolution_force, spec.range_force
    st, rt, lt = spec.noise_torque, spec.resolution_torque, spec.range_torque
    out = (round((w[0] + g(0.0, sf)) / rf) * rf, round((w[1] + g(0.0, sf)) / rf) * rf,
           round((w[2] + g(0.0, sf)) / rf) * rf, round((w[3] + g(0.0, st)) / rt) * rt,
           round((w[4] + g(0.0, st)) / rt) * rt, round((w[5] + g(0.0, st)) / rt) * rt)
    if max(abs(out[0]), abs(out[1]), abs(out[2])) <= lf and max(abs(out[3]), abs(out[4]), abs(out[5])) <= lt:
        return out, False
    lims = (lf, lf, lf, lt, lt, lt)
    return tuple(max(-m, min(m, v)) for v, m in zip(out, lims, strict=True)), True


def _handler_for(box: SimNetFTBox) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        def do_GET(self) -> None:  # noqa: N802 (http.server API)
            if self.path.split("?")[0] != "/netftapi2.xml":
                self.send_error(404)
                return
            body = box.xml().encode()
            self.send_response(200)
            self.send_header("Content-Type", "text/xml")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, fmt: str, *args: Any) -> None:
            log.debug("box %s http: " + fmt, box.sensor, *args)

    return Handler


class SimRobotController:
    """A robot controller speaking the `udp` robot protocol at (host, port).

    It also hears the compensator's feedback datagrams (robot_udp.Feedback) on that socket: counted
    (`feedback`, `feedback_malformed`, dropped, never fatal) and, while the scene has a force limit in
    force (`scene.force_limit(t)`), turned into the admittance scale along the tool axis and hold-still
    (services/simulator/forcelimit.py `decide`), handed to the scene (`scene.feedback`) when they
    change. The loop looks at them at least every 2 ms, so a `stale` alarm stops the robot within one
    robot period (5 ms at 200 Hz)."""

    def __init__(self, scene: Scene, *, host: str = "127.0.0.1", port: int = 0, rate_hz: float = 200.0) -> None:
        self.scene = scene
        self.host, self.port = host, port
        self.rate_hz = rate_hz
        self.sent = 0
        self.feedback = 0            # feedback datagrams accepted
        self.feedback_malformed = 0  # datagrams that were neither a request nor feedback we could read
        self.holds = 0               # times the controller began to hold still (stale, silence)
        self.scale = 1.0             # the admittance scale along the tool axis in force
        self.held = False
        self.last_feedback: robot_udp.Feedback | None = None
        self.last_feedback_rx = 0.0  # monotonic s
        self.force = 0.0             # the force the wall acts on, N (the newest tip, extrapolated over its age)
        self._predictor = ForcePredictor()
        self._client: tuple[str, int] | None = None
        self._last_keepalive = 0.0
        self._stop = threading.Event()
        self._seq = 0
        self._held: list[bytes] = []  # states a stalled link holds (RigParams.pose_stall_s) ...
        self._held_until = 0          # ... until this scene time
        self.stalled = 0              # states that waited for a stall to end

    def start(self) -> SimRobotController:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((self.host, self.port))
        self._sock.setblocking(False)
        self.port = self._sock.getsockname()[1]
        self._thread = threading.Thread(target=self._loop, name="robot-ctl", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self._sock.close()

    def __enter__(self) -> SimRobotController:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _on_feedback(self, data: bytes) -> None:
        try:
            fb = robot_udp.decode_feedback(data)
        except ProtocolError as exc:
            self.feedback_malformed += 1
            if self.feedback_malformed == 1:
                log.warning("robot controller: feedback dropped: %s", exc)
            return
        self.last_feedback, self.last_feedback_rx = fb, time.monotonic()
        self.feedback += 1
        if not fb.keepalive and fb.stamp > 0:
            self._predictor.add(fb.stamp, fb.magnitude)

    def _limit(self) -> None:
        """The wall: scale and hold from the newest feedback, told to the scene when they change."""
        scene: Any = self.scene
        limit_of = getattr(scene, "force_limit", None)
        t = scene.now_ns()
        limit = limit_of(t) if limit_of is not None else None
        if limit is None:
            scale, hold = 1.0, False
        else:
            fb = self.last_feedback
            age = time.monotonic() - self.last_feedback_rx
            if fb is None:
                force = 0.0
            elif limit.predict:  # the datagram's stamp is the drill sample's time, on this host's clock
                force = max(fb.magnitude, self._predictor.predict(time.time_ns()))
            else:
                force = fb.magnitude
            self.force = force
            scale, hold = decide(limit, fb.state if fb else None, force, fb.warn_n if fb else 1.0,
                                 fb.limit_n if fb else 1.0, age)
        if (scale, hold) != (self.scale, self.held):
            if hold and not self.held:
                self.holds += 1
            self.scale, self.held = scale, hold
            scene.feedback(t, scale, hold)

    def _send(self, msgs: list[bytes]) -> None:
        for msg in msgs:
            try:
                self._sock.sendto(msg, self._client)  # type: ignore[arg-type]
                self.sent += 1
            except OSError:
                pass
        self._held = []

    def _loop(self) -> None:
        period = 1.0 / self.rate_hz
        next_due = time.monotonic()
        anchor: tuple[float, int] | None = None  # (monotonic s, scene ns) read together when a stream starts
        last_t = 0
        while not self._stop.is_set():
            while True:
                try:
                    data, addr = self._sock.recvfrom(256)
                except (BlockingIOError, InterruptedError, OSError):
                    break
                if robot_udp.is_feedback(data):
                    self._on_feedback(data)
                    continue
                try:
                    cmd = robot_udp.decode_request(data)
                except ProtocolError:
                    self.feedback_malformed += 1
                    continue
                if cmd == robot_udp.CMD_START:
                    if self._client is None:  # a new stream starts now, not when the loop last looked
                        next_due = time.monotonic()
                    self._client, self._last_keepalive = addr, time.monotonic()
                elif addr == self._client:
                    self._client = None
            if self._held and self._client is not None and self.scene.now_ns() >= self._held_until:
                self._send(self._held)  # the stall is over: what it held arrives at once
            try:
                self._limit()
            except Exception:  # the wall must not end the controller
                log.exception("robot controller: force limit")
            now = time.monotonic()
            if self._client is not None and now - self._last_keepalive > robot_udp.KEEPALIVE_TIMEOUT_S:
                self._client = None
            if self._client is None:
                next_due, anchor = now, None
                time.sleep(0.005)
                continue
            if anchor is None:  # a new stream: its first state is the present
                next_due = time.monotonic()
                anchor = (next_due, self.scene.now_ns())
            if now >= next_due:
                # the state of the instant it was due: a controller samples on its own clock, every
                # period. After a stall the catch-up states are the ones it missed, not copies of the
                # present, and a loop woken a little late still samples on the period. (It used to
                # read the scene clock at each wake-up, and sample there when less than half a period
                # late: on a loaded host the states' spacing varied by ±2.5 ms, and the acceleration
                # estimates, which take the period as the spacing, were noisier than the lab's.)
                t = anchor[1] + round((next_due - anchor[0]) * 1e9)
                t = last_t = max(t, last_t + 1)
                enabled, pos, vel = self.scene.robot_state(t)
                self._seq += 1
                msg = robot_udp.encode_state(robot_udp.RobotState(self._seq, t, enabled, tuple(pos), tuple(vel)))
                stall_end = getattr(self.scene, "stall_end", None)
                end = stall_end(t) if stall_end is not None else None
                if end is not None:
                    self._held.append(msg)
                    self._held_until = max(self._held_until, end)
                    self.stalled += 1
                else:
                    self._send([*self._held, msg])
                next_due += period
                if now - next_due > 0.2:  # fell far behind (a long stall): on from the present
                    anchor = None
            time.sleep(max(0.0, min(next_due - time.monotonic(), 0.002)))
