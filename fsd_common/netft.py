"""ATI Net F/T: the RDT protocol over UDP and the netftapi2.xml calibration page.

Pure encode/decode functions (used by the bridge and by the simulated box alike) and `RdtClient`,
the socket loop that owns one box's stream. Facts and sources: docs/netft.md.

Why not pynetft (measured in benchmarks/netft_clients.py, docs/netft.md): against the same box,
pynetft 2.1 went into backoff under junk datagrams and status errors (the stream ran a fraction of
the time) and at 7 kHz let records vanish without counting them lost; fsd must account for every
record. The simulator needs the codec anyway. `RdtClient` keeps pynetft's accounting semantics.
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field

from fsd_common.errors import ProtocolError

log = logging.getLogger(__name__)

RDT_PORT = 49152
HEADER = 0x1234
CMD_STOP = 0x0000
CMD_START_REALTIME = 0x0002
CMD_START_BUFFERED = 0x0003
CMD_START_MULTI = 0x0004
CMD_RESET_LATCH = 0x0041
CMD_SET_BIAS = 0x0042

REQUEST = struct.Struct(">HHI")
RECORD = struct.Struct(">III6i")
FT_RATE_HZ = 7000  # the box's internal sample clock (ft_sequence counts these)

STATUS_ERROR_SUMMARY = 0x80000000
STATUS_SATURATION = 0x00020000
STATUS_MONITOR_LATCHED = 0x00010000

# SI factor of each unit the box can be configured in (names as in netftapi2.xml scfgfu/scfgtu)
FORCE_UNITS = {"n": 1.0, "kn": 1000.0, "lbf": 4.4482216152605, "klbf": 4448.2216152605,
               "kgf": 9.80665, "gf": 0.00980665}
TORQUE_UNITS = {"nm": 1.0, "nmm": 0.001, "knm": 1000.0, "lbfin": 0.112984829027617,
                "lbfft": 1.3558179483314004, "kgfcm": 0.0980665, "kgfm": 9.80665}


def _unit_key(name: str) -> str:
    return name.lower().replace("-", "").replace(" ", "").replace("·", "").replace("_", "")


def force_unit_si(name: str) -> float:
    try:
        return FORCE_UNITS[_unit_key(name)]
    except KeyError:
        raise ProtocolError(f"unknown force unit {name!r} (known: N, kN, lbf, klbf, kgf, gf)") from None


def torque_unit_si(name: str) -> float:
    try:
        return TORQUE_UNITS[_unit_key(name)]
    except KeyError:
        raise ProtocolError(f"unknown torque unit {name!r} (known: Nm, Nmm, kNm, lbf-in, lbf-ft, kgf-cm)") from None


# --- RDT codec ------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RdtRecord:
    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, int, int, int, int, int]


def encode_request(command: int, sample_count: int = 0) -> bytes:
    return REQUEST.pack(HEADER, command, sample_count)


def decode_request(data: bytes) -> tuple[int, int]:
    """(command, sample_count) of an 8-byte RDT request; ProtocolError otherwise."""
    if len(data) != REQUEST.size:
        raise ProtocolError(f"RDT request must be {REQUEST.size} bytes, got {len(data)}")
    header, command, count = REQUEST.unpack(data)
    if header != HEADER:
        raise ProtocolError(f"RDT request header 0x{header:04x} != 0x1234")
    return command, count


def encode_record(rdt_sequence: int, ft_sequence: int, status: int, counts: tuple[int, ...]) -> bytes:
    return RECORD.pack(rdt_sequence & 0xFFFFFFFF, ft_sequence & 0xFFFFFFFF, status & 0xFFFFFFFF, *counts)


def decode_records(data: bytes) -> list[RdtRecord]:
    """Records of one datagram: 36 bytes each (k of them in buffered mode); ProtocolError otherwise."""
    n = len(data)
    if n == 0 or n % RECORD.size:
        raise ProtocolError(f"RDT datagram of {n} bytes is not a multiple of {RECORD.size}")
    out = []
    for off in range(0, n, RECORD.size):
        r, f, s, *c = RECORD.unpack_from(data, off)
        out.append(RdtRecord(r, f, s, tuple(c)))  # type: ignore[arg-type]
    return out


@dataclass(frozen=True, slots=True)
class Calibration:
    """Counts per configured unit and the units; `to_si` gives N and N·m."""

    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "Nm"
    product: str = ""
    force_si: float = field(init=False)
    torque_si: float = field(init=False)

    def __post_init__(self) -> None:
        if not self.counts_per_force > 0 or not self.counts_per_torque > 0:
            raise ProtocolError("counts per force/torque must be > 0")
        object.__setattr__(self, "force_si", force_unit_si(self.force_unit) / self.counts_per_force)
        object.__setattr__(self, "torque_si", torque_unit_si(self.torque_unit) / self.counts_per_torque)

    def to_si(self, counts: tuple[int, ...]) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        f, t = self.force_si, self.torque_si
        return (counts[0] * f, counts[1] * f, counts[2] * f), (counts[3] * t, counts[4] * t, counts[5] * t)


def si_to_counts(cal: Calibration, force: tuple[float, ...], torque: tuple[float, ...]) -> tuple[int, ...]:
    """Inverse of `to_si`, rounded to whole counts (the box's quantisation), clamped to int32."""
    f, t = cal.force_si, cal.torque_si
    vals = [round(x / f) for x in force] + [round(x / t) for x in torque]
    return tuple(max(-(2**31), min(2**31 - 1, v)) for v in vals)


# --- netftapi2.xml --------------------------------------------------------------------------------


def netftapi2_xml(product: str, cal: Calibration, rate_hz: int, *, serial: str = "") -> str:
    """The calibration page as a box serves it (the subset fsd reads, plus a few neighbours)."""
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n<netft>'
        f"<setcfgsel>0</setcfgsel><cfgnam>fsd-sim</cfgnam><prodname>{product}</prodname>"
        f"<serial>{serial}</serial>"
        f"<cfgcpf>{cal.counts_per_force:g}</cfgcpf><cfgcpt>{cal.counts_per_torque:g}</cfgcpt>"
        f"<scfgfu>{cal.force_unit}</scfgfu><scfgtu>{cal.torque_unit}</scfgtu>"
        f"<comrdtrate>{rate_hz}</comrdtrate><comrdtbsiz>1</comrdtbsiz><runstat>0</runstat>"
        "</netft>"
    )


def parse_netftapi2(text: str) -> tuple[Calibration, int]:
    """(calibration, comrdtrate) from a netftapi2.xml page; ProtocolError naming a missing tag."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ProtocolError(f"netftapi2.xml is not XML: {exc}") from None

    def tag(name: str) -> str:
        el = root.find(f".//{name}")
        if el is None or el.text is None:
            raise ProtocolError(f"netftapi2.xml has no <{name}>")
        return el.text.strip()

    try:
        cal = Calibration(float(tag("cfgcpf")), float(tag("cfgcpt")), tag("scfgfu"), tag("scfgtu"),
                          product=tag("prodname"))
        rate = int(float(tag("comrdtrate")))
    except ValueError as exc:
        raise ProtocolError(f"netftapi2.xml: bad number: {exc}") from None
    return cal, rate


def fetch_calibration(host: str, http_port: int = 80, timeout: float = 2.0) -> tuple[Calibration, int]:
    url = f"http://{host}:{http_port}/netftapi2.xml"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            return parse_netftapi2(resp.read().decode("utf-8", "replace"))
    except OSError as exc:
        raise ProtocolError(f"cannot read {url}: {exc}") from None


# --- the client socket loop -----------------------------------------------------------------------


@dataclass
class RdtCounters:
    """Monotonic counters of one stream (what health publishes)."""

    samples: int = 0        # records delivered
    lost: int = 0           # records the box sent that never arrived (RDT gaps)
    malformed: int = 0      # datagrams that were not RDT records
    status_errors: int = 0  # records with a nonzero status word
    reconnects: int = 0     # start requests re-sent after silence
    duplicates: int = 0
    out_of_order: int = 0
    overflow: int = 0       # records our own queues discarded (none: we publish inline)

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class SequenceTracker:
    """Classifies each rdt_sequence: new (with the gap it closes), duplicate or out of order.

    Wrap-safe: deltas are taken mod 2^32. After a start request the box restarts at 1, so the first
    record of a new stream sets a new baseline instead of counting a huge gap.
    """

    def __init__(self) -> None:
        self.last: int | None = None
        self.restarted = True

    def expect_restart(self) -> None:
        """A start request went out: the next backward jump is a new stream, not disorder."""
        self.restarted = True

    def classify(self, seq: int) -> tuple[str, int]:
        """("new", records lost before this one) | ("duplicate", 0) | ("out_of_order", 0)."""
        if self.last is None:
            self.last, self.restarted = seq, False
            return "new", max(seq - 1, 0)
        delta = (seq - self.last) & 0xFFFFFFFF
        if delta == 0:
            return "duplicate", 0
        if delta >= 2**31:
            if not self.restarted:
                return "out_of_order", 0
            # the box began a new stream at 1 after our start request
            self.last, self.restarted = seq, False
            return "new", max(seq - 1, 0)
        self.last = seq
        return "new", delta - 1


class RdtClient:
    """Owns one box's RDT stream: start, receive, account, restart on silence, stop on exit.

    `on_record(record, recv_ns, force_si, torque_si)` runs on the receive thread for every new
    record; it must not block for long (the kernel buffer absorbs short stalls).
    """

    def __init__(
        self,
        host: str,
        port: int,
        calibration: Calibration,
        on_record: Callable[[RdtRecord, int, tuple[float, float, float], tuple[float, float, float]], None],
        *,
        stall_timeout_s: float = 0.25,
        recv_buffer: int = 4 << 20,
    ) -> None:
        self.host, self.port = host, port
        self.calibration = calibration
        self.on_record = on_record
        self.stall_timeout_s = stall_timeout_s
        self.counters = RdtCounters()
        self.tracker = SequenceTracker()
        self.last_status = 0
        self.last_error = ""
        self.last_record_ns = 0
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer)
        self._sock.connect((host, port))
        self._sock.settimeout(min(0.05, stall_timeout_s / 2))

    def _send(self, command: int) -> None:
        try:
            self._sock.send(encode_request(command))
        except OSError as exc:  # ECONNREFUSED from an earlier ICMP, unreachable host, ...
            self.last_error = f"send to {self.host}:{self.port}: {exc.strerror or exc}"

    def start(self) -> None:
        self.tracker.expect_restart()
        self._send(CMD_START_REALTIME)

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        """Receive until stop(); then send the stop command and close the socket."""
        buf = bytearray(65536)
        view = memoryview(buf)
        self.start()
        last_rx = time.monotonic()
        last_start = last_rx
        in_outage = False
        try:
            while not self._stop.is_set():
                try:
                    n = self._sock.recv_into(buf)
                except TimeoutError:
                    n = -1
                except ConnectionRefusedError:
                    self.last_error = f"{self.host}:{self.port} refused (box down or wrong address)"
                    n = -1
                    time.sleep(0.01)
                now = time.monotonic()
                if n < 0:
                    if now - last_rx > self.stall_timeout_s and now - last_start > self.stall_timeout_s:
                        if not in_outage:
                            self.counters.reconnects += 1
                            in_outage = True
                            log.warning("%s:%d silent for %.2f s, restarting the stream",
                                        self.host, self.port, now - last_rx)
                        self.start()
                        last_start = now
                    continue
                recv_ns = time.time_ns()
                try:
                    records = decode_records(view[:n].tobytes())
                except ProtocolError as exc:
                    self.counters.malformed += 1
                    self.last_error = str(exc)
                    continue
                last_rx = now
                in_outage = False
                for rec in records:
                    self._deliver(rec, recv_ns)
        finally:
            self._send(CMD_STOP)
            self._sock.close()

    def _deliver(self, rec: RdtRecord, recv_ns: int) -> None:
        kind, gap = self.tracker.classify(rec.rdt_sequence)
        c = self.counters
        if kind == "duplicate":
            c.duplicates += 1
            return
        if kind == "out_of_order":
            c.out_of_order += 1
            return
        c.lost += gap
        c.samples += 1
        self.last_status = rec.status
        self.last_record_ns = recv_ns
        if rec.status:
            c.status_errors += 1
        force, torque = self.calibration.to_si(rec.counts)
        self.on_record(rec, recv_ns, force, torque)
