"""One progress line for the long commands: counts, rate, ETA, then a one-line summary.

On a terminal the line is redrawn in place (at most five times a second); in a log or a pipe
(CI, ``| tee``, the test runner) a full line is printed each time another tenth of the work is
done, so a log shows progress too without thousands of lines. Everything goes to stderr, so
a command's stdout (ids, JSON) stays clean for scripts.
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

import click

WIDTH = 24
REDRAW_S = 0.2


def fmt_duration(s: float) -> str:
    """Seconds as ``H:MM:SS``."""
    s = int(max(s, 0))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


class Progress:
    """``label [####----] done/total unit  pct  rate unit/s  ETA h:mm:ss  note``.

    ``update(done, total=None, note="")`` sets the position (absolute, not a step); ``finish(summary)``
    ends the line and prints the summary. Usable as a context manager: leaving it with an exception
    ends the line without a summary, so the error that follows starts on its own line.
    """

    def __init__(self, label: str, total: int | float, unit: str, stream: TextIO | None = None, digits: int = 0) -> None:
        self.label, self.total, self.unit, self.digits = label, max(float(total), 0.0), unit, digits
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.done = 0.0
        self.note = ""
        self.t0 = time.monotonic()
        self._drawn = 0.0
        self._tenth = -1
        self._open = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self._end_line()

    def _num(self, v: float) -> str:
        return f"{v:,.{self.digits}f}"

    def line(self) -> str:
        """The progress line as it stands."""
        frac = min(self.done / self.total, 1.0) if self.total > 0 else 0.0
        n = int(WIDTH * frac)
        elapsed = time.monotonic() - self.t0
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = fmt_duration((self.total - self.done) / rate) if rate > 0 else "?"
        text = (f"{self.label} [{'#' * n}{'-' * (WIDTH - n)}] {self._num(self.done)}/{self._num(self.total)} {self.unit} "
                f"{100 * frac:3.0f}%  {rate:,.1f} {self.unit}/s  ETA {eta}")
        return text + (f"  {self.note}" if self.note else "")

    def update(self, done: float, total: float | None = None, note: str = "") -> None:
        """Move to ``done`` (of ``total`` when it changes) and redraw if it is time to."""
        if total is not None:
            self.total = max(float(total), 0.0)
        self.done = float(done)
        self.note = note or self.note
        tenth = int(10 * min(self.done / self.total, 1.0)) if self.total > 0 else 0
        if self.tty:
            now = time.monotonic()
            if now - self._drawn >= REDRAW_S or self.done >= self.total:
                self._drawn = now
                self.stream.write("\r" + self.line() + "\x1b[K")
                self.stream.flush()
                self._open = True
        elif tenth > self._tenth and self.total > 0:
            self._tenth = tenth
            self.stream.write(self.line() + "\n")
            self.stream.flush()

    def set_note(self, note: str) -> None:
        """What is being done now, shown at the end of the line from its next redraw."""
        self.note = note

    def advance(self, n: float = 1, note: str = "") -> None:
        """``update(done + n)``."""
        self.update(self.done + n, note=note)

    def _end_line(self) -> None:
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False

    def finish(self, summary: str) -> None:
        """End the progress line and print the one-line summary (on stderr, like the bar)."""
        if self._open:
            self.stream.write("\r" + self.line() + "\x1b[K")
        self._end_line()
        click.echo(summary, file=self.stream)

    def elapsed(self) -> float:
        """Seconds since the line started."""
        return time.monotonic() - self.t0
