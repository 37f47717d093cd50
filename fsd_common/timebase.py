"""The one acquisition time of every recorded sample, and the clock maths behind it.

A sample's `stamp` is what its sender wrote: for a Net F/T record the bridge's host *receive* time
(true time plus a delay that is never negative and, on a busy host, sometimes tens of ms), for the
robot state the bridge's stamp, for the tip force the drill record's stamp. Each is on the clock of
the host that wrote it. `acquisition_times(trial, topic)` puts every sample of a topic on one
timeline, the recorder's clock (ns since the Unix epoch), as well as a file allows:

1. Net F/T streams (`ft_seq`, the box's 7000 Hz sample counter): the counter times, pinned to the
   stamp clock by the least-delayed records (`dejitter`): the time the box sampled, not when the
   host heard of it.
2. The tip force: the acquisition time of the drill record it was computed from (joined by `seq`).
3. Any other stream with an integer `stamp`: the stamp.
4. Streams without a stamp: the recorder's receive time (`log_time`).

Then each stamp clock (`service/name`, from the channel's `stamp_clock` metadata or fsd's naming for
older files) is moved onto the recorder's clock by its offset, measured NTP-style by the recorder
and stored in the trial (`/recorder/clock`). A service on the recorder's own host shares its
clock: no offset (a measured one would only add its error bound). docs/recorder.md says how to do
the same without fsd.

Clock offsets: one sample is the four stamps (t0 local send, t1 remote receive, t2 remote send,
t3 local receive), all ns:

    offset = ((t1 - t0) + (t2 - t3)) / 2      remote clock minus local clock
    delay  = (t3 - t0) - (t2 - t1)             round trip spent on the network

The sample with the smallest delay bounds the offset best (its error is at most delay / 2), so
that one is used. A remote stamp goes onto the local (recorder's) timeline as `t - offset`.
"""

from __future__ import annotations

import math
import operator
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from fsd_common.trialfile import Trial

CLOCK_TOPIC = "/recorder/clock"
TIP_TOPIC = "/tip/measured_cf"
ROBOT_TOPIC = "/robot/measured_js"
WRENCH_SCHEMA = "fsd.WrenchSample"


@dataclass(frozen=True)
class ClockSample:
    """One NTP-style exchange (ns): local send, remote receive, remote send, local receive."""

    t0: int
    t1: int
    t2: int
    t3: int

    @property
    def offset_ns(self) -> float:
        return ((self.t1 - self.t0) + (self.t2 - self.t3)) / 2.0

    @property
    def delay_ns(self) -> int:
        return (self.t3 - self.t0) - (self.t2 - self.t1)


@dataclass(frozen=True)
class ClockOffset:
    """The offset (remote minus local, ns) from the minimum-delay sample, with its error bound."""

    offset_ns: float
    delay_ns: int
    samples: int

    @property
    def bound_ns(self) -> float:
        return self.delay_ns / 2.0


def best_offset(samples: Iterable[ClockSample]) -> ClockOffset | None:
    """The minimum-delay sample's offset; None for no samples (same host: offset 0)."""
    ss = [s for s in samples if s.delay_ns >= 0]
    if not ss:
        return None
    best = min(ss, key=lambda s: s.delay_ns)
    return ClockOffset(best.offset_ns, best.delay_ns, len(ss))


def to_local(stamps_ns: np.ndarray, offset: ClockOffset | None) -> np.ndarray:
    """Remote stamps (ns) onto the local timeline."""
    s = np.asarray(stamps_ns, dtype=np.int64)
    if offset is None:
        return s
    return s - np.int64(round(offset.offset_ns))


def median_period(t_s: np.ndarray) -> float:
    d = np.diff(np.asarray(t_s, dtype=float))
    d = d[d > 0]
    return float(np.median(d)) if d.size else math.nan


FT_RATE_HZ = 7000  # the Net F/T box's internal sample counter (ft_sequence) runs at 7000 Hz


@dataclass(frozen=True)
class Dejitter:
    """How `dejitter` moved a stream's stamps: the receive delay it removed (ms)."""

    applied: bool
    p50_ms: float
    p95_ms: float
    max_ms: float
    reason: str = ""


def dejitter(stamp_ns: np.ndarray, ft_seq: np.ndarray, *, window_s: float = 2.0,
             tick_hz: float = FT_RATE_HZ) -> tuple[np.ndarray, Dejitter]:
    """Acquisition times from the box's own sample counter instead of the host receive stamps.

    A Net F/T record's host stamp is its *receive* time: true time plus a delay that is never
    negative and, on a busy host, sometimes tens of ms. The box's ft_sequence counts its 7000 Hz
    internal samples, so x = ft_seq / 7000 s is the acquisition time on the box's clock. The
    least-delayed records (the minimum of stamp - x in each `window_s`) pin the box clock to the
    host clock; a line through them (offset and rate: the box's crystal against the host's clock)
    maps every x to a host time. Returns the stamps unchanged when the counter is not strictly
    increasing (a box restart inside the trial) or there are too few records.
    """
    s = np.asarray(stamp_ns, dtype=np.int64)
    q = np.asarray(ft_seq, dtype=np.int64)
    if s.size < 10 or q.size != s.size:
        return s, Dejitter(False, math.nan, math.nan, math.nan, "too few records")
    if np.any(np.diff(q) <= 0):
        return s, Dejitter(False, math.nan, math.nan, math.nan, "ft_sequence not increasing (box restart?)")
    x = (q - q[0]).astype(float) * (1e9 / tick_hz)          # ns since the first record, box clock
    host_span = float(s[-1] - s[0])
    if host_span <= 0 or not 0.8 < x[-1] / host_span < 1.25:  # a stall may delay the last record
        return s, Dejitter(False, math.nan, math.nan, math.nan, "counter does not run at 7000 Hz of host time")
    r = (s - s[0]).astype(float) - x                          # receive delay + clock offset/drift
    span = x[-1]
    nwin = max(1, int(span / (window_s * 1e9)))
    edges = np.linspace(0.0, span, nwin + 1)
    xs, rs = [], []
    for a, b in zip(edges[:-1], edges[1:], strict=True):
        m = (x >= a) & (x <= b)
        if m.any():
            i = np.flatnonzero(m)[np.argmin(r[m])]
            xs.append(x[i])
            rs.append(r[i])
    if len(xs) >= 2:
        slope, icpt = np.polyfit(np.asarray(xs), np.asarray(rs), 1)
    else:
        slope, icpt = 0.0, float(rs[0])
    if abs(slope) > 1e-3:  # a 7000 Hz counter agrees with the host clock to far better than 1000 ppm
        return s, Dejitter(False, math.nan, math.nan, math.nan, "counter does not run at 7000 Hz")
    fitted = icpt + slope * x
    delay = r - fitted
    if np.min(delay) < -50e6:  # more than 50 ms "early": the counter does not track the clock
        return s, Dejitter(False, math.nan, math.nan, math.nan, "counter and stamps disagree")
    out = s[0] + np.round(x + fitted).astype(np.int64)
    d = np.clip(delay, 0.0, None) / 1e6
    return out, Dejitter(True, float(np.median(d)), float(np.percentile(d, 95)), float(np.max(d)))


# --- the acquisition time of a trial's samples ----------------------------------------------------

METHODS = {
    "box-counter": "the Net F/T box's 7000 Hz sample counter (ft_seq), pinned to the stamp clock by the "
                   "least-delayed records, on the recorder's clock",
    "drill-record": "the acquisition time of the drill record the sample was computed from (joined by seq and stamp)",
    "stamp": "the sender's stamp, on the recorder's clock",
    "receive": "the recorder's receive time (log_time)",
}


class ClockPin:
    """A sender's own sample stamps moved onto the host clock as they arrive, one at a time.

    The offset is the smallest (receive time - sender stamp) over the last `window_s`: the least
    delayed message pins the clock, as `dejitter` does for the box counters. So states the sender
    sampled on time but the host read late (a stalled process catching up on a burst) keep their
    true spacing instead of all taking the burst's receive time. A sender clock that steps forward
    is followed at once (a smaller offset); one that steps back makes pinned times too early, and is
    followed once the old offset leaves the window, or at once when a pinned time falls more than
    `max_behind_s` behind its receipt, which no queue on a working host delays it by."""

    def __init__(self, window_s: float = 10.0, max_behind_s: float = 0.5) -> None:
        self.window_ns = int(window_s * 1e9)
        self.max_behind_ns = int(max_behind_s * 1e9)
        self._mins: deque[tuple[int, int]] = deque()  # (receive time, offset), offsets increasing
        self.resets = 0
        self.unstamped = 0  # messages `stamp` gave their receive time
        self._last_sender = 0

    def __call__(self, sender_ns: int, receive_ns: int) -> int:
        """The host time at which the sender stamped `sender_ns`, given when it arrived."""
        return sender_ns + self.offset(receive_ns, receive_ns - sender_ns)

    def stamp(self, sender_ns: int, receive_ns: int) -> int:
        """`self(sender_ns, receive_ns)` for a stamp that is one, else the receive time (counted in
        `unstamped`): 0 (never filled) or the previous message's stamp again (a frozen clock, which
        pinned would give run after run of states the same time)."""
        frozen = sender_ns == self._last_sender
        self._last_sender = sender_ns
        if sender_ns <= 0 or frozen:
            self.unstamped += 1
            return receive_ns
        return self(sender_ns, receive_ns)

    def offset(self, receive_ns: int, off: int) -> int:
        """Add a message whose offset (receive - sender time) is `off`; the pinned offset after it."""
        q = self._mins
        while q and q[-1][1] >= off:
            q.pop()
        q.append((receive_ns, off))
        while q[0][0] < receive_ns - self.window_ns:
            q.popleft()
        pin = q[0][1]
        if off - pin > self.max_behind_ns:  # the sender's clock stepped: start over from here
            q.clear()
            q.append((receive_ns, off))
            self.resets += 1
            pin = off
        return pin

    def current(self, receive_ns: int) -> int | None:
        """The pinned offset of the window ending at `receive_ns`, adding nothing (None: empty)."""
        q = self._mins
        while q and q[0][0] < receive_ns - self.window_ns:
            q.popleft()
        return q[0][1] if q else None

    def clear(self) -> None:
        self._mins.clear()


MONOTONIC_NS = 50_000_000


class CounterClock:
    """A Net F/T record's acquisition time live, one record at a time: `dejitter`'s rule for a file
    (the box's 7000 Hz `ft_seq` pinned to the host clock by the least-delayed records, `ClockPin`).

    The compensator pairs a drill sample with the robot pose at this time, not at the receive
    stamp: a bridge that stalls delivers its backlog in a burst, and receive stamps up to 40 ms late
    put a moving tool at the wrong pose (seen as 40-120 mN of false tip force on a loaded 2-core
    host, issue 15).

    The counter is trusted only once it has shown that it counts host time: the pinned offset may
    move by at most `max_drift` of the host time between two checkpoints `window_s` apart. A real
    box's crystal is good to tens of ppm; `max_drift` is 0.1 %, because a counter that runs slow
    makes the pin (the least offset of the window) its oldest, so every time comes out early by up
    to max_drift x window_s: 2 ms here, where the 1 % once allowed dated a 0.99x counter's records
    20 ms early while trusted (issue 30). Until then, and for a counter that does not (a replay at
    another rate, an emulator with its own counter), the receive stamp is returned. A counter that stands still or
    steps back (the box restarted) starts the proof again; a 32-bit wrap is unwrapped."""

    def __init__(self, window_s: float = 2.0, tick_hz: int = FT_RATE_HZ, max_drift: float = 0.001,
                 max_behind_s: float = 0.5) -> None:
        self.window_ns = int(window_s * 1e9)
        self.max_behind_ns = int(max_behind_s * 1e9)
        self.tick_hz = tick_hz
        self.max_drift = max_drift
        self.restarts = 0  # the counter stood still or stepped back: proof started again
        self.untrusted = 0  # records given their receive stamp (counter not proven, or disproved)
        self.trusted = False
        self._pin = ClockPin(window_s, max_behind_s)  # offsets: receive time - counter time
        self._raw = -1  # the last ft_seq as sent (32 bits); -1: none yet
        self._ticks = 0  # unwrapped ticks since `_base`, the first record's receive time
        self._base = 0
        self._check: tuple[int, int] | None = None  # (receive ns, pinned offset) at the last checkpoint
        self._last = 0  # the last time returned

    def __call__(self, ft_seq: int, receive_ns: int) -> int:
        """The acquisition time (host clock, ns) of a record with this ft_seq received at receive_ns."""
        return self.many((ft_seq,), (receive_ns,))[0]

    def many(self, ft_seqs: Sequence[int], receive_ns: Sequence[int]) -> list[int]:
        """The acquisition times of a batch of records, oldest first. Up to 14 000 records a second
        reach the compensator, so the usual batch (the counter advancing in order, no step) is
        pinned once, by its least-delayed record, with no Python loop per record beyond list
        building; any other batch takes `_each`, record by record."""
        raw0 = self._raw
        n = len(ft_seqs)
        if n == 0 or raw0 < 0 or not raw0 < ft_seqs[0] <= ft_seqs[-1] <= 0xFFFFFFFF or \
                (n > 1 and not all(map(operator.lt, ft_seqs, ft_seqs[1:]))):
            return self._each(ft_seqs, receive_ns)
        base, first = self._base, self._ticks - raw0  # ticks since `_base` = first + ft_seq
        xs = [base + (first + f) * 1_000_000_000 // self.tick_hz for f in ft_seqs]
        offs = list(map(operator.sub, receive_ns, xs))
        low = min(offs)
        recv = receive_ns[-1]
        current = self._pin.current(recv)
        pin = low if current is None else min(current, low)
        if max(offs) - pin > self.max_behind_ns:  # a record pinned far before its receipt: `_each` decides
            return self._each(ft_seqs, receive_ns)
        self._pin.offset(recv, low)  # the batch's least-delayed record stands for it in the window
        self._check, self.trusted = self._proof(self._check, self.trusted, recv, pin)
        if self.trusted:
            out = [x + pin for x in xs]
        else:
            self.untrusted += n
            out = list(receive_ns)
        self._raw, self._ticks = ft_seqs[-1], first + ft_seqs[-1]
        if out[0] <= self._last or (n > 1 and not all(map(operator.lt, out, out[1:]))):
            return self._monotonic(out)
        self._last = out[-1]
        return out

    def _proof(self, check: tuple[int, int] | None, trusted: bool, recv: int,
               pin: int) -> tuple[tuple[int, int] | None, bool]:
        """The checkpoint and trust after a record received at `recv` with pinned offset `pin`: at
        a checkpoint `window_s` after the last, trusted when the pin drifted by at most `max_drift`
        of the host time between them (~0 for a box's crystal, 1 for a counter that stopped)."""
        if check is None:
            return (recv, pin), trusted
        if recv - check[0] >= self.window_ns:
            return (recv, pin), abs(pin - check[1]) <= self.max_drift * (recv - check[0])
        return check, trusted

    def _monotonic(self, times: list[int]) -> list[int]:
        """Never a step back of less than MONOTONIC_NS (the switch from receive stamps to the
        counter, a quicker record lowering the pin): histories drop a sample not newer than their
        newest, and a run of them reads as a clock step. A larger step is one (the host's clock),
        kept."""
        last = self._last
        out = []
        for t in times:
            if last - MONOTONIC_NS < t <= last:
                t = last + 1
            last = t
            out.append(t)
        self._last = last
        return out

    def _each(self, ft_seqs: Sequence[int], receive_ns: Sequence[int]) -> list[int]:
        """`many`, record by record: the first record, a counter that stood still, stepped back or
        wrapped, a record far behind its pin."""
        tick, pin_of = self.tick_hz, self._pin.offset
        raw0, ticks, base, check, trusted = self._raw, self._ticks, self._base, self._check, self.trusted
        out: list[int] = []
        for ft, recv in zip(ft_seqs, receive_ns, strict=True):
            raw = ft & 0xFFFFFFFF
            d = (raw - raw0) & 0xFFFFFFFF
            if raw0 < 0 or d == 0 or d >= 1 << 31:  # the first record, or one that stood still or stepped back
                if raw0 >= 0:
                    self.restarts += 1
                self._pin.clear()
                ticks, base, check, trusted = 0, recv, None, False
            else:
                ticks += d
            raw0 = raw
            x = base + ticks * 1_000_000_000 // tick
            pin = pin_of(recv, recv - x)  # receive delay, plus the counter's offset and drift
            check, trusted = self._proof(check, trusted, recv, pin)
            if trusted:
                out.append(x + pin)
            else:
                self.untrusted += 1
                out.append(recv)
        self._raw, self._ticks, self._base, self._check, self.trusted = raw0, ticks, base, check, trusted
        return self._monotonic(out)


@dataclass(frozen=True)
class AcquisitionTime:
    """Acquisition times of one topic's messages, in the order `Trial.raw(topic)` gives them.

    `ns`: int64 ns since the Unix epoch on the recorder's clock; `method`: a key of METHODS (the
    one most samples got); `stamp_clock`: the `service/name` clock the stamps were on ("" = the
    recorder's); `offset_ns`: what was subtracted for it (0 on the recorder's host)."""

    ns: np.ndarray
    method: str
    stamp_clock: str
    offset_ns: int
    dejitter: Dejitter | None = None

    @property
    def clock(self) -> str:
        """One line saying which clock the column is (for export metadata and `fsd info`)."""
        where = f", stamps of {self.stamp_clock}" if self.stamp_clock else ""
        return f"{METHODS[self.method]}{where}"


def clock_offsets(trial: Trial) -> dict[str, ClockOffset]:
    """Per `service/name`: the minimum-delay offset (remote minus recorder) over the trial's samples."""
    if CLOCK_TOPIC not in trial.topics or not trial.counts.get(CLOCK_TOPIC):
        return {}
    a = trial.arrays(CLOCK_TOPIC, times=False)
    groups: dict[str, list[ClockSample]] = {}
    for i in range(a["t0"].size):
        key = f"{a['service'][i]}/{a['name'][i]}"
        groups.setdefault(key, []).append(ClockSample(int(a["t0"][i]), int(a["t1"][i]), int(a["t2"][i]),
                                                      int(a["t3"][i])))
    out = {}
    for key, ss in groups.items():
        off = best_offset(ss)
        if off is not None:
            out[key] = off
    return out


def clock_hosts(trial: Trial) -> dict[str, str]:
    """Per `service/name`: the host that answered its clock queries."""
    if CLOCK_TOPIC not in trial.topics or not trial.counts.get(CLOCK_TOPIC):
        return {}
    a = trial.arrays(CLOCK_TOPIC, times=False)
    return {f"{s}/{n}": str(h) for s, n, h in zip(a["service"], a["name"], a["host"], strict=True)}


def stamp_clock(trial: Trial, topic: str) -> str:
    """The `service/name` whose clock a topic's stamps are on ("" = the recorder's own).

    The recorder writes it into each channel's metadata (`stamp_clock`); files from before it did
    are read with fsd's naming: a sensor's bridge is `netft-bridge/<sensor>`, the tip force carries
    the drill record's stamp, the robot state comes from `robot-bridge/robot-bridge`."""
    meta = trial.channel_metadata.get(topic, {})
    if "stamp_clock" in meta:
        return meta["stamp_clock"]
    parts = topic.strip("/").split("/")
    if trial.schema_names.get(topic) == WRENCH_SCHEMA and len(parts) == 2:
        return f"netft-bridge/{parts[0]}"
    if topic == TIP_TOPIC:
        return "netft-bridge/drill"
    if topic == ROBOT_TOPIC:
        return "robot-bridge/robot-bridge"
    return ""


def offset_for(trial: Trial, key: str) -> int:
    """ns to subtract from stamps of clock `key` to put them on the recorder's clock."""
    off = trial.offsets.get(key) if key else None
    if off is None:
        return 0
    own = trial.metadata.get("trial", {}).get("host", "")
    if own and trial.hosts.get(key) == own:
        return 0  # one host, one CLOCK_REALTIME: the measured offset is only its own error
    return int(round(off.offset_ns))


def acquisition_times(trial: Trial, topic: str) -> AcquisitionTime:
    """The acquisition time of every message of `topic` (see the module doc for the rules).
    `Trial.acquisition_time(topic)` caches it."""
    raw = trial.raw(topic)
    cls = trial.message_class(topic)
    fields = {n for n, _ in cls._fields}
    if "stamp" not in fields or not raw:
        log_time = np.fromiter((m.log_time for m in raw), dtype=np.int64, count=len(raw))
        return AcquisitionTime(log_time, "receive", "", 0)
    key = stamp_clock(trial, topic)
    shift = offset_for(trial, key)
    a = trial.arrays(topic, times=False)
    stamp = a["stamp"].astype(np.int64)
    if "ft_seq" in fields:
        # the records in the order the box made them: as they arrived when their counter says so
        # (back-dated buffered-mode stamps may step back a little between two datagrams); else by the
        # counter when no value repeats (a datagram the network delivered late: its stamp is its late
        # receipt, so sorting by stamp left it out of order and the whole trial fell back to stamps);
        # else (a box restart: the counter starts again) by stamp, which dejitter then refuses
        ft = a["ft_seq"]
        order = np.arange(stamp.size)
        if not np.all(np.diff(ft) > 0):
            order = np.argsort(ft, kind="stable")
            if not np.all(np.diff(ft[order]) > 0):  # a value repeats
                order = np.argsort(stamp, kind="stable")
        fixed, dj = dejitter(stamp[order], ft[order])
        if dj.applied:
            out = np.empty_like(stamp)
            out[order] = fixed
            return AcquisitionTime(out - shift, "box-counter", key, shift, dj)
        return AcquisitionTime(stamp - shift, "stamp", key, shift, dj)
    if topic == TIP_TOPIC and "seq" in fields:
        out, drill = drill_record_times(trial, a["seq"], stamp)
        if drill is not None and drill.method == "box-counter":
            return AcquisitionTime(out, "drill-record", key, shift, drill.dejitter)
    return AcquisitionTime(stamp - shift, "stamp", key, shift)


def drill_record_times(trial: Trial, seq: np.ndarray, stamp: np.ndarray) -> tuple[np.ndarray, AcquisitionTime | None]:
    """Acquisition times of samples computed from drill records (the tip force: `seq` is the drill
    record's, `stamp` its stamp): the drill record's acquisition time, joined by (seq, stamp); the stamp on
    the recorder's clock where no drill record matches. Also the drill stream's own times (None
    without a drill stream)."""
    fallback = np.asarray(stamp, dtype=np.int64) - offset_for(trial, stamp_clock(trial, TIP_TOPIC))
    topic = _drill_topic(trial)
    if topic is None:
        return fallback, None
    drill = trial.acquisition_time(topic)
    # joined on (seq, stamp), not seq alone: a bridge that restarts within a trial counts seq from 1
    # again, and seq alone joined the first run's tips to the second run's records (30 s late)
    d = trial.arrays(topic, times=False)
    by_record = dict(zip(zip(d["seq"].tolist(), d["stamp"].tolist(), strict=True), drill.ns.tolist(), strict=True))
    out = np.fromiter((by_record.get((q, s), f) for q, s, f in
                       zip(np.asarray(seq).tolist(), np.asarray(stamp).tolist(), fallback.tolist(), strict=True)),
                      dtype=np.int64, count=fallback.size)
    return out, drill


def _drill_topic(trial: Trial) -> str | None:
    """The Net F/T topic whose clock the tip's stamps are on."""
    key = stamp_clock(trial, TIP_TOPIC)
    sensor = key.split("/", 1)[1] if key.startswith("netft-bridge/") else "drill"
    topic = f"/{sensor}/measured_cf"
    return topic if trial.counts.get(topic) else None


def trial_start_ns(trial: Trial) -> int:
    """The trial's start (the `fsd trial start` command, recorder clock); 0 when the file has none."""
    try:
        return int(trial.metadata.get("trial", {}).get("start_ns", 0) or 0)
    except ValueError:
        return 0
