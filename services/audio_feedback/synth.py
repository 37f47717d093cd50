"""The sound of the tip force: what to play (`cue_for`, a pure function) and the samples (`Synth`).

No I/O here: `cue_for(magnitude, state, tip_age_s, alarm_age_s, ...)` says which sound a moment
asks for, `Synth.render(cue, frames)` turns it into float32 samples in [-1, 1], continuing every
oscillator's and gate's phase from the block before and ramping every gain and pitch change across
the block, so block boundaries and changes of sound never click. docs/audio.md has the table:

| condition | sound |
|---|---|
| `ok` | a sine whose pitch rises with \\|F\\|, `pitch_low_hz` at 0 N to `pitch_high_hz` at the limit level (octaves linear in force), louder with force; quiet but audible at 0 N |
| `warn` | the same tone (its pitch still says the force), beeping at `warn_beep_hz` |
| `limit` | a two-tone alarm, 1.5 x and 2 x `pitch_high_hz`, alternating at `limit_alternate_hz`: above any force tone |
| `stale`, or no tip or no alarm for `stale_s` | a low buzz at `pitch_low_hz` / 2 (below any force tone), pulsing at `stale_pulse_hz` |

No state is ever silent: the gates dip to a floor, not to zero, so silence always means that
the sound itself failed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from services.audio_feedback.config import Settings

STATES = ("ok", "warn", "limit", "stale")

WARN_DUTY, WARN_EDGE, WARN_FLOOR = 0.5, 0.08, 0.1  # of a beep period; the off level
STALE_DUTY, STALE_EDGE, STALE_FLOOR = 0.3, 0.05, 0.15
LIMIT_GAIN = 1.0  # of volume
STALE_GAIN = 0.8
STALE_THIRD = 0.33  # the buzz: fundamental plus its third harmonic


@dataclass(frozen=True)
class Cue:
    """What one block should sound like: the kind (a state of STATES), the force tone's pitch and
    loudness (0..1 of volume), and why (for the stale sound: which input is missing)."""

    kind: str
    pitch_hz: float
    gain: float
    why: str = ""


def pitch_for(magnitude: float, limit_level: float, s: Settings) -> float:
    """The force tone's pitch: pitch_low_hz at 0 N, pitch_high_hz at the limit level and above,
    octaves linear in |F| in between (equal force steps, equal musical intervals)."""
    x = min(max(magnitude / limit_level, 0.0), 1.0) if limit_level > 0 else 1.0
    return s.pitch_low_hz * (s.pitch_high_hz / s.pitch_low_hz) ** x


def gain_for(magnitude: float, limit_level: float, s: Settings) -> float:
    """The force tone's loudness, 0..1 of volume: zero_force_gain at 0 N rising to 1 at the limit."""
    x = min(max(magnitude / limit_level, 0.0), 1.0) if limit_level > 0 else 1.0
    return s.zero_force_gain + (1.0 - s.zero_force_gain) * x


def limit_tones(s: Settings) -> tuple[float, float]:
    return 1.5 * s.pitch_high_hz, 2.0 * s.pitch_high_hz


def stale_hz(s: Settings) -> float:
    return s.pitch_low_hz / 2.0


def cue_for(magnitude: float | None, state: str | None, tip_age_s: float | None, alarm_age_s: float | None,
            limit_level: float, s: Settings) -> Cue:
    """The sound for the newest tip magnitude (N) and alarm state, `tip_age_s` / `alarm_age_s` after
    each arrived (None: never). Either input silent for `stale_s`, or the alarm saying `stale` (or
    anything it should not say), gives the stale sound: "no data" never sounds like "no force"."""
    if tip_age_s is None or magnitude is None:
        return Cue("stale", stale_hz(s), 0.0, "no tip force yet")
    if alarm_age_s is None or state is None:
        return Cue("stale", stale_hz(s), 0.0, "no alarm yet")
    if tip_age_s > s.stale_s:
        return Cue("stale", stale_hz(s), 0.0, f"no tip force for {tip_age_s:.2f} s")
    if alarm_age_s > s.stale_s:
        return Cue("stale", stale_hz(s), 0.0, f"no alarm for {alarm_age_s:.2f} s")
    if state not in ("ok", "warn", "limit"):
        return Cue("stale", stale_hz(s), 0.0, f"alarm {state}")
    if not math.isfinite(magnitude):
        return Cue("stale", stale_hz(s), 0.0, "tip force not finite")
    return Cue(state, pitch_for(magnitude, limit_level, s), gain_for(magnitude, limit_level, s))


def _gate(phase: np.ndarray, duty: float, edge: float, floor: float) -> np.ndarray:
    """A periodic on/off gate over `phase` (cycles, in [0, 1)): on for `duty`, raised-cosine edges
    `edge` long, `floor` when off."""
    g = np.zeros_like(phase)
    rise = phase < edge
    g[rise] = 0.5 - 0.5 * np.cos(np.pi * phase[rise] / edge)
    g[(phase >= edge) & (phase < duty)] = 1.0
    fall = (phase >= duty) & (phase < duty + edge)
    g[fall] = 0.5 + 0.5 * np.cos(np.pi * (phase[fall] - duty) / edge)
    return floor + (1.0 - floor) * g


class Synth:
    """Turns cues into samples, phase-continuous from one block to the next (one per output)."""

    def __init__(self, s: Settings) -> None:
        self.s = s
        self.rate = float(s.sample_rate)
        # oscillator and gate phases, in cycles within [0, 1)
        self._osc = {"force": 0.0, "limit": 0.0, "stale": 0.0}
        self._gate = {"warn": 0.0, "limit": 0.0, "stale": 0.0}
        # the gains and pitch where the last block ended (the next one ramps from there)
        self._force_gain = 0.0
        self._warn_depth = 0.0
        self._limit_gain = 0.0
        self._stale_gain = 0.0
        self._pitch = s.pitch_low_hz

    def _targets(self, cue: Cue) -> tuple[float, float, float, float]:
        """(force gain, warn depth, limit gain, stale gain) the cue asks for."""
        if cue.kind == "ok":
            return cue.gain, 0.0, 0.0, 0.0
        if cue.kind == "warn":
            return cue.gain, 1.0, 0.0, 0.0
        if cue.kind == "limit":
            return 0.0, 0.0, LIMIT_GAIN, 0.0
        return 0.0, 0.0, 0.0, STALE_GAIN

    def _advance(self, name: str, table: dict[str, float], step: np.ndarray) -> np.ndarray:
        """Phases after each sample for per-sample increments `step` (cycles), continuing `table[name]`."""
        ph = table[name] + np.cumsum(step)
        table[name] = float(ph[-1] % 1.0)
        return ph % 1.0

    def render(self, cue: Cue, frames: int) -> np.ndarray:
        s, n = self.s, frames
        ramp = np.arange(1, n + 1, dtype=np.float64) / n  # reaches the targets at the block's end
        force_t, warn_t, limit_t, stale_t = self._targets(cue)
        out = np.zeros(n, dtype=np.float64)

        # the force tone (ok and warn): its pitch glides; a tone starting from silence starts at its pitch
        if force_t > 0 or self._force_gain > 0:
            start_pitch = self._pitch if self._force_gain > 0 else cue.pitch_hz
            target_pitch = cue.pitch_hz if force_t > 0 else start_pitch
            pitch = start_pitch + (target_pitch - start_pitch) * ramp
            osc = np.sin(2 * np.pi * self._advance("force", self._osc, pitch / self.rate))
            gain = self._force_gain + (force_t - self._force_gain) * ramp
            if warn_t > 0 or self._warn_depth > 0:
                if self._warn_depth == 0:  # a warn begins at the fall of a beep: heard at once
                    self._gate["warn"] = WARN_DUTY
                depth = self._warn_depth + (warn_t - self._warn_depth) * ramp
                gp = self._advance("warn", self._gate, np.full(n, s.warn_beep_hz / self.rate))
                gain = gain * (1.0 - depth * (1.0 - _gate(gp, WARN_DUTY, WARN_EDGE, WARN_FLOOR)))
            out += gain * osc
            self._pitch = float(target_pitch)
        self._force_gain, self._warn_depth = force_t, (warn_t if force_t > 0 else 0.0)

        # the limit alarm: two tones alternating, one phase-continuous oscillator
        if limit_t > 0 or self._limit_gain > 0:
            if self._limit_gain == 0:
                self._gate["limit"] = 0.0
            low, high = limit_tones(s)
            gp = self._advance("limit", self._gate, np.full(n, s.limit_alternate_hz / self.rate))
            f = np.where(gp < 0.5, low, high)
            osc = np.sin(2 * np.pi * self._advance("limit", self._osc, f / self.rate))
            out += (self._limit_gain + (limit_t - self._limit_gain) * ramp) * osc
        self._limit_gain = limit_t

        # the stale buzz: low, pulsed
        if stale_t > 0 or self._stale_gain > 0:
            if self._stale_gain == 0:
                self._gate["stale"] = 0.0
            ph = 2 * np.pi * self._advance("stale", self._osc, np.full(n, stale_hz(s) / self.rate))
            osc = (np.sin(ph) + STALE_THIRD * np.sin(3 * ph)) / (1.0 + STALE_THIRD)
            gp = self._advance("stale", self._gate, np.full(n, s.stale_pulse_hz / self.rate))
            gain = (self._stale_gain + (stale_t - self._stale_gain) * ramp) * _gate(gp, STALE_DUTY, STALE_EDGE,
                                                                                      STALE_FLOOR)
            out += gain * osc
        self._stale_gain = stale_t

        return np.clip(out * s.volume, -1.0, 1.0).astype(np.float32)
