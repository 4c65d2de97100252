"""The store's one exception, and the translation of the libraries' errors into one line."""

from __future__ import annotations

import atexit
import contextlib
import errno
import os
import re
import sys
import tempfile
import threading
from collections.abc import Iterator
from typing import Any, Final

# Disk full, quota exceeded, file too large: the same remedy, one line naming the place.
_NO_SPACE: Final = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG}
_NO_SPACE_TEXT: Final = (
    "no space left on device",
    "disk quota exceeded",
    "file too large",
    "os error 28",
    "os error 27",
    "os error 122",
)


class StoreError(Exception):
    """Anything wrong with the store or a request to it (the message is one line)."""


def no_space(exc: BaseException) -> bool:
    """Whether ``exc`` says the disk is full (or a quota or file-size limit was hit)."""
    lowered = str(exc).lower()
    return getattr(exc, "errno", None) in _NO_SPACE or any(t in lowered for t in _NO_SPACE_TEXT)


def one_line(exc: BaseException) -> str:
    """``exc`` as one short line; a full disk says so plainly."""
    if no_space(exc):
        return "no space left on device (or the file size limit was reached)"
    text = str(exc).strip() or type(exc).__name__
    first = text.splitlines()[0].strip()
    return first[:300]


def library_errors() -> tuple[type[Exception], ...]:
    """The exceptions delta-rs, polars, pyarrow and the OS raise for bad data or storage
    (delta-rs also raises plain ``ValueError``/``RuntimeError`` for a few of them)."""
    import polars as pl
    import pyarrow as pa
    from deltalake.exceptions import DeltaError

    return (
        DeltaError,
        OSError,
        pl.exceptions.PolarsError,
        pa.ArrowException,
        ValueError,
        RuntimeError,
    )


#: What a panic report's first line begins with; ``_PANIC`` matches that line's whole start.
_FIRST: Final = b"thread '"
_PANIC: Final = re.compile(rb"^thread '[^']*'( \(\d+\))? panicked at ")


#: The lines of a panic report's backtrace and its closing note (Rust's std format).
_TRACE: Final = re.compile(rb"^(stack backtrace:$|note: |\s+\d+: |\s+at )")


def _may_begin_a_report(part: bytes) -> bool:
    """Whether a line's first part (the rest still being written) may be a report's first."""
    return part.startswith(_FIRST) or _FIRST.startswith(part)


class PanicFilter:
    """Takes Rust's panic reports out of what was written to stderr, fed in pieces: each
    report from its ``thread '...' panicked at`` line to its closing ``note: ...`` line (or
    the piece's end).

    A report can be cut between two pieces (a thread still writing its backtrace when the
    scratch file is drained), so a piece that ends inside a report leaves the next piece to
    begin with that report's rest: its message line if the piece ended on the report's first
    line, then backtrace lines up to the note; a line cut in its middle that is, or may
    begin, a report's waits for the next piece. The first other line ends the report (a
    report without a note, as Rust writes after its first panic, cannot hide what the
    process writes later). This also holds after a piece whose text is dropped
    (:meth:`feed` with ``forward`` false)."""

    def __init__(self) -> None:
        self._rest: str | None = None  # "message" or "trace": a report cut at a piece's end
        self._held = b""  # a report's line cut in the middle

    @property
    def cut(self) -> bool:
        """Whether the last piece ended inside a report."""
        return self._rest is not None or self._held != b""

    def feed(self, text: bytes, *, forward: bool = True) -> bytes:
        out: list[bytes] = []
        inside = False  # in a report (begun in this piece or carried on from the last)
        head = False  # the last line was a report's first
        lines = (self._held + text).splitlines(keepends=True)
        self._held = b""
        for i, line in enumerate(lines):
            if (
                i == len(lines) - 1
                and not line.endswith((b"\n", b"\r"))
                and (inside or self._rest is not None or _may_begin_a_report(line))
            ):
                self._held = line  # still being written, a report's: taken with the next piece
                if not inside and out and out[-1] == b"\n":  # with the empty line before
                    self._held = out.pop() + line
                break
            head = False
            if self._rest == "message":
                self._rest = "trace"
                continue
            if self._rest == "trace":
                self._rest = None
                if _TRACE.match(line):
                    inside = not line.startswith(b"note: ")
                    continue
            if _PANIC.match(line):
                inside = head = True
                if out and out[-1] == b"\n":  # Rust starts a report with an empty line
                    out.pop()
            elif not inside:
                out.append(line)
            elif line.startswith(b"note: "):
                inside = False
        if inside:
            self._rest = "message" if head else "trace"
        return b"".join(out) if forward else b""

    def end(self) -> bytes:
        """At the last drain: a held line that is not the start of a report's first line
        (``thread '...``), to be forwarded; a report's stays held (:attr:`cut`)."""
        held, self._held = self._held, b""
        if self._rest is not None or held.lstrip(b"\n").startswith(_FIRST):
            self._held = held
            return b""
        return held


def without_panics(text: bytes) -> bytes:
    """``text`` (what was written to stderr) without Rust's panic reports (:class:`PanicFilter`)."""
    return PanicFilter().feed(text)


class _Stderr:
    """The process's file descriptor 2 sent to a scratch file while delta-rs or polars work.

    Their Rust threads print a panic's report (``thread 'tokio-rt-worker' panicked at
    ...``, e.g. object_store's upload tasks on a full disk) straight to fd 2, not through
    Python. Inside :meth:`contained` fd 2 goes to a scratch file, which is written back to
    stderr without the panic reports when the work succeeds, and dropped when it fails (its
    error is reported as one line). A full disk's upload tasks may panic a moment after the
    failed call has returned, or while the process exits: after such a failure fd 2 stays
    on the scratch file for the rest of the process, written back (without panic reports)
    at every later block's end and at exit (:meth:`release`; what is written after that is
    dropped); a report still being written when the scratch file is drained is taken out
    of the next drain too (:class:`PanicFilter`). Nested and concurrent blocks share one
    redirection.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._depth = 0
        self._saved = -1
        self._scratch: Any = None
        self._pid = -1
        self._sticky = False
        self._filter = PanicFilter()

    def _enter(self) -> None:
        with self._lock:
            if self._pid != os.getpid():
                self._fresh()
            self._depth += 1
            if self._depth > 1 or self._saved >= 0:
                return
            try:
                sys.stderr.flush()
                self._saved = os.dup(2)
                os.dup2(self._scratch.fileno(), 2)
            except (OSError, ValueError, AttributeError):
                self._saved = -1  # no usable fd 2: leave it alone

    def _fresh(self) -> None:
        """State of its own for this process (a forked child must not share the parent's
        scratch file, and gets its fd 2 back if the parent had it on the scratch)."""
        if self._saved >= 0:
            with contextlib.suppress(OSError):
                os.dup2(self._saved, 2)
                os.close(self._saved)
        if self._scratch is not None:  # the parent's: this process's copy of it is closed
            with contextlib.suppress(OSError):
                self._scratch.close()
        self._depth, self._saved, self._sticky = 0, -1, False
        self._scratch, self._pid = tempfile.TemporaryFile(), os.getpid()
        atexit.register(self._scratch.close)  # closed at exit, not left to the collector
        self._filter = PanicFilter()

    def _exit(self, failure: BaseException | None) -> None:
        with self._lock:
            self._depth -= 1
            if self._saved < 0:
                return
            if failure is not None:
                self._drain(forward=False)
                if no_space(failure):
                    if not self._sticky:
                        atexit.register(self.release)
                    self._sticky = True
            if self._depth > 0:
                return
            self._drain(forward=True)
            if not self._sticky:
                self._restore()

    def _drain(self, *, forward: bool) -> None:
        """Empty the scratch file, writing what it held (less panic reports) to stderr."""
        with contextlib.suppress(OSError, ValueError):
            sys.stderr.flush()
        scratch = self._scratch
        scratch.seek(0)
        text = self._filter.feed(scratch.read(), forward=forward)
        scratch.seek(0)
        scratch.truncate()
        if text:
            with contextlib.suppress(OSError):
                os.write(self._saved, text)

    def _restore(self) -> None:
        saved, self._saved = self._saved, -1
        with contextlib.suppress(OSError, ValueError):
            os.dup2(saved, 2)
        os.close(saved)

    def release(self) -> None:
        """Write back what is left (at exit, after a full disk). fd 2 is not given back:
        delta-rs's upload threads may still panic while the process exits, and Rust writes
        a report in several pieces, so a report begun a moment after the last drain would
        reach the terminal from the piece written after fd 2 was put back on. What is
        written to fd 2 after this goes to the scratch file, which nobody reads."""
        with self._lock:
            if self._saved >= 0 and self._pid == os.getpid():
                self._drain(forward=True)
                with contextlib.suppress(OSError):
                    os.write(self._saved, self._filter.end())

    @contextlib.contextmanager
    def contained(self) -> Iterator[None]:
        self._enter()
        try:
            yield
        except BaseException as exc:
            self._exit(exc)
            raise
        self._exit(None)


_STDERR: Final = _Stderr()


@contextlib.contextmanager
def translated(what: str) -> Iterator[None]:
    """Re-raise a library or OS error inside the block as ``StoreError("<what>: ...")``;
    what the libraries' Rust threads print to stderr meanwhile is dropped if the block
    fails (see :class:`_Stderr`)."""
    try:
        with _STDERR.contained():
            yield
    except StoreError:
        raise
    except library_errors() as exc:
        raise StoreError(f"{what}: {one_line(exc)}") from exc
    except BaseException as exc:
        # polars and delta-rs report some damaged files by a Rust panic, which pyo3 raises
        # as a BaseException (not to be confused with KeyboardInterrupt and the like).
        if type(exc).__name__ != "PanicException":
            raise
        raise StoreError(f"{what}: damaged or truncated file ({one_line(exc)})") from exc
