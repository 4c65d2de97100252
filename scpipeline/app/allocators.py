"""Allocator settings of the processes the app layer runs (the ``scpipe`` command, the DAG's
tasks and the worker processes they start), chosen for bounded memory over raw speed.

A replay or an ingest allocates and frees about the same large buffers group after group.
With their default settings the allocators keep much of that freed memory: polars and
delta-rs each bring a jemalloc, which polars sets to purge freed pages after 0.5 to 1 s
(``_RJEM_MALLOC_CONF``, which polars reads too: ours is appended to its defaults and wins),
and glibc (numpy's arrays) serves blocks of up to 32 MiB from a heap that fragments. Peak
memory then creeps up with the number of groups, that is with the size of the shard. The
settings here make the freed pages go back to the system at once, for some more time spent
in page faults (the measured trade is in ``docs/store.md``).

The glibc thresholds are defaults (a ``MALLOC_*`` variable already in the environment
wins); the jemalloc decay is appended to the variable (its other options stay), and
``SCPIPE_ALLOCATOR=default`` leaves every allocator as it is. jemalloc reads its variable when
its library is loaded, so the setting applies to the current process only if polars and
deltalake are not imported yet (the command line imports this first); processes started
afterwards read it from the environment.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import platform
from typing import Final

#: Opt-out: ``SCPIPE_ALLOCATOR=default`` keeps the libraries' own allocator settings.
OPT_OUT_ENV: Final = "SCPIPE_ALLOCATOR"
#: The variable of the jemalloc that polars and deltalake each link (tikv-jemallocator).
JEMALLOC_ENV: Final = "_RJEM_MALLOC_CONF"
#: Freed pages returned at once.
JEMALLOC_CONF: Final = "dirty_decay_ms:0,muzzy_decay_ms:0"
#: glibc: blocks from 4 MiB up (a group's per-step arrays) get their own mappings, returned
#: when freed; the default threshold grows with the blocks freed, up to 32 MiB, and sends
#: those to the heap, which fragments. Smaller blocks (the per-step temporaries) stay in the
#: heap, where reuse is cheap: a 128 KiB threshold saved little more memory and cost about
#: 10 % more time (shard 0/8 of the 10^5 store, 2 cores).
GLIBC_THRESHOLD_BYTES: Final = 4 * 2**20
_GLIBC_ENV: Final = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
_M_TRIM_THRESHOLD: Final = -1  # mallopt parameters, <malloc.h>
_M_MMAP_THRESHOLD: Final = -3


def configure() -> dict[str, str]:
    """Apply the settings (see the module docstring); the variables this call set."""
    if os.environ.get(OPT_OUT_ENV, "").strip().lower() == "default":
        return {}
    applied: dict[str, str] = {}
    # Appended, not set: a Python parent that imported polars hands its children polars'
    # defaults in this variable, indistinguishable from a user's; the last value of an
    # option wins, so ours decides the decay and any other option there stays.
    conf = os.environ.get(JEMALLOC_ENV, "")
    if not conf.endswith(JEMALLOC_CONF):
        conf = f"{conf},{JEMALLOC_CONF}" if conf else JEMALLOC_CONF
        os.environ[JEMALLOC_ENV] = applied[JEMALLOC_ENV] = conf
    if platform.system() == "Linux" and platform.libc_ver()[0] == "glibc":
        if not any(name in os.environ for name in _GLIBC_ENV):
            for name in _GLIBC_ENV:  # for the processes started from here
                os.environ[name] = applied[name] = str(GLIBC_THRESHOLD_BYTES)
            _mallopt_here()
    return applied


def _mallopt_here() -> None:
    """The glibc thresholds in this process (glibc read the environment at its start)."""
    name = ctypes.util.find_library("c")
    if name is None:
        return
    try:
        libc = ctypes.CDLL(name)
        libc.mallopt(_M_MMAP_THRESHOLD, GLIBC_THRESHOLD_BYTES)
        libc.mallopt(_M_TRIM_THRESHOLD, GLIBC_THRESHOLD_BYTES)
    except (OSError, AttributeError):  # not glibc after all: nothing to set
        return
