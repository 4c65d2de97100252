"""The questionnaire CSVs (``--ratings``, ``--subjects``) into the store, one part each.

The files are read and validated by :mod:`scpipeline.ingest.questionnaires`; rows with bad
cells, unknown episodes or unknown subjects are quarantine rows, the rest is written as the
part ``ratings:<path>`` / ``subjects:<path>`` (``Store.write_part``: a changed file replaces
exactly its own rows). Ratings are checked against the subjects table (``subjects.csv``,
ingested before or in the same run), or against the episodes' subjects when the store has
none. A file of which nothing could be read (no usable header, binary data) is refused.
The columns the tables do not have go to ``extra`` (docs/ingest.md).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd
import polars as pl

from scpipeline.contract import tables
from scpipeline.ingest import claims, decoding, questionnaires, sources, summary
from scpipeline.ingest.claims import Ledger
from scpipeline.ingest.config import Config
from scpipeline.ingest.decoding import Decoded
from scpipeline.ingest.readers import Problem
from scpipeline.ingest.summary import FileReport
from scpipeline.store import PartWriter, Store

__all__ = ["Target", "ingest_csv"]


@dataclass(frozen=True)
class Target:
    """Where a questionnaire file goes: the store (None: there is none yet), the store to
    write (None: a dry run), how a failed write names it, the manifest's parts (updated as
    files go) and the run's ledger of subjects and episodes."""

    store: Store | None
    writable: Store | None
    label: str
    parts: dict[str, Any]
    ledger: Ledger


def ingest_csv(cfg: Config, target: Target, path: Path, kind: str) -> FileReport:
    """Ingest one questionnaire file of ``kind`` (``ratings`` or ``subjects``) into the
    ``target`` store, whose manifest parts say whether it is unchanged; its ledger gives
    the known subjects and episodes (and takes the subjects)."""
    report = FileReport(str(path), kind, "failed", format="csv")

    def body() -> Decoded:
        if not path.exists():
            return Decoded(summary.fail(report, "no such file"))
        why = "a folder, not a CSV file" if path.is_dir() else sources.irregular(path)
        if why is not None:
            return Decoded(summary.refuse(report, why))
        return Decoded(_ingest(cfg, target, path, kind, report))

    return decoding.guarded(report, target.label, body, read_errors=False).report


def _ingest(cfg: Config, target: Target, path: Path, kind: str, report: FileReport) -> FileReport:
    ledger = target.ledger
    sha, size = sources.sha256(path)
    report.size = size
    if kind == "ratings":
        frame, csv_problems, known_hash = _ratings(ledger, path, report)
    else:
        df, csv_problems = questionnaires.read_subjects(path)
        known_hash = ""
        frame = _csv_frame(df, tables.table("subjects"))
    if frame.height == 0 and csv_problems and all(cp.row is None for cp in csv_problems):
        # Nothing of the file could be read (no usable header, binary data...): it is
        # not a table of this kind at all.
        return summary.refuse(report, f"not a {kind} table: {csv_problems[0].reason}")
    problems = [_csv_problem(cp) for cp in csv_problems]
    quarantine = summary.quarantine(report, path, problems, cfg.max_problems)
    frames = {kind: frame, "quarantine": tables.table("quarantine").frame(quarantine)}
    report.rows = {t: df.height for t, df in frames.items() if df.height}
    entry = {
        "kind": kind,
        "path": str(path),
        "sha256": sha,
        "size": size,
        "format": "csv",
        "config_hash": cfg.hash,
        "known_hash": known_hash,
        "quarantined": report.quarantined,
        "warnings": report.warnings,
    }
    key = f"{kind}:{path}"
    old = target.parts.get(key)
    if old is not None and all(old.get(k) == v for k, v in entry.items()):
        if kind == "subjects":
            ledger.subjects_table.update(str(s) for s in frame["subject_id"].to_list())
        report.status = "unchanged"
        return report
    claim = claims.TableClaims(kind, key, path, frame, cfg.replace)
    replaced = claim.replaced(claim.others(target.store.snapshot())) if target.store else set()
    if target.writable is not None:
        _commit(target, claim, frames, entry, replaced)
    for other in sorted(replaced):
        verb = "would replace" if target.writable is None else "replaces"
        report.warnings.append(f"{verb} {other.split(':', 1)[1]}")
    if kind == "subjects":
        if replaced and target.writable is not None:  # the replaced files' subjects are gone
            ids = target.writable.read("subjects", ["subject_id"])
            ledger.subjects_table.clear()
            ledger.subjects_table.update(str(s) for s in ids.get_column("subject_id", default=[]))
        ledger.subjects_table.update(str(s) for s in frame["subject_id"].to_list())
    report.status = "ingested"
    return report


def _commit(
    target: Target,
    claim: claims.TableClaims,
    frames: dict[str, pl.DataFrame],
    entry: dict[str, Any],
    replaced: set[str],
) -> None:
    """Write the file's part, checked inside the commit against everything committed
    before it (another ingest may have stored an overlapping file meanwhile: the later is
    undone and refused); the files it replaces go once it is committed."""
    store = target.writable
    assert store is not None

    def fill(w: PartWriter | None) -> None:
        assert w is not None
        w.append_all(frames)
        w.set_entry(entry)

    def check(version: int) -> None:
        replaced.update(claim.replaced(claim.others(store.snapshot(version - 1)), replaced))
        claim.check_unique(store.snapshot(version), replaced)
        for other in sorted(replaced):
            store.remove_part(other, missing_ok=True)
            target.parts.pop(other, None)

    _, prepared = decoding.prepare(store, claim.key, fill)
    assert prepared is not None
    store.commit_prepared(prepared, check=check)


def _ratings(
    ledger: Ledger, path: Path, report: FileReport
) -> tuple[pl.DataFrame, list[questionnaires.CsvProblem], str]:
    """The ratings' rows, problems and the hash of what they were checked against;
    subjects must be in the subjects table (subjects.csv), without one in the episodes."""
    subjects = ledger.subjects_table or ledger.subjects
    known_s = sorted(subjects) if subjects else None
    known_e = sorted(ledger.episodes) if ledger.episodes else None
    if known_e is None:
        checked = "subjects checked" if subjects else "subjects and episodes not checked"
        report.warnings.append(f"no episodes in the store: the ratings' {checked}")
    elif not ledger.subjects_table:
        report.warnings.append(
            "no subjects table in the store: the ratings' subjects were checked "
            "against the episodes only (ingest subjects.csv first)"
        )
    df, csv_problems = questionnaires.read_ratings(
        path, known_subjects=known_s, known_episodes=known_e
    )
    known_hash = hashlib.sha256(json.dumps([known_s, known_e]).encode()).hexdigest()
    return _csv_frame(df, tables.table("ratings")), csv_problems, known_hash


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
