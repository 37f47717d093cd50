"""audio-feedback: the tip force as sound (docs/audio.md).

The synthesis mapping is checked by FFT on rendered blocks; the service end to end with real Zenoh
on loopback: known tip forces and alarm states are published, the service writes `--wav`, and the
file read back has, in time order and at the right times, the pitches the forces asked for, the
warn beep, the limit alarm and the stale sound where the stream stopped. No test needs
`sounddevice`: a missing one is forced (or a fake stands in for it) wherever a device would matter.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import types
import wave
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from fsd_common.cli import main as cli_main
from fsd_common.config import parse_config
from fsd_common.errors import ConfigError
from fsd_common.messages import Health, TipAlarm, TipForce
from fsd_common.zsession import open_session
from services.audio_feedback import run
from services.audio_feedback.config import Settings, settings
from services.audio_feedback.output import WavRecorder
from services.audio_feedback.synth import Synth, cue_for, limit_tones, pitch_for, stale_hz
from services.registry import REGISTRY
from tests.helpers import ServiceThread, wait_until

REPO = Path(__file__).resolve().parents[1]
RATE = 16_000  # enough for every tone (the limit alarm's upper one is 1760 Hz) and cheap to analyse
HOP_S, WIN_S = 0.01, 0.04


def make_settings(**over: Any) -> Settings:
    cfg = parse_config(f"session: t\nzenoh: {{router: tcp/127.0.0.1:7447}}\naudio_feedback: {{sample_rate: {RATE}}}\n",
                       "t.yaml", REGISTRY.sections)
    return replace(settings(cfg), **over)


# --- analysis of a sound -----------------------------------------------------------------------


def dominant_hz(x: np.ndarray, rate: int) -> float:
    n = 1 << max(13, int(np.ceil(np.log2(len(x)))))
    spec = np.abs(np.fft.rfft(x * np.hanning(len(x)), n))
    k = int(spec.argmax())
    if 0 < k < len(spec) - 1:  # parabolic interpolation of the peak
        a, b, c = np.log(spec[k - 1] + 1e-12), np.log(spec[k] + 1e-12), np.log(spec[k + 1] + 1e-12)
        k += 0.5 * (a - c) / (a - 2 * b + c)
    return float(k * rate / n)


def envelope_rate_hz(x: np.ndarray, rate: int) -> tuple[float, float]:
    """(modulation rate, depth) of the amplitude envelope: 5 ms RMS frames, the envelope's FFT peak."""
    step = rate // 200
    env = np.sqrt(np.mean(x[: len(x) // step * step].reshape(-1, step) ** 2, axis=1))
    depth = float((np.percentile(env, 95) - np.percentile(env, 5)) / max(np.percentile(env, 95), 1e-9))
    e = env - env.mean()
    n = 1 << 14
    spec = np.abs(np.fft.rfft(e * np.hanning(len(e)), n))
    freqs = np.fft.rfftfreq(n, 1 / 200)
    spec[freqs < 1.0] = 0
    return float(freqs[spec.argmax()]), depth


@dataclass
class Segment:
    kind: str  # tone | limit | stale
    start_s: float
    end_s: float
    freqs: list[float]  # the dominant frequency of each window

    @property
    def hz(self) -> float:
        return float(np.median(self.freqs))

    def like(self, kind: str, hz: float) -> bool:
        return self.kind == kind and (kind != "tone" or abs(hz / self.hz - 1) < 0.04)


def segments(x: np.ndarray, rate: int, s: Settings) -> list[Segment]:
    """The sound cut where its kind or its tone's pitch changes (10 ms hops of 40 ms windows)."""
    win, hop = int(WIN_S * rate), int(HOP_S * rate)
    lo, hi = limit_tones(s)
    out: list[Segment] = []
    for i in range(0, len(x) - win, hop):
        f = dominant_hz(x[i:i + win], rate)
        kind = "stale" if abs(f - stale_hz(s)) < 15 else "limit" if min(abs(f - lo), abs(f - hi)) < 40 else "tone"
        t = (i + win / 2) / rate
        if out and out[-1].like(kind, f):
            out[-1].end_s = t
            out[-1].freqs.append(f)
        else:
            out.append(Segment(kind, t, t, [f]))
    # a window across a change is a mixture: drop segments under 60 ms, then merge what they split
    merged: list[Segment] = []
    for g in (g for g in out if g.end_s - g.start_s >= 0.06):
        if merged and merged[-1].like(g.kind, g.hz):
            merged[-1].end_s = g.end_s
            merged[-1].freqs += g.freqs
        else:
            merged.append(g)
    return merged


def read_wav(path: Path) -> tuple[int, np.ndarray]:
    with wave.open(str(path), "rb") as w:
        assert (w.getnchannels(), w.getsampwidth()) == (1, 2)
        data = w.readframes(w.getnframes())
        return w.getframerate(), np.frombuffer(data, "<i2").astype(np.float64) / 32767.0


def render(synth: Synth, cue: Any, seconds: float, s: Settings) -> np.ndarray:
    n = round(seconds / s.block_s)
    return np.concatenate([synth.render(cue, s.block_frames) for _ in range(n)])


# --- the mapping ---------------------------------------------------------------------------------


def test_the_pitch_rises_with_the_force_and_zero_force_still_sounds():
    s = make_settings()
    heard = []
    for f in (0.0, 0.4, 1.6):
        synth = Synth(s)
        x = render(synth, cue_for(f, "ok", 0.0, 0.0, 2.0, s), 0.3, s)[s.block_frames * 4:]
        hz = dominant_hz(x, RATE)
        assert hz == pytest.approx(pitch_for(f, 2.0, s), rel=0.01), f
        heard.append((hz, float(np.sqrt(np.mean(x ** 2)))))
    assert heard[0][0] == pytest.approx(s.pitch_low_hz, rel=0.01)
    assert heard[0][1] > 0.05  # "no sound" never means "no force"
    assert heard[0][0] < heard[1][0] < heard[2][0] and heard[0][1] < heard[2][1]
    assert pitch_for(2.0, 2.0, s) == pytest.approx(s.pitch_high_hz) == pitch_for(9.0, 2.0, s)


def test_warn_beeps_at_its_rate_with_the_force_pitch():
    s = make_settings()
    x = render(Synth(s), cue_for(1.5, "warn", 0.0, 0.0, 2.0, s), 1.0, s)
    assert dominant_hz(x, RATE) == pytest.approx(pitch_for(1.5, 2.0, s), rel=0.01)
    rate, depth = envelope_rate_hz(x, RATE)
    assert rate == pytest.approx(s.warn_beep_hz, rel=0.08) and depth > 0.8
    _, ok_depth = envelope_rate_hz(render(Synth(s), cue_for(1.5, "ok", 0.0, 0.0, 2.0, s), 1.0, s)[800:], RATE)
    assert ok_depth < 0.05  # an ok tone is steady


def test_limit_is_a_two_tone_alarm_above_every_force_tone():
    s = make_settings()
    x = render(Synth(s), cue_for(2.5, "limit", 0.0, 0.0, 2.0, s), 1.0, s)
    half = int(RATE / s.limit_alternate_hz / 2)
    seen = {round(dominant_hz(x[i + 200:i + half - 200], RATE)) for i in range(0, len(x) - half, half)}
    lo, hi = limit_tones(s)
    assert seen == {round(lo), round(hi)} and lo > s.pitch_high_hz


@pytest.mark.parametrize(("tip_age", "alarm_age", "state", "why"), [
    (None, None, None, "no tip force yet"),
    (0.0, None, None, "no alarm yet"),
    (0.5, 0.0, "ok", "no tip force for"),
    (0.0, 0.5, "ok", "no alarm for"),
    (0.0, 0.0, "stale", "alarm stale"),
    (0.0, 0.0, "bogus", "alarm bogus"),
])
def test_stale_and_silence_sound_alike_and_like_no_force(tip_age, alarm_age, state, why):
    s = make_settings()
    cue = cue_for(0.0 if tip_age is not None else None, state, tip_age, alarm_age, 2.0, s)
    assert cue.kind == "stale" and cue.why.startswith(why)
    x = render(Synth(s), cue, 1.0, s)
    assert dominant_hz(x, RATE) == pytest.approx(stale_hz(s), rel=0.01)
    assert stale_hz(s) < s.pitch_low_hz  # below every force tone
    rate, depth = envelope_rate_hz(x, RATE)
    assert rate == pytest.approx(s.stale_pulse_hz, rel=0.1) and 0.5 < depth < 0.95  # pulsed, never silent


def test_changes_of_sound_never_click():
    """Every block boundary and every change of cue continues the waveform: no sample-to-sample step
    larger than the steepest tone's own slope."""
    s = make_settings()
    synth = Synth(s)
    cues = [cue_for(*a, 2.0, s) for a in ((0.0, "ok", 0, 0), (1.9, "ok", 0, 0), (1.2, "warn", 0, 0),
                                          (2.5, "limit", 0, 0), (None, None, None, None), (0.1, "ok", 0, 0),
                                          (2.5, "limit", 0, 0), (1.5, "warn", 0, 0), (0.0, "stale", 0, 0))]
    x = np.concatenate([render(synth, c, 0.2, s) for c in cues])
    steepest = 2 * np.pi * limit_tones(s)[1] / RATE * s.volume
    assert np.abs(np.diff(x)).max() <= 1.05 * steepest
    assert np.abs(x).max() <= s.volume + 1e-6


# --- outputs -------------------------------------------------------------------------------------


def test_the_wav_file_is_valid_while_it_is_written(tmp_path):
    """A kill -9 loses at most the last flush: the header is patched on every flush."""
    path = tmp_path / "a.wav"
    rec = WavRecorder(str(path), RATE)
    try:
        block = np.full(160, 0.25, np.float32)
        for _ in range(50):
            rec.write(block)
        wait_until(lambda: rec.frames == 50 * 160, timeout=3, what="the blocks flushed")
        rate, x = read_wav(path)  # the file as a crash would leave it
        assert rate == RATE and len(x) == 50 * 160 and x == pytest.approx(0.25, abs=1e-4)
    finally:
        rec.close()
    assert len(read_wav(path)[1]) == 50 * 160


class FakeStream:
    """Stands in for sounddevice.OutputStream: a thread asks the callback for blocks at its pace."""

    played: list[np.ndarray]

    def __init__(self, *, samplerate: int, blocksize: int, callback: Any, finished_callback: Any,
                 **kw: Any) -> None:
        self.rate, self.frames, self.cb = samplerate, blocksize, callback
        self.latency, self.device = 0.004, 0
        self.played = FakeStream.played = []
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._loop, daemon=True)

    def start(self) -> None:
        self._t.start()

    stall_after = 0  # blocks after which the device stops asking (0: never), as an unplugged one does

    def _loop(self) -> None:
        t0, k = time.monotonic(), 0
        while not self._stop.wait(max(0.0, t0 + k * self.frames / self.rate - time.monotonic())):
            if k == self.stall_after > 0:
                return
            k += 1
            out = np.zeros((self.frames, 1), np.float32)
            self.cb(out, self.frames, None, types.SimpleNamespace(output_underflow=False))
            self.played.append(out[:, 0].copy())

    def abort(self) -> None:
        self._stop.set()
        self._t.join(1)

    def close(self) -> None:
        pass


# --- the service, end to end --------------------------------------------------------------------


class Publisher:
    """What the compensator sends: a TipForce and a TipAlarm every 10 ms, phase by phase."""

    def __init__(self, session: Any, keys: Any) -> None:
        self.tip = session.declare_publisher(keys.tip)
        self.alarm = session.declare_publisher(keys.tip_alarm)
        self.seq = 0

    def send(self, magnitude: float, state: str) -> None:
        now = time.time_ns()
        self.seq += 1
        self.tip.put(TipForce(stamp=now, seq=self.seq, force=(0.0, 0.0, magnitude), magnitude=magnitude,
                              wrench=(0.0, 0.0, magnitude, 0.0, 0.0, 0.0), tool_weight=(0.0,) * 6,
                              hand_force=(0.0,) * 6, calibration="", flags=[], latency_ns=0).encode())
        self.alarm.put(TipAlarm(stamp=now, state=state, magnitude=magnitude, warn_level=1.0, limit_level=2.0,
                                flags=[]).encode())

    def phases(self, plan: list[tuple[float, str, float]]) -> list[float]:
        """Publish each (magnitude, state, seconds) at 100 Hz; the monotonic time each began, and
        the time of the last message."""
        starts = []
        for magnitude, state, seconds in plan:
            t0 = time.monotonic()
            starts.append(t0)
            k = 0
            while time.monotonic() < t0 + seconds:
                self.send(magnitude, state)
                k += 1
                time.sleep(max(0.0, t0 + k * 0.01 - time.monotonic()))
        starts.append(time.monotonic())
        return starts


class HealthWatch:
    def __init__(self, session: Any, keys: Any) -> None:
        self.last: Health | None = None
        session.declare_subscriber(keys.health("audio-feedback"), self._on)

    def _on(self, sample: Any) -> None:
        self.last = Health.decode(sample.payload.to_bytes())

    def counter(self, name: str) -> int:
        return self.last.counters.get(name, -1) if self.last is not None else -1


PLAN = [(0.2, "ok", 0.5), (0.9, "ok", 0.5), (1.4, "warn", 0.6), (2.5, "limit", 0.5)]
TOLERANCE_S = 0.05


def check_recording(path: Path, s: Settings, times: list[float]) -> None:
    """The WAV has, in order: stale, the two pitches, the warn beep, the limit alarm, stale again;
    each change where the stream changed (relative to the first: ±50 ms), the last stale_s after
    the stream stopped."""
    rate, x = read_wav(path)
    assert rate == s.sample_rate
    segs = segments(x, rate, s)
    kinds = [g.kind for g in segs]
    assert kinds == ["stale", "tone", "tone", "tone", "limit", "stale"], segs
    for g, (f, _, _) in zip(segs[1:4], PLAN[:3], strict=True):
        assert g.hz == pytest.approx(pitch_for(f, 2.0, s), rel=0.02), (g, f)
    start, end = int(segs[3].start_s * rate), int(segs[3].end_s * rate)
    beep, depth = envelope_rate_hz(x[start:end], rate)
    assert beep == pytest.approx(s.warn_beep_hz, rel=0.15) and depth > 0.7  # the warn segment beeps
    _, steady = envelope_rate_hz(x[int(segs[2].start_s * rate):int(segs[2].end_s * rate)], rate)
    assert steady < 0.2  # ... and the ok one does not
    heard = [g.start_s - segs[1].start_s for g in segs[2:]]
    sent = [t - times[0] for t in times[1:]]
    sent[-1] += s.stale_s  # the stale sound starts stale_s after the last message
    assert np.abs(np.array(heard) - np.array(sent)).max() <= TOLERANCE_S, (heard, sent)


def test_the_wav_has_the_forces_the_alarms_and_the_stale_sound_in_time(make_session, router, tmp_path,
                                                                       monkeypatch):
    """In-process, and with no sound device (sounddevice missing, as in CI): health says so,
    degraded, and the WAV is written at real-time pace all the same."""
    monkeypatch.setitem(sys.modules, "sounddevice", None)  # import fails: no device on this host
    wav = tmp_path / "out.wav"
    cfg = make_session(f"""
audio_feedback:
  sample_rate: {RATE}
  wav: {wav}
""")
    s = settings(cfg)
    router(cfg)
    with open_session(cfg) as session:
        from fsd_common.keys import Keys

        keys = Keys(cfg.session)
        health = HealthWatch(session, keys)
        pub = Publisher(session, keys)
        svc = ServiceThread(run, cfg, "audio-feedback").start()
        try:
            h = wait_until(lambda: health.last if health.counter("stale_ms") >= 300 else None, timeout=10,
                           what="the service's stale sound before any data")
            assert h.state == "degraded" and "no sound device: sounddevice is not installed" in h.last_error
            times = pub.phases(PLAN)
            ended = health.counter("stale_ms")
            wait_until(lambda: health.counter("stale_ms") > ended + 500, timeout=5, what="the stale sound after")
            h = health.last
            assert h is not None and h.counters["tips_seen"] >= 190 and h.counters["underruns"] >= 0
            c = h.counters
            assert 0 < c["tip_to_block_p50_us"] <= c["tip_to_block_p99_us"] <= c["tip_to_block_max_us"]
            assert c["tip_to_block_p99_us"] < 20_000 and c["tip_to_block_p50_us"] <= c["tip_age_p50_us"] < 20_000
        finally:
            svc.stop()
    check_recording(wav, s, times)


def test_the_device_plays_what_the_wav_holds(make_session, router, tmp_path, monkeypatch):
    """With a device (a fake sounddevice here), its callback takes each block, and the WAV holds
    exactly the blocks it played."""
    monkeypatch.setitem(sys.modules, "sounddevice",
                        types.SimpleNamespace(OutputStream=FakeStream,
                                              query_devices=lambda *a, **kw: {"name": "fake"}))
    wav = tmp_path / "dev.wav"
    cfg = make_session(f"audio_feedback: {{sample_rate: {RATE}, wav: {wav}}}\n")
    router(cfg)
    with open_session(cfg) as session:
        from fsd_common.keys import Keys

        keys = Keys(cfg.session)
        health = HealthWatch(session, keys)
        pub = Publisher(session, keys)
        svc = ServiceThread(run, cfg, "audio-feedback").start()
        try:
            wait_until(lambda: health.counter("blocks") > 20, timeout=10, what="blocks")
            assert health.last is not None and health.last.state == "ok", health.last
            assert health.last.counters["output_latency_us"] == 4000
            pub.phases([(0.5, "ok", 0.4)])
            wait_until(lambda: health.counter("ok_ms") >= 200, timeout=5, what="the force tone")
            ended = health.counter("stale_ms")
            wait_until(lambda: health.counter("stale_ms") > ended + 200, timeout=5, what="the stale sound after")
        finally:
            svc.stop()
    played = np.concatenate(FakeStream.played)
    rate, x = read_wav(wav)
    pcm = np.round(np.clip(played, -1, 1) * 32767).astype(np.int64)  # what a 16-bit file can hold
    assert len(x) == len(played) and np.array_equal(np.round(x * 32767).astype(np.int64), pcm)
    segs = segments(x, rate, settings(cfg))
    assert [g.kind for g in segs] == ["stale", "tone", "stale"], segs
    assert segs[1].hz == pytest.approx(pitch_for(0.5, 2.0, settings(cfg)), rel=0.02)


def test_a_device_that_stops_is_given_up_and_the_clock_goes_on(make_session, router, tmp_path, monkeypatch):
    class Stalling(FakeStream):
        stall_after = 40

    monkeypatch.setitem(sys.modules, "sounddevice",
                        types.SimpleNamespace(OutputStream=Stalling, query_devices=lambda *a, **kw: {"name": "fake"}))
    wav = tmp_path / "stall.wav"
    cfg = make_session(f"audio_feedback: {{sample_rate: {RATE}, wav: {wav}}}\n")
    router(cfg)
    with open_session(cfg) as session:
        from fsd_common.keys import Keys

        health = HealthWatch(session, Keys(cfg.session))
        svc = ServiceThread(run, cfg, "audio-feedback").start()
        try:
            h = wait_until(lambda: health.last if health.last is not None and health.last.state == "degraded"
                           else None, timeout=10, what="the stalled device given up")
            assert "no sound device: no block asked for in 0.5 s" in h.last_error
            blocks = health.counter("blocks")
            wait_until(lambda: health.counter("blocks") > blocks + 50, timeout=5, what="blocks from the clock")
        finally:
            svc.stop()
    assert len(read_wav(wav)[1]) > 40 * 80 + 50 * 80  # the file goes on past the device's last block


def test_fsd_run_audio_feedback_wav(make_session, router, tmp_path):
    """`fsd run audio-feedback --wav FILE` (a subprocess, as `fsd up` runs it): a force, then the
    stream stops; SIGTERM leaves a valid WAV with stale, the force's pitch, stale."""
    cfg = make_session(f"audio_feedback: {{sample_rate: {RATE}, device: none}}\n")
    s = settings(cfg)
    router(cfg)
    wav = tmp_path / "cli.wav"
    with open_session(cfg) as session:
        from fsd_common.keys import Keys

        keys = Keys(cfg.session)
        health = HealthWatch(session, keys)
        pub = Publisher(session, keys)
        proc = subprocess.Popen([sys.executable, "-m", "services.main", "run", "audio-feedback", "--config", cfg.path,
                                 "--wav", str(wav)], cwd=REPO, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
        try:
            wait_until(lambda: health.counter("stale_ms") >= 200, timeout=15, what="the service's health")
            assert health.last is not None and health.last.state == "ok", health.last  # device: none is no problem
            times = pub.phases([(0.7, "ok", 0.5)])
            ended = health.counter("stale_ms")
            wait_until(lambda: health.counter("stale_ms") > ended + 300, timeout=5, what="the stale sound")
        finally:
            proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=10)
    assert proc.returncode == 0, out.decode()
    rate, x = read_wav(wav)
    segs = segments(x, rate, s)
    assert [g.kind for g in segs] == ["stale", "tone", "stale"], segs
    assert segs[1].hz == pytest.approx(pitch_for(0.7, 2.0, s), rel=0.02)
    assert abs((segs[2].start_s - segs[1].start_s) - (times[1] - times[0] + s.stale_s)) <= TOLERANCE_S


# --- the command line and the section ------------------------------------------------------------


def test_run_flags_are_the_services_own(capsys, make_session, tmp_path):
    with pytest.raises(SystemExit) as e:
        cli_main(["run", "audio-feedback", "-h"], REGISTRY)
    assert e.value.code == 0 and "--wav FILE" in capsys.readouterr().out
    cfg = make_session()
    # a flag a service does not take is a usage error naming it, as before
    with pytest.raises(SystemExit) as e:
        cli_main(["run", "router", "--config", cfg.path, "--wav", "x.wav"], REGISTRY)
    assert e.value.code == 2 and "unrecognized arguments: --wav" in capsys.readouterr().err
    # a WAV that cannot be written: exit 2 naming the flag, before anything starts
    assert cli_main(["run", "audio-feedback", "-c", cfg.path, "--wav", str(tmp_path / "no" / "x.wav")],
                    REGISTRY) == 2
    err = capsys.readouterr().err
    assert "--wav" in err and "cannot write" in err


@pytest.mark.parametrize(("yaml", "key"), [
    ("audio_feedback: {volume: 2}", "audio_feedback.volume"),
    ("audio_feedback: {block_ms: 20}", "audio_feedback.block_ms"),
    ("audio_feedback: {pitch_low_hz: 500, pitch_high_hz: 600}", "audio_feedback.pitch_high_hz"),
    ("audio_feedback: {sample_rate: 8000, pitch_high_hz: 2000}", "audio_feedback.pitch_high_hz"),
    ("audio_feedback: {loudness: 1}", "audio_feedback.loudness"),
])
def test_a_bad_section_names_its_key(yaml, key):
    with pytest.raises(ConfigError) as e:
        parse_config(f"session: t\nzenoh: {{router: tcp/127.0.0.1:7447}}\n{yaml}\n", "s.yaml", REGISTRY.sections)
    assert e.value.key == key and "s.yaml" in str(e.value)


def test_fsd_up_starts_it_only_with_its_section():
    from services.launcher import plan

    base = "session: t\nzenoh: {router: tcp/127.0.0.1:7447}\ncompensator: {}\n"
    without = parse_config(base, "a.yaml", REGISTRY.sections)
    with_it = parse_config(base + "audio_feedback: {}\n", "b.yaml", REGISTRY.sections)
    assert "audio-feedback" not in [p.service for p in plan(without)]
    order = [p.service for p in plan(with_it)]
    assert order.index("audio-feedback") == order.index("compensator") + 1
    s = settings(with_it)
    assert (s.warn_n, s.limit_n, s.stale_s, s.block_s) == (1.0, 2.0, 0.1, 0.005)


def test_no_device_says_what_to_install(tmp_path, monkeypatch):
    from services.audio_feedback.output import DeviceOutput, DeviceUnavailable

    monkeypatch.setitem(sys.modules, "sounddevice", None)
    with pytest.raises(DeviceUnavailable, match=r"sounddevice is not installed \(pip install -e '\.\[audio\]'"):
        DeviceOutput(lambda n: np.zeros(n), "default", 80, RATE)
    # the module without its PortAudio library raises OSError on import (sounddevice does)
    (tmp_path / "sounddevice.py").write_text("raise OSError('PortAudio library not found')\n")
    monkeypatch.delitem(sys.modules, "sounddevice")
    monkeypatch.syspath_prepend(str(tmp_path))
    with pytest.raises(DeviceUnavailable, match="PortAudio library not found.*apt install libportaudio2"):
        DeviceOutput(lambda n: np.zeros(n), "default", 80, RATE)
