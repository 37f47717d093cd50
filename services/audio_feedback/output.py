"""Where the samples go: the sound device (PortAudio through `sounddevice`, an optional extra) and
the WAV file (stdlib `wave`, 16-bit PCM mono), and the clock that paces blocks when no device does.

Nothing here decides what to play: a driver asks `produce(frames)` for each block (services/
audio_feedback/feedback.py) and hands the block to the device; every block produced also goes to
the WAV file, so the file holds exactly what was played.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
import wave
from collections.abc import Callable
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

WAV_FLUSH_S = 0.1  # the WAV header and data reach the file this often: what a kill -9 loses at most
AUDIO_EXTRA = "pip install -e '.[audio]', or pip install sounddevice"


class DeviceUnavailable(Exception):
    """No sound device could be opened; the message says why and what to do."""


class WavRecorder:
    """Appends blocks to a WAV file from its own thread, so a slow disk never holds up the audio.

    The header is rewritten with every flush (`wave` patches it on each `writeframes`) and the file
    flushed to the OS, so the file is a valid WAV up to the last flush even after a kill; `close()`
    writes what is left. A write error stops the writing (the sound goes on) and is kept in
    `error`."""

    def __init__(self, path: str, sample_rate: int) -> None:
        self.path = path
        self._file = open(path, "wb")  # noqa: SIM115 - open while the service runs; close() closes it
        try:
            self._wav = wave.open(self._file, "wb")  # noqa: SIM115 - the same
            self._wav.setnchannels(1)
            self._wav.setsampwidth(2)
            self._wav.setframerate(sample_rate)
            self._wav.writeframes(b"")  # a valid (empty) file from the start
            self._file.flush()
        except Exception:
            self._file.close()
            raise
        self._queue: queue.SimpleQueue[bytes | None] = queue.SimpleQueue()
        self.frames = 0
        self.error = ""
        self._thread = threading.Thread(target=self._write_loop, name="audio-wav", daemon=True)
        self._thread.start()

    def write(self, block: np.ndarray) -> None:
        """Queue one block (float samples in [-1, 1])."""
        pcm = np.round(np.clip(block, -1.0, 1.0) * 32767.0).astype("<i2")
        self._queue.put(pcm.tobytes())

    def _write_loop(self) -> None:
        done = False
        while not done:
            chunks: list[bytes] = []
            try:
                item = self._queue.get(timeout=WAV_FLUSH_S)
            except queue.Empty:
                continue
            deadline = time.monotonic() + WAV_FLUSH_S
            while True:  # gather up to WAV_FLUSH_S of blocks per write: one header patch per flush
                if item is None:
                    done = True
                    break
                chunks.append(item)
                try:
                    item = self._queue.get(timeout=max(0.0, deadline - time.monotonic()))
                except queue.Empty:
                    break
            self._flush(b"".join(chunks))

    def _flush(self, data: bytes) -> None:
        if not data or self.error:
            return
        try:
            self._wav.writeframes(data)
            self._file.flush()
            self.frames += len(data) // 2
        except (OSError, ValueError) as exc:
            self.error = f"WAV {self.path}: {getattr(exc, 'strerror', None) or exc} (no longer written)"
            log.error("audio-feedback: %s", self.error)

    def close(self) -> None:
        self._queue.put(None)
        self._thread.join(timeout=2.0)
        try:
            self._wav.close()  # patches the header a last time
        except (OSError, ValueError) as exc:
            self.error = self.error or f"WAV {self.path}: {exc}"
        finally:
            self._file.close()


class PacedClock:
    """Produces blocks at real-time pace from the monotonic clock, as a sound card would take them:
    block k is produced when its playback would begin (t0 + k x block), so the count of blocks
    follows elapsed time without drift; a late wake-up produces every block owed at once, and a
    block produced more than one block late counts as an underrun (a device would have run dry)."""

    def __init__(self, produce: Callable[[int], np.ndarray], frames: int, sample_rate: int,
                 stop: threading.Event) -> None:
        self._produce = produce
        self.frames = frames
        self.block_s = frames / sample_rate
        self._stop = stop
        self.underruns = 0
        self._thread = threading.Thread(target=self._loop, name="audio-clock", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def _loop(self) -> None:
        t0 = time.monotonic()
        produced = 0
        while not self._stop.is_set():
            due = int((time.monotonic() - t0) / self.block_s) + 1  # blocks whose playback has begun
            if due - produced > 1:
                self.underruns += due - produced - 1
            while produced < due:
                self._produce(self.frames)
                produced += 1
            self._stop.wait(max(0.0, t0 + produced * self.block_s - time.monotonic()))

    def join(self, timeout: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout)

    @property
    def failed(self) -> str:
        return ""


class DeviceOutput:
    """A PortAudio output stream whose callback asks for each block: the device's own clock paces
    the sound, and a block is made from the newest input just before the device needs it."""

    def __init__(self, produce: Callable[[int], np.ndarray], device: str, frames: int, sample_rate: int) -> None:
        try:
            import sounddevice as sd  # the optional extra: fsd[audio]
        except ImportError:
            raise DeviceUnavailable(f"sounddevice is not installed ({AUDIO_EXTRA})") from None
        except OSError as exc:  # the module is there, the PortAudio library is not
            raise DeviceUnavailable(f"{exc} (apt install libportaudio2)") from None
        self._produce = produce
        self.underruns = 0
        self.errors = 0
        self._failed = ""
        which: int | str | None = None if device == "default" else (int(device) if device.isdigit() else device)
        if which is None:
            try:
                sd.query_devices(kind="output")
            except Exception as exc:  # PortAudio's "Error querying device -1": a host with no sound card
                raise DeviceUnavailable(f"PortAudio finds no default output device ({exc}; "
                                        "python -m sounddevice lists the devices, audio_feedback.device "
                                        "picks one)") from None
        try:
            self._stream: Any = sd.OutputStream(samplerate=sample_rate, blocksize=frames, channels=1,
                                                dtype="float32", latency="low", device=which,
                                                callback=self._callback, finished_callback=self._finished)
            self._stream.start()
        except Exception as exc:  # sd.PortAudioError, ValueError (no such device), ...
            raise DeviceUnavailable(f"{device}: {exc}") from None
        info: Any = None
        try:
            info = sd.query_devices(self._stream.device)
        except Exception as exc:  # only for the log line
            log.debug("query_devices: %s", exc)
        self.name = str(info["name"]) if isinstance(info, dict) and "name" in info else str(device)
        self.latency_s = float(self._stream.latency)

    def _callback(self, outdata: Any, frames: int, time_info: Any, status: Any) -> None:
        if status and getattr(status, "output_underflow", False):
            self.underruns += 1
        try:
            outdata[:, 0] = self._produce(frames)
        except Exception:  # never raise into PortAudio (it would end the stream): play silence, say so
            self.errors += 1
            outdata.fill(0)
            if self.errors == 1:
                log.exception("audio-feedback: a block could not be made")

    def _finished(self) -> None:
        self._failed = "the sound device stopped the stream"

    @property
    def failed(self) -> str:
        return self._failed

    def close(self) -> None:
        try:
            self._stream.abort()
            self._stream.close()
        except Exception as exc:
            log.debug("closing the sound device: %s", exc)


def wav_path(path: str) -> str:
    """`path` as given, with ~ expanded (relative: to the working directory)."""
    return os.path.expanduser(path)
