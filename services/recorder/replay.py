"""`fsd replay`: publish a recorded trial back onto Zenoh with its original timing (scaled by a rate).

Each message goes out on `fsd/<session><topic>` as the same msgpack payload a live service sends,
at `t0 + (acq_time - first_acq_time) / rate` (the acquisition times of `fsd_common.timebase`: the
timing the sensors had, not the jitter of the recording host's receive path), through advanced publishers like the live bridges'
(so a recovering recorder loses nothing), with the attachment `fsd-replay` so the recorder skips
it (or records it when asked: `fsd trial start --include-replay`, `recorder.record_replayed`).
The recorder's own topics (/trial/event, /recorder/...) are not replayed unless named in --topics.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import msgpack

from fsd_common.config import SessionConfig
from fsd_common.errors import ConfigError, FsdError
from fsd_common.keys import Keys, Topics
from fsd_common.service import ServiceRuntime
from fsd_common.trialfile import Trial
from fsd_common.zsession import open_session

log = logging.getLogger(__name__)

REPLAY_MARK = b"fsd-replay"
SKIP_BY_DEFAULT = (Topics.TRIAL_EVENT, Topics.RECORDER)


@dataclass
class ReplayStats:
    published: int
    loops: int
    duration_s: float
    late_max_s: float


def default_topics(trial: Trial) -> list[str]:
    return [t for t in trial.fsd_topics if not any(t == s or t.startswith(s) for s in SKIP_BY_DEFAULT)
            and not t.startswith(Topics.HEALTH)]


def replay(trial: Trial, cfg: SessionConfig, *, session: str | None = None, rate: float = 1.0,
           loop: bool = False, topics: Iterable[str] | None = None, stop: threading.Event | None = None,
           runtime: ServiceRuntime | None = None, linger_s: float = 0.5) -> ReplayStats:
    """Publish `trial` into `session` (default: the config's); blocks until done (or stop is set)."""
    if not 0 < rate < math.inf:
        raise ConfigError("<command line>", "--rate", f"must be a finite number > 0, got {rate}")
    try:
        keys = Keys(session or cfg.session)
    except ValueError as exc:
        raise ConfigError("<command line>", "--session", str(exc)) from None
    stop = stop or threading.Event()
    chosen = list(topics) if topics else default_topics(trial)
    missing = [t for t in chosen if t not in trial.topics]
    if missing:
        raise FsdError(f"not in the trial: {', '.join(missing)} (it has {', '.join(trial.topics)})")
    # only the times are read before the first message goes out; each message is turned back into
    # its wire payload just before it is sent (a 23 s trial took 8 s to convert up front, deaf to a stop)
    t_load = time.monotonic()
    index: list[tuple[int, int, str, Any]] = []
    for topic in chosen:
        if stop.is_set():
            return ReplayStats(0, 0, 0.0, 0.0)
        acq = trial.acquisition_time(topic).ns
        for m, at in zip(trial.raw(topic), acq.tolist(), strict=True):
            index.append((at, len(index), topic, m))
    index.sort(key=lambda x: (x[0], x[1]))
    if not index:
        raise FsdError(f"{trial.path}: nothing to replay")
    log.info("replaying %d messages of %d topics (loaded in %.2f s)", len(index), len(chosen),
             time.monotonic() - t_load)
    first, last = index[0][0], index[-1][0]
    span = max(1, last - first)
    rates: dict[str, float] = {}
    for topic in chosen:
        n = len(trial.raw(topic))
        rates[topic] = max(1.0, n / (span / 1e9) * rate)

    def go(rt: ServiceRuntime) -> ReplayStats:
        pubs: dict[str, Any] = {t: rt.publisher(f"{keys.prefix}{t}", rate_hz=rates[t]) for t in chosen}
        published = 0
        loops = 0
        late_max = 0.0
        t_start = time.monotonic()
        payloads: list[bytes | None] = [None] * len(index)  # converted once, kept for --loop
        while not stop.is_set():
            t0 = time.monotonic()
            for i, (acq_time, _, topic, m) in enumerate(index):
                due = t0 + (acq_time - first) / 1e9 / rate
                delay = due - time.monotonic()
                if delay > 0.0005:
                    if stop.wait(delay):
                        break
                else:
                    late_max = max(late_max, -delay)
                if stop.is_set():  # a stop while late (every message due at once) ends it too
                    break
                payload = payloads[i]
                if payload is None:
                    payload = wire_payload(trial, m)
                    if loop:
                        payloads[i] = payload
                pubs[topic].put(payload, attachment=REPLAY_MARK)
                published += 1
            loops += 1
            if not loop:
                break
        duration = time.monotonic() - t_start
        stop.wait(linger_s)  # let subscribers recover the tail from the publishers' caches
        return ReplayStats(published, loops, duration, late_max)

    if runtime is not None:
        return go(runtime)
    rcfg = cfg if session is None else _with_session(cfg, session)
    # a command, not a service: no router is an error after a few seconds, not an endless wait
    with open_session(rcfg, timeout_s=5.0) as zs, ServiceRuntime(rcfg, "replay", "replay", stop, session=zs) as rt:
        return go(rt)


def wire_payload(trial: Trial, m: Any) -> bytes:
    """A recorded message as the msgpack payload its sender put: its JSON fields in their order
    (what `Message.encode` packs), without the file-only header, bytes fields from base64. Not
    through today's message class: a file recorded by an older fsd (a status with fewer fields)
    replays as it was recorded."""
    return msgpack.packb(trial.wire_fields(m), use_bin_type=True)


def _with_session(cfg: SessionConfig, session: str) -> SessionConfig:
    from dataclasses import replace

    return replace(cfg, session=session)
