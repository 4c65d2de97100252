"""``scpipe ingest``: recordings and questionnaire CSVs into the store.

The inputs are described in data_schema/README.md (log topics, messages and CSV files), the
tables written in ``scpipeline.contract.tables``.

:func:`ingest` expands the given paths (folders are walked, hidden entries skipped; a rosbag2
folder is one source), detects each format from its content, cuts every study recording
into episodes (:mod:`scpipeline.ingest.episodes`) and writes one store part per source:

- part key ``log:<absolute path>`` (``ratings:<path>``, ``subjects:<path>`` for the CSVs);
- manifest entry: path, sha256, size, format, rows per table, episodes, problem counts,
  warnings and the hash of the configuration (mapping + parameters + ingest version);
- an unchanged source (same sha256, same configuration) is not read again and reported as
  ``unchanged``; a changed one replaces exactly its own rows (``Store.write_part`` for the
  CSVs; a log's rows stream through ``Store.prepared_writer``, one episode at a time, so
  memory does not grow with the file, and are committed by ``Store.commit_prepared``).

Bad input never raises: each problem becomes one line ``file: location: reason`` in the
summary and a ``quarantine`` row (at most ``max_problems`` per source, then one row counting
the rest; the manifest holds counts only); complete episodes of a damaged file are kept.
Files met in a folder that are not study logs are reported as ``skipped`` with what they are
(and nothing is written); a file named as a log (``.mcap``, ``.bag``, ``.db3``) that holds
none is data lost (``failed``, with a quarantine row).

Refused before anything is written (:class:`IngestError`, nothing created): a path that does
not exist, a path that is neither a regular file nor a folder (FIFO, device, socket: never
opened), a mapping file or setting that is invalid. Refused per source (status ``refused``,
nothing of it written): a file given by name that is not a log, a CSV without a usable
header, and a recording holding an episode id the store already has from another source
(one recording under two paths or formats), unless ``replace`` is given: then the new source
replaces the old one (within one run, the second copy is always refused). A failed write (a
full disk) fails its source with one line naming the store; that source leaves nothing
behind. ``IngestSummary.exit_code``: 0 all in, 1 something quarantined or lost, 2 a
source refused (docs/ingest.md).

There is no lock: other ingests (of other files) and replays may write the same store at
once (docs/store.md). Every recording is decoded into a *prepared* part (its rows appended,
not committed): in this process, or with ``workers > 1`` in worker processes. This process
then commits the parts in input order, each after the check that its episode ids are no
other source's, made against the committed state at commit time; right after the commit the
check is made again against everything committed before it (a concurrent ingest of a copy),
and the later of two such commits is undone and refused (see :func:`_settle`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import math
import os
import re
import stat
from collections import Counter
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pandas as pd
import polars as pl

from scpipeline.common import parallel
from scpipeline.contract import tables
from scpipeline.core.params import Params, to_dict
from scpipeline.ingest import commonroad, derive, episodes, questionnaires, tracks_csv
from scpipeline.ingest.derive import EpisodeRows
from scpipeline.ingest.episodes import EpisodeCutter, Quarantined
from scpipeline.ingest.mapping import Mapping, identity, load_mapping
from scpipeline.ingest.readers import LogReader, NotALog, Problem, detect, open_log
from scpipeline.store import PartRecord, PartWriter, Store, StoreError, episode_filter

__all__ = [
    "INGEST_VERSION",
    "MAX_PROBLEMS",
    "FileReport",
    "IngestError",
    "IngestSummary",
    "ProgressEvent",
    "expand_paths",
    "ingest",
]

#: Bumped whenever ingest derives rows differently (part of the configuration hash).
INGEST_VERSION = "2"
#: The tables a study log writes to.
_LOG_TABLES = ("episodes", "samples", "decisions", "eeg_bandpower", "quarantine", "sources")
_HASH_BLOCK = 1 << 20
#: Problems listed (printed and stored in ``quarantine``) per source; the rest are counted.
MAX_PROBLEMS = 20

Status = Literal["ingested", "unchanged", "skipped", "failed", "refused"]
_STATUSES: tuple[Status, ...] = ("ingested", "unchanged", "skipped", "failed", "refused")


class _Refused(Exception):
    """This source is refused as a whole (its reason is the message); nothing of it is kept."""


class IngestError(Exception):
    """An ingest that cannot run at all (a missing or non-regular path, a bad mapping file
    or setting, the store unusable or not writable): one line, exit status 2."""


@dataclass(frozen=True)
class ProgressEvent:
    """``kind`` is ``start`` or ``end`` of one file; byte counts are for a progress bar."""

    kind: Literal["start", "end"]
    path: str
    index: int  # 0-based among ``n_files``
    n_files: int
    bytes: int  # this file's size
    bytes_done: int  # all files finished before this event (including this one at "end")
    bytes_total: int
    status: str | None = None  # at "end"


@dataclass
class FileReport:
    path: str
    kind: str  # log, ratings, subjects
    status: Status
    format: str | None = None
    size: int = 0
    episodes: int = 0
    failed: int = 0
    quarantined: int = 0
    algorithms: dict[str, int] = field(default_factory=dict)
    rows: dict[str, int] = field(default_factory=dict)
    reason: str = ""  # why skipped / failed
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


@dataclass
class IngestSummary:
    store: str
    dry_run: bool
    files: list[FileReport] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # run-wide

    @property
    def episodes(self) -> int:
        return sum(f.episodes for f in self.files)

    @property
    def failed_interactions(self) -> int:
        return sum(f.failed for f in self.files)

    @property
    def quarantined(self) -> int:
        return sum(f.quarantined for f in self.files)

    @property
    def per_algorithm(self) -> dict[str, int]:
        c: Counter[str] = Counter()
        for f in self.files:
            c.update(f.algorithms)
        return dict(sorted(c.items()))

    @property
    def problems(self) -> list[str]:
        return [p for f in self.files for p in f.problems]

    @property
    def all_warnings(self) -> list[str]:
        return self.warnings + [f"{f.path}: {w}" for f in self.files for w in f.warnings]

    def count(self, status: Status) -> int:
        return sum(f.status == status for f in self.files)

    @property
    def exit_code(self) -> int:
        """0: every source went in (or was in already) whole; 1: something was quarantined,
        lost or unreadable; 2: a source was refused (nothing of it written)."""
        if self.count("refused"):
            return 2
        return 1 if (self.problems or self.quarantined or self.count("failed")) else 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "store": self.store,
            "dry_run": self.dry_run,
            "exit_code": self.exit_code,
            "episodes": self.episodes,
            "failed_interactions": self.failed_interactions,
            "quarantined": self.quarantined,
            "per_algorithm": self.per_algorithm,
            "status_counts": {s: self.count(s) for s in _STATUSES},
            "files": [dataclasses.asdict(f) for f in self.files],
            "problems": self.problems,
            "warnings": self.all_warnings,
        }

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), indent=2, sort_keys=True, default=str)

    def lines(self) -> list[str]:
        """A human summary: one line per file, then problems and warnings (each once: a file's
        reason is on its own line)."""
        out = []
        shown: set[str] = set()
        for f in self.files:
            what = f"{f.status:9s} {f.path}"
            if f.status in ("ingested", "unchanged") and f.kind == "log":
                algos = ", ".join(f"{a} {n}" for a, n in sorted(f.algorithms.items()))
                what += f": {f.episodes} episodes ({algos}), {f.failed} failed"
                if f.quarantined:
                    what += f", {f.quarantined} quarantined"
            elif f.status in ("ingested", "unchanged"):
                what += f": {f.rows.get(f.kind, 0)} rows"
                if f.quarantined:
                    what += f", {f.quarantined} quarantined"
            elif f.reason:
                what += f": {f.reason}"
                shown.update(q for q in f.problems if q.endswith(f": {f.reason}"))
            out.append(what)
        out += [p for p in self.problems if p not in shown]
        out += [f"warning: {w}" for w in self.all_warnings]
        return out


# ------------------------------------------------------------------------------ sources


_SPLIT_RE = re.compile(r"^(.*)_[0-9]+\.(mcap|db3)$")


def is_bag_dir(path: Path) -> bool:
    """A rosbag2 bag folder: ``metadata.yaml``, or nothing but split storage files
    ``<name>_<n>.mcap|db3`` of one ``<name>``.

    ``readers.detect`` calls any folder holding ``.mcap``/``.db3`` files a ``ros2-dir``; a
    folder of separate recordings (``S01-1.mcap``, ``S02-1.mcap``) is walked instead.
    """
    if not path.is_dir() or detect(path) != "ros2-dir":
        return False
    if (path / "metadata.yaml").is_file():
        return True
    entries = [q for q in path.iterdir() if not q.name.startswith(".")]
    if not entries or not all(q.is_file() for q in entries):
        return False
    prefixes = {m.group(1) if (m := _SPLIT_RE.match(q.name)) else None for q in entries}
    return None not in prefixes and len(prefixes) == 1


def expand_paths(paths: Iterable[Path], exclude: Iterable[Path] = ()) -> list[Path]:
    """Sources in order: files as given, folders walked (sorted, hidden entries skipped).

    A folder that is a rosbag2 bag (:func:`is_bag_dir`) is one source.
    Paths are made absolute and resolved; duplicates are dropped; ``exclude`` is left out.
    """
    skip = {Path(p).resolve() for p in exclude}
    out: list[Path] = []
    seen: set[Path] = set()

    def add(p: Path) -> None:
        # A symlink to a FIFO or device keeps its name: it is refused under that name.
        rp = p.resolve() if irregular(p) is None else p.absolute()
        if rp not in seen and rp not in skip:
            seen.add(rp)
            out.append(rp)

    for raw in paths:
        p = Path(raw)
        if p.is_dir() and not is_bag_dir(p):
            for root, dirs, files in os.walk(p):
                rootp = Path(root)
                dirs.sort()
                keep = []
                for d in dirs:
                    if d.startswith("."):
                        continue
                    if is_bag_dir(rootp / d):
                        add(rootp / d)
                    else:
                        keep.append(d)
                dirs[:] = keep
                for name in sorted(files):
                    if not name.startswith("."):
                        add(rootp / name)
        else:
            add(p)
    return out


def _sha256(path: Path) -> tuple[str, int]:
    """Content hash and size; a folder hashes its files' relative names and contents."""
    h = hashlib.sha256()
    size = 0
    files = sorted(q for q in path.rglob("*") if q.is_file()) if path.is_dir() else [path]
    for q in files:
        if path.is_dir():
            h.update(str(q.relative_to(path)).encode("utf-8", "surrogateescape") + b"\0")
        with q.open("rb") as f:
            while block := f.read(_HASH_BLOCK):
                h.update(block)
                size += len(block)
    return h.hexdigest(), size


_KINDS_OF_FILE = (
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISSOCK, "a socket"),
)


def irregular(path: Path) -> str | None:
    """Why ``path`` is not read: it is (or, in a folder, holds; also behind a symlink) a FIFO,
    a device or a socket, which could block or never end. None for a regular file, a folder
    of regular files and folders, or a path that does not exist."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if stat.S_ISDIR(mode):
        for q in sorted(path.rglob("*")):
            why = irregular(q) if not q.is_dir() else None
            if why is not None:
                return f"holds {q.relative_to(path)}, {why}"
        return None
    for test, what in _KINDS_OF_FILE:
        if test(mode):
            target = f"a symlink to {os.readlink(path)}, " if path.is_symlink() else ""
            return f"{target}{what}, not a regular file: not read"
    return None


def _no_space(exc: BaseException) -> bool:
    """Whether ``exc`` (or what caused it) says the disk is full or a size limit was met."""
    seen: BaseException | None = exc
    while seen is not None:
        if getattr(seen, "errno", None) in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
            return True
        text = str(seen).lower()
        if any(t in text for t in ("no space left", "quota exceeded", "file too large")):
            return True
        seen = seen.__cause__ or seen.__context__
    return False


def _size(path: Path) -> int:
    try:
        if path.is_dir():
            return sum(q.stat().st_size for q in path.rglob("*") if q.is_file())
        return path.stat().st_size
    except OSError:
        return 0


def _config_hash(mapping: Mapping, params: Params, max_gap_s: float, max_problems: int) -> str:
    what: dict[str, Any] = {
        "version": INGEST_VERSION,
        "mapping": mapping.canonical,
        "params": to_dict(params),
    }
    # Defaults hash as before, so that a store is not read again only for them.
    if max_gap_s != episodes.MAX_GAP_S:
        what["max_gap_s"] = max_gap_s
    if max_problems != MAX_PROBLEMS:
        what["max_problems"] = max_problems
    text = json.dumps(what, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    if len(text) > 300:
        text = text[:297] + "..."
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


# ------------------------------------------------------------------------------ frames


@dataclass(frozen=True)
class _Compact:
    """An episode's rows as frames, ready to append to its file's part."""

    episode_id: str
    episode: dict[str, Any]
    samples: pl.DataFrame
    decisions: pl.DataFrame
    eeg: pl.DataFrame


def _compact(ep: EpisodeRows) -> _Compact:
    return _Compact(
        ep.episode_id,
        ep.episode,
        derive.samples_frame([ep.samples]),
        tables.table("decisions").frame(ep.decisions),
        tables.table("eeg_bandpower").frame(ep.eeg),
    )


# ------------------------------------------------------------------------------ ingest


@dataclass
class _Run:
    store: Store | None
    manifest: dict[str, Any]
    summary: IngestSummary
    mapping: Mapping
    params: Params
    config_hash: str
    dry_run: bool
    replace: bool = False
    max_problems: int = MAX_PROBLEMS
    max_gap_s: float = episodes.MAX_GAP_S
    named: set[Path] = field(default_factory=set)  # files given by name (not met in a walk)
    subjects_table: set[str] = field(default_factory=set)  # subject ids of ``subjects``
    known_subjects: set[str] = field(default_factory=set)  # subject ids of ``episodes``
    known_episodes: dict[str, str] = field(default_factory=dict)  # episode_id -> source
    this_run: set[str] = field(default_factory=set)  # sources written by this run
    #: In a decoding run (one recording, see ``_decode``): the file's part prepared (rows
    #: appended, not committed), and whether its old part is to go.
    prepared: PartRecord | None = None
    remove: bool = False


def ingest(
    paths: Sequence[Path],
    store_dir: Path | str,
    *,
    ratings: Path | None = None,
    subjects: Path | None = None,
    mapping: Path | None = None,
    dry_run: bool = False,
    params: Params | None = None,
    progress: Callable[[ProgressEvent], None] | None = None,
    workers: int = 1,
    replace: bool = False,
    max_problems: int = MAX_PROBLEMS,
    max_gap_s: float = episodes.MAX_GAP_S,
) -> IngestSummary:
    """Ingest recordings (files or folders) and the questionnaire CSVs into ``store_dir``
    (a folder, or a URL the store accepts: docs/store.md).

    Raises :class:`IngestError` only when nothing can be ingested: a path that does not
    exist or is not a regular file or folder, an invalid mapping file or setting, an
    unusable store (or one that cannot be created: a full disk). Nothing is created before
    these checks; a write that fails later fails its source only (``failed``, nothing of it
    written). Every problem with the input itself is reported in the returned
    :class:`IngestSummary`. ``dry_run`` reads and derives everything but writes nothing
    (the store is not created). ``workers > 1`` decodes the recordings in that many
    processes; the store and the summary are those of ``workers=1``.
    ``replace``: a source may take over episode ids that another source stored earlier (that
    source's rows are removed). ``max_problems`` (>= 1): problems listed per source.
    ``max_gap_s`` (s, > 0): the longest gap in an episode's states that is interpolated.
    """
    p = params or Params()
    if isinstance(max_problems, bool) or not isinstance(max_problems, int) or max_problems < 1:
        raise IngestError(f"max_problems must be a whole number >= 1, not {max_problems!r}")
    if not (isinstance(max_gap_s, int | float) and math.isfinite(max_gap_s) and max_gap_s > 0):
        raise IngestError(f"max_gap_s must be a finite number of seconds > 0, not {max_gap_s!r}")
    _check_paths([*paths, *(q for q in (ratings, subjects) if q is not None)])
    try:
        mp = load_mapping(mapping) if mapping is not None else identity()
    except ValueError as exc:
        raise IngestError(f"invalid mapping file: {exc}") from None
    extra = [q for q in (ratings, subjects) if q is not None]
    sources = expand_paths(paths, exclude=extra)
    try:
        if dry_run:
            store = Store(store_dir) if Store.exists(store_dir) else None
        else:
            store = Store.create(store_dir)
        manifest = store.manifest() if store is not None else {"parts": {}}
    except (StoreError, OSError) as exc:
        where = Store.location(store_dir)
        raise IngestError(f"cannot open the store {where}: {_one_line(exc)}") from None
    summary = IngestSummary(Store.location(store_dir), dry_run)
    run = _Run(
        store,
        manifest,
        summary,
        mp,
        p,
        _config_hash(mp, p, max_gap_s, max_problems),
        dry_run,
        replace,
        max_problems,
        max_gap_s,
        {Path(q).resolve() for q in paths if not Path(q).is_dir()},
    )
    return _ingest_all(run, sources, ratings, subjects, progress, workers)


def _check_paths(paths: Iterable[Path]) -> None:
    """Refuse the run (:class:`IngestError`) for a path that does not exist or that is not a
    regular file or folder, before anything is created or opened."""
    given = [Path(q).absolute() for q in paths]
    missing = [str(q) for q in given if not q.exists()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise IngestError(f"{missing[0]}: no such file or directory{more}; nothing ingested")
    for q in given:
        why = None if q.is_dir() else irregular(q)  # a folder's entries: each in its turn
        if why is not None:
            raise IngestError(f"{q}: {why}; nothing ingested")


def _write_failed(store: str, exc: BaseException) -> str:
    """The one line of a failed write to the store (what it held before is kept)."""
    what = "no space left on device (or a file size limit)" if _no_space(exc) else _one_line(exc)
    return f"cannot write to the store {store}: {what}; it keeps what it held before"


def _write_failure(run: _Run, report: FileReport, exc: BaseException) -> FileReport:
    """``report`` as failed by a write to the store (nothing of the source was written)."""
    report.status = "failed"
    report.reason = _write_failed(run.summary.store, exc) + " (without this file)"
    report.problems = [f"{report.path}: {report.reason}"]
    return report


def _ingest_all(
    run: _Run,
    sources: list[Path],
    ratings: Path | None,
    subjects: Path | None,
    progress: Callable[[ProgressEvent], None] | None,
    workers: int = 1,
) -> IngestSummary:
    _load_known(run)
    csvs = [(q, kind) for q, kind in ((subjects, "subjects"), (ratings, "ratings")) if q]
    all_files = [*sources, *(Path(q).absolute() for q, _ in csvs)]
    sizes = [_size(q) for q in all_files]
    total = sum(sizes)
    done = 0
    jobs = [_job(run, src) for src in sources]
    if workers > 1 and len(jobs) > 1:
        decoded = _decode_parallel(jobs, workers)
    else:
        decoded = (_decode(job, run.store) for job in jobs)
    for i, src in enumerate(all_files):
        if progress is not None:
            progress(ProgressEvent("start", str(src), i, len(all_files), sizes[i], done, total))
        if i < len(sources):
            report = _settle(run, src, next(decoded))
        else:
            report = _ingest_csv(run, src, csvs[i - len(sources)][1])
        run.summary.files.append(report)
        done += sizes[i]
        if progress is not None:
            progress(
                ProgressEvent(
                    "end", str(src), i, len(all_files), sizes[i], done, total, report.status
                )
            )
    return run.summary


@contextlib.contextmanager
def _log_writer(run: _Run, key: str) -> Iterator[PartWriter | None]:
    """The part writer of one recording, which prepares the part (``run.prepared``: rows
    appended, nothing committed) for :func:`_settle` to commit; ``None`` without a store or
    in a dry run."""
    if run.store is None or run.dry_run:
        yield None
        return
    w = run.store.prepared_writer(key)
    try:
        yield w
    except BaseException:
        w.abort()
        raise
    run.prepared = w.prepare()


@dataclass(frozen=True)
class _Job:
    """What decoding one recording needs (sent to a worker process): the store's location
    (``None``: a dry run), the file's committed part if any, and the run's settings."""

    uri: str | None
    parts: dict[str, Any]
    mapping: Mapping
    params: Params
    config_hash: str
    max_problems: int
    max_gap_s: float
    named: bool  # given by name (not met in a walk)
    path: Path


@dataclass(frozen=True)
class _Decoded:
    """What decoding hands back for one recording: its report, its part prepared (``None``:
    nothing to write), whether its old part is to go, and the episode ids and subjects it
    holds, in order (for the checks against the other sources, made by :func:`_settle`)."""

    report: FileReport
    prepared: PartRecord | None
    remove: bool
    episodes: list[str]
    subjects: set[str]


def _job(run: _Run, path: Path) -> _Job:
    key = f"log:{path}"
    old = run.manifest["parts"].get(key)
    return _Job(
        run.store.uri if run.store is not None and not run.dry_run else None,
        {key: old} if old is not None else {},
        run.mapping,
        run.params,
        run.config_hash,
        run.max_problems,
        run.max_gap_s,
        path in run.named,
        path,
    )


def _decode(job: _Job, store: Store | None = None) -> _Decoded:
    """:func:`_ingest_log` of one recording, preparing its part (no commit); in this
    process (``store``) or in a worker (which opens the store at ``job.uri``)."""
    if store is None and job.uri is not None:
        store = Store(job.uri)
    dry_run = job.uri is None
    run = _Run(
        store,
        {"parts": dict(job.parts)},
        IngestSummary(job.uri or "", dry_run),
        job.mapping,
        job.params,
        job.config_hash,
        dry_run,
        max_problems=job.max_problems,
        max_gap_s=job.max_gap_s,
        named={job.path} if job.named else set(),
    )
    report = _ingest_log(run, job.path)
    return _Decoded(report, run.prepared, run.remove, list(run.known_episodes), run.known_subjects)


def _decode_parallel(jobs: list[_Job], workers: int) -> Iterator[_Decoded]:
    """The recordings decoded by ``workers`` processes, in input order (lazily)."""
    with parallel.process_pool(min(workers, len(jobs))) as pool:
        yield from pool.map(_decode, jobs)


def _settle(run: _Run, path: Path, decoded: _Decoded) -> FileReport:
    """Commit one decoded recording, in input order, as the only writer would.

    Its episode ids are checked (:func:`_claims`) against the sources committed now and
    those of this run: one held by another source refuses it (its prepared rows deleted),
    unless ``replace``. Without a lock another ingest may commit a copy between that check
    and this commit, so the check is made again inside the commit against everything
    committed before it (the ``_parts`` version before this one): of two commits of one
    recording the later is undone and refused, whatever order the two processes checked
    in. The sources it replaces are removed inside the commit too (a failed removal undoes
    it), so both are never left. A failed write fails the source, with nothing of it kept.
    """
    report = decoded.report
    try:
        replaced = _claims(run, path, decoded.episodes, _committed(run, decoded.episodes))
    except _Refused as exc:
        _discard(run, decoded.prepared)
        return _refuse(report, str(exc))
    except StoreError as exc:
        _discard(run, decoded.prepared)
        return _write_failure(run, report, exc)

    def check(version: int) -> None:
        before = _committed(run, decoded.episodes, version - 1)
        replaced.update(_claims(run, path, decoded.episodes, before, replaced))
        _remove_replaced(run, replaced, report)

    try:
        if decoded.remove and run.store is not None:
            run.store.remove_part(f"log:{path}", missing_ok=True)
            run.manifest["parts"].pop(f"log:{path}", None)
        if decoded.prepared is not None and run.store is not None:
            run.store.commit_prepared(decoded.prepared, check=check)
        else:
            _remove_replaced(run, replaced, report)  # a dry run says what it would replace
    except _Refused as exc:
        return _refuse(report, str(exc))
    except (StoreError, OSError) as exc:
        return _write_failure(run, report, exc)
    for eid in decoded.episodes:
        run.known_episodes[eid] = str(path)
    run.known_subjects.update(decoded.subjects)
    if report.status == "ingested":
        run.this_run.add(str(path))
    return report


def _discard(run: _Run, prepared: PartRecord | None) -> None:
    if prepared is not None and run.store is not None:
        run.store.discard_prepared(prepared)


def _committed(run: _Run, episode_ids: list[str], version: int | None = None) -> dict[str, str]:
    """``{episode_id: source}`` of the committed episodes among ``episode_ids``: now, or at
    ``_parts`` version ``version``; in a dry run (nothing commits), what this run knows."""
    if run.store is None or run.dry_run or not episode_ids:
        return {e: run.known_episodes[e] for e in episode_ids if e in run.known_episodes}
    if version is not None and version < 0:
        return {}
    snap = run.store.snapshot(version)
    df = snap.read("episodes", ["episode_id", "source"], episode_filter("episodes", episode_ids))
    if df.height == 0:
        return {}
    return {str(e): str(src) for e, src in df.select("episode_id", "source").iter_rows()}


def _load_known(run: _Run) -> None:
    if run.store is None:
        return
    try:
        eps = run.store.read("episodes")
    except (StoreError, pl.exceptions.PolarsError):
        return
    if eps.height and {"episode_id", "subject_id", "source"} <= set(eps.columns):
        for eid, sid, src in eps.select("episode_id", "subject_id", "source").iter_rows():
            run.known_episodes[str(eid)] = str(src)
            run.known_subjects.add(str(sid))
    with contextlib.suppress(StoreError, pl.exceptions.PolarsError):
        subj = run.store.read("subjects")
        if "subject_id" in subj.columns:
            run.subjects_table.update(str(s) for s in subj["subject_id"].to_list())


def _entry_report(path: Path, kind: str, entry: dict[str, Any]) -> FileReport:
    return FileReport(
        path=str(path),
        kind=kind,
        status="unchanged",
        format=entry.get("format"),
        size=int(entry.get("size", 0)),
        episodes=int(entry.get("episodes", 0)),
        failed=int(entry.get("failed", 0)),
        quarantined=int(entry.get("quarantined", 0)),
        algorithms=dict(entry.get("algorithms", {})),
        rows=dict(entry.get("rows", {})),
        warnings=list(entry.get("warnings", [])),
    )


def _strip_name(location: str, name: str) -> str:
    prefix = f"{name}: "
    return location[len(prefix) :] if location.startswith(prefix) else location


def _ingest_log(run: _Run, path: Path) -> FileReport:
    key = f"log:{path}"
    report = FileReport(str(path), "log", "failed")
    try:
        if not path.exists():
            report.reason = "no such file or directory"
            report.problems.append(f"{path}: {report.reason}")
            return report
        why = irregular(path)
        if why is not None:  # before hashing: reading a FIFO or /dev/zero never ends
            return _refuse(report, why)
        sha, size = _sha256(path)
        report.size = size
        old = run.manifest["parts"].get(key)
        if (
            old is not None
            and old.get("sha256") == sha
            and old.get("config_hash") == run.config_hash
        ):
            return _entry_report(path, "log", old)
        return _read_log(run, path, key, sha, size, report)
    except _Refused as exc:
        return _refuse(report, str(exc))
    except (OSError, StoreError) as exc:
        if isinstance(exc, StoreError) or _no_space(exc):
            return _write_failure(run, report, exc)
        report.status = "failed"
        report.reason = f"cannot read: {exc.strerror or exc}"
        report.problems.append(f"{path}: {report.reason}")
        return report
    except Exception as exc:  # never a traceback for one bad file: record and go on
        if _no_space(exc):
            return _write_failure(run, report, exc)
        report.status = "failed"
        report.reason = f"unexpected error: {_one_line(exc)}"
        report.problems.append(f"{path}: {report.reason}")
        return report


def _refuse(report: FileReport, reason: str) -> FileReport:
    """``report`` as refused for ``reason`` (nothing of the source is written)."""
    report.status = "refused"
    report.reason = reason
    report.problems, report.warnings = [f"{report.path}: {reason}"], []
    report.episodes = report.failed = report.quarantined = 0
    report.algorithms, report.rows = {}, {}
    return report


def _skip(run: _Run, key: str, report: FileReport, reason: str) -> FileReport:
    report.status = "skipped"
    report.reason = reason
    if key in run.manifest["parts"] and run.store is not None and not run.dry_run:
        # The path held a study log before; it no longer does: its rows go.
        run.remove = True  # by _settle, in input order
        run.manifest["parts"].pop(key)
        report.warnings.append("was a study log before: its old rows were removed")
    return report


def _not_a_log(
    run: _Run, path: Path, key: str, sha: str, size: int, report: FileReport, exc: NotALog
) -> FileReport:
    """A source that is no log: lost data if its name says it is one (``failed``, with a
    quarantine row unless the store holds an earlier version's rows, which are kept);
    refused if given by name; else skipped."""
    if exc.problem is not None:
        report.format = exc.kind
        quarantine = _quarantine(report, path, [exc.problem], run.max_problems)
        report.status, report.reason = "failed", exc.problem.reason
        if key in run.manifest["parts"]:
            report.warnings.append("the rows of its earlier version are kept")
        else:
            frame = tables.table("quarantine").frame(quarantine)
            report.rows = {"quarantine": frame.height}
            with _log_writer(run, key) as w:
                if w is not None:
                    w.append("quarantine", frame)
                    w.set_entry(_log_entry(path, sha, size, report, run))
        return report
    reason = f"not a log: {exc.kind} ({exc.reason})"
    if path in run.named:
        return _refuse(report, reason)
    return _skip(run, key, report, reason)


def _log_entry(path: Path, sha: str, size: int, report: FileReport, run: _Run) -> dict[str, Any]:
    """The manifest entry of an ingested log file (every source kind shares these keys)."""
    return {
        "kind": "log",
        "path": str(path),
        "sha256": sha,
        "size": size,
        "format": report.format,
        "config_hash": run.config_hash,
        "episodes": report.episodes,
        "failed": report.failed,
        "quarantined": report.quarantined,
        "algorithms": report.algorithms,
        "warnings": report.warnings,
    }


def _read_log(
    run: _Run, path: Path, key: str, sha: str, size: int, report: FileReport
) -> FileReport:
    try:
        log = open_log(path)
    except NotALog as exc:
        if exc.kind == "commonroad-xml" or (exc.kind == "csv" and tracks_csv.is_tracks_csv(path)):
            return _read_realdata(run, path, key, sha, size, report, exc.kind)
        return _not_a_log(run, path, key, sha, size, report, exc)
    with log:
        report.format = log.format
        topics = log.topics()
        sources = run.mapping.source_topics()
        event_src = run.mapping.source_for("/episode/event") or "/episode/event"
        if event_src not in topics:
            found = ", ".join(sorted(topics)) or "none"
            what = "/episode/event topic"
            if event_src != "/episode/event":
                what += f" (mapped from {event_src})"
            reason = f"not a study log: no {what}; topics found: {found}"
            if path in run.named:
                return _refuse(report, reason)
            return _skip(run, key, report, reason)
        # Streaming: each episode's rows go to the store (invisible) as it is cut, so
        # memory holds one episode whatever the file size; the part is prepared (all rows
        # appended) only when the block ends without an error, and committed by _settle.
        with _log_writer(run, key) as writer:
            kept = _stream_episodes(run, path, sha, size, log, sources, topics, writer, report)
    for ep in kept:
        run.known_episodes[str(ep["episode_id"])] = str(path)
        run.known_subjects.add(str(ep["subject_id"]))
    report.status = "ingested"
    return report


def _claims(
    run: _Run,
    path: Path,
    episode_ids: list[str],
    committed: dict[str, str],
    replaced: set[str] | frozenset[str] = frozenset(),
) -> set[str]:
    """The sources that ``path`` replaces: those other than itself and ``replaced`` holding
    one of its ``episode_ids`` in ``committed`` (``{episode_id: source}``). Raises
    :class:`_Refused` for one of them unless ``replace`` is given and it was not written by
    this run (within one run, the second copy is always refused)."""
    out: set[str] = set()
    twice = "one recording under two paths (a copy, or another format) would count twice"
    for eid in episode_ids:
        other = committed.get(eid)
        if other is None or other == str(path) or other in replaced or other in out:
            continue
        if other in run.this_run:
            raise _Refused(
                f"episode {eid} was read from {other} in this run: {twice}; ingest only one of them"
            )
        if not run.replace:
            raise _Refused(
                f"episode {eid} is already in the store from {other}: {twice}; "
                f"give --replace to replace {other} by this file"
            )
        out.add(other)
    for eid, other in committed.items():
        if other in out:
            run.known_episodes.setdefault(eid, other)
    return out


def _remove_replaced(run: _Run, replaced: set[str], report: FileReport) -> None:
    """Remove the sources this one replaces (after it was committed: nothing is ever
    missing; see :func:`_settle`)."""
    for other in sorted(replaced):
        gone = [e for e, src in run.known_episodes.items() if src == other]
        verb = "would replace" if run.dry_run else "replaces"
        report.warnings.append(f"{verb} {other} (its {len(gone)} episodes)")
        if run.dry_run:
            continue
        key = f"log:{other}"
        if run.store is not None:
            run.store.remove_part(key, missing_ok=True)
        run.manifest["parts"].pop(key, None)
        for e in gone:
            run.known_episodes.pop(e)


def _stream_episodes(
    run: _Run,
    path: Path,
    sha: str,
    size: int,
    log: LogReader,
    sources: Iterable[str],
    topics: Iterable[str],
    writer: PartWriter | None,
    report: FileReport,
) -> list[dict[str, Any]]:
    """Cut ``log`` into episodes, appending each one's rows to ``writer`` (if any) as it
    comes; then the episodes and quarantine tables and the manifest entry. Returns the kept
    episodes' rows (one dict each: the only per-episode state kept to the end); whether
    their ids belong to another source is checked by :func:`_settle`."""
    mapper = run.mapping.mapper()
    cutter = EpisodeCutter(str(path), run.params, max_gap_s=run.max_gap_s)
    wanted = set(sources) & set(topics)

    def stream() -> Iterable[Any]:
        for msg in log.messages(wanted):
            yield from mapper.apply(msg)

    # The reader yields only the mapped topics: the identity mapping has nothing to do.
    messages = log.messages(wanted) if run.mapping.is_identity else stream()
    kept: list[dict[str, Any]] = []
    bad: list[Quarantined] = []
    duplicates: list[Quarantined] = []
    seen: set[str] = set()
    rows = dict.fromkeys(_LOG_TABLES, 0)
    for item in cutter.run(messages):
        if not isinstance(item, EpisodeRows):
            bad.append(item)
            continue
        # duplicate episode ids within the file (another source's: see _settle)
        if item.episode_id in seen:
            duplicates.append(
                Quarantined(f"episode {item.episode_id}", "duplicate episode id in this recording")
            )
            continue
        seen.add(item.episode_id)
        kept.append(_append_episode(item, writer, rows))
    problems: list[Problem] = [
        Problem(_strip_name(pr.location, path.name), pr.reason) for pr in log.problems
    ]
    problems += [Problem(f"topic {t} ({n} messages)", r) for (t, r), n in mapper.trouble.items()]
    problems += cutter.problems
    if not kept and not problems and not bad:
        problems.append(Problem("topic /episode/event", "no episode events: nothing recorded"))
    quarantine = _quarantine(report, path, [*problems, *bad, *duplicates], run.max_problems)
    report.warnings += _bounded(cutter.warnings, run.max_problems, "warnings")
    report.episodes = len(kept)
    report.failed = sum(bool(ep["failed"]) for ep in kept)
    report.algorithms = dict(sorted(Counter(str(ep["algorithm"]) for ep in kept).items()))
    episodes = tables.table("episodes").frame(kept)
    quarantine_df = tables.table("quarantine").frame(quarantine)
    source = _source_frame(path, log)
    rows["episodes"], rows["quarantine"] = episodes.height, quarantine_df.height
    rows["sources"] = source.height
    report.rows = {t: n for t, n in rows.items() if n}
    if writer is not None:
        writer.append("episodes", episodes)
        writer.append("quarantine", quarantine_df)
        writer.append("sources", source)
        writer.set_entry(_log_entry(path, sha, size, report, run))
    return kept


def _source_frame(path: Path, log: LogReader) -> pl.DataFrame:
    """The log's ``sources`` row: its format and metadata records (the study's parameters
    travel in them), as canonical JSON."""
    meta = json.dumps(log.metadata(), sort_keys=True, ensure_ascii=False)
    return tables.table("sources").frame(
        [{"source": str(path), "format": log.format, "metadata": meta}]
    )


def _append_episode(
    item: EpisodeRows, writer: PartWriter | None, rows: dict[str, int]
) -> dict[str, Any]:
    """Append the episode's per-step rows to ``writer`` (if any), counted in ``rows``; its
    ``episodes`` row."""
    ep = _compact(item)  # compact at once: memory ~ the rows, not Python dicts
    for table, df in (
        ("samples", ep.samples),
        ("decisions", ep.decisions),
        ("eeg_bandpower", ep.eeg),
    ):
        rows[table] += df.height
        if writer is not None:
            writer.append(table, df)
    return ep.episode


def _read_realdata(
    run: _Run, path: Path, key: str, sha: str, size: int, report: FileReport, kind: str
) -> FileReport:
    """Real recorded traffic (CommonRoad XML or INTERACTION track CSV): crossing pairs."""
    if kind == "commonroad-xml":
        scenario_id, tracks, problems = commonroad.read_commonroad(path)
        report.format = "commonroad-xml"
    else:
        scenario_id, tracks, problems = tracks_csv.read_tracks_csv(path)
        report.format = "tracks-csv"
    pairs, pair_problems, notes = commonroad.derive_pairs(
        scenario_id, tracks, str(path), run.params
    )
    problems = problems + pair_problems
    if not pairs and not problems:
        return _skip(
            run,
            key,
            report,
            f"real traffic ({report.format}, {len(tracks)} motor vehicles): "
            "no crossing pair of vehicles",
        )
    kept = pairs  # episode ids are unique within a scenario by construction
    quarantine = _quarantine(report, path, problems, run.max_problems)
    report.warnings += _bounded(notes, run.max_problems, "warnings")
    report.episodes = len(kept)
    report.failed = sum(bool(p.rows.episode["failed"]) for p in kept)
    report.algorithms = {"human": len(kept)} if kept else {}
    frames = {
        "episodes": tables.table("episodes").frame([p.rows.episode for p in kept]),
        "samples": derive.samples_frame([p.rows.samples for p in kept]),
        "paths": tables.table("paths").frame([r for p in kept for r in p.paths]),
        "crossings": tables.table("crossings").frame([p.crossing for p in kept]),
        "quarantine": tables.table("quarantine").frame(quarantine),
    }
    report.rows = {t: df.height for t, df in frames.items() if df.height}
    licence = (
        commonroad.LICENCE_IND
        if "inD" in _source_attr(path)
        else "not recorded in the file: see the data set's own terms"
    )
    entry = {**_log_entry(path, sha, size, report, run), "realdata": True, "licence": licence}
    if run.store is not None and not run.dry_run:
        with _log_writer(run, key) as w:
            assert w is not None
            w.append_all(frames)
            w.set_entry(entry)
    for p in kept:
        run.known_episodes[p.rows.episode_id] = str(path)
    report.status = "ingested"
    return report


def _quarantine(
    report: FileReport, path: Path, found: Sequence[Problem | Quarantined], limit: int
) -> list[dict[str, Any]]:
    """The ``quarantine`` rows of what ``path`` held that was refused or unreadable: the
    first ``limit``, then one row counting the rest; the report lists the same as its
    problems (``file: location: reason``) and counts them all in ``quarantined``."""
    rows = [
        {"source": str(path), "location": q.location, "reason": q.reason} for q in found[:limit]
    ]
    if len(found) > limit:
        rows.append(
            {
                "source": str(path),
                "location": "file",
                "reason": f"{len(found) - limit} more problems, not listed (the first "
                f"{limit} are; see --max-problems)",
            }
        )
    report.problems = [f"{path}: {q['location']}: {q['reason']}" for q in rows]
    report.quarantined = len(found)
    return rows


def _bounded(lines: Sequence[str], limit: int, what: str) -> list[str]:
    """The first ``limit`` of ``lines``, then one line counting the rest."""
    if len(lines) <= limit:
        return list(lines)
    return [*lines[:limit], f"{len(lines) - limit} more {what}, not listed"]


def _source_attr(path: Path) -> str:
    """The scenario's ``source`` attribute (CommonRoad root), '' if none."""
    if path.suffix.lower() != ".xml":
        return ""
    try:
        import xml.etree.ElementTree as ET

        for _ev, elem in ET.iterparse(path, events=("start",)):
            return str(elem.get("source", ""))
    except (ET.ParseError, OSError):
        return ""
    return ""


def _ingest_csv(run: _Run, path: Path, kind: str) -> FileReport:
    key = f"{kind}:{path}"
    report = FileReport(str(path), kind, "failed", format="csv")
    try:
        if not path.exists():
            report.reason = "no such file"
            report.problems.append(f"{path}: {report.reason}")
            return report
        why = "a folder, not a CSV file" if path.is_dir() else irregular(path)
        if why is not None:
            return _refuse(report, why)
        sha, size = _sha256(path)
        report.size = size
        if kind == "ratings":
            # Subjects must be in the subjects table (subjects.csv); without one, in episodes.
            subjects = run.subjects_table or run.known_subjects
            known_s = sorted(subjects) if subjects else None
            known_e = sorted(run.known_episodes) if run.known_episodes else None
            if known_e is None:
                checked = "subjects checked" if subjects else "subjects and episodes not checked"
                report.warnings.append(f"no episodes in the store: the ratings' {checked}")
            elif not run.subjects_table:
                report.warnings.append(
                    "no subjects table in the store: the ratings' subjects were checked "
                    "against the episodes only (ingest subjects.csv first)"
                )
            df, csv_problems = questionnaires.read_ratings(
                path, known_subjects=known_s, known_episodes=known_e
            )
            known_hash = hashlib.sha256(json.dumps([known_s, known_e]).encode()).hexdigest()
            frame = _csv_frame(df, tables.table("ratings"))
        else:
            df, csv_problems = questionnaires.read_subjects(path)
            known_hash = ""
            frame = _csv_frame(df, tables.table("subjects"))
        if frame.height == 0 and csv_problems and all(cp.row is None for cp in csv_problems):
            # Nothing of the file could be read (no usable header, binary data...): it is
            # not a table of this kind at all.
            return _refuse(report, f"not a {kind} table: {csv_problems[0].reason}")
        problems = [_csv_problem(cp) for cp in csv_problems]
        quarantine = _quarantine(report, path, problems, run.max_problems)
        frames = {kind: frame, "quarantine": tables.table("quarantine").frame(quarantine)}
        report.rows = {t: df.height for t, df in frames.items() if df.height}
        entry = {
            "kind": kind,
            "path": str(path),
            "sha256": sha,
            "size": size,
            "format": "csv",
            "config_hash": run.config_hash,
            "known_hash": known_hash,
            "quarantined": report.quarantined,
            "warnings": report.warnings,
        }
        old = run.manifest["parts"].get(key)
        unchanged = old is not None and all(old.get(k) == v for k, v in entry.items())
        if run.store is not None and not run.dry_run and not unchanged:
            run.store.write_part(key, frames, entry)
        if kind == "subjects":
            run.subjects_table.update(str(s) for s in frame["subject_id"].to_list())
        report.status = "unchanged" if unchanged else "ingested"
        return report
    except Exception as exc:  # never a traceback for one bad file: record and go on
        if isinstance(exc, StoreError) or _no_space(exc):
            return _write_failure(run, report, exc)
        report.status = "failed"
        report.reason = f"unexpected error: {_one_line(exc)}"
        report.problems.append(f"{path}: {report.reason}")
        return report


def _csv_problem(cp: questionnaires.CsvProblem) -> Problem:
    """A CSV problem located by its row and column (``file`` if neither)."""
    loc = []
    if cp.row is not None:
        loc.append(f"row {cp.row}")
    if cp.column is not None:
        loc.append(f"column {cp.column}")
    return Problem(", ".join(loc) or "file", cp.reason)


def _csv_frame(df: pd.DataFrame, table: tables.Table) -> pl.DataFrame:
    """The table's rows of ``df``; the file's other columns go to ``extra``, as a JSON object
    of their text (empty cells left out; null when none has a value)."""
    known = [c for c in table.names if c != tables.EXTRA_COLUMN]
    others = [c for c in df.columns if c not in known]
    rows = []
    for rec in df.to_dict("records"):
        row = {c: (None if pd.isna(rec.get(c)) else rec.get(c)) for c in known}
        extra = {c: str(rec[c]) for c in others if not pd.isna(rec[c]) and str(rec[c]) != ""}
        row[tables.EXTRA_COLUMN] = json.dumps(extra, ensure_ascii=False) if extra else None
        rows.append(row)
    return table.frame(rows)
