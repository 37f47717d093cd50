"""Which streams a trial label requires, whether they are alive and at rate before a start
(pre-flight), and whether they had gaps inside the trial (its `gaps` status)."""

from __future__ import annotations

from typing import Any

from fsd_common.config import SessionConfig
from fsd_common.keys import Topics
from services.recorder.streams import StreamTable

REQUIRED_GAP_S = 0.5        # a required stream without data this long makes the trial `gaps`


class Requirements:
    """`recorder.required` of a session, read against its sensors and robot."""

    def __init__(self, cfg: SessionConfig, required: dict[str, list[str]], rate_tolerance: float) -> None:
        self.cfg = cfg
        self.required = required
        self.tolerance = rate_tolerance

    def streams(self, label: str) -> list[str]:
        req = self.required
        if label in req:
            names = list(req[label])
        elif "default" in req:
            names = list(req["default"])
        elif label == "freehand":
            names = ["phantom"]
        else:
            names = list(self.cfg.sensors)
            if self.cfg.robot is not None:
                names.append("robot")
        return names

    def topic(self, name: str) -> tuple[str, float | None]:
        """A required stream name -> (topic, expected rate or None)."""
        cfg = self.cfg
        if name.startswith("/"):
            return name, None
        if name in cfg.sensors:
            return Topics.measured_cf(name), cfg.sensors[name].rate_hz
        if name == "robot":
            rate = cfg.robot["rate_hz"] if cfg.robot is not None else None
            return Topics.MEASURED_JS, rate
        if name == "tip":
            return Topics.TIP, cfg.sensors["drill"].rate_hz if "drill" in cfg.sensors else None
        return Topics.measured_cf(name), None

    def preflight(self, label: str, streams: StreamTable, now_ns: int) -> list[str]:
        """Problems with the streams `label` needs (empty when all are alive and at rate)."""
        problems = []
        for name in self.streams(label):
            topic, rate = self.topic(name)
            st = streams.find(topic)
            if st is None or st.received == 0:
                problems.append(f"{name} ({topic}) missing: no data received")
                continue
            age = (now_ns - st.last_recv_ns) / 1e9
            if age > 1.0:
                problems.append(f"{name} ({topic}) missing: silent for {age:.1f} s")
                continue
            measured = st.rate_hz(now_ns)
            if rate is not None and measured < self.tolerance * rate:
                problems.append(f"{name} ({topic}) below rate: {measured:.0f} Hz < {self.tolerance:g} x {rate:g} Hz")
        return problems

    def gaps(self, label: str, summaries: dict[str, dict[str, Any]], stop_ns: int) -> list[str]:
        """Required streams with no data for longer than REQUIRED_GAP_S inside the trial window."""
        problems = []
        for name in self.streams(label):
            topic, _ = self.topic(name)
            st = summaries.get(topic)
            if st is None or st["count"] == 0:
                problems.append(f"{topic}: no data")
                continue
            worst = st["gap_max_s"]
            tail = (stop_ns - st["last_stamp"]) / 1e9
            if tail > worst:
                worst = tail
            if worst > REQUIRED_GAP_S:
                problems.append(f"{topic}: {worst:.1f} s without data ({st['gap_count']} gap(s))")
        return problems
