"""Build the study report from a store: the paper's Table 3 and Figs. 10-14 (docs/model.md
sections 9 and 10), the counterfactual replays, the real-data pairs and the provenance.

``build_report(store_dir, out_dir)`` writes::

    out_dir/index.html        self-contained (figures as data URIs, inline CSS)
    out_dir/summary.md        the headline numbers in Markdown
    out_dir/tables/*.csv      every table shown (and a few more)
    out_dir/figures/*.png     every figure shown, and the same figure as *.svg (for papers)
    out_dir/mcap/*.mcap       with ``case_files``: the counterfactual cases for Foxglove
    out_dir/.scpipe-report    the marker that lets a later build replace this folder

Any store table may be missing or empty: the sections that need it say so and the rest is
built. A section that fails unexpectedly is reported in place (with the error) instead of
aborting the build. Outputs are deterministic: same store and parameters, same bytes (no
timestamps, no absolute paths, fixed float formatting, deterministic PNGs).

The sections live in :mod:`scpipeline.report.sections`, one module each; this module loads
the store into a :class:`~scpipeline.report.context.Context`, runs the sections in order and
writes the files.
"""

from __future__ import annotations

import os
import re
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

import scpipeline
from scpipeline.contract import tables
from scpipeline.core.params import Params
from scpipeline.report import html
from scpipeline.report.context import Context
from scpipeline.report.sections import (
    case_study,
    counterfactuals,
    data,
    drivers,
    eeg,
    fig10,
    provenance,
    questionnaires,
    realdata,
    replication,
    table3,
)
from scpipeline.store import Snapshot, Store, StoreError

_NAME_RE = re.compile(r"[a-z0-9][a-z0-9_]*\.(csv|png|svg)")
#: Written into every report folder: a folder without it is never built into.
MARKER = ".scpipe-report"
#: The files a build replaces as a set, by sub-folder.
_OWNED = {"tables": ("*.csv",), "figures": ("*.png", "*.svg"), "mcap": ("*.mcap",)}
#: The files a build writes at the top of the report folder.
_TOP_FILES = ("index.html", "summary.md", MARKER)
_CSV_FLOAT = "%.10g"
#: The first characters that make a spreadsheet read a CSV cell as a formula (OWASP's CSV
#: injection rule); such a cell that is not a number is written with a leading quote.
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")
_NUMBER_RE = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?|[+-]?(inf|nan)", re.IGNORECASE)


@dataclass(frozen=True)
class ReportResult:
    """What :func:`build_report` wrote."""

    out_dir: Path
    index_html: Path
    summary_md: Path
    tables: tuple[Path, ...]
    figures: tuple[Path, ...]
    missing: tuple[str, ...]  # human-readable: which inputs were missing / empty
    errors: tuple[str, ...]  # sections that failed (should be empty)
    cases: tuple[str, ...]  # the Fig. 11 episodes


class ReportPathError(ValueError):
    """An output folder that cannot take the report (a file, or a folder of other things),
    or a file name for the report that is not a safe plain name inside it."""


class ReportCaseError(ValueError):
    """A requested Fig. 11 case that is not an episode of the store."""


def check_out_dir(out_dir: Path) -> None:
    """Raise :class:`ReportPathError` unless ``out_dir`` is new, empty or a previous report
    (it has the ``MARKER``): a build never deletes files it did not write. In a previous
    report, none of the files and folders a build writes may be a symbolic link, nor may a
    file it replaces be a folder: a build never writes or deletes outside the folder."""
    if out_dir.exists() and not out_dir.is_dir():
        raise ReportPathError(f"--out {out_dir} is a file, not a folder")
    if not out_dir.is_dir() or not any(out_dir.iterdir()):
        return
    if not (out_dir / MARKER).exists() and not (out_dir / MARKER).is_symlink():
        raise ReportPathError(
            f"--out {out_dir} is a folder that holds other files and no previous report "
            f"(no {MARKER}); give a new or empty folder"
        )
    for name in (*_TOP_FILES, *_OWNED):
        if (out_dir / name).is_symlink():
            raise ReportPathError(
                f"--out {out_dir}: {name} is a symbolic link, which a build never writes "
                "through; remove it or give a new folder"
            )
    for sub, patterns in _OWNED.items():
        if (out_dir / sub).exists() and not (out_dir / sub).is_dir():
            raise ReportPathError(f"--out {out_dir}: {sub} is a file, not a folder of a report")
        for pattern in patterns:
            for old in (out_dir / sub).glob(pattern):
                if old.is_dir() and not old.is_symlink():
                    raise ReportPathError(
                        f"--out {out_dir}: {sub}/{old.name} is a folder, not a file of a report"
                    )


def _check_cases(ctx: Context, cases: Sequence[str] | None) -> None:
    """Every requested case must be an episode of the store."""
    if not cases:
        return
    ep = ctx.df("episodes")
    known = set(ep["episode_id"].astype(str)) if "episode_id" in ep.columns else set()
    unknown = [c for c in cases if c not in known]
    if unknown:
        raise ReportCaseError(
            f"--case {', '.join(unknown)}: no such episode in the store "
            "(scpipe episodes --store STORE lists them)"
        )


def build_report(
    store_dir: Path | str,
    out_dir: Path,
    *,
    cases: Sequence[str] | None = None,
    params: Params | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    case_files: Callable[[str, Path], Path] | None = None,
    as_of: int | None = None,
) -> ReportResult:
    """Build the report of the store at ``store_dir`` (a folder or URL) into ``out_dir``
    (created), from the store as it is now or, with ``as_of``, as it was at that version
    (``scpipe store versions``; time travel as far back as ``vacuum`` allows). The
    provenance names the version of every table read.

    ``cases``: episode ids for Fig. 11 (default: chosen automatically, see
    ``sections.case_study.CASE_RULE``); an id the store does not hold raises
    :class:`ReportCaseError` before anything is written.
    ``params``: the parameter set to record in the provenance (default ``Params()``).
    ``progress``: ``progress(stage, done, total)`` over the steps (load, each section, write).
    ``case_files``: ``case_files(episode_id, folder)`` writes a file of a shown case into
    ``folder`` (``out_dir/mcap``) and returns its path; the counterfactual section links it.
    ``out_dir`` must be new, empty or a previous report (:func:`check_out_dir`); of a previous
    build, the ``tables/*.csv``, ``figures/*.png|svg`` and ``mcap/*.mcap`` files are replaced
    as a set and other files are left in place.
    """
    check_out_dir(Path(out_dir))
    store = Store(store_dir)
    ctx = Context(
        store=store,
        out_dir=Path(out_dir),
        params=params if params is not None else Params(),
        progress=lambda _s: None,
        snapshot=store.snapshot(as_of),
        case_files=case_files,
    )
    sections: list[tuple[str, str, Callable[[Context], str]]] = [
        ("data", "Data", data.render),
        ("replication", "Replication", lambda c: replication.render(c, cases)),
        ("table3", "Table 3: safety and efficiency", table3.render),
        ("fig10", "Fig. 10: lagging vehicle at the end", fig10.render),
        ("fig11", "Fig. 11: case study", lambda c: case_study.render(c, cases)),
        ("questionnaires", "Figs. 12-13: questionnaires", questionnaires.render),
        ("eeg", "Fig. 14: EEG", eeg.render),
        ("counterfactuals", "Counterfactuals", counterfactuals.render),
        ("drivers", "The drivers", drivers.render),
        ("realdata", "Real-data episodes", realdata.render),
        ("provenance", "Provenance", provenance.render),
    ]
    step = progress or (lambda _stage, _done, _total: None)
    n_steps = len(sections) + 2  # loading, the sections, writing: each called as it starts
    step("loading the store", 0, n_steps)
    _load(ctx)
    _check_cases(ctx, cases)
    _clear_previous(ctx.out_dir)
    for k, (anchor, title, render) in enumerate(sections, start=1):
        step(title, k, n_steps)
        _section(ctx, anchor, title, render)
    step("writing the files", n_steps - 1, n_steps)
    table_paths, fig_paths = _write_files(ctx)
    index = ctx.out_dir / "index.html"
    _write_file(index, _index_html(ctx).encode("utf-8"))
    summary = ctx.out_dir / "summary.md"
    _write_file(summary, _summary_md(ctx).encode("utf-8"))
    _write_file(ctx.out_dir / MARKER, b"a report of scpipe report; safe to rebuild\n")
    step("written", n_steps, n_steps)
    return ReportResult(
        out_dir=ctx.out_dir,
        index_html=index,
        summary_md=summary,
        tables=tuple(table_paths),
        figures=tuple(fig_paths),
        missing=tuple(ctx.missing),
        errors=tuple(ctx.errors),
        cases=tuple(ctx.cases),
    )


#: Tables of one row per step: read for the episodes a section draws, never loaded whole.
STEPWISE = ("samples", "decisions", "replay_samples")


def _load(ctx: Context) -> None:
    """Every table of the registry into ``ctx`` (the per-step ones only counted), with its
    status (rows, missing, ...), all at the snapshot's version."""
    assert ctx.snapshot is not None
    recorded = {t: n for t, n in _recorded_rows(ctx.snapshot).items() if n}
    for t in tables.TABLE_NAMES:
        try:
            if t in STEPWISE:
                rows, width = recorded.get(t, 0), int(t in recorded)
            else:
                df = ctx.snapshot.read(t)
                rows, width = df.height, df.width
        except StoreError as exc:
            ctx.status[t] = f"unreadable ({exc})"
            ctx.missing.append(f"{t}: unreadable ({exc})")
            continue
        if width == 0 or rows == 0:
            absent = tables.table(t).absent
            ctx.status[t] = absent or ("missing" if width == 0 else "empty")
            if not absent:
                ctx.missing.append(f"{t}: {ctx.status[t]}")
            continue
        ctx.status[t] = f"{rows} rows"
        if t in STEPWISE:
            ctx.stepwise[t] = rows
        else:
            ctx.data[t] = df.to_pandas()


def _recorded_rows(snapshot: Snapshot) -> dict[str, int]:
    """Rows per table as the snapshot's parts record them."""
    out: dict[str, int] = {}
    for entry in snapshot.parts().values():
        for t, n in entry.get("rows", {}).items():
            out[t] = out.get(t, 0) + int(n)
    return out


def _section(ctx: Context, anchor: str, title: str, fn: Callable[[Context], str]) -> None:
    """Run one section; one that fails shows its error in place of its content."""
    try:
        inner = fn(ctx)
    except Exception as exc:  # a broken section must not break the report
        msg = f"{title}: {type(exc).__name__}: {exc}"
        ctx.errors.append(msg)
        tb = traceback.format_exception_only(type(exc), exc)
        inner = html.p(f"This section failed: {''.join(tb).strip()}", "missing")
    ctx.sections.append((anchor, title, inner))


def _safe_path(out_dir: Path, sub: str, name: str) -> Path:
    if _NAME_RE.fullmatch(name) is None or sub not in ("tables", "figures"):
        raise ReportPathError(f"unsafe report file name {sub}/{name!r}")
    base = (out_dir / sub).resolve()
    path = (base / name).resolve()
    if path.parent != base:
        raise ReportPathError(f"report file {name!r} escapes {base}")
    return path


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    """``df`` as CSV, its text cells and column names made safe (:func:`csv_safe`)."""
    safe = df.rename(columns=lambda c: csv_safe(c) if isinstance(c, str) else c)
    for col in safe.columns:
        if safe[col].dtype == object or pd.api.types.is_string_dtype(safe[col].dtype):
            safe[col] = safe[col].map(lambda v: csv_safe(v) if isinstance(v, str) else v)
    text = safe.to_csv(index=False, lineterminator="\n", float_format=_CSV_FLOAT)
    _write_file(path, text.encode("utf-8"))


def csv_safe(text: str) -> str:
    """``text`` as a CSV cell a spreadsheet shows as text: one that starts like a formula
    (:data:`_FORMULA_START`) and is not a number gets a leading single quote; a carriage
    return becomes a line feed (the writer quotes a cell for the line feeds its line
    terminator holds, but not for a bare carriage return, which would split the row)."""
    if text.startswith(_FORMULA_START) and _NUMBER_RE.fullmatch(text) is None:
        text = "'" + text
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


def _write_files(ctx: Context) -> tuple[list[Path], list[Path]]:
    """The registered tables and figures (PNG and SVG), replacing those of a previous build;
    their paths (the figures' PNGs)."""
    for sub in ("tables", "figures"):
        folder = ctx.out_dir / sub
        folder.mkdir(parents=True, exist_ok=True)
        if folder.is_symlink():  # made one since the build began: never written through
            raise ReportPathError(f"report folder {folder} is a symbolic link")
    table_paths = []
    for name, df in sorted(ctx.tables.items()):
        path = _safe_path(ctx.out_dir, "tables", f"{name}.csv")
        _write_csv(path, df)
        table_paths.append(path)
    fig_paths = []
    for name, png in sorted(ctx.figures.items()):
        path = _safe_path(ctx.out_dir, "figures", f"{name}.png")
        _write_file(path, png)
        fig_paths.append(path)
        svg = ctx.vectors.get(name)
        if svg is not None:
            _write_file(_safe_path(ctx.out_dir, "figures", f"{name}.svg"), svg)
    return table_paths, fig_paths


def _write_file(path: Path, data: bytes) -> None:
    """``data`` as the file ``path``, created or truncated; a symbolic link in its place is
    refused (``O_NOFOLLOW``), never followed."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o666)
    except OSError as exc:
        if path.is_symlink():
            raise ReportPathError(f"report file {path} is a symbolic link") from None
        raise exc
    with os.fdopen(fd, "wb") as fh:
        fh.write(data)


def _clear_previous(out_dir: Path) -> None:
    """Remove the files a previous build wrote that a build replaces as a set (a symbolic
    link among them is removed itself, not what it points to)."""
    for sub, patterns in _OWNED.items():
        for pattern in patterns:
            for old in sorted((out_dir / sub).glob(pattern)):
                old.unlink()


def _index_html(ctx: Context) -> str:
    """The page: what it was built from, what was missing or failed, then the sections."""
    preamble = html.p(
        f"Study report built from store '{ctx.store.name}' by scpipeline {scpipeline.__version__}.",
        "note",
    )
    if ctx.missing:
        preamble += html.p("Missing inputs: " + "; ".join(ctx.missing) + ".", "missing")
    if ctx.errors:
        preamble += html.p("Sections that failed: " + "; ".join(ctx.errors), "missing")
    return html.page("scpipeline study report", ctx.sections, preamble)


def _summary_md(ctx: Context) -> str:
    """summary.md: the same header as the page, then the sections' Markdown.

    What comes from the store (the store's name, episode ids, table values, error texts)
    reaches it as text, never as HTML: the Markdown of summary.md has no HTML of its own, so
    every ``&``, ``<`` and ``>`` in it is written as an entity (:func:`md_text`); the
    store's name is a code span, and a header line keeps to one line.
    """
    md = ["# scpipeline study report\n\n"]
    md.append(f"Store {_md_code(ctx.store.name)}, scpipeline {scpipeline.__version__}.\n\n")
    if ctx.missing:
        md.append("Missing inputs:\n\n" + "".join(f"- {_md_line(m)}\n" for m in ctx.missing) + "\n")
    if ctx.errors:
        items = "".join(f"- {_md_line(e)}\n" for e in ctx.errors)
        md.append("Sections that failed:\n\n" + items + "\n")
    if ctx.cases:
        md.append("Fig. 11 cases: " + ", ".join(_md_line(c) for c in ctx.cases) + "\n\n")
    return "".join(md + [md_text(part) for part in ctx.md])


def md_text(text: str) -> str:
    """Markdown text with ``&``, ``<`` and ``>`` as entities: no raw HTML gets through."""
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def _md_line(text: str) -> str:
    """:func:`md_text` of ``text`` on one line (line breaks as spaces)."""
    return md_text(" ".join(str(text).splitlines()))


def _md_code(text: str) -> str:
    """``text`` on one line as a Markdown code span (shown as it is, never as HTML), its
    fence longer than any run of backticks in it."""
    line = " ".join(text.splitlines())
    runs = re.findall(r"`+", line)
    fence = "`" * (max((len(r) for r in runs), default=0) + 1)
    pad = " " if line.startswith("`") or line.endswith("`") else ""
    return f"{fence}{pad}{line}{pad}{fence}"
