"""Recorder messages: its status (recorder/status) and the raw clock-offset samples it records."""

from __future__ import annotations

from fsd_common.messages import Message, doc, message


@message("fsd.RecorderStatus")
class RecorderStatus(Message):
    """The recorder's state on recorder/status, periodically and on every change."""

    stamp: int = doc("ns since the Unix epoch")
    state: str = doc("idle | recording | stopping")
    trial: str = doc("running trial id, or the last one when idle")
    label: str = doc("label of that trial")
    path: str = doc("its final file path")
    elapsed_s: float = doc("seconds since the start command (0 when idle)")
    messages: int = doc("messages written into the running trial")
    queue: int = doc("samples waiting between the Zenoh receive path and the writer")
    overflow: int = doc("samples dropped because that queue was full (since the recorder started)")
    malformed: int = doc("payloads that did not decode (since the recorder started)")
    free_mb: float = doc("free space where trials are written, MB")
    last_status: str = doc("status of the last finished trial: complete | stopped-disk | incomplete")
    last_error: str = doc("the most recent problem, or empty")


@message("fsd.ClockSample")
class ClockSample(Message):
    """One NTP-style exchange with a service's clock queryable, on /recorder/clock in trial files.

    offset = ((t1 - t0) + (t2 - t3)) / 2 is the remote clock minus the recorder's; rtt = (t3 - t0) -
    (t2 - t1). `best` marks the minimum-RTT exchange of each round (the one to use)."""

    stamp: int = doc("recorder time of the exchange (t0), ns")
    host: str = doc("host that answered")
    service: str = doc("service kind")
    name: str = doc("service instance")
    t0: int = doc("recorder realtime when the query left, ns")
    t1: int = doc("remote realtime when the query arrived, ns")
    t2: int = doc("remote realtime when the reply left, ns")
    t3: int = doc("recorder realtime when the reply arrived, ns")
    offset_ns: int = doc("remote minus recorder clock, ns")
    rtt_ns: int = doc("round-trip time without the remote's processing, ns")
    best: bool = doc("the minimum-RTT exchange of its round")
