"""Which source holds what: the checks, made when a source is committed, that one recording
is not counted twice.

A recording's episode ids belong to the source (path) that stored them. A second source
holding one of them (a copy, or the same study in another format) is refused
(:class:`Refused`), unless the run replaces: then the older source is removed once the new
one is committed. Within one run the second copy is always refused. :class:`Ledger` is what
the run knows of the store's sources, updated as each source commits; :func:`held`
reads what the store holds at a version of its ``_parts`` table (docs/ingest.md, "One
recording under two paths").

The questionnaire tables follow the same rule (:class:`TableClaims`): a rating is one
(subject, episode) pair, a subject one id (:data:`IDENTITY`). A file holding a row whose
identity another file of that kind stored is refused, with another message when the two
give a subject other attributes, unless the run replaces; and when the file is committed,
the check is made again and no identity may be held twice (docs/ingest.md, "One
questionnaire under two paths").
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import polars as pl

from scpipeline.contract import tables
from scpipeline.ingest.summary import FileReport
from scpipeline.store import Snapshot, Store, StoreError, episode_filter, frames

__all__ = ["IDENTITY", "TWICE", "Ledger", "Refused", "TableClaims", "held"]

TWICE = "one recording under two paths (a copy, or another format) would count twice"


class Refused(Exception):
    """This source is refused as a whole (its reason is the message); nothing of it is kept."""


@dataclass
class Ledger:
    """The run's view of the store's sources: ``episodes`` (episode id -> source),
    ``subjects`` (subject ids of the episodes), ``subjects_table`` (subject ids of the
    ``subjects`` table), ``this_run`` (sources written by this run)."""

    episodes: dict[str, str] = field(default_factory=dict)
    subjects: set[str] = field(default_factory=set)
    subjects_table: set[str] = field(default_factory=set)
    this_run: set[str] = field(default_factory=set)

    @classmethod
    def of_store(cls, store: Store | None) -> Ledger:
        """What ``store`` holds now (empty without a store, or for unreadable tables)."""
        ledger = cls()
        if store is None:
            return ledger
        try:
            eps = store.read("episodes")
        except (StoreError, pl.exceptions.PolarsError):
            return ledger
        if eps.height and {"episode_id", "subject_id", "source"} <= set(eps.columns):
            for eid, sid, src in eps.select("episode_id", "subject_id", "source").iter_rows():
                ledger.episodes[str(eid)] = str(src)
                ledger.subjects.add(str(sid))
        with contextlib.suppress(StoreError, pl.exceptions.PolarsError):
            subj = store.read("subjects")
            if "subject_id" in subj.columns:
                ledger.subjects_table.update(str(s) for s in subj["subject_id"].to_list())
        return ledger

    def claims(
        self,
        path: Path,
        episode_ids: list[str],
        held: dict[str, str],
        replace: bool,
        replaced: set[str] | frozenset[str] = frozenset(),
    ) -> set[str]:
        """The sources that ``path`` replaces: those other than itself and ``replaced``
        holding one of its ``episode_ids`` in ``held`` (``{episode_id: source}``). Raises
        :class:`Refused` for one of them unless ``replace`` is given and it was not written
        by this run (within one run, the second copy is always refused)."""
        out: set[str] = set()
        for eid in episode_ids:
            other = held.get(eid)
            if other is None or other == str(path) or other in replaced or other in out:
                continue
            if other in self.this_run:
                raise Refused(
                    f"episode {eid} was read from {other} in this run: {TWICE}; "
                    "ingest only one of them"
                )
            if not replace:
                raise Refused(
                    f"episode {eid} is already in the store from {other}: {TWICE}; "
                    f"give --replace to replace {other} by this file"
                )
            out.add(other)
        for eid, other in held.items():
            if other in out:
                self.episodes.setdefault(eid, other)
        return out

    def remove_replaced(
        self,
        store: Store | None,
        parts: dict[str, Any],
        replaced: set[str],
        report: FileReport,
        dry_run: bool,
    ) -> None:
        """Remove the sources that ``report``'s source replaces (after it was committed:
        nothing is ever missing) from the store and from the manifest's ``parts``; a dry run
        only says what it would replace."""
        for other in sorted(replaced):
            gone = [e for e, src in self.episodes.items() if src == other]
            verb = "would replace" if dry_run else "replaces"
            report.warnings.append(f"{verb} {other} (its {len(gone)} episodes)")
            if dry_run:
                continue
            key = f"log:{other}"
            if store is not None:
                store.remove_part(key, missing_ok=True)
            parts.pop(key, None)
            for e in gone:
                self.episodes.pop(e)

    def note(self, path: Path, episode_ids: list[str], subjects: set[str], written: bool) -> None:
        """``path`` committed with these episodes and subjects; ``written``: by this run."""
        for eid in episode_ids:
            self.episodes[eid] = str(path)
        self.subjects.update(subjects)
        if written:
            self.this_run.add(str(path))


def held(
    store: Store | None, ledger: Ledger, episode_ids: list[str], version: int | None = None
) -> dict[str, str]:
    """``{episode_id: source}`` of the committed episodes among ``episode_ids``: now, or at
    ``_parts`` version ``version``; without a store (a dry run: nothing commits), what
    ``ledger`` knows.

    The read checks the table it reads (``episodes``) against the commit point, as every
    read does; the others are not verified here (the run verified the whole store when it
    opened it). Each commit is checked twice, and verifying every table each time reopened
    them all at a new version and listed their files: a cost growing with the store."""
    if store is None or not episode_ids:
        return {e: ledger.episodes[e] for e in episode_ids if e in ledger.episodes}
    if version is not None and version < 0:
        return {}
    snap = store.snapshot(version, verify=False)
    df = snap.read("episodes", ["episode_id", "source"], episode_filter("episodes", episode_ids))
    if df.height == 0:
        return {}
    return {str(e): str(src) for e, src in df.select("episode_id", "source").iter_rows()}


#: The columns that identify a row of each questionnaire table.
IDENTITY: Mapping[str, tuple[str, ...]] = {
    "ratings": ("subject_id", "episode_id"),
    "subjects": ("subject_id",),
}
_SHOWN = 3  # identities named in a message


@dataclass(frozen=True)
class TableClaims:
    """The identity rule of one questionnaire file: ``kind`` (``ratings`` or
    ``subjects``), its part ``key``, its path, its valid rows ``frame`` (the table's
    columns) and whether it may ``replace`` the sources it overlaps."""

    kind: str
    key: str
    path: Path
    frame: pl.DataFrame
    replace: bool

    def others(self, snap: Snapshot) -> dict[str, pl.DataFrame]:
        """The rows of the other files of this kind in ``snap``: part key -> rows."""
        names = list(tables.table(self.kind).names)
        out = {}
        for key, entry in snap.parts().items():
            if key == self.key or entry.get("kind") != self.kind:
                continue
            where = pl.col(frames.PART) == frames.encode_key(key)
            df = snap.read(self.kind, names, where)
            if df.height:
                out[key] = df
        return out

    def replaced(
        self, others: Mapping[str, pl.DataFrame], done: set[str] | frozenset[str] = frozenset()
    ) -> set[str]:
        """The part keys of ``others`` (but those ``done``) that hold one of this file's
        identities: replaced with ``replace``, else :class:`Refused` naming the other file,
        the identities and, for subjects, the attributes that differ."""
        cols = list(IDENTITY[self.kind])
        out: set[str] = set()
        for key, df in sorted(others.items()):
            if key in done:
                continue
            both = self.frame.join(df, on=cols, how="semi")
            if both.height == 0:
                continue
            if not self.replace:
                raise Refused(self._why(key, df, both))
            out.add(key)
        return out

    def _why(self, key: str, theirs: pl.DataFrame, both: pl.DataFrame) -> str:
        """The refusal of this file for the identities ``both`` it shares with part ``key``."""
        cols = list(IDENTITY[self.kind])
        other = _source_of(key)
        hint = f"give --replace to replace {other} by this file"
        if self.kind == "ratings":
            return (
                f"{both.height} ratings ({', '.join(cols)}) are already in the store from "
                f"{other}: {_shown(both, cols)}; one questionnaire under two paths would count "
                f"twice; {hint}"
            )
        conflicts, first = _conflicts(both, theirs, cols)
        if conflicts.height:
            what = "subject" if conflicts.height == 1 else "subjects"
            verb = "has" if conflicts.height == 1 else "have"
            return (
                f"{what} {_shown(conflicts, cols)} of this file {verb} other attributes in "
                f"{other} ({first}): refused; {hint}"
            )
        what = "subject" if both.height == 1 else "subjects"
        verb = "is" if both.height == 1 else "are"
        return (
            f"{what} {_shown(both, cols)} {verb} already in the store from {other}: one "
            f"subject under two paths; {hint}"
        )

    def check_unique(self, snap: Snapshot, gone: set[str]) -> None:
        """:class:`Refused` if ``snap`` (with this file's rows, without the parts ``gone``)
        holds one identity twice."""
        cols = list(IDENTITY[self.kind])
        rows = [self.frame.select(cols)]
        rows += [df.select(cols) for key, df in self.others(snap).items() if key not in gone]
        all_rows = pl.concat(rows)
        twice = all_rows.filter(all_rows.is_duplicated())
        if twice.height:
            first = ", ".join(str(v) for v in twice.row(0))
            raise Refused(
                f"({first}) would be in the {self.kind} table twice once this file is "
                "committed (another ingest stored it meanwhile): refused; ingest again"
            )


def _source_of(key: str) -> str:
    """The path of a questionnaire part key ``<kind>:<path>``."""
    return key.split(":", 1)[1] if ":" in key else key


def _shown(rows: pl.DataFrame, cols: list[str]) -> str:
    """The first identities of ``rows``, and how many more there are."""
    ids = [", ".join(str(v) for v in row) for row in rows.select(cols).iter_rows()]
    shown = ("; " if len(cols) > 1 else ", ").join(
        f"({i})" if len(cols) > 1 else i for i in ids[:_SHOWN]
    )
    return shown + (f" and {len(ids) - _SHOWN} more" if len(ids) > _SHOWN else "")


def _conflicts(
    ours: pl.DataFrame, theirs: pl.DataFrame, cols: list[str]
) -> tuple[pl.DataFrame, str]:
    """The rows of ``ours`` whose identity ``theirs`` holds with another value in some
    column, and the first such difference as ``column of id: there -> here``."""
    joined = ours.join(theirs, on=cols, how="inner", suffix="__there")
    differ = pl.lit(False)
    for column in (c for c in ours.columns if c not in cols):
        differ = differ | pl.col(column).ne_missing(pl.col(f"{column}__there"))
    rows = joined.filter(differ)
    first = ""
    if rows.height:
        row = rows.row(0, named=True)
        who = ", ".join(str(row[c]) for c in cols)
        column = next(c for c in ours.columns if c not in cols and row[c] != row[f"{c}__there"])
        first = f"{column} of {who}: {row[f'{column}__there']!r} there, {row[column]!r} here"
    return rows.select(ours.columns), first
