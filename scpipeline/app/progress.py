"""Progress of a long command on stderr: one bar per stage, with elapsed time and ETA.

A :class:`Bar` is the ``progress(stage, done, total)`` callback the library functions take.
On a terminal it redraws one line in place and ends it when the stage is complete; elsewhere
(a log file, a pipe) it writes one line per completed stage, so logs stay short.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import TextIO

__all__ = ["Bar", "clock_text"]

WIDTH = 24


def clock_text(seconds: float) -> str:
    """``seconds`` as ``M:SS`` (or ``H:MM:SS`` from an hour on)."""
    s = max(round(seconds), 0)
    h, rest = divmod(s, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Bar:
    """``progress(stage, done, total)`` drawn as ``label: stage [####----] 3/8 0:04, ETA 0:07``.

    The stage is left out where it repeats the label. A phase (one bar, one clock) starts at
    the first call and whenever the total changes or the count goes back; within a phase the
    stage may change (e.g. the report's section titles). A phase whose first call already
    counts work done (a step that reports only when it is over) is timed from the previous
    call, or from the bar's creation: its work began then, not at the call. ``stream``
    (default stderr) and ``clock`` (default ``time.monotonic``) are for tests; ``tty``
    overrides whether the stream is a terminal.
    """

    def __init__(
        self,
        label: str,
        *,
        stream: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
        tty: bool | None = None,
    ) -> None:
        self.label = label
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.tty = self.stream.isatty() if tty is None else tty
        self._phase: tuple[int, int] | None = None  # (total, last done)
        self._start = 0.0
        self._last = clock()  # the time of the latest call (at first: the bar's creation)
        self._open = False  # a redrawn line without its newline yet

    def _name(self, stage: str) -> str:
        return self.label if stage in ("", self.label) else f"{self.label}: {stage}"

    def __call__(self, stage: str, done: int, total: int) -> None:
        now = self.clock()
        if self._phase is None or total != self._phase[0] or done < self._phase[1]:
            if self._open:  # the previous phase stopped short of its total
                self.stream.write("\n")
                self._open = False
            self._start = now if done <= 0 else self._last
        self._phase = (total, done)
        self._last = now
        elapsed = now - self._start
        complete = done >= total
        if not self.tty:
            if complete:
                self.stream.write(f"{self._name(stage)} {done}/{total} in {clock_text(elapsed)}\n")
                self.stream.flush()
            return
        fill = int(WIDTH * min(done, total) / max(total, 1))
        bar = "#" * fill + "-" * (WIDTH - fill)
        timing = clock_text(elapsed)
        if complete:
            timing += ", done"
        elif done > 0:
            timing += f", ETA {clock_text(elapsed * (total - done) / done)}"
        self.stream.write(f"\r{self._name(stage)} [{bar}] {done}/{total} {timing}\x1b[K")
        if complete:
            self.stream.write("\n")
        self._open = not complete
        self.stream.flush()
