"""The `recorder` section of a session config (docs/recorder.md)."""

from __future__ import annotations

from typing import Any

from fsd_common.config import Field, Section, in_range, non_negative, positive


def _required_streams(v: dict[str, Any]) -> str | None:
    for label, streams in v.items():
        if not isinstance(streams, list) or not all(isinstance(s, str) and s for s in streams):
            return f"required.{label}: expected a list of stream names (e.g. [drill, wrist, robot])"
    return None


def _str_list(v: list[Any]) -> str | None:
    return None if all(isinstance(x, str) and x for x in v) else "expected a list of strings"


SECTION = Section(
    {
        "pretrigger_s": Field(float, default=2.0, check=in_range(0, 60),
                              doc="seconds of every stream kept from before the start command"),
        "postroll_s": Field(float, default=0.5, check=in_range(0, 30),
                            doc="seconds still recorded after the stop command"),
        "flush_s": Field(float, default=1.0, check=in_range(0.05, 10),
                         doc="end a chunk this often: the most a kill -9 can lose"),
        "fsync": Field(bool, default=False, doc="fsync on every flush (power-loss safety, slower)"),
        "chunk_mb": Field(float, default=4.0, check=positive, doc="largest chunk before it is ended early"),
        "reserve_mb": Field(float, default=500.0, check=non_negative,
                            doc="free-space reserve: refuse a start below it, stop a running trial at it"),
        "queue_max": Field(int, default=400_000, check=positive,
                           doc="bounded queue between the Zenoh receive path and the writer (samples)"),
        "rate_tolerance": Field(float, default=0.8, check=in_range(0, 1),
                                doc="pre-flight: a stream must run at >= this fraction of its rate_hz"),
        "required": Field(dict, default={}, check=_required_streams,
                          doc="per label, the streams the pre-flight checks (names or topics); "
                              "`default` for every other label"),
        "ignore": Field(list, default=[], check=_str_list,
                        doc="topics (or prefixes ending in /) never recorded"),
        "record_replayed": Field(bool, default=False,
                                 doc="record messages `fsd replay` publishes (normally skipped)"),
        "clock_period_s": Field(float, default=5.0, check=positive, doc="clock-offset measurement period"),
        "clock_exchanges": Field(int, default=4, check=in_range(1, 50),
                                 doc="NTP-style exchanges per measurement (min-RTT one kept)"),
        "status_period_s": Field(float, default=1.0, check=positive, doc="recorder/status period"),
        "max_stamp_skew_s": Field(float, default=60.0, check=in_range(1, 86_400),
                                  doc="samples stamped further than this from their arrival are counted "
                                      "implausible_stamp and not written (replays excepted)"),
        "history_s": Field(float, default=0.0, check=in_range(0, 60),
                           doc="on (re)start, fetch this much history from publisher caches"),
    }
)
