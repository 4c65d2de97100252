"""``scpipe ingest``: recordings and questionnaire CSVs into the store.

The inputs are described in data_schema/README.md (log topics, messages and CSV files), the
tables written in ``scpipeline.contract.tables``.

:func:`ingest` expands the given paths (:mod:`~scpipeline.ingest.sources`: folders are
walked, hidden entries skipped; a rosbag2 folder is one source), decodes every recording
into a prepared store part (:mod:`~scpipeline.ingest.logs`, real traffic in
:mod:`~scpipeline.ingest.realdata`) and commits the parts in input order, then the
questionnaire CSVs (:mod:`~scpipeline.ingest.csvs`):

- part key ``log:<absolute path>`` (``ratings:<path>``, ``subjects:<path>`` for the CSVs);
- manifest entry: path, sha256, size, format, rows per table, episodes, problem counts,
  warnings and the hash of the configuration (:mod:`~scpipeline.ingest.config`: mapping +
  parameters + ingest version);
- an unchanged source (same sha256, same configuration) is not read again and reported as
  ``unchanged``; a changed one replaces exactly its own rows (``Store.write_part`` for the
  CSVs; a log's rows stream through ``Store.prepared_writer``, a batch of episodes at a
  time, so memory does not grow with the file, and are committed by
  ``Store.commit_prepared``).

Bad input never raises: each problem becomes one line ``file: location: reason`` in the
summary (:mod:`~scpipeline.ingest.summary`) and a ``quarantine`` row (at most
``max_problems`` per source, then one row counting the rest; the manifest holds counts
only); complete episodes of a damaged file are kept. Files met in a folder that are not
study logs are reported as ``skipped`` with what they are (and nothing is written); a file
named as a log (``.mcap``, ``.bag``, ``.db3``) that holds none is data lost (``failed``,
with a quarantine row).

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
other source's (:mod:`~scpipeline.ingest.claims`), made against the committed state at
commit time; right after the commit the check is made again against everything committed
before it (a concurrent ingest of a copy), and the later of two such commits is undone and
refused (see :func:`_settle`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from scpipeline.core.params import Params
from scpipeline.ingest import claims, config, episodes, logs, sources, summary
from scpipeline.ingest.claims import Ledger, Refused
from scpipeline.ingest.config import INGEST_VERSION, MAX_PROBLEMS, Config, IngestError
from scpipeline.ingest.decoding import Decoded, Job
from scpipeline.ingest.sources import expand_paths
from scpipeline.ingest.summary import FileReport, IngestSummary, ProgressEvent
from scpipeline.store import PartRecord, Store, StoreError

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
    batch: int = episodes.BATCH_EPISODES,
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
    ``batch`` (>= 1): the episodes of a recording derived together in one batched rollout;
    1 derives them one at a time (slower, the same rows: the reference of the tests and of
    ``benchmarks/bench_ingest.py --unbatched``).
    """
    config.check_limits(max_problems, max_gap_s, batch)
    sources.check_paths([*paths, *(q for q in (ratings, subjects) if q is not None)])
    mp = config.load(mapping)
    cfg = Config(mp, params or Params(), dry_run, replace, max_problems, max_gap_s, batch)
    extra = [q for q in (ratings, subjects) if q is not None]
    found = expand_paths(paths, exclude=extra)
    try:
        if dry_run:
            store = Store(store_dir) if Store.exists(store_dir) else None
        else:
            store = Store.create(store_dir)
        manifest = store.manifest() if store is not None else {"parts": {}}
    except (StoreError, OSError) as exc:
        where = Store.location(store_dir)
        raise IngestError(f"cannot open the store {where}: {summary.one_line(exc)}") from None
    if store is not None:
        # A damaged store is refused before anything is added to it: the checks against
        # what it holds would otherwise pass over what cannot be read.
        try:
            store.snapshot()
        except StoreError as exc:
            raise IngestError(str(exc)) from None
    run = _Run(
        config=cfg,
        store=store,
        writable=None if dry_run else store,
        parts=manifest["parts"],
        ledger=Ledger.of_store(store),
        summary=IngestSummary(Store.location(store_dir), dry_run),
    )
    named = {Path(q).resolve() for q in paths if not Path(q).is_dir()}
    csv_files = [(q, kind) for q, kind in ((subjects, "subjects"), (ratings, "ratings")) if q]
    return _ingest_all(run, found, named, csv_files, progress, workers)


@dataclass(frozen=True)
class _Run:
    """The run's settings and what it works on: the store (``writable``: None in a dry
    run), the manifest's parts (updated as sources go), the ledger of the sources' episodes
    and the summary."""

    config: Config
    store: Store | None
    writable: Store | None
    parts: dict[str, Any]
    ledger: Ledger
    summary: IngestSummary


def _ingest_all(
    run: _Run,
    found: list[Path],
    named: set[Path],
    csv_files: list[tuple[Path, str]],
    progress: Callable[[ProgressEvent], None] | None,
    workers: int,
) -> IngestSummary:
    all_files = [*found, *(Path(q).absolute() for q, _ in csv_files)]
    sizes = [sources.size(q) for q in all_files]
    total = sum(sizes)
    done = 0
    uri = run.writable.uri if run.writable is not None else None
    jobs = [Job(run.config, uri, run.parts.get(f"log:{q}"), q in named, q) for q in found]
    ingest_csv = _csv_ingest(run) if csv_files else None
    decoded: Iterator[Decoded]
    if workers > 1 and len(jobs) > 1:
        decoded = logs.decode_parallel(jobs, workers)
    else:
        decoded = (logs.decode(job, run.store) for job in jobs)
    for i, src in enumerate(all_files):
        if progress is not None:
            progress(ProgressEvent("start", str(src), i, len(all_files), sizes[i], done, total))
        if i < len(found):
            report = _settle(run, src, next(decoded))
        else:
            assert ingest_csv is not None
            report = ingest_csv(src, csv_files[i - len(found)][1])
        run.summary.files.append(report)
        done += sizes[i]
        if progress is not None:
            progress(
                ProgressEvent(
                    "end", str(src), i, len(all_files), sizes[i], done, total, report.status
                )
            )
    return run.summary


def _csv_ingest(run: _Run) -> Callable[[Path, str], FileReport]:
    """The run's ingest of one questionnaire CSV. The CSV ingest (its readers, and pandas,
    which they read with) is imported here, when the run has a CSV: an ingest of logs alone
    never pays its import."""
    from scpipeline.ingest import csvs

    target = csvs.Target(run.store, run.writable, run.summary.store, run.parts, run.ledger)
    return functools.partial(csvs.ingest_csv, run.config, target)


def _settle(run: _Run, path: Path, decoded: Decoded) -> FileReport:
    """Commit one decoded recording, in input order, as the only writer would.

    Its episode ids are checked (:meth:`Ledger.claims`) against the sources committed now
    and those of this run: one held by another source refuses it (its prepared rows
    deleted), unless ``replace``. Without a lock another ingest may commit a copy between
    that check and this commit, so the check is made again inside the commit against
    everything committed before it (the ``_parts`` version before this one): of two commits
    of one recording the later is undone and refused, whatever order the two processes
    checked in. The sources it replaces are removed inside the commit too (a failed removal
    undoes it), so both are never left. A failed write fails the source, with nothing of it
    kept.
    """
    report, ledger, store = decoded.report, run.ledger, run.writable
    replace, label = run.config.replace, run.summary.store
    try:
        now = claims.held(store, ledger, decoded.episodes)
        replaced = ledger.claims(path, decoded.episodes, now, replace)
    except Refused as exc:
        _discard(store, decoded.prepared)
        return summary.refuse(report, str(exc))
    except StoreError as exc:
        _discard(store, decoded.prepared)
        return summary.write_failure(report, label, exc)

    def check(version: int) -> None:
        before = claims.held(store, ledger, decoded.episodes, version - 1)
        replaced.update(ledger.claims(path, decoded.episodes, before, replace, replaced))
        ledger.remove_replaced(store, run.parts, replaced, report, run.config.dry_run)

    try:
        if decoded.remove and store is not None:
            store.remove_part(f"log:{path}", missing_ok=True)
            run.parts.pop(f"log:{path}", None)
        if decoded.prepared is not None and store is not None:
            store.commit_prepared(decoded.prepared, check=check)
        else:  # a dry run says what it would replace
            ledger.remove_replaced(store, run.parts, replaced, report, run.config.dry_run)
    except Refused as exc:
        return summary.refuse(report, str(exc))
    except (StoreError, OSError) as exc:
        return summary.write_failure(report, label, exc)
    ledger.note(path, decoded.episodes, decoded.subjects, report.status == "ingested")
    return report


def _discard(store: Store | None, prepared: PartRecord | None) -> None:
    if prepared is not None and store is not None:
        store.discard_prepared(prepared)
