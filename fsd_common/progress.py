"""Progress lines for long steps (a fit, an analysis, an export, the demo's phases) on stderr.

fsd depends on neither rich nor tqdm, and a long step needs only one line saying what is being
done, how far it is and for how long it has run:

    with Progress("fitting the hand-force models", total=6) as p:
        for cand in candidates:
            p.step(f"forest {cand}")        # or p.update(done, "detail")
    # -> "fsd: fitting the hand-force models: 6/6 forest ... (12.3 s) done" on stderr

On a terminal the line is redrawn in place (at most 10 times a second); anywhere else (a log file,
a pipe, the demo's captured commands) a new line is written when something is first shown and
then at most every `every_s` seconds, so a log of a 3-minute fit has a line per few seconds, not
thousands. Nothing is shown of a step that ends within `delay_s` (default 0: always shown), so a
step that is usually quick (an export) stays silent unless it is slow.
Nothing here touches stdout, which keeps a command's results (`--json`) clean.

`FSD_PROGRESS=0` in the environment silences it (scripts that want a quiet stderr).
"""

from __future__ import annotations

import os
import sys
import threading
import time
from types import TracebackType
from typing import IO

ENV = "FSD_PROGRESS"
TTY_REDRAW_S = 0.1
LOG_EVERY_S = 5.0


def enabled() -> bool:
    return os.environ.get(ENV, "1").strip().lower() not in ("0", "no", "off", "false")


def _fmt_s(seconds: float) -> str:
    if seconds < 60:
        return f"{seconds:.1f} s"
    m, s = divmod(int(seconds), 60)
    return f"{m} min {s:02d} s"


class Progress:
    """One long step's progress line (see the module doc). Thread-safe: a worker thread may update
    it while a ticker thread (`heartbeat=True`) redraws the elapsed time of a step that reports no
    counts (one long library call: `fit()`), so a silent minute still shows it is alive."""

    def __init__(self, what: str, total: int | None = None, *, stream: IO[str] | None = None,
                 every_s: float = LOG_EVERY_S, prefix: str = "fsd: ", heartbeat: bool = False,
                 tty: bool | None = None, delay_s: float = 0.0, show: bool = True, detail: str = "") -> None:
        self.what = what
        self.total = total
        self.done = 0
        self.detail = detail
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = every_s
        self.prefix = prefix
        self.on = show and enabled()
        if tty is None:
            try:
                tty = bool(self.stream.isatty())
            except (AttributeError, ValueError):
                tty = False
        self.tty = tty
        self.t0 = time.monotonic()
        self.delay_s = delay_s
        self._shown = False
        self._last = -1e9
        self._width = 0
        self._lock = threading.Lock()
        self._closed = threading.Event()
        self._ticker: threading.Thread | None = None
        if heartbeat and self.on:
            self._ticker = threading.Thread(target=self._tick, name="progress", daemon=True)
            self._ticker.start()
        if delay_s <= 0:
            self._show(force=True)

    # --- what callers use ---------------------------------------------------------------------------

    def update(self, done: int | None = None, detail: str | None = None) -> None:
        with self._lock:
            if done is not None:
                self.done = done
            if detail is not None:
                self.detail = detail
        self._show()

    def step(self, detail: str | None = None, n: int = 1) -> None:
        """One more unit done (`detail`: what is being done now)."""
        with self._lock:
            self.done += n
            if detail is not None:
                self.detail = detail
        self._show()

    def note(self, text: str, *, detail: bool = True) -> None:
        """A message of the step on a line of its own (above the redrawn line on a terminal); it also
        becomes the line's detail unless `detail` is False."""
        if detail:
            with self._lock:
                self.detail = text.strip()[:100]
        if not self.on:
            return
        try:
            with self._lock:
                if self.tty and self._width:
                    self.stream.write("\r" + " " * self._width + "\r")
                    self._width = 0
                self.stream.write(text + "\n")
                self.stream.flush()
        except (OSError, ValueError):
            self.on = False
            return
        if self.tty and self._shown:
            self._show(force=True)

    def close(self, outcome: str = "done") -> None:
        if self._closed.is_set():
            return
        self._closed.set()
        if self._ticker is not None:
            self._ticker.join(timeout=1.0)
        self._show(force=True, final=outcome)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if kind is None:
            self.close("done")
        elif issubclass(kind, KeyboardInterrupt):
            self.close("interrupted")
        else:
            self.close("failed")

    # --- drawing --------------------------------------------------------------------------------------

    @property
    def elapsed_s(self) -> float:
        return time.monotonic() - self.t0

    def line(self, final: str = "") -> str:
        with self._lock:
            count = ""
            if self.total:
                count = f" {self.done}/{self.total}"
            elif self.done:
                count = f" {self.done}"
            detail = f" {self.detail}" if self.detail else ""
        end = f" {final}" if final else ""
        return f"{self.prefix}{self.what}:{count}{detail} ({_fmt_s(self.elapsed_s)}){end}"

    def _tick(self) -> None:
        while not self._closed.wait(0.5):  # _show rate-limits what it writes
            self._show()

    def _show(self, *, force: bool = False, final: str = "") -> None:
        if not self.on:
            return
        now = time.monotonic()
        if now - self.t0 < self.delay_s:  # a quick step shows nothing, not even its end
            return
        period = TTY_REDRAW_S if self.tty else self.every_s
        if not force and self._shown and now - self._last < period:
            return
        self._last = now
        self._shown = True
        text = self.line(final)
        try:
            with self._lock:
                if self.tty:
                    pad = max(0, self._width - len(text))
                    self.stream.write("\r" + text + " " * pad + ("\n" if final else ""))
                    self._width = len(text)
                else:
                    self.stream.write(text + "\n")
                self.stream.flush()
        except (OSError, ValueError):  # a closed stderr: progress is a courtesy, never a failure
            self.on = False
