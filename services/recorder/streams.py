"""Stream registration: what the recorder knows about each key it hears (topic, message class,
live counters), and the per-stream accounting inside one trial (the `trial_end` record)."""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

from fsd_common.errors import CodecError
from fsd_common.keys import Keys, topic_schema
from fsd_common.load import OVERLOAD_LAG_P99_S, OVERLOAD_RATE, LagHistogram
from fsd_common.messages import Message, all_message_types

GAP_NS = 200_000_000        # consecutive stamps further apart than this are a gap in trial_end
GAPS_KEPT = 50              # gaps listed per stream (all are counted)

# The overload rule (docs/overload.md; its numbers in fsd_common.load): a required stream whose
# rate while it streamed (its gaps left out: those make a trial `gaps`) is below OVERLOAD_RATE x its
# nominal rate, or whose lag at the recorder (receive time minus the sample's stamp) has a p99 above
# OVERLOAD_LAG_P99_S, makes a trial that would be `complete` `overloaded`. Fewer than
# OVERLOAD_MIN_SAMPLES samples say nothing.
OVERLOAD_MIN_SAMPLES = 20
OVERLOAD_GAP_NS = 500_000_000  # gaps longer than this (preflight.REQUIRED_GAP_S: the `gaps` rule's) are left out of the rate
LATE_SHARE = 0.01  # a source with more than this share of its samples later than OVERLOAD_LAG_P99_S: p99 above it
__all__ = ["GAP_NS", "OVERLOAD_LAG_P99_S", "OVERLOAD_MIN_SAMPLES", "OVERLOAD_RATE", "Stream", "StreamTable",
           "TrialStream", "class_for_topic", "overload_problems"]


@dataclass
class Stream:
    """What the recorder knows about one key: its topic, message class and live counters."""

    key: str
    topic: str
    cls: type[Message] | None
    ignored: bool = False
    received: int = 0
    first_recv_ns: int = 0
    last_recv_ns: int = 0
    snaps: deque[tuple[int, int]] = field(default_factory=lambda: deque(maxlen=6))  # (ns, received)
    replay_skipped: int = 0
    malformed: int = 0

    def snapshot(self, now_ns: int) -> None:
        self.snaps.append((now_ns, self.received))

    def rate_hz(self, now_ns: int) -> float:
        """Receive rate over the last ~1-2 s (from snapshots taken every 0.5 s, or since the first sample)."""
        if self.received == 0 or now_ns - self.last_recv_ns > 1_000_000_000:
            return 0.0
        base = None
        for t, n in self.snaps:
            if now_ns - t <= 2_500_000_000 and now_ns - t >= 400_000_000:
                base = (t, n)
                break
        if base is None:
            span = (self.last_recv_ns - self.first_recv_ns) / 1e9
            return (self.received - 1) / span if span > 0.05 else 0.0
        return (self.received - base[1]) / ((now_ns - base[0]) / 1e9)

    def set_class(self, cls: type[Message]) -> None:
        self.cls = cls


def class_for_topic(topic: str, types: dict[str, type[Message]] | None = None) -> type[Message] | None:
    """The message class of `topic` (fsd_common.keys.topic_schema), None for a topic fsd does not know."""
    name = topic_schema(topic)
    if name is None:
        return None
    return (types if types is not None else all_message_types()).get(name)


class StreamTable:
    """Every key heard so far -> its Stream; registration decides topic, class and whether the key
    is ignored (`recorder.ignore`, the recorder's own status)."""

    def __init__(self, keys: Keys, ignore: list[str], ignored_keys: tuple[str, ...] = ()) -> None:
        self.keys = keys
        self._ignore = list(ignore)
        self._ignored_keys = ignored_keys
        self._types: dict[str, type[Message]] = {}
        self.by_key: dict[str, Stream] = {}

    def _message_types(self) -> dict[str, type[Message]]:
        if not self._types:
            self._types = all_message_types()
        return self._types

    def get(self, key: str) -> Stream:
        st = self.by_key.get(key)
        if st is None:
            st = self._register(key)
        return st

    def _register(self, key: str) -> Stream:
        prefix = self.keys.prefix
        topic = key[len(prefix):] if key.startswith(prefix + "/") else "/" + key
        st = Stream(key=key, topic=topic, cls=None)
        st.ignored = key in self._ignored_keys or any(
            topic == p or (p.endswith("/") and topic.startswith(p)) for p in self._ignore)
        cls = class_for_topic(topic, self._message_types())
        if cls is not None:
            st.set_class(cls)
        self.by_key[key] = st
        return st

    def find(self, topic: str) -> Stream | None:
        """The stream of a topic, None while nothing was heard on it."""
        return self.by_key.get(self.keys.prefix + topic)

    def infer(self, d: dict[str, Any]) -> type[Message] | None:
        """The class a payload of an unknown topic is, from its field names (None: none fits)."""
        keys = d.keys()
        for cls in self._message_types().values():
            if keys == {n for n, _ in cls._fields}:
                try:
                    cls.from_dict(d)
                except CodecError:
                    continue
                return cls
        return None

    def snapshot(self, now_ns: int) -> None:
        for st in self.by_key.values():
            st.snapshot(now_ns)

    def replay_skipped(self) -> int:
        return sum(s.replay_skipped for s in self.by_key.values())

    def live(self, now_ns: int) -> dict[str, dict[str, Any]]:
        """Per recorded topic: rate, count and age (recorder status)."""
        return {st.topic: {"rate_hz": round(st.rate_hz(now_ns), 1), "received": st.received,
                           "age_s": round((now_ns - st.last_recv_ns) / 1e9, 2)}
                for st in self.by_key.values() if not st.ignored}


@dataclass
class TrialStream:
    """Per-stream accounting inside one trial (the `trial_end` record)."""

    key: str
    schema: str
    count: int = 0
    first_stamp: int = 0
    last_stamp: int = 0
    seq_min: int | None = None
    seq_max: int | None = None
    malformed: int = 0
    replayed: int = 0
    overflow0: int = 0
    gaps: list[tuple[int, int]] = field(default_factory=list)  # (start ns, length ns) without data
    gap_count: int = 0
    implausible_stamp: int = 0  # samples stamped further than max_stamp_skew_s from their arrival
    stray_stamp: int = 0  # single stamps far ahead of the stream's (written, kept out of span and gaps)
    long_gaps_ns: int = 0  # the length of the gaps longer than OVERLOAD_GAP_NS (left out of the streaming rate)
    long_gaps: int = 0
    lag: LagHistogram = field(default_factory=LagHistogram)  # receive time - stamp, every stamped sample
    _jump: tuple[int, bool, int] | None = None  # the last stamp leapt a gap ahead: (last before it, gap kept, gap)

    def stamped(self, stamp: int) -> None:
        """Account one written message's acquisition stamp (span and gaps). A stamp that leaps more
        than a gap ahead and is followed by one back where the stream was is a stray (a sender's clock
        glitch, within the skew the recorder accepts): its gap is taken back, and the span ends where
        the stream really is. Else one stamp 55 s ahead made a false 55 s gap and hid real ones."""
        if self.count == 0:
            self.first_stamp = self.last_stamp = stamp
            return
        if self._jump is not None:
            before, kept, length = self._jump
            self._jump = None
            if stamp < self.last_stamp - GAP_NS:  # back where the stream was: that one was a stray
                self.stray_stamp += 1
                self.gap_count -= 1
                if length > OVERLOAD_GAP_NS:
                    self.long_gaps -= 1
                    self.long_gaps_ns -= length
                if kept:
                    self.gaps.pop()
                self.last_stamp = before
        if stamp - self.last_stamp > GAP_NS:
            self.gap_count += 1
            if stamp - self.last_stamp > OVERLOAD_GAP_NS:
                self.long_gaps += 1
                self.long_gaps_ns += stamp - self.last_stamp
            kept = len(self.gaps) < GAPS_KEPT
            if kept:
                self.gaps.append((self.last_stamp, stamp - self.last_stamp))
            self._jump = (self.last_stamp, kept, stamp - self.last_stamp)
        self.last_stamp = max(self.last_stamp, stamp)

    def sequenced(self, seq: int) -> None:
        if self.seq_min is None or seq < self.seq_min:
            self.seq_min = seq
        if self.seq_max is None or seq > self.seq_max:
            self.seq_max = seq

    def summary(self, overflow_now: int, source: dict[str, int] | None = None) -> dict[str, Any]:
        """The stream's `trial_end` record: counts, its gaps and what its bridge lost before the wire
        (`source_lost`, `source_dropped`: the bridge's own counters over the trial)."""
        span = (self.last_stamp - self.first_stamp) / 1e9
        rate = (self.count - 1) / span if self.count > 1 and span > 0 else 0.0
        lost = 0
        if self.seq_min is not None and self.seq_max is not None:
            lost = max(0, self.seq_max - self.seq_min + 1 - self.count)
        out = {"key": self.key, "schema": self.schema, "count": self.count, "first_stamp": self.first_stamp,
               "last_stamp": self.last_stamp, "rate_hz": round(rate, 3), "lost": lost,
               "malformed": self.malformed, "overflow": overflow_now - self.overflow0,
               "replayed": self.replayed, "gap_count": self.gap_count, "implausible_stamp": self.implausible_stamp,
               "stray_stamp": self.stray_stamp,
               "gaps": [[start, round(length / 1e9, 3)] for start, length in self.gaps],
               "gap_max_s": round(max((g for _, g in self.gaps), default=0) / 1e9, 3)}
        # load (docs/overload.md): the rate while it streamed (the gaps the `gaps` rule reports left
        # out; shorter ones count: a stream in bursts is slow) and the lag at the recorder
        streaming = span - self.long_gaps_ns / 1e9
        intervals = self.count - 1 - self.long_gaps
        out["streaming_rate_hz"] = round(intervals / streaming, 3) if intervals > 0 and streaming > 0 else 0.0
        lag = self.lag.figures()
        out.update(lag_n=lag.n, lag_p50_ms=round(lag.p50_us / 1e3, 3), lag_p99_ms=round(lag.p99_us / 1e3, 3),
                   lag_max_ms=round(lag.max_us / 1e3, 3))
        if source is not None:
            out.update(source)
        return out


def host_busy(load: dict[str, Any] | None) -> bool:
    """The trial's load record shows a busy host: a service stalled during it (its stall thread
    woke more than STALL_S late), or the host's load average reached its core count. No record
    (an older caller): assumed busy, as before."""
    if not load:
        return True
    if any(int(v.get("stalls", 0)) > 0 for v in load.get("services", {}).values()):
        return True
    cores = int(load.get("host_cores", 0) or 0)
    return cores > 0 and float(load.get("host_load1", 0.0)) >= cores


def overload_problems(required: list[tuple[str, float | None, str]], summaries: dict[str, dict[str, Any]],
                      load: dict[str, Any] | None = None) -> list[str]:
    """The overload rule over a trial's stream summaries and its services' load (`trial_end`'s
    `load`): for each required (topic, nominal rate or None, source service/name) that breaks it,
    one line with its figures. The lag is the larger of the recorder's (receive time minus stamp,
    p99 over the trial) and the source's own (handled minus acquisition time: more than LATE_SHARE
    of its samples later than OVERLOAD_LAG_P99_S). Streams without data are the gaps rule's."""
    services = (load or {}).get("services", {})
    limit_ms = OVERLOAD_LAG_P99_S * 1e3
    problems = []
    for topic, nominal, source in required:
        st = summaries.get(topic)
        if st is None or st.get("count", 0) < OVERLOAD_MIN_SAMPLES:
            continue
        rate = float(st.get("streaming_rate_hz", 0.0))
        p99 = float(st.get("lag_p99_ms", 0.0))
        src = services.get(source) or {}
        late_pct = float(src.get("lag_late_pct", 0.0)) if src.get("lag_n", 0) >= OVERLOAD_MIN_SAMPLES else 0.0
        slow = nominal is not None and nominal > 0 and rate < OVERLOAD_RATE * nominal
        # late at the recorder alone is a busy host only when the host shows it: after a router
        # restart or a link cut the publishers' caches deliver the outage's samples seconds late,
        # at rate, with nothing busy (tests/test_recorder_router.py, test_netns_remote.py)
        late_here = st.get("lag_n", 0) >= OVERLOAD_MIN_SAMPLES and p99 > limit_ms and host_busy(load)
        late_there = late_pct > LATE_SHARE * 100
        if not (slow or late_here or late_there):
            continue
        why = ([f"rate below {OVERLOAD_RATE:g}x"] if slow else []) + \
            ([f"lag p99 above {limit_ms:g} ms"] if late_here or late_there else [])
        text = f"{topic} {rate:.1f} Hz of {nominal:g} ({rate / nominal:.2f}x)" if nominal else topic
        text += f", lag p99 {p99:.0f} ms at the recorder"
        if src:
            text += f", {late_pct:.2f} % of {source}'s samples over {limit_ms:g} ms late"
        problems.append(f"{text} [{', '.join(why)}]")
    return problems
