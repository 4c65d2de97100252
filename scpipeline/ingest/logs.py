"""Study recordings (MCAP, ROS 1 bags, ROS 2 bags) decoded into a prepared store part.

:func:`decode` takes one :class:`~scpipeline.ingest.decoding.Job`: a source whose content
and configuration are unchanged is reported from its manifest entry and not read again;
otherwise the log is opened by its content (:func:`scpipeline.ingest.readers.open_log`),
its messages mapped onto the log schema and cut into episodes
(:class:`~scpipeline.ingest.episodes.EpisodeCutter`), and each episode's rows are appended
to the source's part as it comes, so memory holds about one batch of episodes (at most
``episodes.BATCH_EPISODES``, derived together in the core) whatever the file size.
Real recorded traffic met here goes to :mod:`~scpipeline.ingest.realdata`. The part is only
prepared; :mod:`~scpipeline.ingest.pipeline` commits it after the checks of
:mod:`~scpipeline.ingest.claims`.

Bad input never raises: a damaged part of the file, an episode that cannot be derived and
a duplicate episode id within the file are quarantine rows, and the good part is kept. A
file named as a log that holds none is ``failed`` (with a quarantine row); a file that is no
study log is refused when given by name, else skipped.
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import polars as pl

from scpipeline.common import parallel
from scpipeline.contract import tables
from scpipeline.ingest import decoding, derive, realdata, sources, summary, tracks_csv
from scpipeline.ingest.decoding import Decoded, Job
from scpipeline.ingest.derive import EpisodeRows
from scpipeline.ingest.episodes import EpisodeCutter, Quarantined
from scpipeline.ingest.readers import LogReader, Message, NotALog, Problem, open_log
from scpipeline.ingest.summary import FileReport
from scpipeline.store import PartWriter, Store

__all__ = ["LOG_TABLES", "decode", "decode_parallel"]

#: The tables a study log writes to.
LOG_TABLES = ("episodes", "samples", "decisions", "eeg_bandpower", "quarantine", "sources")


def decode(job: Job, store: Store | None = None) -> Decoded:
    """One recording decoded into its prepared part (no commit); in this process
    (``store``) or in a worker (which opens the store at ``job.uri``)."""
    if store is None and job.uri is not None:
        store = Store(job.uri)
    writable = store if job.uri is not None else None
    path = job.path
    report = FileReport(str(path), "log", "failed")

    def body() -> Decoded:
        if not path.exists():
            return Decoded(summary.fail(report, "no such file or directory"))
        why = sources.irregular(path)
        if why is not None:  # before hashing: reading a FIFO or /dev/zero never ends
            return Decoded(summary.refuse(report, why))
        sha, size = sources.sha256(path)
        report.size = size
        old = job.old
        if (
            old is not None
            and old.get("sha256") == sha
            and old.get("config_hash") == job.config.hash
        ):
            return Decoded(summary.entry_report(path, "log", old))
        return _read_log(job, writable, sha, size, report)

    return decoding.guarded(report, job.store_label, body, read_errors=True)


def decode_parallel(jobs: list[Job], workers: int) -> Iterator[Decoded]:
    """The recordings decoded by ``workers`` processes, in input order (lazily).
    ``scipy.signal``, which the EEG's filters use (:mod:`scpipeline.ingest.eeg`), is
    imported by the fork server, once, where every worker imported it (about 1 s of CPU
    each; a run without EEG pays it once, in the server)."""
    with parallel.process_pool(min(workers, len(jobs)), preload=("scipy.signal",)) as pool:
        yield from pool.map(decode, jobs)


def _read_log(job: Job, store: Store | None, sha: str, size: int, report: FileReport) -> Decoded:
    path, cfg = job.path, job.config
    try:
        log = open_log(path)
    except NotALog as exc:
        if exc.kind == "commonroad-xml" or (exc.kind == "csv" and tracks_csv.is_tracks_csv(path)):
            return realdata.decode(job, store, sha, size, report, exc.kind)
        return _not_a_log(job, store, sha, size, report, exc)
    with log:
        report.format = log.format
        topics = log.topics()
        wanted = set(cfg.mapping.source_topics()) & set(topics)
        event_src = cfg.mapping.source_for("/episode/event") or "/episode/event"
        if event_src not in topics:
            found = ", ".join(sorted(topics)) or "none"
            what = "/episode/event topic"
            if event_src != "/episode/event":
                what += f" (mapped from {event_src})"
            reason = f"not a study log: no {what}; topics found: {found}"
            if job.named:
                return Decoded(summary.refuse(report, reason))
            return decoding.skipped(job, report, reason)
        # Streaming: each episode's rows go to the store (invisible) once its batch is
        # derived, so memory holds one batch whatever the file size; the part is prepared (all rows
        # appended) only when the block ends without an error, and committed at commit.
        kept, prepared = decoding.prepare(
            store,
            job.key,
            lambda w: _stream_episodes(job, sha, size, log, wanted, w, report),
        )
    report.status = "ingested"
    return Decoded(
        report,
        prepared,
        episodes=list(dict.fromkeys(str(ep["episode_id"]) for ep in kept)),
        subjects={str(ep["subject_id"]) for ep in kept},
    )


def _not_a_log(
    job: Job, store: Store | None, sha: str, size: int, report: FileReport, exc: NotALog
) -> Decoded:
    """A source that is no log: lost data if its name says it is one (``failed``, with a
    quarantine row unless the store holds an earlier version's rows, which are kept);
    refused if given by name; else skipped."""
    path = job.path
    if exc.problem is not None:
        report.format = exc.kind
        quarantine = summary.quarantine(report, path, [exc.problem], job.config.max_problems)
        report.status, report.reason = "failed", exc.problem.reason
        if job.old is not None:
            report.warnings.append("the rows of its earlier version are kept")
            return Decoded(report)
        frame = tables.table("quarantine").frame(quarantine)
        report.rows = {"quarantine": frame.height}

        def fill(w: PartWriter | None) -> None:
            if w is not None:
                w.append("quarantine", frame)
                w.set_entry(decoding.log_entry(path, sha, size, report, job.config.hash))

        _, prepared = decoding.prepare(store, job.key, fill)
        return Decoded(report, prepared)
    reason = f"not a log: {exc.kind} ({exc.reason})"
    if job.named:
        return Decoded(summary.refuse(report, reason))
    return decoding.skipped(job, report, reason)


def _stream_episodes(
    job: Job,
    sha: str,
    size: int,
    log: LogReader,
    wanted: set[str],
    writer: PartWriter | None,
    report: FileReport,
) -> list[dict[str, Any]]:
    """Cut ``log`` into episodes, appending each one's rows to ``writer`` (if any) as it
    comes; then the episodes and quarantine tables and the manifest entry. Returns the kept
    episodes' rows (one dict each: the only per-episode state kept to the end); whether
    their ids belong to another source is checked at commit."""
    cfg, path = job.config, job.path
    cutter = EpisodeCutter(str(path), cfg.params, max_gap_s=cfg.max_gap_s, batch=cfg.batch)
    mapper = cfg.mapping.mapper()

    def stream() -> Iterator[Message]:
        for msg in log.messages(wanted):
            yield from mapper.apply(msg)

    # The reader yields only the mapped topics: the identity mapping has nothing to do.
    messages = log.messages(wanted) if cfg.mapping.is_identity else stream()
    kept: list[dict[str, Any]] = []
    episode_frames: list[pl.DataFrame] = []
    bad: list[Quarantined] = []
    duplicates: list[Quarantined] = []
    seen: set[str] = set()
    rows = dict.fromkeys(LOG_TABLES, 0)
    for item in cutter.run(messages):
        if not isinstance(item, EpisodeRows):
            bad.append(item)
            continue
        # duplicate episode ids within the file (another source's: checked at commit)
        if item.episode_id in seen:
            duplicates.append(
                Quarantined(f"episode {item.episode_id}", "duplicate episode id in this recording")
            )
            continue
        seen.add(item.episode_id)
        appended = _append_episode(item, writer, rows)
        if isinstance(appended, Quarantined):
            bad.append(appended)
            continue
        kept.append(item.episode)
        episode_frames.append(appended)
    problems: list[Problem] = [
        Problem(_strip_name(pr.location, path.name), pr.reason) for pr in log.problems
    ]
    problems += [Problem(f"topic {t} ({n} messages)", r) for (t, r), n in mapper.trouble.items()]
    problems += cutter.problems
    if not kept and not problems and not bad:
        problems.append(Problem("topic /episode/event", "no episode events: nothing recorded"))
    found: list[summary.Located] = [*problems, *bad, *duplicates]
    quarantine = summary.quarantine(report, path, found, cfg.max_problems)
    report.warnings += summary.bounded(cutter.warnings, cfg.max_problems, "warnings")
    report.episodes = len(kept)
    report.failed = sum(bool(ep["failed"]) for ep in kept)
    report.algorithms = dict(sorted(Counter(str(ep["algorithm"]) for ep in kept).items()))
    episodes = (
        pl.concat(episode_frames).rechunk()
        if episode_frames
        else tables.table("episodes").frame([])
    )
    quarantine_df = tables.table("quarantine").frame(quarantine)
    source = _source_frame(path, log)
    rows["episodes"], rows["quarantine"] = episodes.height, quarantine_df.height
    rows["sources"] = source.height
    report.rows = {t: n for t, n in rows.items() if n}
    if writer is not None:
        writer.append("episodes", episodes)
        writer.append("quarantine", quarantine_df)
        writer.append("sources", source)
        writer.set_entry(decoding.log_entry(path, sha, size, report, cfg.hash))
    return kept


def _strip_name(location: str, name: str) -> str:
    prefix = f"{name}: "
    return location[len(prefix) :] if location.startswith(prefix) else location


def _source_frame(path: Path, log: LogReader) -> pl.DataFrame:
    """The log's ``sources`` row: its format and metadata records (the study's parameters
    travel in them), as canonical JSON."""
    meta = json.dumps(log.metadata(), sort_keys=True, ensure_ascii=False)
    return tables.table("sources").frame(
        [{"source": str(path), "format": log.format, "metadata": meta}]
    )


def _append_episode(
    item: EpisodeRows, writer: PartWriter | None, rows: dict[str, int]
) -> pl.DataFrame | Quarantined:
    """Append the episode's per-step rows to ``writer`` (if any), counted in ``rows``; its
    ``episodes`` row as a frame. The rows are made frames at once (memory ~ the rows, not
    dicts), and before anything is appended: a value that cannot be stored quarantines
    this episode only."""
    try:
        episode = tables.table("episodes").frame([item.episode])
        per_step = (
            ("samples", derive.samples_frame([item.samples])),
            ("decisions", tables.table("decisions").frame(item.decisions)),
            ("eeg_bandpower", tables.table("eeg_bandpower").frame(item.eeg)),
        )
    except (pl.exceptions.PolarsError, ValueError, TypeError, OverflowError) as exc:
        where = f"episode {item.episode_id} (t={item.episode['t_spawn_s']:.2f} s)"
        return Quarantined(where, f"cannot be stored: {summary.one_line(exc)}")
    for table, df in per_step:
        rows[table] += df.height
        if writer is not None:
            writer.append(table, df)
    return episode
