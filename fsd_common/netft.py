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
import math
import platform
import select
import socket
import struct
import sys
import threading
import time
import urllib.request
import xml.etree.ElementTree as ET
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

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


class RdtRecord(NamedTuple):
    """One RDT record (a tuple: the bridge makes up to 7000 a second per box)."""

    rdt_sequence: int
    ft_sequence: int
    status: int
    counts: tuple[int, ...]  # Fx, Fy, Fz, Tx, Ty, Tz in counts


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


MAX_BUFFER = 40  # records per datagram a box may be set to in buffered mode (comrdtbsiz 1..40)


def decode_records(data: bytes | memoryview, max_records: int = MAX_BUFFER) -> list[RdtRecord]:
    """Records of one datagram: 36 bytes each, 1..max_records of them (k in buffered mode);
    ProtocolError otherwise."""
    n = len(data)
    if n == 0 or n % RECORD.size or n > max_records * RECORD.size:
        raise ProtocolError(f"RDT datagram of {n} bytes is not 1..{max_records} records of {RECORD.size}")
    return [_record(t) for t in RECORD.iter_unpack(data)]


def _record(t: tuple[int, ...]) -> RdtRecord:
    """An unpacked `>III6i` as an RdtRecord, made in C (RdtRecord's own __new__ is Python code)."""
    return tuple.__new__(RdtRecord, (t[0], t[1], t[2], t[3:]))


@dataclass(frozen=True, slots=True)
class Calibration:
    """Counts per configured unit and the units; `to_si` gives N and N·m."""

    counts_per_force: float
    counts_per_torque: float
    force_unit: str = "N"
    torque_unit: str = "Nm"
    product: str = ""
    rated: tuple[float, ...] | None = None  # calibrated range per axis, N and N·m (netftapi2 cfgmr)
    force_si: float = field(init=False)
    torque_si: float = field(init=False)

    def __post_init__(self) -> None:
        if not 0 < self.counts_per_force < math.inf or not 0 < self.counts_per_torque < math.inf:
            raise ProtocolError("counts per force/torque must be finite and > 0")
        if self.rated is not None and (len(self.rated) != 6 or not all(0 < r < math.inf for r in self.rated)):
            raise ProtocolError(f"rated range must be six finite values > 0, got {self.rated}")
        object.__setattr__(self, "force_si", force_unit_si(self.force_unit) / self.counts_per_force)
        object.__setattr__(self, "torque_si", torque_unit_si(self.torque_unit) / self.counts_per_torque)
        # a count is an int32: every one must give a finite value (1e-320 counts per N gives inf N)
        if not (math.isfinite(self.force_si * 2**31) and math.isfinite(self.torque_si * 2**31)):
            raise ProtocolError(f"counts per force/torque {self.counts_per_force:g}/{self.counts_per_torque:g} "
                                "are too small: an int32 count would not be a finite wrench")

    def to_si(self, counts: tuple[int, ...]) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        f, t = self.force_si, self.torque_si
        return (counts[0] * f, counts[1] * f, counts[2] * f), (counts[3] * t, counts[4] * t, counts[5] * t)


def si_to_counts(cal: Calibration, force: tuple[float, ...], torque: tuple[float, ...]) -> tuple[int, ...]:
    """Inverse of `to_si`, rounded to whole counts (the box's quantisation), clamped to int32."""
    f, t = cal.force_si, cal.torque_si
    vals = [round(x / f) for x in force] + [round(x / t) for x in torque]
    return tuple(max(-(2**31), min(2**31 - 1, v)) for v in vals)


# --- netftapi2.xml --------------------------------------------------------------------------------


def netftapi2_xml(product: str, cal: Calibration, rate_hz: int, *, serial: str = "", buffer_size: int = 1) -> str:
    """The calibration page as a box serves it (the subset fsd reads, plus a few neighbours)."""
    mr = ""
    if cal.rated is not None:  # cfgmr is in the configured units, like the counts
        f, t = force_unit_si(cal.force_unit), torque_unit_si(cal.torque_unit)
        mr = "<cfgmr>" + ";".join(f"{r / u:g}" for r, u in zip(cal.rated, (f, f, f, t, t, t), strict=True)) + "</cfgmr>"
    return (
        '<?xml version="1.0" encoding="utf-8"?>\n<netft>'
        f"<setcfgsel>0</setcfgsel><cfgnam>fsd-sim</cfgnam><prodname>{product}</prodname>"
        f"<serial>{serial}</serial>"
        f"<cfgcpf>{cal.counts_per_force:g}</cfgcpf><cfgcpt>{cal.counts_per_torque:g}</cfgcpt>"
        f"<scfgfu>{cal.force_unit}</scfgfu><scfgtu>{cal.torque_unit}</scfgtu>{mr}"
        f"<comrdtrate>{rate_hz}</comrdtrate><comrdtbsiz>{buffer_size}</comrdtbsiz><runstat>0</runstat>"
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
        cpf, cpt = float(tag("cfgcpf")), float(tag("cfgcpt"))
        fu, tu = tag("scfgfu"), tag("scfgtu")
        rated = None
        mr = root.find(".//cfgmr")
        if mr is not None and mr.text:
            f, t = force_unit_si(fu), torque_unit_si(tu)
            values = [float(x) for x in mr.text.strip().split(";")]
            if len(values) != 6:
                raise ProtocolError(f"netftapi2.xml: <cfgmr> has {len(values)} values, not 6")
            rated = tuple(v * u for v, u in zip(values, (f, f, f, t, t, t), strict=True))
        cal = Calibration(cpf, cpt, fu, tu, product=tag("prodname"), rated=rated)
        rate = int(float(tag("comrdtrate")))
    except (ValueError, OverflowError) as exc:
        raise ProtocolError(f"netftapi2.xml: bad number: {exc}") from None
    if not 1 <= rate <= FT_RATE_HZ:
        raise ProtocolError(f"netftapi2.xml: <comrdtrate> {rate} is not 1..{FT_RATE_HZ} Hz")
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
    lost: int = 0           # records the box sent that never arrived (RDT gaps; a late arrival gives one back)
    malformed: int = 0      # datagrams that were not exactly one RDT record
    status_errors: int = 0  # records with a nonzero status word
    reconnects: int = 0     # start requests re-sent after silence or sustained disorder
    duplicates: int = 0
    out_of_order: int = 0   # records that came after a later one (within the reorder window), delivered
    overflow: int = 0       # records our own queues discarded (none: we publish inline)
    suspect: int = 0        # records with an implausible sequence that no following record confirmed
    implausible: int = 0    # records whose values exceed the sensor's range: never published

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


RANGE_MARGIN = 1.5     # values beyond this times the rated range cannot come from the transducer
REORDER_WINDOW = 32    # records a late one may trail the newest and still be delivered
CONFIRM = 3            # records of one consistent run that make a far jump the new baseline
_CHAIN_TTL = 16        # arrivals a candidate run may go without growing before it is dropped
_MAX_CHAINS = 4
_MAX_CHAIN = 64        # records one refused run may hold
_WINDOW_MASK = (1 << REORDER_WINDOW) - 1


def limit_counts(calibration: Calibration, rated: tuple[float, ...]) -> tuple[float, ...]:
    """Per-axis count limits for `rated` (six magnitudes in N and N·m: the sensor's calibrated
    range), RANGE_MARGIN above it, so genuine saturation (flagged in the status word) still passes."""
    fs, ts = calibration.force_si, calibration.torque_si
    return tuple([RANGE_MARGIN * r / fs for r in rated[:3]] + [RANGE_MARGIN * r / ts for r in rated[3:]])


def _ft_step(first: RdtRecord, last: RdtRecord) -> float:
    """ft ticks per record between two records of one run."""
    return _signed(last.ft_sequence - first.ft_sequence) / _signed(last.rdt_sequence - first.rdt_sequence)


def _ft_close(dft: int, records: int, step: float) -> bool:
    """Does the box clock's advance match `records` records of `step` ticks (±25 % + 2 records)?"""
    expected = records * step
    return abs(dft - expected) <= 0.25 * abs(expected) + 2 * step + 2


def _signed(delta: int) -> int:
    """A mod-2^32 difference as a signed number in [-2^31, 2^31)."""
    delta &= 0xFFFFFFFF
    return delta - (1 << 32) if delta >= 1 << 31 else delta


@dataclass
class _Chain:
    """Records that agree with each other but not with the baseline: a stream restart, or junk."""

    records: list[tuple[RdtRecord, int]]
    idle: int = 0

    @property
    def last(self) -> RdtRecord:
        return self.records[-1][0]


class StreamGuard:
    """Decides which RDT records are genuine: each one delivered once, nothing injected delivered.

    Two witnesses say how much time passed since the newest accepted record: its rdt_sequence
    (the box's record counter) and its ft_sequence (the box's 7 kHz clock). A record is accepted at
    once when it is at most `max_jump` records ahead, or at most REORDER_WINDOW behind (late but
    not yet seen), and its ft_sequence moved about as far as the rdt_sequence says. Anything else is
    held as a candidate: a box that restarted its stream (at 1 after a start request, or at a new
    ft_sequence after a reboot) produces CONFIRM consistent records in a row, which then become the
    new baseline and are all delivered; a random or corrupted datagram never does and is counted
    `suspect`. So `lost` only grows by what both witnesses allow.

    A record whose sequence is genuine but with a count beyond `limit_counts` (six per-axis
    magnitudes, see `limit_counts`) is `implausible`: counted, never delivered, and not lost.
    Pure: no sockets, no clock.
    """

    def __init__(self, rate_hz: float, *, window_s: float = 3.0,
                 limit_counts: tuple[float, ...] | None = None, counters: RdtCounters | None = None) -> None:
        self.counters = counters or RdtCounters()
        self.max_jump = max(64, int(window_s * rate_hz))
        self.ft_step = FT_RATE_HZ / rate_hz  # ft ticks per record, re-learned from each confirmed run
        self.limit_counts = limit_counts
        self.alive_ns = int(max(0.05, 10 / rate_hz) * 1e9)  # the baseline is live if it spoke this recently
        self._last_accept_ns = 0
        self.base: RdtRecord | None = None
        self._seen = 0  # bit i: record base-1-i was delivered
        self._chains: list[_Chain] = []

    @property
    def pending(self) -> int:
        """Records held as candidates (neither delivered nor counted yet)."""
        return sum(len(ch.records) for ch in self._chains)

    def feed(self, rec: RdtRecord, recv_ns: int) -> list[tuple[RdtRecord, int]]:
        """The records this one releases for delivery, oldest first (often [rec], sometimes [])."""
        fast = self.feed_next(rec, recv_ns)
        if fast >= 0:
            return [(rec, recv_ns)] if fast else []
        return self.feed_other(rec, recv_ns)

    def feed_other(self, rec: RdtRecord, recv_ns: int) -> list[tuple[RdtRecord, int]]:
        """`feed` for a record `feed_next` declined (-1): duplicates, reorders, jumps, restarts."""
        c = self.counters
        base = self.base
        if base is not None:
            d = _signed(rec.rdt_sequence - base.rdt_sequence)
            if d == 0 or (-REORDER_WINDOW <= d < 0 and self._seen >> (-d - 1) & 1):
                if self._ft_agrees(d, rec.ft_sequence - base.ft_sequence):
                    c.duplicates += 1
                    return []
            elif -REORDER_WINDOW <= d <= self.max_jump and self._ft_agrees(d, rec.ft_sequence - base.ft_sequence):
                self._age_chains()
                self._advance(d)
                if d > 0:
                    self.base = rec
                self._last_accept_ns = recv_ns
                return [(rec, recv_ns)] if self._release(rec) else []
        return self._candidate(rec, recv_ns)

    def feed_next(self, rec: RdtRecord, recv_ns: int) -> int:
        """`feed` for the common case, kept cheap (up to 7000 records a second): the record right
        after the baseline, its box clock one step on, nothing held. 1: deliver it; 0: counted, not
        delivered (beyond the range); -1: not that case, `feed` decides."""
        base = self.base
        if base is None or self._chains or (rec[0] - base[0]) & 0xFFFFFFFF != 1:
            return -1
        step = self.ft_step
        if step >= 0.5:  # else a box whose ft_sequence does not count: rdt_sequence alone decides
            dft = (rec[1] - base[1]) & 0xFFFFFFFF
            if dft >= 1 << 31:
                dft -= 1 << 32
            if abs(dft - step) > 2.25 * step + 2:  # _ft_close for one record
                return -1
        self._seen = (self._seen << 1 | 1) & _WINDOW_MASK
        self.base = rec
        self._last_accept_ns = recv_ns
        return 1 if self._release(rec) else 0

    def _within_limit(self, rec: RdtRecord) -> bool:
        lim = self.limit_counts
        if lim is None:
            return True
        c = rec.counts  # unrolled: this runs for every record
        return (-lim[0] <= c[0] <= lim[0] and -lim[1] <= c[1] <= lim[1] and -lim[2] <= c[2] <= lim[2]
                and -lim[3] <= c[3] <= lim[3] and -lim[4] <= c[4] <= lim[4] and -lim[5] <= c[5] <= lim[5])

    def _ft_agrees(self, d: int, dft: int) -> bool:
        if self.ft_step < 0.5:  # a box whose ft_sequence does not count: rdt_sequence alone decides
            return True
        return _ft_close(_signed(dft), d, self.ft_step)

    def _jump(self, rec: RdtRecord) -> tuple[int, int]:
        """(records, ft ticks) from the baseline to `rec`, both signed."""
        assert self.base is not None
        return (_signed(rec.rdt_sequence - self.base.rdt_sequence),
                _signed(rec.ft_sequence - self.base.ft_sequence))

    def _advance(self, d: int) -> None:
        """Move the window for an accepted record d ahead of the baseline (d < 0: a late one)."""
        c = self.counters
        if d > 0:
            c.lost += d - 1
            self._seen = ((self._seen << 1 | 1) << (d - 1)) & _WINDOW_MASK
        else:  # late: it was counted lost when the record after it arrived
            c.lost -= 1
            c.out_of_order += 1
            self._seen |= 1 << (-d - 1)

    def _release(self, rec: RdtRecord) -> bool:
        """Count a record whose sequence is genuine; False when its values cannot be physical."""
        c = self.counters
        if not self._within_limit(rec):
            c.implausible += 1
            return False
        c.samples += 1
        if rec.status:
            c.status_errors += 1
        return True

    # --- candidates ---------------------------------------------------------------------------

    def _candidate(self, rec: RdtRecord, recv_ns: int) -> list[tuple[RdtRecord, int]]:
        for chain in self._chains:
            if self._extends(chain, rec):
                chain.records.append((rec, recv_ns))
                chain.idle = 0
                if len(chain.records) >= CONFIRM and self._may_adopt(chain, recv_ns):
                    return self._adopt(chain)
                if len(chain.records) > _MAX_CHAIN:  # a run the live stream keeps contradicting
                    chain.records.pop(0)
                    self.counters.suspect += 1
                self._age_chains(but=chain)
                return []
        self._age_chains()
        self._chains.append(_Chain([(rec, recv_ns)]))
        if len(self._chains) > _MAX_CHAINS:
            self.counters.suspect += len(self._chains.pop(0).records)
        return []

    def _extends(self, chain: _Chain, rec: RdtRecord) -> bool:
        first, last = chain.records[0][0], chain.last
        g = _signed(rec.rdt_sequence - last.rdt_sequence)
        if not 1 <= g <= 4:
            return False
        dft = _signed(rec.ft_sequence - last.ft_sequence)
        if len(chain.records) == 1:  # no step yet: between 0 and 1 s of box time per record
            return 0 <= dft <= g * FT_RATE_HZ
        return _ft_close(dft, g, _ft_step(first, last))

    def _age_chains(self, but: _Chain | None = None) -> None:
        keep = []
        for chain in self._chains:
            if chain is not but:
                chain.idle += 1
            if chain.idle > _CHAIN_TTL:
                self.counters.suspect += len(chain.records)
            else:
                keep.append(chain)
        self._chains = keep

    def _may_adopt(self, chain: _Chain, now_ns: int) -> bool:
        """While the baseline stream is alive, only a run its ft clock can explain (the box went on
        counting, or paused) may replace it; a run that jumps further than the time that passed is
        someone else's. Once the baseline has gone quiet, any confirmed run is the new stream."""
        if self.base is None or now_ns - self._last_accept_ns > self.alive_ns:
            return True
        d, dft = self._jump(chain.records[0][0])
        return d > 0 and dft >= 0.75 * d * self.ft_step - 2 * self.ft_step

    def _adopt(self, chain: _Chain) -> list[tuple[RdtRecord, int]]:
        """A confirmed run becomes the baseline; what it skipped counts lost as far as time allows."""
        first, last = chain.records[0][0], chain.last
        self.ft_step = _ft_step(first, last)
        c = self.counters
        new_stream = True
        if self.base is not None:
            d, dft = self._jump(first)
            if d > 0 and dft > 0 and self.ft_step >= 0.5:  # same stream, a longer gap than the window
                c.lost += max(0, min(d - 1, round(dft / self.ft_step) - 1))
                new_stream = False
        if new_stream and 1 <= first.rdt_sequence <= self.max_jump:
            # the first stream, or the box restarted at 1: its records before this one were lost; a
            # run that starts further away tells nothing about what came before it
            c.lost += first.rdt_sequence - 1
        out: list[tuple[RdtRecord, int]] = []
        prev: RdtRecord | None = None
        for rec, recv_ns in chain.records:
            if prev is not None:
                c.lost += _signed(rec.rdt_sequence - prev.rdt_sequence) - 1
            prev = rec
            if self._release(rec):
                out.append((rec, recv_ns))
        # late records may still fill the run's own gaps; anything older than the run is not
        # deliverable any more (it was never counted lost, so it must not be given back)
        self.base = last
        self._last_accept_ns = chain.records[-1][1]
        self._seen = _WINDOW_MASK
        for (a, _), (b, _) in zip(chain.records, chain.records[1:], strict=False):
            for k in range(1, _signed(b.rdt_sequence - a.rdt_sequence)):
                back = _signed(last.rdt_sequence - a.rdt_sequence - k)
                if back <= REORDER_WINDOW:
                    self._seen &= ~(1 << (back - 1))
        others = [r for ch in self._chains if ch is not chain for r in ch.records]
        others.sort(key=lambda r: r[1])
        self._chains = []
        for rec, recv_ns in others:  # late records of the new stream, or junk that stays junk
            out.extend(self.feed(rec, recv_ns))
        return out


def decode_record(data: bytes | memoryview) -> RdtRecord:
    """The one record of a real-time-mode datagram: exactly 36 bytes; ProtocolError otherwise."""
    if len(data) != RECORD.size:
        raise ProtocolError(f"RDT datagram of {len(data)} bytes in real-time mode (one record is {RECORD.size})")
    return _record(RECORD.unpack(data))


Batch = list[tuple[RdtRecord, int]]  # genuine records with their receive stamps, oldest first
DRAIN = 64  # datagrams read per wake-up at most (what the kernel queued while we worked)

# The kernel's receive time of each datagram (Linux SO_TIMESTAMPNS, CLOCK_REALTIME, like
# time.time_ns()): a datagram that waited in the socket while the receive thread was descheduled,
# paused by the garbage collector or draining a backlog keeps the time it arrived. Python's socket
# module does not name the option; 35 is its value in Linux's asm-generic and x86 headers (other
# architectures differ), with a 64-bit timespec on these 64-bit machines.
_SO_TIMESTAMPNS = 35 if sys.platform == "linux" and platform.machine() in ("x86_64", "aarch64") else None
_TIMESPEC = struct.Struct("=qq")
_ANCILLARY = socket.CMSG_SPACE(_TIMESPEC.size) if _SO_TIMESTAMPNS is not None else 0


def enable_kernel_stamps(sock: socket.socket) -> bool:
    """Ask the kernel to stamp every datagram `sock` receives; False where it cannot (the receive
    loop then stamps when it reads)."""
    if _SO_TIMESTAMPNS is None:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def kernel_stamp(ancdata: list[tuple[int, int, bytes]]) -> int:
    """The kernel's receive stamp (ns since the Unix epoch) in a recvmsg's ancillary data; 0 if
    there is none."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(data) >= _TIMESPEC.size:
            sec, nsec = _TIMESPEC.unpack_from(data)
            return sec * 1_000_000_000 + nsec
    return 0


class RdtClient:
    """Owns one box's RDT stream: start, receive, account, restart on silence, stop on exit.

    `buffer_size` 1 requests real-time mode, where a datagram that is not exactly one record is
    `malformed`; k > 1 requests buffered mode (the box's "RDT buffer size", set on its web page, says
    how many records it packs), where a datagram of 1..40 whole records is accepted and record i of
    n is stamped (n-1-i) periods before the datagram's arrival. Arrival is the kernel's receive time
    where it stamps datagrams (`kernel_stamps`; Linux), else the time the loop read it. `StreamGuard` decides which records
    are genuine. No genuine record for `stall_timeout_s` (a silent box, or one that only sends what
    the guard refuses) re-sends the start request.

    Each wake-up reads every datagram the kernel has queued (up to DRAIN), so a slow moment costs one
    call, not one per datagram: `on_records(batch)` runs on the receive thread with the genuine
    records of that read, oldest first; it must not block for long (the kernel buffer absorbs
    short stalls).
    """

    def __init__(
        self,
        host: str,
        port: int,
        calibration: Calibration,
        on_records: Callable[[Batch], None],
        *,
        rate_hz: float = 100.0,
        buffer_size: int = 1,
        stall_timeout_s: float = 0.25,
        recv_buffer: int = 4 << 20,
    ) -> None:
        if not 1 <= buffer_size <= MAX_BUFFER:
            raise ValueError(f"RDT buffer size must be 1..{MAX_BUFFER}, got {buffer_size}")
        self.host, self.port = host, port
        self.calibration = calibration
        self.on_records = on_records
        self.buffer_size = buffer_size
        self.period_ns = round(1e9 / rate_hz)
        self.stall_timeout_s = stall_timeout_s
        self.counters = RdtCounters()
        limits = limit_counts(calibration, calibration.rated) if calibration.rated is not None else None
        self.guard = StreamGuard(rate_hz, limit_counts=limits, counters=self.counters)
        self.last_status = 0
        self.last_error = ""
        self.last_error_ns = 0
        self.last_record_ns = 0
        self._stop = threading.Event()
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, recv_buffer)
        self.kernel_stamps = enable_kernel_stamps(self._sock)
        self._sock.connect((host, port))
        # non-blocking, waited on with poll: a socket timeout would make every recv wait first,
        # even one meant only to drain what the kernel has already queued
        self._sock.setblocking(False)
        self._poll = select.poll()
        self._poll.register(self._sock, select.POLLIN)
        self._wait_ms = min(50, stall_timeout_s * 500)

    def _error(self, text: str) -> None:
        self.last_error, self.last_error_ns = text, time.time_ns()

    def _send(self, command: int) -> None:
        try:
            self._sock.send(encode_request(command))
        except OSError as exc:  # ECONNREFUSED from an earlier ICMP, unreachable host, ...
            self._error(f"send to {self.host}:{self.port}: {exc.strerror or exc}")

    def start(self) -> None:
        self._send(CMD_START_REALTIME if self.buffer_size == 1 else CMD_START_BUFFERED)

    def stop(self) -> None:
        self._stop.set()

    def run(self) -> None:
        """Receive until stop(); then send the stop command and close the socket."""
        buf = bytearray(RECORD.size * MAX_BUFFER + 1)  # +1: a longer datagram shows as too long
        bufs = [buf]
        view = memoryview(buf)
        kernel_stamps = self.kernel_stamps
        sock = self._sock
        poll = self._poll.poll
        self.start()
        last_ok = time.monotonic()  # last genuine record
        last_start = last_ok
        in_outage = False
        try:
            while not self._stop.is_set():
                batch: Batch = []
                wait = self._wait_ms
                for _ in range(DRAIN):
                    # poll, not a failing recv, says when the queue is empty (an exception costs more)
                    if not poll(wait):
                        break
                    wait = 0
                    try:
                        if kernel_stamps:
                            n, ancdata, _, _ = sock.recvmsg_into(bufs, _ANCILLARY)
                            recv_ns = kernel_stamp(ancdata) or time.time_ns()
                        else:
                            n, recv_ns = sock.recv_into(buf), time.time_ns()
                    except (BlockingIOError, InterruptedError):
                        break
                    except ConnectionRefusedError:
                        self._error(f"{self.host}:{self.port} refused (box down or wrong address)")
                        time.sleep(0.01)
                        break
                    self._take(view[:n], recv_ns, batch)
                now = time.monotonic()
                if batch:
                    last_ok, in_outage = now, False
                    rec, t = batch[-1]
                    self.last_status, self.last_record_ns = rec.status, t
                    self.on_records(batch)
                if now - last_ok > self.stall_timeout_s and now - last_start > self.stall_timeout_s:
                    if not in_outage:
                        self.counters.reconnects += 1
                        in_outage = True
                        log.warning("%s:%d: no genuine record for %.2f s, restarting the stream",
                                    self.host, self.port, now - last_ok)
                    self.start()
                    last_start = now
        finally:
            self._send(CMD_STOP)
            self._sock.close()

    def _take(self, data: memoryview, recv_ns: int, batch: Batch) -> None:
        """Decode one datagram and add the records the guard releases to `batch`."""
        try:
            records = [decode_record(data)] if self.buffer_size == 1 else decode_records(data)
        except ProtocolError as exc:
            self.counters.malformed += 1
            self._error(str(exc))
            return
        period = self.period_ns
        t = recv_ns - (len(records) - 1) * period  # record i of n: n-1-i periods before arrival
        guard = self.guard
        for rec in records:
            fast = guard.feed_next(rec, t)
            if fast > 0:
                batch.append((rec, t))
            elif fast < 0:
                batch.extend(guard.feed_other(rec, t))  # feed_next has declined it already
            t += period
