"""`audio-feedback` service: the tip force as sound, for the surgeon (docs/audio.md).

Reads `tip/measured_cf` (fsd.TipForce) and `tip/alarm` (fsd.TipAlarm) and plays, on the default
sound device (PortAudio through `sounddevice`: the optional extra `fsd[audio]`), a tone whose pitch
rises with |F|, a beep at warn, a two-tone alarm at limit and a low pulsed buzz when the force
cannot be trusted or does not come (`stale`, or silence): "no data" never sounds like "no force".
`--wav FILE` (or `audio_feedback.wav`) also writes exactly what is played; without a device the
blocks are paced by the monotonic clock instead, so the file is what a device would have played.

    fsd run audio-feedback --wav out.wav

Parts: `config.py` (the `audio_feedback:` section), `synth.py` (the pure mapping: cue and samples),
`output.py` (device, WAV file, paced clock), `feedback.py` (inputs, one block, health).
"""

from __future__ import annotations

import argparse
import logging
import threading

from fsd_common.config import SessionConfig
from fsd_common.errors import ConfigError
from fsd_common.service import ServiceRuntime
from services.audio_feedback.config import settings
from services.audio_feedback.feedback import AudioFeedback
from services.audio_feedback.output import WavRecorder, wav_path

log = logging.getLogger(__name__)

SERVICE = "audio-feedback"


def add_run_arguments(parser: argparse.ArgumentParser) -> None:
    """The flags of `fsd run audio-feedback` (fsd_common.cli passes them to `run` as `options`)."""
    parser.add_argument("--wav", metavar="FILE", default=None,
                        help="also write exactly what is played to FILE (16-bit PCM mono WAV; "
                             "overrides audio_feedback.wav)")
    parser.add_argument("--device", default=None,
                        help="'default', 'none' (only the WAV) or a sound device's name or index "
                             "(python -m sounddevice lists them; overrides audio_feedback.device)")


def run(cfg: SessionConfig, name: str, stop: threading.Event | None = None,
        options: argparse.Namespace | None = None) -> None:
    stop = stop or threading.Event()
    wav_flag = getattr(options, "wav", None)
    s = settings(cfg, wav=wav_flag, device=getattr(options, "device", None))
    if not s.device.strip():
        raise ConfigError("<command line>", "--device", "must not be empty: 'default', 'none' or a device")
    wav: WavRecorder | None = None
    if s.wav:
        try:
            wav = WavRecorder(wav_path(s.wav), s.sample_rate)
        except OSError as exc:  # before anything starts: exit 2, `fsd up` does not restart it
            where, key = ("<command line>", "--wav") if wav_flag is not None else (cfg.path, "audio_feedback.wav")
            raise ConfigError(where, key, f"cannot write {s.wav}: {exc.strerror or exc}") from None
    try:
        with ServiceRuntime(cfg, SERVICE, name, stop) as rt:
            fb = AudioFeedback(rt, s, wav)
            fb.subscribe()
            fb.start_output()
            rt.start_health(fb.health)
            log.info("audio-feedback: %s from %s%s", "sound" if fb.device else "no sound", rt.keys.tip,
                     f", writing {s.wav}" if wav else "")
            try:
                fb.watch()
            finally:
                fb.close()
    finally:
        if wav is not None:
            wav.close()
