"""Trial files: crash-safe MCAP writing and a small reader that gives messages back as dataclasses.

Writing (the recorder, `fsd sim record`, tests):

    w = TrialWriter(path, session="sim")           # writes <path>.part until finish()
    w.add_metadata("trial", {"label": "egg-point", ...})
    w.write("/drill/measured_cf", sample, log_time_ns=time.time_ns())
    final_path = w.finish()                         # renamed from <path>.part

Messages are stored as `json` with the `jsonschema` schema of their class (`schema_for(cls)`, named
`cls.SCHEMA_NAME`), so Foxglove shows named fields; chunks are zstd-compressed and ended about once a
second (`flush_interval_s`), so a crash loses at most that much. `recover_part(path)` turns a
leftover `.part` file into a valid MCAP file holding every complete chunk.

Reading (calibration, analysis, export, replay):

    t = read_trial(path)
    t.metadata["trial"]["label"]; t.attachments["session.yaml"]
    t.messages("/drill/measured_cf")      # -> list[WrenchSample]
    a = t.arrays("/drill/measured_cf")    # {"stamp": int64 (N,), "force": (N, 3), ...,
                                          #  "log_time": int64 (N,), "publish_time": int64 (N,)}

Times where other tools look (file-only fields, docs/recorder.md): while a trial is written each
stamped message carries `header.stamp` = its stamp; `finish()` (and `recover_part`) then rewrites
the file once with every fsd message's acquisition time (`fsd_common.timebase`, computed from the
whole file, exactly what `Trial.arrays(...)["acq_time"]` gives) as `header.stamp` {sec, nsec}
(Foxglove's "header stamp") and as `acq_time_s`, float seconds since the Unix epoch (PlotJuggler's
"use field as timestamp"), and joint states with `joints.<name>.position/velocity`. Readers drop
these fields (`Trial.wire_fields`), so replay and export see the wire message.
"""

from __future__ import annotations

import atexit
import base64
import contextlib
import fcntl
import functools
import json
import logging
import os
import re
import struct
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from mcap.records import Attachment as McapAttachment
from mcap.records import Channel, Metadata, Schema
from mcap.records import Message as McapMessage
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from fsd_common import __version__
from fsd_common.catalogdb import CatalogDB
from fsd_common.errors import FsdError
from fsd_common.files import fsync_dir
from fsd_common.messages import JointState, Message, all_message_types, schema_for
from fsd_common.timebase import (
    AcquisitionTime,
    ClockOffset,
    acquisition_times,
    clock_hosts,
    clock_offsets,
    trial_start_ns,
)

PART_SUFFIX = ".part"
PROFILE = "fsd"
LIBRARY = f"fsd {__version__}"
MESSAGE_ENCODING = "json"
SCHEMA_ENCODING = "jsonschema"

log = logging.getLogger(__name__)


class TrialFileError(FsdError):
    """A trial file that cannot be read (or a writer used after finish)."""


def part_path(path: Path | str) -> Path:
    """`x.mcap` -> `x.mcap.part` (the name a trial has while it is being written)."""
    p = Path(path)
    return p if p.name.endswith(PART_SUFFIX) else p.with_name(p.name + PART_SUFFIX)


def final_path(path: Path | str) -> Path:
    """`x.mcap.part` -> `x.mcap`."""
    p = Path(path)
    return p.with_name(p.name[: -len(PART_SUFFIX)]) if p.name.endswith(PART_SUFFIX) else p


# file-only: `header.stamp` {sec, nsec}, where Foxglove's plots look for a message's own time ("header
# stamp" timestamp method), as in ROS messages: the stamp while a file is written (and live, `fsd
# foxglove`), the acquisition time in a finished file (`write_acquisition_times`)
TIME_FIELD = "header"
# file-only, finished files: the acquisition time as float seconds since the Unix epoch, a top-level
# number for PlotJuggler's "use field as timestamp" (float64: ~0.24 us steps at today's epoch)
SECONDS_FIELD = "acq_time_s"
# file-only, finished files, fsd.JointState: {name: {"position": p, "velocity": v}}, the joints by name
# (PlotJuggler flattens it to joints/roll/position; Foxglove: .joints.roll.position)
JOINTS_FIELD = "joints"
FILE_ONLY_FIELDS = (TIME_FIELD, SECONDS_FIELD, JOINTS_FIELD)
_NS = 1_000_000_000


def has_time(cls: type[Message]) -> bool:
    """True when the files give `cls` a `header.stamp`: it has an integer `stamp` (and no own `header`)."""
    # mypy checks a class object's hashability against its instances' __hash__ (dataclasses): a class is hashable
    return _has_time(cls)  # type: ignore[arg-type]


@functools.cache  # per class, asked for every recorded message
def _has_time(cls: type[Message]) -> bool:
    kinds = _field_kinds(cls)
    return kinds.get("stamp") == "integer" and TIME_FIELD not in kinds


def file_schema_for(cls: type[Message], *, acq: bool = False, joint_names: Iterable[str] = ()) -> dict[str, Any]:
    """The JSON Schema of `cls` as stored in trial files: the wire schema plus, for stamped classes,
    `header.stamp` as {sec, nsec} (Foxglove's time type), which Foxglove's plots use with their
    "header stamp" timestamp method: the stamp while the file is written (and live), or, with
    `acq` (a finished file), the acquisition time, which `acq_time_s` then also gives in seconds;
    a joint state's `joints` has the `joint_names` (the names in the file)."""
    return _file_schema(schema_for(cls), has_time(cls), acq=acq,
                        joint_names=joint_names if cls is JointState else None)


def _file_schema(wire: dict[str, Any], timed: bool, *, acq: bool,
                 joint_names: Iterable[str] | None = None) -> dict[str, Any]:
    """`wire` (a class's JSON schema, today's or the one a file holds) with the file-only fields."""
    if not timed and not acq:
        return wire
    schema = {**wire, "properties": dict(wire.get("properties", {})), "required": list(wire.get("required", []))}
    props, required = schema["properties"], schema["required"]
    if timed:
        what = "the acquisition time" if acq else "the stamp"
        props[TIME_FIELD] = {
            "type": "object", "description": f"files only: {what}, where Foxglove looks for a message's time",
            "properties": {"stamp": {
                "type": "object", "title": "time",
                "description": f"{what} as {{sec, nsec}} since the Unix epoch (Foxglove time)",
                "properties": {"sec": {"type": "integer", "minimum": 0},
                               "nsec": {"type": "integer", "minimum": 0, "maximum": _NS - 1}},
                "required": ["sec", "nsec"], "additionalProperties": False,
            }},
            "required": ["stamp"], "additionalProperties": False,
        }
        required.append(TIME_FIELD)
    if acq:
        props[SECONDS_FIELD] = {
            "type": "number",
            "description": "files only: the acquisition time (recorder clock), s since the Unix epoch as a "
                           "float64 (steps of ~0.24 us; the exact ns: header.stamp), for PlotJuggler's "
                           "'use field as timestamp'",
        }
        required.append(SECONDS_FIELD)
    if acq and joint_names is not None:
        joint = {"type": "object", "properties": {"position": {"type": "number", "description": "m or rad"},
                                                  "velocity": {"type": "number", "description": "m/s or rad/s"}},
                 "additionalProperties": False}
        props[JOINTS_FIELD] = {
            "type": "object", "description": "files only: position and velocity by joint name (from name, "
                                             "position, velocity)",
            "properties": {n: joint for n in sorted(set(joint_names))},
            "additionalProperties": False,
        }
        required.append(JOINTS_FIELD)
    schema["required"] = list(dict.fromkeys(required))  # a file's own schema may have some already
    return schema


def encode_json(msg: Message, *, checked: bool = False) -> bytes:
    """The MCAP json payload of a message: fsd's one JSON codec (`Message.encode_json`: msgspec,
    non-finite numbers refused, as Foxglove's JSON.parse would; `checked=True` for a message just
    decoded, which was checked then), plus the file-only `header.stamp` of stamped classes
    (`file_schema_for`)."""
    data = msg.encode_json(checked=checked)
    if not has_time(type(msg)):
        return data
    stamp = msg.stamp  # type: ignore[attr-defined]
    # the payload is a JSON object ending in '}': the header goes in as its last member
    return b"%s,\"%s\":{\"stamp\":{\"sec\":%d,\"nsec\":%d}}}" % (data[:-1], TIME_FIELD.encode(), stamp // _NS, stamp % _NS)


def _compression(name: str) -> CompressionType:
    try:
        return {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}[name]
    except KeyError:
        raise ValueError(f"compression must be zstd, lz4 or none, got {name!r}") from None


def part_in_use(part: Path) -> bool:
    """True while a live TrialWriter (in any process) holds `part` open for writing."""
    try:
        with open(part, "rb") as f:
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                return True
            fcntl.flock(f, fcntl.LOCK_UN)
    except FileNotFoundError:
        return False
    return False


class TrialWriter:
    """A crash-safe MCAP trial writer: `<path>.part` while open, renamed to `<path>` by `finish()`.

    `write()` registers a topic's channel (and its class's schema) on first use. A chunk is ended
    and the file flushed every `flush_interval_s` of wall time (checked on each write and by
    `maybe_flush()`), so `kill -9` loses at most about that much; `fsync=True` also syncs the disk.
    """

    def __init__(self, path: Path | str, *, session: str, chunk_size: int = 4 * 1024 * 1024,
                 compression: str = "zstd", flush_interval_s: float = 1.0, fsync: bool = False,
                 exist_ok: bool = False, acq_times: bool | str = True) -> None:
        self.path = final_path(path)
        self.part = part_path(self.path)
        self.session = session
        self.flush_interval_s = flush_interval_s
        self.fsync = fsync
        # finish() writes the acquisition times in (write_acquisition_times): True at once,
        # "background" by a child process after the file is in place (TIMES_IN_BACKGROUND), False never
        if acq_times not in (True, False, "background"):
            raise ValueError(f"acq_times must be True, False or 'background', got {acq_times!r}")
        self.acq_times = acq_times
        self.chunk_size = chunk_size
        self.compression = compression
        if not exist_ok and (self.path.exists() or self.part.exists()):
            raise FileExistsError(f"{self.path} (or its .part) exists: trial files are never overwritten")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = open(self.part, "wb")  # noqa: SIM115 - closed by finish()/abort()
        # held while writing: a second recorder's crash recovery must not take a file that is alive
        fcntl.flock(self._f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._w = Writer(self._f, chunk_size=chunk_size, compression=_compression(compression))
        self._w.start(profile=PROFILE, library=LIBRARY)
        self._add = _fast_adder(self._w, chunk_size) or self._w.add_message
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._channel_schema: dict[str, str] = {}
        self._next_flush = time.monotonic() + flush_interval_s
        self.counts: dict[str, int] = {}
        self.bytes_written = 0
        self.closed = False

    # --- registration ---------------------------------------------------------------------------

    def schema_id(self, cls: type[Message]) -> int:
        return self._schema_id(cls.SCHEMA_NAME, lambda: file_schema_for(cls))

    def _schema_id(self, name: str, schema: Callable[[], dict[str, Any]]) -> int:
        sid = self._schemas.get(name)
        if sid is None:
            data = json.dumps(schema(), separators=(",", ":")).encode()
            sid = self._schemas[name] = self._w.register_schema(name, SCHEMA_ENCODING, data)
        return sid

    def channel_id(self, topic: str, cls: type[Message], metadata: dict[str, str] | None = None) -> int:
        """The channel of `topic` (registered on first use; one message class per topic)."""
        return self._channel_id(topic, cls.SCHEMA_NAME, lambda: file_schema_for(cls), metadata)

    def _channel_id(self, topic: str, schema_name: str, schema: Callable[[], dict[str, Any]],
                    metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schema_id(schema_name, schema)
            cid = self._channels[topic] = self._w.register_channel(topic, MESSAGE_ENCODING, sid, metadata or {})
            self._channel_schema[topic] = schema_name
            self.counts[topic] = 0
        elif self._channel_schema[topic] != schema_name:
            raise TypeError(f"{topic} carries {self._channel_schema[topic]}, not {schema_name}")
        return cid

    # --- records --------------------------------------------------------------------------------

    def write(self, topic: str, msg: Message, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Add one message (json) on `topic`; publish_time defaults to log_time."""
        seq = getattr(msg, "seq", None)
        self.write_json(topic, type(msg), encode_json(msg), log_time_ns, publish_time_ns,
                        seq if type(seq) is int else None)

    def write_json(self, topic: str, cls: type[Message], data: bytes, log_time_ns: int,
                   publish_time_ns: int | None = None, sequence: int | None = None) -> None:
        """Add an already encoded json payload of class `cls` (the recorder's fast path).

        `sequence` is the publisher's counter (its `seq`, modulo 2**32: MCAP's field is uint32); with
        none, the writer numbers the channel's messages from 1, as MCAP asks a recorder to."""
        if self.closed:
            raise TrialFileError(f"{self.path}: write after finish")
        cid = self._channels.get(topic)
        if cid is None or self._channel_schema[topic] != cls.SCHEMA_NAME:
            cid = self.channel_id(topic, cls)
        self._append(topic, cid, data, log_time_ns, publish_time_ns, sequence)

    def write_foreign(self, topic: str, schema_name: str, schema: dict[str, Any], payload: dict[str, Any],
                      log_time_ns: int) -> None:
        """Add a json message of a schema fsd does not define as a Message class (e.g. foxglove.Log,
        so Foxglove's panels understand it); readers skip such topics (`Trial.fsd_topics`)."""
        if self.closed:
            raise TrialFileError(f"{self.path}: write after finish")
        cid = self._channel_id(topic, schema_name, lambda: schema)
        self._append(topic, cid, msgspec.json.encode(payload), log_time_ns, None, None)

    def _append(self, topic: str, cid: int, data: bytes, log_time_ns: int, publish_time_ns: int | None,
                sequence: int | None) -> None:
        n = self.counts[topic] + 1
        self._add(cid, int(log_time_ns), data,
                  int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                  n & 0xFFFFFFFF if sequence is None else sequence & 0xFFFFFFFF)
        self.counts[topic] = n
        self.bytes_written += len(data)
        if self.flush_interval_s > 0 and n % 64 == 0:
            self.maybe_flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        if self.closed:
            raise TrialFileError(f"{self.path}: metadata after finish")
        self._w.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def add_attachment(self, name: str, media_type: str, data: bytes, log_time_ns: int | None = None,
                       create_time_ns: int | None = None) -> None:
        if self.closed:
            raise TrialFileError(f"{self.path}: attachment after finish")
        now = time.time_ns()
        self._w.add_attachment(create_time=int(create_time_ns if create_time_ns is not None else now),
                               log_time=int(log_time_ns if log_time_ns is not None else now),
                               name=name, media_type=media_type, data=bytes(data))

    # --- durability -----------------------------------------------------------------------------

    def maybe_flush(self) -> bool:
        """Flush if `flush_interval_s` has passed since the last flush; True when it flushed."""
        now = time.monotonic()
        if now < self._next_flush or self.closed:
            return False
        self.flush()
        return True

    def flush(self) -> None:
        """End the current chunk and push everything to the OS (and the disk with fsync=True)."""
        if self.closed:
            return
        self._w.flush()
        if self.fsync:
            os.fsync(self._f.fileno())
        self._next_flush = time.monotonic() + self.flush_interval_s

    def size(self) -> int:
        return self._f.tell()

    def finish(self) -> Path:
        """Write the summary, close and rename `.part` to the final name; returns the final path.

        With `acq_times` (the default) the final file is the `.part` rewritten once with every
        message's acquisition time (`write_acquisition_times`); should that fail, the `.part` is
        renamed as it is (header.stamp = the stamp) and a warning logged. The `.part` stays locked
        until the final file is in place, so no crash recovery takes it meanwhile."""
        if self.closed:
            return self.path
        self._w.finish()
        self._f.flush()
        os.fsync(self._f.fileno())
        timed = self.acq_times is True and _times_into(self.part, self.path, chunk_size=self.chunk_size,
                                                       compression=self.compression)
        try:
            if timed:
                self.part.unlink()
            else:
                os.replace(self.part, self.path)
        finally:
            self._f.close()
            self.closed = True
        fsync_dir(self.path.parent)
        if self.acq_times == "background":
            times_in_background(self.path, chunk_size=self.chunk_size, compression=self.compression)
        return self.path

    def abort(self) -> Path:
        """Close without a summary (the `.part` file stays for recovery); returns the .part path."""
        if not self.closed:
            try:
                self._w.flush()
            finally:
                self._f.close()
                self.closed = True
        return self.part

    def __enter__(self) -> TrialWriter:
        return self

    def __exit__(self, et: Any, ev: Any, tb: Any) -> None:
        if et is None:
            self.finish()
        else:
            self.abort()


_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel id, sequence, log time, publish time


def _fast_adder(w: Writer, chunk_size: int) -> Callable[[int, int, bytes, int, int], None] | None:
    """`Writer.add_message` in one struct.pack: the same bytes, statistics and message index, about
    three times cheaper (3 vs 9.5 us per message with chunk compression; at 3 x 7 kHz the difference
    is ~14 % of a core, more than the recorder's 1.1x budget: docs/benchmarks.md). It relies on mcap
    1.6's Writer internals, so pyproject.toml pins mcap to 1.6.x, tests/test_recorder_files.py
    compares its bytes with add_message's, and it is only used when the internals are there (else
    None: the caller uses add_message)."""
    from mcap._chunk_builder import ChunkBuilder
    from mcap.records import MessageIndex

    cb = getattr(w, "_Writer__chunk_builder", None)
    stats = getattr(w, "_Writer__statistics", None)
    finalize = getattr(w, "_Writer__finalize_chunk", None)
    if (type(cb) is not ChunkBuilder or stats is None or finalize is None
            or not hasattr(cb, "record_writer") or not hasattr(cb.record_writer, "_buffer")
            or not hasattr(stats, "channel_message_counts")):
        return None
    pack = _MSG_HEAD.pack
    opcode = 0x05

    def add(channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        if stats.message_count == 0 or log_time < stats.message_start_time:
            stats.message_start_time = log_time
        if log_time > stats.message_end_time:
            stats.message_end_time = log_time
        stats.channel_message_counts[channel_id] += 1
        stats.message_count += 1
        buf = cb.record_writer._buffer
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        idx = cb.message_indices.get(channel_id)
        if idx is None:
            idx = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        pos = buf.tell()
        idx.records.append((log_time, pos))
        cb.num_messages += 1
        buf.write(pack(opcode, 22 + len(data), channel_id, sequence, log_time, publish_time))
        buf.write(data)
        if pos + 31 + len(data) > chunk_size:
            finalize()

    return add


_decode = msgspec.json.Decoder()


def _loads(data: bytes) -> Any:
    """A JSON payload parsed (msgspec, ~10x json.loads; json.loads for what msgspec refuses, e.g. the
    NaN an older writer let through)."""
    try:
        return _decode.decode(data)
    except msgspec.DecodeError:
        return json.loads(data)


@functools.cache
def _row_decoder(names: tuple[str, ...]) -> msgspec.json.Decoder[Any]:
    """Decodes a message's JSON object to a struct of just `names` (absent: None; other keys, such
    as the file-only ones, skipped), all in C."""
    return msgspec.json.Decoder(msgspec.defstruct("Row", [(n, Any, None) for n in names]))


def _rows(payloads: list[bytes], names: tuple[str, ...]) -> list[tuple[Any, ...]]:
    """Per payload, the values of `names` (None where a field is missing), as json.loads would
    give them; payloads msgspec refuses (the NaN an older writer let through) go through json."""
    dec, astuple = _row_decoder(names), msgspec.structs.astuple
    out: list[tuple[Any, ...]] = []
    for data in payloads:
        try:
            out.append(astuple(dec.decode(data)))
        except (msgspec.DecodeError, msgspec.ValidationError):
            d = json.loads(data)
            out.append(tuple(d.get(n) for n in names))
    return out


# --- acquisition times into the file -----------------------------------------------------------

@functools.cache
def _file_only_of(cls: type[Message]) -> tuple[str, ...]:
    fields = {n for n, _ in cls._fields}
    return tuple(n for n in FILE_ONLY_FIELDS if n not in fields)


def _file_only(cls: type[Message]) -> tuple[str, ...]:
    """The file-only field names a reader drops from `cls`'s JSON (none a class has of its own)."""
    return _file_only_of(cls)  # type: ignore[arg-type]  # classes are hashable (see has_time)


# the file-only header encode_json appends (the stamp), at the very end of a payload
_HEADER_TAIL = re.compile(rb',"header":\{"stamp":\{"sec":-?\d+,"nsec":\d+\}\}\}\Z')


def _seconds(ns: int) -> bytes:
    return repr(ns / _NS).encode()  # int / int: correctly rounded; repr: the shortest that reads back


def _joints(d: dict[str, Any]) -> dict[str, dict[str, float]]:
    """A joint state's positions and velocities by name (a name repeated: its last values)."""
    names, pos, vel = d.get("name") or [], d.get("position") or [], d.get("velocity") or []
    out: dict[str, dict[str, float]] = {}
    for i, n in enumerate(names):
        j: dict[str, float] = {}
        if i < len(pos) and isinstance(pos[i], (int, float)):
            j["position"] = float(pos[i])
        if i < len(vel) and isinstance(vel[i], (int, float)):
            j["velocity"] = float(vel[i])
        out[str(n)] = j
    return out


def _timed_payload(data: bytes, cls: type[Message], acq_ns: int, joints: bytes | None) -> bytes:
    """`data` (a message's file JSON) with `header.stamp` = `acq_ns` (stamped classes), `acq_time_s`
    and, given, `joints`: spliced in when the payload ends as encode_json writes it, else re-encoded."""
    timed = has_time(cls)
    tail = b""
    if timed:
        tail = b',"%s":{"stamp":{"sec":%d,"nsec":%d}}' % (TIME_FIELD.encode(), acq_ns // _NS, acq_ns % _NS)
    tail += b',"%s":%s' % (SECONDS_FIELD.encode(), _seconds(acq_ns))
    if joints is not None:
        tail += b',"%s":%s' % (JOINTS_FIELD.encode(), joints)
    if timed:
        m = _HEADER_TAIL.search(data, max(0, len(data) - 64))
        if m is not None:
            return data[: m.start()] + tail + b"}"
    elif data[:1] == b"{" and data[-1:] == b"}" and data != b"{}" and b'"%s":' % SECONDS_FIELD.encode() not in data:
        return data[:-1] + tail + b"}"  # an object of fields: the time goes in as its last member
    d = json.loads(data)
    if not isinstance(d, dict):
        raise ValueError("a payload that is not a JSON object")
    for name in _file_only(cls):
        d.pop(name, None)
    body = msgspec.json.encode(d)
    return (body[:-1] + tail[1:] + b"}") if body == b"{}" else (body[:-1] + tail + b"}")


_REC_HEAD = struct.Struct("<BQ")  # opcode, record length
_MSG_FIELDS = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_CHUNK_HEAD = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, compression name length
_OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x03, 0x04, 0x05, 0x06
_OP_ATTACHMENT, _OP_METADATA, _OP_DATA_END = 0x09, 0x0C, 0x0F
_CHUNK_END = object()  # _file_records: the end of a chunk


def _chunk_bytes(compression: str, data: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        return zstandard.decompress(data, size)
    if compression == "lz4":
        import lz4.frame  # type: ignore[import-untyped]

        return lz4.frame.decompress(data)
    if compression == "":
        return data
    raise TrialFileError(f"chunk compression {compression!r} is not supported")


def _file_records(path: Path) -> Iterator[Any]:
    """The data section of a finished MCAP file, in file order: Schema, Channel, Metadata and
    Attachment records (mcap's classes), each message as a tuple (channel id, sequence, log time,
    publish time, data), and `_CHUNK_END` after each chunk's. Parsed here with one struct call per
    record, skipping message indexes and the summary: mcap's StreamReader takes several times as
    long per message and makes an object of each."""
    from io import BytesIO

    from mcap.data_stream import ReadDataStream

    def record(cls: Any, content: bytes) -> Any:
        return cls.read(ReadDataStream(BytesIO(content)))

    buf = Path(path).read_bytes()
    if buf[:len(MCAP_MAGIC)] != MCAP_MAGIC:
        raise TrialFileError(f"{path}: not an MCAP file")
    pos, end = len(MCAP_MAGIC), len(buf)
    unpack_head, unpack_msg = _REC_HEAD.unpack_from, _MSG_FIELDS.unpack_from
    while pos + 9 <= end:
        op, length = unpack_head(buf, pos)
        body, pos = pos + 9, pos + 9 + length
        if pos > end:
            raise TrialFileError(f"{path}: record cut at byte {body}")
        if op == _OP_CHUNK:
            _, _, size, _, nlen = _CHUNK_HEAD.unpack_from(buf, body)
            at = body + _CHUNK_HEAD.size
            compression = buf[at:at + nlen].decode()
            (rlen,) = struct.unpack_from("<Q", buf, at + nlen)
            data = _chunk_bytes(compression, buf[at + nlen + 8:at + nlen + 8 + rlen], size)
            cpos, cend = 0, len(data)
            while cpos < cend:
                cop, clen = unpack_head(data, cpos)
                cbody, cpos = cpos + 9, cpos + 9 + clen
                if cop == _OP_MESSAGE:
                    yield (*unpack_msg(data, cbody), data[cbody + 22:cpos])
                elif cop == _OP_SCHEMA:
                    yield record(Schema, data[cbody:cpos])
                elif cop == _OP_CHANNEL:
                    yield record(Channel, data[cbody:cpos])
            yield _CHUNK_END
        elif op == _OP_MESSAGE:  # an unchunked file
            yield (*unpack_msg(buf, body), buf[body + 22:pos])
        elif op == _OP_SCHEMA:
            yield record(Schema, buf[body:pos])
        elif op == _OP_CHANNEL:
            yield record(Channel, buf[body:pos])
        elif op == _OP_METADATA:
            yield record(Metadata, buf[body:pos])
        elif op == _OP_ATTACHMENT:
            yield record(McapAttachment, buf[body:pos])
        elif op == _OP_DATA_END:
            return  # the summary repeats what came before
    raise TrialFileError(f"{path}: no data end record (not a finished file)")


def write_acquisition_times(src: Path | str, dst: Path | str, *, chunk_size: int = 4 * 1024 * 1024,
                            compression: str = "zstd") -> int:
    """Copy the finished trial file `src` to `dst` with every fsd message's acquisition time in it:
    `header.stamp` (stamped classes) and `acq_time_s`, the values `read_trial(dst).arrays(topic)
    ["acq_time"]` gives (computed here from the same file: `fsd_common.timebase` reads only fields,
    log times, channel metadata and clock samples, which the copy keeps); a joint state also gets
    `joints`. Schemas get the fields; everything else (records, order, times, sequence numbers,
    metadata, attachments) is copied as it is. A topic whose acquisition time cannot be computed
    (payloads today's class cannot read) gets its stamp, or its log time. Returns the messages."""
    src, dst = Path(src), Path(dst)
    records = list(_file_records(src))
    known = all_message_types()
    schemas: dict[int, Schema] = {}
    topic_of: dict[int, str] = {}
    cls_of: dict[int, type[Message] | None] = {}
    file_order: dict[str, list[RawMessage]] = {}
    for rec in records:
        if isinstance(rec, Schema):
            schemas.setdefault(rec.id, rec)
        elif isinstance(rec, Channel) and rec.id not in topic_of:
            topic_of[rec.id] = rec.topic
            sch = schemas.get(rec.schema_id)
            cls_of[rec.id] = known.get(sch.name) if sch is not None and sch.encoding == SCHEMA_ENCODING else None
            file_order.setdefault(rec.topic, [])
        elif type(rec) is tuple and rec[0] in topic_of:
            topic = topic_of[rec[0]]
            file_order[topic].append(RawMessage(topic, rec[2], rec[3], rec[4]))
    trial = Trial(src)  # summary, channels, metadata; its messages are the ones read here
    trial._raw = {t: sorted(ms, key=lambda m: m.log_time) for t, ms in file_order.items()}  # Trial._scan's order
    trial._counts = {t: len(ms) for t, ms in file_order.items()}
    trial._loaded = True
    acq: dict[str, list[int]] = {}
    joints: dict[str, list[bytes]] = {}
    names: set[str] = set()
    timed_topics = {topic_of[c] for c, k in cls_of.items() if k is not None}
    for topic in timed_topics:
        msgs = file_order[topic]
        cls = trial.message_class(topic)
        order = sorted(range(len(msgs)), key=lambda j: msgs[j].log_time)
        try:
            ns = trial.acquisition_time(topic).ns.tolist()
        except Exception as exc:
            log.warning("%s: %s: no acquisition time (%s: %s); its stamps are used", src, topic, type(exc).__name__, exc)
            ns = [_stamp_or(m) for m in trial._raw[topic]] if has_time(cls) else [m.log_time for m in trial._raw[topic]]
        out = [0] * len(msgs)
        for k, j in enumerate(order):
            out[j] = int(ns[k])
        acq[topic] = out
        if cls is JointState:
            js = [_joints(_loads(m.data)) for m in msgs]
            names.update(n for j in js for n in j)
            joints[topic] = [msgspec.json.encode(j) for j in js]
    del trial, file_order  # the parsed columns: only the times are needed from here on
    with open(dst, "wb") as f:
        w = Writer(f, chunk_size=chunk_size, compression=_compression(compression))
        w.start(profile=PROFILE, library=LIBRARY)
        add = _fast_adder(w, chunk_size) or w.add_message
        schema_map: dict[int, int] = {}
        chan_map: dict[int, int] = {}
        index: dict[str, int] = {}  # per topic: messages copied so far
        n = 0
        for rec in records:
            if isinstance(rec, Schema):
                if rec.id not in schema_map:
                    data = rec.data
                    scls = known.get(rec.name) if rec.encoding == SCHEMA_ENCODING else None
                    if scls is not None:
                        wire = json.loads(rec.data)
                        if has_time(scls):
                            wire.get("properties", {}).pop(TIME_FIELD, None)
                        data = json.dumps(_file_schema(wire, has_time(scls), acq=True,
                                                       joint_names=names if scls is JointState else None),
                                          separators=(",", ":")).encode()
                    schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, data)
            elif isinstance(rec, Channel):
                if rec.id not in chan_map:
                    chan_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          schema_map.get(rec.schema_id, 0), dict(rec.metadata))
            elif type(rec) is tuple:
                src_cid, sequence, log_time, publish_time, data = rec
                cid = chan_map.get(src_cid)
                if cid is None:
                    continue
                mcls = cls_of.get(src_cid)
                if mcls is not None:
                    topic = topic_of[src_cid]
                    i = index.get(topic, 0)
                    index[topic] = i + 1
                    jt = joints.get(topic)
                    data = _timed_payload(data, mcls, acq[topic][i], jt[i] if jt is not None else None)
                add(cid, log_time, data, publish_time, sequence)
                n += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
            elif isinstance(rec, McapAttachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            elif rec is _CHUNK_END:
                w.flush()  # the source's chunks (about a second each: TrialWriter.flush_interval_s)
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    return n


def _times_into(src: Path, dest: Path, **kw: Any) -> bool:
    """`write_acquisition_times(src, dest)` through a temporary file; False (logged, `dest` untouched)
    when it fails: the file without the times is still whole, and the caller keeps that one."""
    tmp = dest.with_name(dest.name + ".times")
    try:
        write_acquisition_times(src, tmp, **kw)
        os.replace(tmp, dest)
        return True
    except Exception as exc:
        log.warning("%s: acquisition times not written into the file (%s: %s); header.stamp stays the stamp",
                    dest, type(exc).__name__, exc)
        with contextlib.suppress(OSError):
            tmp.unlink()
        return False


# The recorder's finished files get their acquisition times from a child process: the rewrite
# takes ~40 us and ~1.5 kB of memory per message (a 10-minute trial: ~20 s and ~600 MB), which in
# the recorder would hold up its next start and stay in its resident set. The file is whole and
# readable meanwhile (header.stamp = the stamp until the child replaces it, atomically); a child
# killed midway leaves that file and a `<name>.times` to delete.
_BACKGROUND: list[Any] = []  # subprocess.Popen of the running rewrites


def times_in_background(path: Path | str, *, chunk_size: int = 4 * 1024 * 1024, compression: str = "zstd") -> None:
    """Start `python -m fsd_common.trialfile acq-times PATH` (at a lower priority) and return."""
    import subprocess
    import sys

    _reap()
    cmd = [sys.executable, "-m", "fsd_common.trialfile", "acq-times", str(path), "--chunk-size", str(chunk_size),
           "--compression", compression]
    try:
        # its own session: a session stop signals the recorder's process group, and the rewrite
        # should finish its few seconds rather than leave the file without its times
        _BACKGROUND.append(subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                            start_new_session=True))
    except OSError as exc:  # the file stays as recorded: whole, header.stamp = the stamp
        log.warning("%s: acquisition times not written (could not start the rewrite: %s)", path, exc)


def wait_for_times(timeout_s: float = 120.0) -> bool:
    """Wait for the background rewrites this process started; False when one is still running."""
    deadline = time.monotonic() + timeout_s
    for proc in list(_BACKGROUND):
        try:
            proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        except Exception:
            return False
    _reap()
    return True


def _reap() -> None:
    _BACKGROUND[:] = [p for p in _BACKGROUND if p.poll() is None]


@atexit.register
def _detach() -> None:
    """At exit, leave the running rewrites to finish on their own (their own session): marked so
    that Popen's destructor does not warn about a child it was never meant to wait for."""
    for proc in _BACKGROUND:
        if proc.poll() is None:
            proc.returncode = 0


def _times_main(argv: list[str]) -> int:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m fsd_common.trialfile")
    sub = ap.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("acq-times", help="write the acquisition times into a finished trial file, in place")
    a.add_argument("path", type=Path)
    a.add_argument("--chunk-size", type=int, default=4 * 1024 * 1024)
    a.add_argument("--compression", default="zstd")
    args = ap.parse_args(argv)
    with contextlib.suppress(OSError):
        os.nice(5)  # below the services that record
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    return 0 if _times_into(args.path, args.path, chunk_size=args.chunk_size, compression=args.compression) else 1


def _stamp_or(m: RawMessage) -> int:
    """A message's integer `stamp`, else its log time."""
    try:
        stamp = json.loads(m.data).get("stamp")
    except (ValueError, AttributeError):
        return m.log_time
    return stamp if type(stamp) is int else m.log_time


# --- recovery -------------------------------------------------------------------------------------


@dataclass
class Recovery:
    """What `recover_part` salvaged from a `.part` file."""

    path: Path
    messages: int
    chunks_ok: bool  # False when the tail was cut (the usual case after a crash)
    error: str
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]
    first_log: dict[str, int]
    last_log: dict[str, int]


def iter_records(path: Path | str) -> Iterator[Any]:
    """Every complete record of an MCAP file, in file order, stopping silently at a cut tail."""
    yield from _iter_with_error(path, [])


def _iter_with_error(path: Path | str, errors: list[str]) -> Iterator[Any]:
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False, record_size_limit=1 << 31)
        it = reader.records
        while True:
            try:
                rec = next(it)
            except StopIteration:
                return
            except Exception as exc:  # a cut tail shows up as several different errors
                errors.append(f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__)
                return
            yield rec


def recover_part(part: Path | str, out: Path | str | None = None, *,
                 extra_metadata: dict[str, dict[str, str]] | Callable[[Recovery], dict[str, dict[str, str]]]
                 | None = None, acq_times: bool = True) -> Recovery:
    """Copy every complete record of a crashed `.part` file into a valid MCAP file.

    The output (default: the final name) gets the schemas, channels, messages, metadata and
    attachments that were complete on disk, then the `extra_metadata` records (e.g. `recovery`;
    a callable gets the `Recovery` so far and returns them), with the acquisition times written in
    as by `TrialWriter.finish` (`acq_times`).
    The `.part` file is removed once the new file is safely written.
    """
    part = Path(part)
    dest = Path(out) if out is not None else final_path(part)
    if dest.exists():
        raise FileExistsError(f"{dest} exists; not overwriting it with a recovery of {part}")
    tmp = dest.with_name(dest.name + ".recovering")
    errors: list[str] = []
    counts: dict[str, int] = {}
    first: dict[str, int] = {}
    last: dict[str, int] = {}
    meta: dict[str, dict[str, str]] = {}
    n = 0
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile=PROFILE, library=LIBRARY)
        schema_map: dict[int, int] = {}
        chan_map: dict[int, int] = {}
        chan_topic: dict[int, str] = {}
        for rec in _iter_with_error(part, errors):
            if isinstance(rec, Schema):
                if rec.id not in schema_map:
                    schema_map[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel):
                if rec.id not in chan_map:
                    chan_map[rec.id] = w.register_channel(rec.topic, rec.message_encoding,
                                                          schema_map.get(rec.schema_id, 0), dict(rec.metadata))
                    chan_topic[rec.id] = rec.topic
            elif isinstance(rec, McapMessage):
                cid = chan_map.get(rec.channel_id)
                if cid is None:
                    continue
                w.add_message(cid, rec.log_time, rec.data, rec.publish_time, rec.sequence)
                topic = chan_topic[rec.channel_id]
                counts[topic] = counts.get(topic, 0) + 1
                first.setdefault(topic, rec.log_time)
                last[topic] = rec.log_time
                n += 1
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, dict(rec.metadata))
                meta[rec.name] = dict(rec.metadata)
            elif isinstance(rec, McapAttachment):
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
        so_far = Recovery(dest, n, not errors, errors[0] if errors else "", meta, counts, first, last)
        extra = extra_metadata(so_far) if callable(extra_metadata) else (extra_metadata or {})
        for name, data in extra.items():
            w.add_metadata(name, {str(k): str(v) for k, v in data.items()})
            meta[name] = {str(k): str(v) for k, v in data.items()}
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    if acq_times and _times_into(tmp, dest):
        tmp.unlink()
    else:
        os.replace(tmp, dest)
    fsync_dir(dest.parent)
    part.unlink()
    return Recovery(dest, n, not errors, errors[0] if errors else "", meta, counts, first, last)


# --- reading --------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One stored message: topic, times and the json payload (decode with `Trial.decode`)."""

    topic: str
    log_time: int
    publish_time: int
    data: bytes


class Trial:
    """A trial file read back. Messages are read once, on first use, and kept per topic."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.metadata: dict[str, dict[str, str]] = {}
        self.attachments: dict[str, bytes] = {}
        self.attachment_types: dict[str, str] = {}
        self.schema_names: dict[str, str] = {}  # topic -> schema name
        self.schemas: dict[str, dict[str, Any]] = {}  # schema name -> JSON schema
        self.channel_metadata: dict[str, dict[str, str]] = {}
        self.complete = True  # False for a .part file read up to its cut tail
        self.error = ""
        self._raw: dict[str, list[RawMessage]] = {}
        self._topic_list: dict[str, None] = {}
        self._counts: dict[str, int] = {}
        self._loaded = False
        self._loaded_once = False
        self._parsed: dict[str, dict[str, np.ndarray]] = {}
        self._acq: dict[str, AcquisitionTime] = {}
        # per topic: its class's bytes fields and file-only fields (wire_fields)
        self._bytes_of: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {}
        self._load()

    def _load(self) -> None:
        """Schemas, channels, metadata and attachments now (from the summary of a finished file);
        messages on first use. A file without a summary (a .part) is scanned once, up to its cut."""
        from mcap.reader import make_reader

        summary = None
        try:
            with open(self.path, "rb") as f:
                reader = make_reader(f)
                summary = reader.get_summary()
                if summary is not None and summary.statistics is not None:
                    meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
                    atts = [(a.name, a.media_type, bytes(a.data)) for a in reader.iter_attachments()]
                else:
                    summary = None
        except Exception:
            summary = None
        if summary is None:
            self._scan(messages=True)
            return
        self.metadata = meta
        for name, media_type, data in atts:
            self.attachments[name] = data
            self.attachment_types[name] = media_type
        for ch in summary.channels.values():
            self._channel(ch, summary.schemas.get(ch.schema_id))
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        self._counts = {ch.topic: counts.get(cid, 0) for cid, ch in summary.channels.items()}
        self._raw = {}
        self._loaded = False

    def _channel(self, ch: Channel, s: Schema | None) -> None:
        self._topic_list.setdefault(ch.topic, None)
        if s is not None:
            self.schema_names[ch.topic] = s.name
            try:
                self.schemas[s.name] = json.loads(s.data)
            except ValueError:
                self.schemas[s.name] = {}
        self.channel_metadata[ch.topic] = dict(ch.metadata)

    def _scan(self, messages: bool) -> None:
        errors: list[str] = []
        schema_by_id: dict[int, Schema] = {}
        topic_by_channel: dict[int, str] = {}
        raw: dict[str, list[RawMessage]] = {t: [] for t in self._topic_list}
        for rec in _iter_with_error(self.path, errors):
            if isinstance(rec, McapMessage):
                topic = topic_by_channel.get(rec.channel_id)
                if topic is not None:
                    raw[topic].append(RawMessage(topic, rec.log_time, rec.publish_time, rec.data))
            elif isinstance(rec, Schema):
                schema_by_id[rec.id] = rec
            elif isinstance(rec, Channel):
                if rec.id in topic_by_channel:
                    continue
                topic_by_channel[rec.id] = rec.topic
                raw.setdefault(rec.topic, [])
                if not self._loaded_once:
                    self._channel(rec, schema_by_id.get(rec.schema_id))
            elif not self._loaded_once and isinstance(rec, Metadata):
                self.metadata[rec.name] = dict(rec.metadata)
            elif not self._loaded_once and isinstance(rec, McapAttachment):
                self.attachments[rec.name] = bytes(rec.data)
                self.attachment_types[rec.name] = rec.media_type
        self._loaded_once = True
        if errors:
            self.complete = False
            self.error = errors[0]
        for msgs in raw.values():
            msgs.sort(key=lambda m: m.log_time)
        self._raw = raw
        self._counts = {t: len(m) for t, m in raw.items()}
        self._loaded = True

    def _messages_by_topic(self) -> dict[str, list[RawMessage]]:
        if not self._loaded:
            self._scan(messages=True)
        return self._raw

    # --- what is inside -------------------------------------------------------------------------

    @property
    def topics(self) -> list[str]:
        return sorted(self._topic_list)

    @property
    def fsd_topics(self) -> list[str]:
        """The topics whose schema is an fsd message class (not e.g. the foxglove.Log copy of events)."""
        known = all_message_types()
        return [t for t in self.topics if self.schema_names.get(t) in known]

    @property
    def counts(self) -> dict[str, int]:
        """Messages per topic (from the summary: no message is read for this)."""
        return {t: self._counts.get(t, 0) for t in self.topics}

    @property
    def label(self) -> str:
        return self.metadata.get("trial", {}).get("label", "")

    @property
    def trial_id(self) -> str:
        return self.metadata.get("trial", {}).get("trial", "")

    def message_class(self, topic: str) -> type[Message]:
        name = self.schema_names.get(topic)
        if name is None:
            raise KeyError(f"{self.path}: no topic {topic!r} (topics: {', '.join(self.topics)})")
        cls = all_message_types().get(name)
        if cls is None:
            raise TrialFileError(f"{self.path}: {topic} holds {name}, which this fsd does not know")
        return cls

    def raw(self, topic: str | None = None) -> list[RawMessage]:
        """Stored messages of one topic (or all, merged by log_time)."""
        raw = self._messages_by_topic()
        if topic is None:
            out = [m for msgs in raw.values() for m in msgs]
            out.sort(key=lambda m: m.log_time)
            return out
        if topic not in raw:
            raise KeyError(f"{self.path}: no topic {topic!r} (topics: {', '.join(self.topics)})")
        return raw[topic]

    def decode(self, m: RawMessage) -> Message:
        cls = self.message_class(m.topic)
        return cls.from_dict(self.wire_fields(m))

    def wire_fields(self, m: RawMessage) -> dict[str, Any]:
        """A message's fields as its sender put them on the wire (the JSON without the file-only
        `header`, `acq_time_s` and `joints`, bytes fields from base64), in their order, not checked
        against today's class."""
        fields = self._bytes_of.get(m.topic)
        if fields is None:  # once per topic: the class lookup costs ~11 us, a message ~2
            cls = self.message_class(m.topic)
            fields = self._bytes_of[m.topic] = (_bytes_fields(cls), tuple(_file_only(cls)))
        conv, file_only = fields
        d = json.loads(m.data)
        for name in file_only:
            d.pop(name, None)
        for name in conv:
            if isinstance(d.get(name), str):
                d[name] = base64.b64decode(d[name])
        return d

    def messages(self, topic: str) -> list[Message]:
        """The messages of `topic` as their dataclasses, in log_time order."""
        cls = self.message_class(topic)
        return [cls.from_dict(self.wire_fields(m)) for m in self.raw(topic)]

    def log_times(self, topic: str) -> np.ndarray:
        return np.fromiter((m.log_time for m in self.raw(topic)), dtype=np.int64)

    def _columns(self, topic: str) -> dict[str, np.ndarray]:
        """The field and time columns of `topic`, parsed once (numpy arrays, not the parsed rows:
        a long 7 kHz trial's rows would not fit in memory twice)."""
        cols = self._parsed.get(topic)
        if cols is None:
            cls = self.message_class(topic)
            msgs = self.raw(topic)
            kinds = _field_kinds(cls)
            names = tuple(kinds)
            values = list(zip(*_rows([m.data for m in msgs], names), strict=True)) if msgs else [()] * len(names)
            cols = {name: _column(list(v), kinds[name]) for name, v in zip(names, values, strict=True)}
            del values
            cols["log_time"] = np.fromiter((m.log_time for m in msgs), dtype=np.int64, count=len(msgs))
            cols["publish_time"] = np.fromiter((m.publish_time for m in msgs), dtype=np.int64, count=len(msgs))
            self._parsed[topic] = cols
        return cols

    def arrays(self, topic: str, *, times: bool = True) -> dict[str, np.ndarray]:
        """Column arrays of `topic`: one per field (int -> int64, float -> float64, bool -> bool,
        fixed tuples -> (N, k) float64, equal-length lists -> (N, k), str -> object), plus
        `log_time` and `publish_time` (int64, recorder receive time and the sender's Zenoh time) and,
        with `times`, `acq_time` (int64 ns, the acquisition time on the recorder's clock:
        `fsd_common.timebase`) and `t` (float64 s since the trial's start). The arrays are the
        caller's own (copies)."""
        out = {k: v.copy() for k, v in self._columns(topic).items()}
        if times:
            acq = self.acquisition_time(topic)
            out["acq_time"] = acq.ns.copy()
            out["t"] = (acq.ns - self.start_ns).astype(np.float64) * 1e-9
        return out

    def acquisition_time(self, topic: str) -> AcquisitionTime:
        """The acquisition times of `topic` (`fsd_common.timebase.acquisition_times`), computed once."""
        acq = self._acq.get(topic)
        if acq is None:
            acq = self._acq[topic] = acquisition_times(self, topic)
        return acq

    @functools.cached_property
    def offsets(self) -> dict[str, ClockOffset]:
        """Per `service/name`: its clock's offset to the recorder's (`fsd_common.timebase.clock_offsets`)."""
        return clock_offsets(self)

    @functools.cached_property
    def hosts(self) -> dict[str, str]:
        """Per `service/name`: the host that answered its clock queries."""
        return clock_hosts(self)

    @property
    def start_ns(self) -> int:
        """The trial's start on the recorder's clock (the `fsd trial start` command; for a file with
        no trial metadata, its first message's log time): where `t` = 0."""
        start = trial_start_ns(self)
        if start:
            return start
        firsts = [m[0].log_time for m in self._messages_by_topic().values() if m]
        return min(firsts) if firsts else 0

    def events(self) -> list[Message]:
        """The trial events (/trial/event) of the file."""
        return self.messages("/trial/event") if "/trial/event" in self._topic_list else []

    def __repr__(self) -> str:
        return f"Trial({str(self.path)!r}, label={self.label!r}, topics={self.topics})"


MCAP_MAGIC = b"\x89MCAP0\r\n"


def check_mcap(path: Path | str) -> Path:
    """`path` if it is an MCAP file (by its magic bytes), else TrialFileError saying what it is."""
    p = Path(path)
    if not p.exists():
        raise TrialFileError(f"{p}: no such file")
    if p.is_dir():
        raise TrialFileError(f"{p}: a directory, not an MCAP trial file")
    try:
        with open(p, "rb") as f:
            head = f.read(len(MCAP_MAGIC))
    except OSError as exc:
        raise TrialFileError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if head != MCAP_MAGIC:
        what = "empty" if not head else f"starts with {head[:8]!r}"
        raise TrialFileError(f"{p}: not an MCAP file ({what}; MCAP files start with {MCAP_MAGIC!r})")
    return p


def read_trial(path: Path | str) -> Trial:
    """Read a trial file (a `.part` file too: up to its last complete chunk, `complete=False`).
    Anything that is not an MCAP file is refused (TrialFileError, one line saying why)."""
    return Trial(check_mcap(path))


def resolve_trial(ref: str | Path, cfg_or_data_dir: Any = None) -> Path:
    """A trial file path from a path or a catalog id (`<session>-<YYYYMMDD>-<label>-<NNN>`, a
    catalog row number, or a unique suffix such as `egg-point-001`).

    `cfg_or_data_dir` is a SessionConfig, a data_dir path, or None (then only paths work).
    """
    p = Path(ref)
    if p.exists():
        return p
    if cfg_or_data_dir is None:
        raise TrialFileError(f"{ref}: no such file (and no catalog given to look it up)")
    data_dir = Path(getattr(cfg_or_data_dir, "data_dir", cfg_or_data_dir))
    with CatalogDB(data_dir) as cat:
        row = cat.find(str(ref))
    if row is None:
        raise TrialFileError(f"{ref}: neither a file nor a trial in the catalog at {data_dir}")
    path = Path(row["path"])
    if not path.is_absolute():
        path = data_dir / path
    if not path.exists():
        raise TrialFileError(f"trial {row['id']}: its file {path} is missing (fsd trials reindex?)")
    return path


# --- column helpers -------------------------------------------------------------------------------


def _field_kinds(cls: type[Message]) -> dict[str, str]:
    props = schema_for(cls)["properties"]
    kinds: dict[str, str] = {}
    for name, s in props.items():
        t = s.get("type")
        if t == "array":
            it = s.get("items", {}).get("type")
            fixed = s.get("minItems") is not None and s.get("minItems") == s.get("maxItems")
            kinds[name] = f"{'tuple' if fixed else 'list'}:{it}"
        elif t == "string" and s.get("contentEncoding") == "base64":
            kinds[name] = "bytes"
        else:
            kinds[name] = str(t)
    return kinds


def _bytes_fields(cls: type[Message]) -> tuple[str, ...]:
    """A class's bytes fields (from its type hints: ~1 ms, so callers look it up once per topic)."""
    return tuple(n for n, k in _field_kinds(cls).items() if k == "bytes")


_DTYPES = {"integer": np.int64, "number": np.float64, "boolean": np.bool_}


def _column(values: list[Any], kind: str) -> np.ndarray:
    if kind in _DTYPES:
        return np.asarray(values, dtype=_DTYPES[kind]) if values else np.zeros(0, dtype=_DTYPES[kind])
    if kind.startswith(("tuple:", "list:")):
        item = kind.split(":", 1)[1]
        dt = _DTYPES.get(item, object)
        if not values:
            return np.zeros((0, 0), dtype=dt)
        lengths = {len(v) for v in values}
        if len(lengths) == 1:
            return np.asarray(values, dtype=dt).reshape(len(values), lengths.pop())
        arr = np.empty(len(values), dtype=object)
        for i, v in enumerate(values):
            arr[i] = np.asarray(v, dtype=dt)
        return arr
    arr = np.empty(len(values), dtype=object)
    for i, v in enumerate(values):
        arr[i] = v
    return arr


def trial_summary(path: Path | str) -> tuple[dict[str, dict[str, str]], dict[str, int]]:
    """Metadata records and per-topic message counts of a finished file, without reading messages."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        reader = make_reader(f)
        try:
            summary = reader.get_summary()
            meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        except Exception:
            summary = None
    if summary is None or summary.statistics is None:
        t = read_trial(path)
        return t.metadata, t.counts
    topics = {cid: ch.topic for cid, ch in summary.channels.items()}
    counts = {topics[cid]: n for cid, n in summary.statistics.channel_message_counts.items() if cid in topics}
    for topic in topics.values():
        counts.setdefault(topic, 0)
    return meta, dict(sorted(counts.items()))


if __name__ == "__main__":
    import sys

    raise SystemExit(_times_main(sys.argv[1:]))
