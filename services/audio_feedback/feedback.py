"""The running audio feedback: the newest tip and alarm in, one block of sound out per block period.

- Zenoh callbacks (tip/measured_cf, tip/alarm) only keep the newest payload and its arrival time
  (`Latest`: one tuple swap, no decoding), so a 7 kHz tip stream costs them nothing.
- Each block (`AudioFeedback.produce`, called by the device's callback or by the paced clock when
  there is no device) decodes the newest tip and alarm if they changed, picks the cue
  (`synth.cue_for`), renders it (`synth.Synth`), hands it to the WAV file and measures, for each
  tip at the first block that uses it, arrival -> block and publish (stamp + latency_ns) -> block.
- Health once a second: state, blocks/s, counters, those latencies' p50/p99/max.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np
import zenoh

from fsd_common.errors import CodecError
from fsd_common.messages import TipAlarm, TipForce, tip_disagreement
from fsd_common.service import HealthSnapshot, RateMeter, ServiceRuntime
from services.audio_feedback.config import Settings
from services.audio_feedback.output import DeviceOutput, DeviceUnavailable, PacedClock, WavRecorder
from services.audio_feedback.synth import STATES, Cue, Synth, cue_for

log = logging.getLogger(__name__)

LATENCY_WINDOW = 2000  # blocks the latency percentiles are taken over (10 s of 5 ms blocks)
DEVICE_SILENT_S = 0.5  # no callback from the device for this long: it is gone, the clock takes over


class Latest:
    """The newest payload of one key and when it came (monotonic ns), as a Zenoh callback leaves it."""

    def __init__(self) -> None:
        self.slot: tuple[int, bytes] | None = None
        self.count = 0

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.slot = (time.monotonic_ns(), sample.payload.to_bytes())
        self.count += 1


class AudioFeedback:
    def __init__(self, rt: ServiceRuntime, s: Settings, wav: WavRecorder | None) -> None:
        self.rt = rt
        self.s = s
        self.wav = wav
        self.synth = Synth(s)
        self.tip, self.alarm = Latest(), Latest()
        self._tip_seen: tuple[int, bytes] | None = None
        self._alarm_seen: tuple[int, bytes] | None = None
        self.magnitude: float | None = None
        self.state: str | None = None
        self.limit_level = s.limit_n
        self.warn_level = s.warn_n
        self.cue = Cue("stale", 0.0, 0.0, "not started")
        self.blocks = 0
        self.malformed = 0
        self.frames_by_kind = dict.fromkeys(STATES, 0)
        self._lat_lock = threading.Lock()
        # per tip, at its first block: arrival -> block (monotonic), and publish -> block (wall clock:
        # the compensator's stamp + latency_ns, so it includes the Zenoh hop; right on one host only)
        self._wait_us: deque[int] = deque(maxlen=LATENCY_WINDOW)
        self._age_us: deque[int] = deque(maxlen=LATENCY_WINDOW)
        self._fresh_tip = False  # the newest tip has not been in a block yet
        self._tip_publish_ns = 0
        self._tip_arrival_ns = 0
        self.device: DeviceOutput | None = None
        self.clock: PacedClock | None = None
        self.device_problem = ""
        self.last_block_mono = 0.0
        self.rate = RateMeter()
        self._subs: list[Any] = []

    # --- inputs ----------------------------------------------------------------------------------

    def subscribe(self) -> None:
        s = self.rt.session
        self._subs = [s.declare_subscriber(self.rt.keys.tip, self.tip.on_sample),
                      s.declare_subscriber(self.rt.keys.tip_alarm, self.alarm.on_sample)]

    def _take_inputs(self) -> tuple[int | None, int | None]:
        """Decode the newest tip and alarm if they changed; their arrival times (monotonic ns)."""
        tip = self.tip.slot
        if tip is not None and tip is not self._tip_seen:
            self._tip_seen = tip
            try:
                newest = TipForce.decode_views(tip[1])[-1]  # a batch (RDT buffered mode): its last
                why = tip_disagreement(newest.magnitude, newest.force, newest.wrench)
                if why:  # schema-valid but self-contradictory: no sound for a force nobody measured
                    raise CodecError(f"TipForce: {why}")
                self.magnitude = float(newest.magnitude)
                self._tip_publish_ns = int(newest.stamp) + int(newest.latency_ns)
                self._tip_arrival_ns = tip[0]
                self._fresh_tip = True
            except CodecError as exc:
                self._malformed("tip", exc)
        alarm = self.alarm.slot
        if alarm is not None and alarm is not self._alarm_seen:
            self._alarm_seen = alarm
            try:
                a = TipAlarm.decode(alarm[1])
            except CodecError as exc:
                self._malformed("alarm", exc)
            else:
                self.state = a.state
                if a.limit_level > 0:
                    self.limit_level, self.warn_level = a.limit_level, a.warn_level
                if self.magnitude is None:
                    self.magnitude = a.magnitude
        return (tip[0] if tip is not None else None), (alarm[0] if alarm is not None else None)

    def _malformed(self, what: str, exc: CodecError) -> None:
        self.malformed += 1
        if self.malformed == 1:
            log.warning("audio-feedback: a %s payload was dropped: %s", what, exc)

    # --- one block -------------------------------------------------------------------------------

    def produce(self, frames: int) -> np.ndarray:
        """The next `frames` samples (the device's callback or the paced clock asks)."""
        tip_at, alarm_at = self._take_inputs()
        now = time.monotonic_ns()
        tip_age = (now - tip_at) / 1e9 if tip_at is not None else None
        alarm_age = (now - alarm_at) / 1e9 if alarm_at is not None else None
        self.cue = cue = cue_for(self.magnitude, self.state, tip_age, alarm_age, self.limit_level, self.s)
        block = self.synth.render(cue, frames)
        if self.wav is not None:
            self.wav.write(block)
        if self._fresh_tip:  # the newest tip's first block: tip -> audio buffer
            self._fresh_tip = False
            with self._lat_lock:
                self._wait_us.append(max(0, (time.monotonic_ns() - self._tip_arrival_ns) // 1000))
                self._age_us.append((time.time_ns() - self._tip_publish_ns) // 1000)
        self.frames_by_kind[cue.kind] += frames
        self.blocks += 1
        self.last_block_mono = time.monotonic()
        return block

    # --- outputs ---------------------------------------------------------------------------------

    def start_output(self) -> None:
        s = self.s
        if s.device != "none":
            try:
                self.device = DeviceOutput(self.produce, s.device, s.block_frames, s.sample_rate)
            except DeviceUnavailable as exc:
                self.device_problem = f"no sound device: {exc}"
                log.warning("audio-feedback: %s; %s", self.device_problem,
                            f"writing {s.wav} only" if s.wav else "nothing is played or written")
            else:
                self.last_block_mono = time.monotonic()  # a device that never asks for a block fails too
                log.info("audio-feedback: playing on %s (%d Hz, %d-frame blocks, output latency %.1f ms)",
                         self.device.name, s.sample_rate, s.block_frames, self.device.latency_s * 1e3)
                return
        self._start_clock()

    def _start_clock(self) -> None:
        self.clock = PacedClock(self.produce, self.s.block_frames, self.s.sample_rate, self.rt.stop)
        self.clock.start()

    def watch(self) -> None:
        """Until stop: a device that stops asking for blocks is given up, and the clock goes on."""
        while not self.rt.stop.wait(0.1):
            dev = self.device
            if dev is None:
                continue
            silent = time.monotonic() - self.last_block_mono > DEVICE_SILENT_S
            if dev.failed or silent:
                why = dev.failed or f"no block asked for in {DEVICE_SILENT_S:g} s"
                self.device_problem = f"no sound device: {why} (restart the service to play again)"
                log.error("audio-feedback: %s", self.device_problem)
                self.device = None
                dev.close()
                self._start_clock()

    def close(self) -> None:
        self.rt.stop.set()
        if self.device is not None:
            self.device.close()
        if self.clock is not None:
            self.clock.join(timeout=1.0)
        for sub in self._subs:
            try:
                sub.undeclare()
            except zenoh.ZError as exc:
                log.debug("undeclare: %s", exc)

    # --- health ----------------------------------------------------------------------------------

    def latency_us(self) -> dict[str, int]:
        """p50, p99 and max over the last LATENCY_WINDOW tips that reached a block: `tip_to_block`
        from the tip's arrival here, `tip_age` from its publication (stamp + latency_ns)."""
        with self._lat_lock:
            series = {"tip_to_block": sorted(self._wait_us), "tip_age": sorted(self._age_us)}
        out = {}
        for name, vals in series.items():
            n = len(vals)
            out[f"{name}_p50_us"] = vals[n // 2] if n else 0
            out[f"{name}_p99_us"] = vals[min(n - 1, int(0.99 * n))] if n else 0
            out[f"{name}_max_us"] = vals[-1] if n else 0
        return out

    def health(self) -> HealthSnapshot:
        ms = {k: v * 1000 // self.s.sample_rate for k, v in self.frames_by_kind.items()}
        underruns = (self.device.underruns if self.device is not None else 0) + \
                    (self.clock.underruns if self.clock is not None else 0)
        counters = {
            "blocks": self.blocks, "underruns": underruns, "tips_seen": self.tip.count,
            "alarms_seen": self.alarm.count, "malformed": self.malformed,
            "ok_ms": ms["ok"], "warn_ms": ms["warn"], "limit_ms": ms["limit"], "stale_ms": ms["stale"],
            "stale_now": int(self.cue.kind == "stale"),
            **self.latency_us(),
            "block_us": self.s.block_frames * 1_000_000 // self.s.sample_rate,
            "output_latency_us": int(self.device.latency_s * 1e6) if self.device is not None else 0,
            "wav_frames": self.wav.frames if self.wav is not None else 0,
        }
        problems = [p for p in (self.device_problem, self.wav.error if self.wav is not None else "") if p]
        if self.device is not None and self.device.errors:
            problems.append(f"{self.device.errors} blocks could not be made (see the log)")
        note = f"playing the stale sound: {self.cue.why}" if self.cue.kind == "stale" else ""
        return HealthSnapshot(state="degraded" if problems else "ok", rate_hz=self.rate.update(self.blocks),
                              counters=counters, last_error="; ".join(problems + ([note] if note else [])))
