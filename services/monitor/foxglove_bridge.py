"""`fsd foxglove`: the live session in the Foxglove app, exactly as trial files show it afterwards.

Topics are the Zenoh keys without `fsd/<session>` (`/drill/measured_cf`, `/tip/measured_cf`, ...),
messages are json exactly as in trial files (`encode_json`: the fields plus the file-only
`header.stamp`), schemas `file_schema_for(cls)` named `cls.SCHEMA_NAME`: the encoding, schemas and
names the recorder writes, so a Foxglove layout made for trial files (deploy/foxglove/) works live
and back, "header stamp" plots included. Live, `header.stamp` is the sender's stamp (the acquisition
time of a finished file needs the whole trial: docs/recorder.md). `/trial/log` is advertised from the
start and carries every live trial event (start, mark, stop, ...) as `foxglove.Log`, made by the
recorder's own `foxglove_log`, as in trial files, so the layout's Log panel works live too.

It speaks what foxglove-sdk speaks: the WebSocket subprotocol `foxglove.sdk.v1` only (foxglove-sdk
0.30); a client that offers only the older `foxglove.websocket.v1` (older Foxglove Studio and
Lichtblick releases) gets HTTP 400 at the handshake.

The bridge is a Zenoh client that only subscribes (router role `monitor`). Samples go into a zenoh
RingChannel; one worker thread decodes and logs them, so a slow Foxglove client or a 7 kHz stream
never blocks Zenoh (under overload the *live view* drops the oldest samples; recording is not
affected). A message type is found from its msgpack field names, so service-specific messages
(compensator/status, recorder/status, ...) appear without this file knowing them. A channel is
encoded only while a Foxglove client subscribes to it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from typing import Any

import msgpack
import zenoh

from fsd_common.errors import CodecError, FsdError
from fsd_common.messages import Message, TrialEvent, all_message_types
from fsd_common.trialfile import encode_json, file_schema_for
from services.monitor.core import sender_time
from services.recorder.conventions import LOG_SCHEMA, LOG_SCHEMA_NAME, LOG_TOPIC, foxglove_log

log = logging.getLogger(__name__)


class TypeIndex:
    """Message classes by their field names (the msgpack map keys of a payload)."""

    def __init__(self) -> None:
        self._by_fields: dict[frozenset[str], type[Message]] = {}
        for cls in all_message_types().values():
            self._by_fields.setdefault(frozenset(name for name, _ in cls._fields), cls)

    def find(self, raw: dict[str, Any]) -> type[Message] | None:
        return self._by_fields.get(frozenset(raw))


class FoxgloveBridge:
    """Zenoh session -> Foxglove WebSocket server (see the module docstring)."""

    def __init__(self, session: zenoh.Session, keys: Any, *, host: str, port: int, max_rate: float = 0.0,
                 ring: int = 16384) -> None:
        import foxglove

        self._fg = foxglove
        self.keys = keys
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=f"fsd {keys.session}", host=host, port=port, context=self.ctx)
        except Exception as exc:  # the SDK raises its own error type for a port in use
            raise FsdError(f"foxglove: cannot listen on {host}:{port}: {exc}") from None
        self.port = self.server.port
        self.types = TypeIndex()
        self.channels: dict[str, Any] = {}
        self._key_type: dict[str, type[Message] | None] = {}
        self.min_gap_ns = int(1e9 / max_rate) if max_rate > 0 else 0
        self._last_ns: dict[str, int] = {}
        self.counts = {"received": 0, "logged": 0, "undecodable": 0, "unknown_type": 0, "throttled": 0}
        self._event_topic = keys.topic(keys.trial_event)
        # the trial events as foxglove.Log, advertised before any event, as trial files have it
        self.log_channel = foxglove.Channel(LOG_TOPIC, message_encoding="json", context=self.ctx, schema=foxglove.Schema(
            name=LOG_SCHEMA_NAME, encoding="jsonschema", data=json.dumps(LOG_SCHEMA).encode()))
        self._sub = session.declare_subscriber(keys.all, zenoh.handlers.RingChannel(ring))

    def _channel(self, topic: str, cls: type[Message]) -> Any:
        ch = self.channels.get(topic)
        if ch is None:
            schema = self._fg.Schema(name=cls.SCHEMA_NAME, encoding="jsonschema",
                                     data=json.dumps(file_schema_for(cls)).encode())
            ch = self.channels[topic] = self._fg.Channel(topic, schema=schema, message_encoding="json",
                                                         context=self.ctx)
            log.info("foxglove: advertising %s (%s)", topic, cls.SCHEMA_NAME)
        return ch

    def handle(self, sample: zenoh.Sample) -> None:
        self.counts["received"] += 1
        key = str(sample.key_expr)
        try:
            raw = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
        except Exception:
            self.counts["undecodable"] += 1
            return
        if isinstance(raw, list) and raw:  # a batch (a bridge in RDT buffered mode): its messages in order
            for item in raw:
                self._log(key, item)
            return
        self._log(key, raw)

    def _log(self, key: str, raw: Any) -> None:
        if not isinstance(raw, dict):
            self.counts["undecodable"] += 1
            return
        cls = self._key_type.get(key)
        if cls is None:
            cls = self.types.find(raw)
            if cls is None:
                self.counts["unknown_type"] += 1
                return
            self._key_type[key] = cls
        topic = self.keys.topic(key)
        ch = self._channel(topic, cls)
        if cls is TrialEvent and topic == self._event_topic:
            self._log_event(raw)
        if not ch.has_sinks():
            return
        # throttle on this host's clock: on the sender's stamp, one stamp far ahead held the topic back
        # until the sender's clock caught up (for ever, for 2**63 - 1)
        rx = time.monotonic_ns()
        if self.min_gap_ns and rx - self._last_ns.get(topic, -self.min_gap_ns) < self.min_gap_ns:
            self.counts["throttled"] += 1
            return
        try:
            msg = cls.from_dict(raw)
        except CodecError:
            self.counts["undecodable"] += 1
            return
        if self.min_gap_ns:
            self._last_ns[topic] = rx
        now = time.time_ns()
        # plotted at the sender's stamp, unless that clock is far off this host's (then at receipt)
        stamp = sender_time(raw.get("stamp"), now)
        log_time = now if stamp is None else stamp
        ch.log(encode_json(msg), log_time=log_time)
        self.counts["logged"] += 1

    def _log_event(self, raw: dict[str, Any]) -> None:
        """A trial event on `/trial/log` (never thinned: events are few and each one counts)."""
        if not self.log_channel.has_sinks():
            return
        try:
            ev = TrialEvent.from_dict(raw)
            payload = json.dumps(foxglove_log(ev), allow_nan=False).encode()
        except (CodecError, ValueError, TypeError):
            self.counts["undecodable"] += 1
            return
        now = time.time_ns()
        stamp = sender_time(ev.stamp, now)
        self.log_channel.log(payload, log_time=now if stamp is None else stamp)
        self.counts["logged"] += 1

    def run(self, stop: threading.Event) -> None:
        """Drain the ring until `stop`; never blocks Zenoh."""
        while not stop.is_set():
            got = False
            while True:
                try:
                    s = self._sub.try_recv()
                except Exception:
                    return
                if s is None:
                    break
                got = True
                try:
                    self.handle(s)
                except Exception as exc:  # a bad sample never stops the bridge
                    self.counts["undecodable"] += 1
                    log.debug("foxglove: %s", exc)
            if not got:
                stop.wait(0.005)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._sub.undeclare()
        self.server.stop()


def serve_foxglove(target: Any, *, host: str, port: int, max_rate: float, stop: threading.Event,
                   ready: threading.Event | None = None) -> None:
    with target.open() as session:
        bridge = FoxgloveBridge(session, target.keys, host=host, port=port, max_rate=max_rate)
        try:
            log.info("foxglove bridge of session %r on ws://%s:%d (open it in Foxglove: "
                     "Open connection -> Foxglove WebSocket)", target.keys.session, host, bridge.port)
            if ready is not None:
                ready.set()
            bridge.run(stop)
        finally:
            bridge.close()
