"""The store's one exception, and the translation of the libraries' errors into one line."""

from __future__ import annotations

import contextlib
import errno
from collections.abc import Iterator
from typing import Final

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


def one_line(exc: BaseException) -> str:
    """``exc`` as one short line; a full disk says so plainly."""
    code = getattr(exc, "errno", None)
    text = str(exc).strip() or type(exc).__name__
    lowered = text.lower()
    if code in _NO_SPACE or any(t in lowered for t in _NO_SPACE_TEXT):
        return "no space left on device (or the file size limit was reached)"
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


@contextlib.contextmanager
def translated(what: str) -> Iterator[None]:
    """Re-raise a library or OS error inside the block as ``StoreError("<what>: ...")``."""
    try:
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
