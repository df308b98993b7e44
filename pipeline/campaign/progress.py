"""A campaign's progress: a bar on a terminal, plain lines otherwise (a journal, CI)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

#: plain lines: one at least every this many seconds, and at every tenth of the runs
PROGRESS_LINE_S = 10.0
BAR_WIDTH_CHARS = 30
#: a terminal's bar is redrawn at most this often
BAR_REDRAW_S = 0.2


class Progress:
    """Counts finished runs and failures; ``update`` after each result."""

    def __init__(self, total: int, what: str = "runs", stream: TextIO | None = None,
                 tty: bool | None = None) -> None:
        self.total = total
        self.what = what
        self.stream = stream if stream is not None else sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.done = 0
        self.failed = 0
        self.t0 = time.monotonic()
        self._last_line = self.t0
        self._last_tenth = 0
        self._last_draw = 0.0

    def _eta(self) -> str:
        el = time.monotonic() - self.t0
        if not self.done:
            return "?"
        left = el / self.done * (self.total - self.done)
        return f"{left:.0f} s"

    def update(self, failed: bool) -> None:
        self.done += 1
        self.failed += int(failed)
        now = time.monotonic()
        if self.tty:
            if now - self._last_draw < BAR_REDRAW_S and self.done < self.total:
                return
            self._last_draw = now
            k = int(BAR_WIDTH_CHARS * self.done / max(1, self.total))
            bar = "#" * k + "." * (BAR_WIDTH_CHARS - k)
            self.stream.write(f"\r[{bar}] {self.done}/{self.total} {self.what}, "
                              f"{self.failed} failed, {self._eta()} left ")
            if self.done >= self.total:
                self.stream.write("\n")
            self.stream.flush()
            return
        tenth = self.done * 10 // max(1, self.total)
        if tenth > self._last_tenth or now - self._last_line >= PROGRESS_LINE_S \
                or self.done >= self.total:
            self._last_tenth = tenth
            self._last_line = now
            print(f"{self.done}/{self.total} {self.what} done, {self.failed} failed, "
                  f"{now - self.t0:.0f} s, {self._eta()} left", file=self.stream, flush=True)

    def note(self, line: str) -> None:
        """A line of its own (a run lost and retried), not lost in the bar."""
        if self.tty:
            self.stream.write("\r" + " " * (BAR_WIDTH_CHARS + 60) + "\r")
        print(line, file=self.stream, flush=True)
