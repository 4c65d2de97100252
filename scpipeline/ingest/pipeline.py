"""``scpipe ingest``: recordings and questionnaire CSVs into the store.

The inputs are described in data_schema/README.md (log topics, messages and CSV files), the
tables written in ``scpipeline.contract.tables``.

:func:`ingest` expands the given paths (folders are walked, hidden entries skipped; a rosbag2
folder is one source), detects each format from its content, cuts every study recording
into episodes (:mod:`scpipeline.ingest.episodes`) and writes one store part per source:

- part key ``log:<absolute path>`` (``ratings:<path>``, ``subjects:<path>`` for the CSVs);
- manifest entry: path, sha256, size, format, rows per table, episodes, problems, warnings
  and the hash of the configuration (mapping + parameters + ingest version);
- an unchanged source (same sha256, same configuration) is not read again and reported as
  ``unchanged``; a changed one replaces exactly its own rows (``Store.write_part``; a log's
  rows stream through ``Store.part_writer``, one episode at a time, so memory does not grow
  with the file).

Bad input never raises: each problem becomes one line ``file: location: reason`` in the
summary and a ``quarantine`` row; complete episodes of a damaged file are kept. Files that are
not study logs are reported as ``skipped`` with what they are (and nothing is written).

There is no lock: other ingests (of other files) and replays may write the same store at
once (docs/store.md). With ``workers > 1`` the recordings are decoded in worker processes,
each appending its file's rows without committing them; this process then commits the
parts in input order, with the entries (and warnings) a serial run would have written.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import re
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
from scpipeline.ingest import commonroad, derive, questionnaires, tracks_csv
from scpipeline.ingest.derive import EpisodeRows
from scpipeline.ingest.episodes import EpisodeCutter, Quarantined
from scpipeline.ingest.mapping import Mapping, identity, load_mapping
from scpipeline.ingest.readers import LogReader, NotALog, Problem, detect, open_log
from scpipeline.store import PartRecord, PartWriter, Store, StoreError

__all__ = [
    "INGEST_VERSION",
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

Status = Literal["ingested", "unchanged", "skipped", "failed"]


class IngestError(Exception):
    """An ingest that cannot run at all (bad mapping file, store unusable)."""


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
        """0 when every file went in cleanly; 1 if anything was quarantined or failed."""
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
            "status_counts": {
                s: self.count(s) for s in ("ingested", "unchanged", "skipped", "failed")
            },
            "files": [dataclasses.asdict(f) for f in self.files],
            "problems": self.problems,
            "warnings": self.all_warnings,
        }

    def to_json(self) -> str:
        return json.dumps(self.as_dict(), indent=2, sort_keys=True, default=str)

    def lines(self) -> list[str]:
        """A human summary: one line per file, then problems and warnings."""
        out = []
        for f in self.files:
            what = f"{f.status:9s} {f.path}"
            if f.status in ("ingested", "unchanged") and f.kind == "log":
                algos = ", ".join(f"{a} {n}" for a, n in sorted(f.algorithms.items()))
                what += f": {f.episodes} episodes ({algos}), {f.failed} failed"
                if f.quarantined:
                    what += f", {f.quarantined} quarantined"
            elif f.status in ("ingested", "unchanged"):
                what += f": {sum(f.rows.values())} rows"
                if f.quarantined:
                    what += f", {f.quarantined} quarantined"
            elif f.reason:
                what += f": {f.reason}"
            out.append(what)
        out += self.problems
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
        rp = p.resolve()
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


def _size(path: Path) -> int:
    try:
        if path.is_dir():
            return sum(q.stat().st_size for q in path.rglob("*") if q.is_file())
        return path.stat().st_size
    except OSError:
        return 0


def _config_hash(mapping: Mapping, params: Params) -> str:
    text = json.dumps(
        {"version": INGEST_VERSION, "mapping": mapping.canonical, "params": to_dict(params)},
        sort_keys=True,
        default=str,
    )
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
    known_subjects: set[str] = field(default_factory=set)
    known_episodes: dict[str, str] = field(default_factory=dict)  # episode_id -> source
    #: In a decoding worker: the file's part is prepared (rows appended, not committed) and
    #: left in ``prepared``; a part to remove is flagged in ``remove``. See ``_Decoded``.
    prepare: bool = False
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
) -> IngestSummary:
    """Ingest recordings (files or folders) and the questionnaire CSVs into ``store_dir``
    (a folder, or a URL the store accepts: docs/store.md).

    Raises :class:`IngestError` only when nothing can be ingested: an invalid mapping file
    or an unusable store. Every problem with the input itself is reported in the returned
    :class:`IngestSummary`. ``dry_run`` reads and derives everything but writes nothing
    (the store is not created). ``workers > 1`` decodes the recordings in that many
    processes; the store and the summary are those of ``workers=1``.
    """
    p = params or Params()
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
    except StoreError as exc:
        raise IngestError(f"cannot open the store: {exc}") from None
    summary = IngestSummary(Store.location(store_dir), dry_run)
    run = _Run(
        store,
        store.manifest() if store is not None else {"parts": {}},
        summary,
        mp,
        p,
        _config_hash(mp, p),
        dry_run,
    )
    return _ingest_all(run, sources, ratings, subjects, progress, workers)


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
    decoded = _decode_parallel(run, sources, workers) if workers > 1 and len(sources) > 1 else None
    for i, src in enumerate(all_files):
        if progress is not None:
            progress(ProgressEvent("start", str(src), i, len(all_files), sizes[i], done, total))
        if i < len(sources):
            report = _ingest_log(run, src) if decoded is None else _settle(run, src, next(decoded))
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
    """The part writer of one recording: ``None`` without a store or in a dry run; in a
    decoding worker one that prepares the part (``run.prepared``) instead of committing."""
    if run.store is None or run.dry_run:
        yield None
    elif not run.prepare:
        with run.store.part_writer(key) as w:
            yield w
    else:
        w = run.store.prepared_writer(key)
        try:
            yield w
        except BaseException:
            w.abort()
            raise
        run.prepared = w.prepare()


@dataclass(frozen=True)
class _Decoded:
    """What a decoding worker hands back for one recording: its report, its part prepared
    (``None``: nothing to write), whether its old part is to go, and the episode ids and
    subjects it holds, in order (for the checks against the files before it)."""

    report: FileReport
    prepared: PartRecord | None
    remove: bool
    episodes: list[str]
    subjects: set[str]


def _decode_one(job: tuple[str | None, dict[str, Any], Mapping, Params, str, Path]) -> _Decoded:
    """A worker's :func:`_ingest_log` of one recording, preparing its part (no commit)."""
    uri, parts, mapping, params, config_hash, path = job
    store = Store(uri) if uri is not None else None
    run = _Run(
        store,
        {"parts": parts},
        IngestSummary("", uri is None),
        mapping,
        params,
        config_hash,
        uri is None,
        prepare=True,
    )
    report = _ingest_log(run, path)
    return _Decoded(report, run.prepared, run.remove, list(run.known_episodes), run.known_subjects)


def _decode_parallel(run: _Run, sources: list[Path], workers: int) -> Iterator[_Decoded]:
    """The recordings decoded by ``workers`` processes, in input order (lazily)."""
    uri = run.store.uri if run.store is not None and not run.dry_run else None
    jobs = [
        (uri, _old_parts(run, f"log:{src}"), run.mapping, run.params, run.config_hash, src)
        for src in sources
    ]
    with parallel.process_pool(min(workers, len(jobs))) as pool:
        yield from pool.map(_decode_one, jobs)


def _old_parts(run: _Run, key: str) -> dict[str, Any]:
    old = run.manifest["parts"].get(key)
    return {key: old} if old is not None else {}


def _settle(run: _Run, path: Path, decoded: _Decoded) -> FileReport:
    """Commit one decoded recording as the serial run would have: the warnings about
    episodes already in the store or in an earlier file first, then its part."""
    report = decoded.report
    key = f"log:{path}"
    seen = [
        f"episode {eid} is also in the store from {other}"
        for eid in decoded.episodes
        if (other := run.known_episodes.get(eid)) is not None and other != str(path)
    ]
    report.warnings[:0] = seen
    try:
        if decoded.remove and run.store is not None:
            run.store.remove_part(key, missing_ok=True)
            run.manifest["parts"].pop(key, None)
        if decoded.prepared is not None and run.store is not None:
            entry = decoded.prepared.entry
            if seen:
                entry = {**entry, "warnings": report.warnings}
            run.store.commit_prepared(decoded.prepared, entry)
    except StoreError as exc:
        report.status = "failed"
        report.reason = f"cannot write to the store: {_one_line(exc)}"
        report.problems.append(f"{path}: {report.reason}")
        return report
    for eid in decoded.episodes:
        run.known_episodes[eid] = str(path)
    run.known_subjects.update(decoded.subjects)
    return report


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
        problems=list(entry.get("problems", [])),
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
    except OSError as exc:
        report.status = "failed"
        report.reason = f"cannot read: {exc.strerror or exc}"
        report.problems.append(f"{path}: {report.reason}")
        return report
    except StoreError as exc:
        report.status = "failed"
        report.reason = f"cannot write to the store: {_one_line(exc)}"
        report.problems.append(f"{path}: {report.reason}")
        return report
    except Exception as exc:  # never a traceback for one bad file: record and go on
        report.status = "failed"
        report.reason = f"unexpected error: {_one_line(exc)}"
        report.problems.append(f"{path}: {report.reason}")
        return report


def _skip(run: _Run, key: str, report: FileReport, reason: str) -> FileReport:
    report.status = "skipped"
    report.reason = reason
    if key in run.manifest["parts"] and run.store is not None and not run.dry_run:
        # The path held a study log before; it no longer does: its rows go.
        if run.prepare:
            run.remove = True
        else:
            run.store.remove_part(key)
        run.manifest["parts"].pop(key)
        report.warnings.append("was a study log before: its old rows were removed")
    return report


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
        "problems": report.problems,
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
        return _skip(run, key, report, f"not a log: {exc.kind} ({exc.reason})")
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
            return _skip(run, key, report, f"not a study log: no {what}; topics found: {found}")
        # Streaming: each episode's rows go to the store (invisible) as it is cut, so
        # memory holds one episode whatever the file size; the part is committed
        # (atomically, as write_part) only when the block ends without an error.
        with _log_writer(run, key) as writer:
            kept = _stream_episodes(run, path, sha, size, log, sources, topics, writer, report)
    for ep in kept:
        run.known_episodes[str(ep["episode_id"])] = str(path)
        run.known_subjects.add(str(ep["subject_id"]))
    report.status = "ingested"
    return report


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
    episodes' rows (one dict each: the only per-episode state kept to the end)."""
    mapper = run.mapping.mapper()
    cutter = EpisodeCutter(str(path), run.params)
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
        # duplicate episode ids (within the file, or from another source in the store)
        if item.episode_id in seen:
            duplicates.append(
                Quarantined(f"episode {item.episode_id}", "duplicate episode id in this recording")
            )
            continue
        seen.add(item.episode_id)
        other = run.known_episodes.get(item.episode_id)
        if other is not None and other != str(path):
            report.warnings.append(f"episode {item.episode_id} is also in the store from {other}")
        kept.append(_append_episode(item, writer, rows))
    problems: list[Problem] = [
        Problem(_strip_name(pr.location, path.name), pr.reason) for pr in log.problems
    ]
    problems += [Problem(f"topic {t} ({n} messages)", r) for (t, r), n in mapper.trouble.items()]
    problems += cutter.problems
    quarantine = _quarantine(report, path, [*problems, *bad, *duplicates])
    report.warnings += cutter.warnings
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
    for p in kept:
        other = run.known_episodes.get(p.rows.episode_id)
        if other is not None and other != str(path):
            report.warnings.append(f"episode {p.rows.episode_id} is also in the store from {other}")
    quarantine = _quarantine(report, path, problems)
    report.warnings += notes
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
        if run.prepare:
            with _log_writer(run, key) as w:
                assert w is not None
                w.append_all(frames)
                w.set_entry(entry)
        else:
            run.store.write_part(key, frames, entry)
    for p in kept:
        run.known_episodes[p.rows.episode_id] = str(path)
    report.status = "ingested"
    return report


def _quarantine(
    report: FileReport, path: Path, found: Sequence[Problem | Quarantined]
) -> list[dict[str, Any]]:
    """The ``quarantine`` rows of what ``path`` held that was refused or unreadable; the
    report lists them as its problems (``file: location: reason``)."""
    rows = [{"source": str(path), "location": q.location, "reason": q.reason} for q in found]
    report.problems = [f"{path}: {q['location']}: {q['reason']}" for q in rows]
    report.quarantined = len(rows)
    return rows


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
        if not path.is_file():
            report.reason = "no such file"
            report.problems.append(f"{path}: {report.reason}")
            return report
        sha, size = _sha256(path)
        report.size = size
        if kind == "ratings":
            known_s = sorted(run.known_subjects) if run.known_subjects else None
            known_e = sorted(run.known_episodes) if run.known_episodes else None
            if known_e is None:
                report.warnings.append(
                    "no episodes in the store: subjects and episodes of the ratings not checked"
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
        quarantine = _quarantine(report, path, [_csv_problem(cp) for cp in csv_problems])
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
            "problems": report.problems,
            "warnings": report.warnings,
        }
        old = run.manifest["parts"].get(key)
        unchanged = old is not None and all(old.get(k) == v for k, v in entry.items())
        if run.store is not None and not run.dry_run and not unchanged:
            run.store.write_part(key, frames, entry)
        if kind == "subjects":
            run.known_subjects.update(str(s) for s in frame["subject_id"].to_list())
        report.status = "unchanged" if unchanged else "ingested"
        return report
    except Exception as exc:  # never a traceback for one bad file: record and go on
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
    rows = [
        {c: (None if pd.isna(v) else v) for c, v in rec.items()}
        for rec in df.reindex(columns=list(table.names)).to_dict("records")
    ]
    return table.frame(rows)
