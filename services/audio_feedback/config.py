"""The `audio_feedback:` section of a session config, and the typed settings the service runs with.

The alarm levels are not set here: they come with every `tip/alarm` message (its warn_level and
limit_level), and the `compensator:` section's warn_n / limit_n stand in until the first alarm.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from fsd_common.config import Field, Section, SessionConfig, in_range, validate
from services.compensator.config import SECTION as COMPENSATOR_SECTION


def _device(v: str) -> str | None:
    return None if v.strip() else "must not be empty: 'default', 'none' or a sound device's name or index"


def _pitches(sec: dict[str, Any]) -> tuple[str, str] | None:
    lo, hi = sec["pitch_low_hz"], sec["pitch_high_hz"]
    if hi < 1.5 * lo:
        return "pitch_high_hz", f"must be at least 1.5 x pitch_low_hz ({1.5 * lo:g} Hz), got {hi:g}"
    top = 0.225 * sec["sample_rate"]  # the limit alarm's upper tone, 2 x pitch_high_hz, stays below 0.9 x Nyquist
    if hi >= top:
        return "pitch_high_hz", (f"must be below {top:g} Hz at sample_rate {sec['sample_rate']} "
                                 f"(the limit alarm's upper tone is 2 x pitch_high_hz), got {hi:g}")
    return None


SECTION = Section(
    {
        "device": Field(str, default="default", check=_device,
                        doc="sound output: 'default' (the system's default device), 'none' (no device: "
                            "only the WAV file), or a PortAudio device name or index (python -m sounddevice)"),
        "wav": Field(str, default="", doc="also write exactly what is played to this WAV file "
                                          "(16-bit PCM mono; '' = none; `fsd run audio-feedback --wav FILE`)"),
        "sample_rate": Field(int, default=48_000, check=in_range(8_000, 192_000), doc="samples a second"),
        "block_ms": Field(float, default=5.0, check=in_range(1.0, 10.0),
                          doc="audio block length, ms: the newest tip is read once per block, so a tip "
                              "reaches the audio buffer within one block"),
        "volume": Field(float, default=0.5, check=in_range(0.0, 1.0), doc="peak amplitude, 0..1 of full scale"),
        "zero_force_gain": Field(float, default=0.3, check=in_range(0.05, 1.0),
                                 doc="loudness of the force tone at zero force, relative to at limit: "
                                     "zero force still sounds, so silence never means 'no force'"),
        "pitch_low_hz": Field(float, default=220.0, check=in_range(50.0, 4000.0),
                              doc="pitch of the force tone at zero force"),
        "pitch_high_hz": Field(float, default=880.0, check=in_range(100.0, 20_000.0),
                               doc="pitch of the force tone at the limit level (octaves linear in force)"),
        "warn_beep_hz": Field(float, default=8.0, check=in_range(2.0, 20.0),
                              doc="warn: the force tone beeps at this rate"),
        "limit_alternate_hz": Field(float, default=4.0, check=in_range(1.0, 10.0),
                                    doc="limit: the two-tone alarm alternates at this rate"),
        "stale_pulse_hz": Field(float, default=2.0, check=in_range(0.5, 5.0),
                                doc="stale / silence: the low buzz pulses at this rate"),
        "stale_s": Field(float, check=in_range(0.01, 5.0),
                         doc="no tip sample or no alarm for this long -> the stale sound "
                             "(default: the compensator's alarm_stale_s)"),
    },
    rules=(_pitches,),
)


@dataclass(frozen=True)
class Settings:
    """What the service runs with (the section with its defaults, and the fallbacks it names)."""

    device: str
    wav: str
    sample_rate: int
    block_frames: int
    volume: float
    zero_force_gain: float
    pitch_low_hz: float
    pitch_high_hz: float
    warn_beep_hz: float
    limit_alternate_hz: float
    stale_pulse_hz: float
    stale_s: float
    warn_n: float  # until the first alarm says otherwise
    limit_n: float

    @property
    def block_s(self) -> float:
        return self.block_frames / self.sample_rate


def settings(cfg: SessionConfig, *, wav: str | None = None, device: str | None = None) -> Settings:
    """The settings of `cfg` (its `audio_feedback:` section, or the defaults when it has none); `wav`
    and `device` (command-line flags) win over the section."""
    sec = cfg.section("audio_feedback")
    if sec is None:
        sec = validate(SECTION, {}, cfg.path, "audio_feedback")
    comp = cfg.section("compensator")
    if comp is None:
        comp = validate(COMPENSATOR_SECTION, {}, cfg.path, "compensator")
    rate = int(sec["sample_rate"])
    return Settings(
        device=device if device is not None else sec["device"],
        wav=wav if wav is not None else sec["wav"],
        sample_rate=rate,
        block_frames=max(1, round(rate * sec["block_ms"] / 1000.0)),
        volume=sec["volume"], zero_force_gain=sec["zero_force_gain"],
        pitch_low_hz=sec["pitch_low_hz"], pitch_high_hz=sec["pitch_high_hz"],
        warn_beep_hz=sec["warn_beep_hz"], limit_alternate_hz=sec["limit_alternate_hz"],
        stale_pulse_hz=sec["stale_pulse_hz"],
        stale_s=sec.get("stale_s") or comp["alarm_stale_s"],
        warn_n=comp["warn_n"], limit_n=comp["limit_n"],
    )
