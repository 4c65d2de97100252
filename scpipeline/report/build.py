"""Build the study report from a store: the paper's Table 3 and Figs. 10-14 (docs/model.md
sections 9 and 10), the counterfactual replays, the real-data pairs and the provenance.

``build_report(store_dir, out_dir)`` writes::

    out_dir/index.html        self-contained (figures as data URIs, inline CSS)
    out_dir/summary.md        the headline numbers in Markdown
    out_dir/episodes.html     every episode and replay, a table to sort and filter (offline)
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
from scpipeline.common import paramfile, replay_status, studyparams
from scpipeline.contract import tables
from scpipeline.core.params import Params
from scpipeline.report import browser, html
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
from scpipeline.store import Snapshot, Store

_NAME_RE = re.compile(r"[a-z0-9][a-z0-9_]*\.(csv|png|svg)")
#: Written into every report folder: a folder without it is never built into.
MARKER = ".scpipe-report"
#: The files a build replaces as a set, by sub-folder.
_OWNED = {"tables": ("*.csv",), "figures": ("*.png", "*.svg"), "mcap": ("*.mcap",)}
#: The files a build writes at the top of the report folder.
_TOP_FILES = ("index.html", "summary.md", "episodes.html", MARKER)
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
    episodes_html: Path  # every episode and replay (browser.page)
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


class ReportSectionError(ValueError):
    """A section name that is not one of the report's (:data:`SECTIONS`)."""


class ReportMixedError(ValueError):
    """Replays made under different parameter sets, which a report does not pool (unless
    it is asked to show each set apart)."""


#: The report's sections in page order: the anchor (the name ``sections`` and ``scpipe
#: report --section`` take) and the heading.
SECTIONS: tuple[tuple[str, str], ...] = (
    ("data", "Data"),
    ("replication", "Replication"),
    ("table3", "Table 3: safety and efficiency"),
    ("fig10", "Fig. 10: lagging vehicle at the end"),
    ("fig11", "Fig. 11: case study"),
    ("questionnaires", "Figs. 12-13: questionnaires"),
    ("eeg", "Fig. 14: EEG"),
    ("counterfactuals", "Counterfactuals"),
    ("drivers", "The drivers"),
    ("realdata", "Real-data episodes"),
    ("provenance", "Provenance"),
)
SECTION_NAMES: tuple[str, ...] = tuple(anchor for anchor, _ in SECTIONS)


def check_sections(sections: Sequence[str] | None) -> tuple[str, ...]:
    """The anchors of the sections to build, in page order (``None``: every section);
    :class:`ReportSectionError` naming the report's sections for a name that is none."""
    if sections is None:
        return SECTION_NAMES
    asked = [sections] if isinstance(sections, str) else list(sections)  # a str: one name
    unknown = [s for s in asked if s not in SECTION_NAMES]
    if unknown:
        raise ReportSectionError(
            f"--section {', '.join(unknown)}: no such section of the report; "
            f"the sections are {', '.join(SECTION_NAMES)}"
        )
    return tuple(s for s in SECTION_NAMES if s in asked)


def _renderer(anchor: str, cases: Sequence[str] | None) -> Callable[[Context], str]:
    """The function that renders section ``anchor`` (``cases``: the requested Fig. 11
    cases, for the sections that show them)."""
    if anchor == "replication":
        return lambda c: replication.render(c, cases)
    if anchor == "fig11":
        return lambda c: case_study.render(c, cases)
    plain: dict[str, Callable[[Context], str]] = {
        "data": data.render,
        "table3": table3.render,
        "fig10": fig10.render,
        "questionnaires": questionnaires.render,
        "eeg": eeg.render,
        "counterfactuals": counterfactuals.render,
        "drivers": drivers.render,
        "realdata": realdata.render,
        "provenance": provenance.render,
    }
    return plain[anchor]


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
    allow_mixed: bool = False,
    params_said: str = "",
    sections: Sequence[str] | None = None,
) -> ReportResult:
    """Build the report of the store at ``store_dir`` (a folder or URL) into ``out_dir``
    (created), from the store as it is now or, with ``as_of``, as it was at that version
    (``scpipe store versions``; time travel as far back as ``vacuum`` allows). The
    provenance names the version of every table read.

    ``cases``: episode ids for Fig. 11 (default: chosen automatically, see
    ``sections.case_study.CASE_RULE``); an id the store does not hold raises
    :class:`ReportCaseError` before anything is written.
    ``params``: the parameter set of the report (default: the store's recorded set, or the
    defaults when it records none; ``params_said`` says where a given one comes from).
    Replays made from a log the store no longer holds are left out and named
    (:func:`scpipeline.common.replay_status.split_stale`); replays of several parameter
    sets raise :class:`ReportMixedError` before anything is written, unless
    ``allow_mixed`` (the counterfactuals then show each set apart).
    ``progress``: ``progress(stage, done, total)`` over the steps (load, each section, write).
    ``case_files``: ``case_files(episode_id, folder)`` writes a file of a shown case into
    ``folder`` (``out_dir/mcap``) and returns its path; the counterfactual section links it.
    ``out_dir`` must be new, empty or a previous report (:func:`check_out_dir`); of a previous
    build, the ``tables/*.csv``, ``figures/*.png|svg`` and ``mcap/*.mcap`` files are replaced
    as a set and other files are left in place.
    ``sections``: the anchors of the sections to build (:data:`SECTION_NAMES`; default:
    every one), shown in page order. The store is loaded, the replays screened and the
    Fig. 11 cases chosen as for a full build, so a section built alone is as in a full
    build; the page and summary.md name the sections left out. A name that is not a
    section raises :class:`ReportSectionError` before anything is written.
    """
    chosen = check_sections(sections)
    check_out_dir(Path(out_dir))
    store = Store(store_dir)
    written: dict[str, str] = {}  # episode id -> its MCAP file, relative to the report

    def recorded(episode_id: str, folder: Path) -> Path:
        assert case_files is not None
        path = case_files(episode_id, folder)
        written[episode_id] = f"mcap/{path.name}"
        return path

    ctx = Context(
        store=store,
        out_dir=Path(out_dir),
        params=params if params is not None else Params(),
        progress=lambda _s: None,
        snapshot=store.snapshot(as_of),
        case_files=None if case_files is None else recorded,
        as_of=as_of,
    )
    left_out = [(a, t) for a, t in SECTIONS if a not in chosen]
    built = [(a, t, _renderer(a, cases)) for a, t in SECTIONS if a in chosen]
    step = progress or (lambda _stage, _done, _total: None)
    n_steps = len(built) + 2  # loading, the sections, writing: each called as it starts
    step("loading the store", 0, n_steps)
    _load(ctx)
    if params is None:
        ctx.params, ctx.params_said = _store_params(ctx)
    else:
        ctx.params_said = (
            params_said or f"parameters: as given; hash {paramfile.params_hash(params)}"
        )
    _screen_replays(ctx, allow_mixed)
    _check_cases(ctx, cases)
    _clear_previous(ctx.out_dir)
    if "fig11" not in chosen:  # the other sections and the browser show its cases
        try:
            ctx.cases = case_study.chosen_cases(ctx, cases)
        except Exception as exc:  # reported as the section itself would report it
            ctx.errors.append(f"Fig. 11 cases: {type(exc).__name__}: {exc}")
    for k, (anchor, title, render) in enumerate(built, start=1):
        step(title, k, n_steps)
        _section(ctx, anchor, title, render)
    step("writing the files", n_steps - 1, n_steps)
    table_paths, fig_paths = _write_files(ctx)
    index = ctx.out_dir / "index.html"
    _write_file(index, _index_html(ctx, left_out).encode("utf-8"))
    summary = ctx.out_dir / "summary.md"
    _write_file(summary, _summary_md(ctx, left_out).encode("utf-8"))
    runs = browser.runs_frame(ctx.df("episodes"), ctx.df("replays"))
    links = browser.episode_links(ctx.cases, written, ctx.store.uri)
    episodes = ctx.out_dir / "episodes.html"
    _write_file(episodes, browser.page(runs, links).encode("utf-8"))
    _write_file(ctx.out_dir / MARKER, b"a report of scpipe report; safe to rebuild\n")
    step("written", n_steps, n_steps)
    return ReportResult(
        out_dir=ctx.out_dir,
        index_html=index,
        summary_md=summary,
        episodes_html=episodes,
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
    status (rows, missing, ...), all at the snapshot's version; ``StoreError`` if one cannot
    be read."""
    assert ctx.snapshot is not None
    recorded = {t: n for t, n in _recorded_rows(ctx.snapshot).items() if n}
    for t in tables.TABLE_NAMES:
        # A table that cannot be read (a file damaged inside, with its size and end marker
        # intact) is a damaged store: its StoreError ends the build, so that no report of a
        # part of the store is ever published.
        if t in STEPWISE:
            rows, width = recorded.get(t, 0), int(t in recorded)
        else:
            df = ctx.snapshot.read(t)
            rows, width = df.height, df.width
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


def _store_params(ctx: Context) -> tuple[Params, str]:
    """The store's recorded parameter set and where it comes from (the defaults, saying why,
    when the store records none or its sources disagree)."""
    try:
        choice = studyparams.choose(ctx.study, None)
    except studyparams.ParamsError as exc:
        return Params(), f"parameters: the defaults ({exc})"
    return choice.params, choice.said


def _screen_replays(ctx: Context, allow_mixed: bool) -> None:
    """Leave the stale replays out of ``ctx`` (kept in ``ctx.stale_replays``, named by the
    counterfactuals); refuse replays of several parameter sets unless ``allow_mixed``."""
    rp = ctx.df("replays")
    if rp.empty:
        return
    assert ctx.snapshot is not None
    txns = replay_status.log_txns(ctx.snapshot.records)
    current, stale = replay_status.split_stale(rp, ctx.df("episodes"), txns)
    ctx.data["replays"], ctx.stale_replays = current, stale
    hashes = replay_status.params_hashes(current)
    if len(hashes) > 1 and not allow_mixed:
        counts = current["params_hash"].astype(str).value_counts().to_dict()
        raise ReportMixedError(
            replay_status.mixed_message(f"the replays of store {ctx.store.uri}", hashes, counts)
        )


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


def built_from(ctx: Context) -> str:
    """What the report was built from, in one sentence: the store's location (its absolute
    path or URL), the generation read and, for an ``--as-of`` report, the store's latest."""
    assert ctx.snapshot is not None
    gen = ctx.snapshot.version
    text = f"Study report of the store {ctx.store.uri} at generation {gen}"
    if ctx.as_of is not None:
        latest = ctx.store.snapshot().version
        now = "the latest" if latest == gen else f"the store is now at generation {latest}"
        text += f" (--as-of {ctx.as_of}: the store as it was then; {now})"
    return text + f", built by scpipeline {scpipeline.__version__}."


def left_out_text(left_out: Sequence[tuple[str, str]]) -> str:
    """The sentence that names the sections a build left out (``(anchor, heading)``, page
    order) and how to build them; '' for a full build."""
    if not left_out:
        return ""
    built = [a for a in SECTION_NAMES if a not in {anchor for anchor, _ in left_out}]
    asked = " ".join(f"--section {a}" for a in built) or "no section"
    names = "; ".join(f"{title} ({anchor})" for anchor, title in left_out)
    return (
        f"Sections left out of this build ({asked}): {names}. scpipe report without "
        "--section builds every section; --section NAME (repeatable) builds the ones named."
    )


def _index_html(ctx: Context, left_out: Sequence[tuple[str, str]]) -> str:
    """The page: what it was built from, what was missing or failed, the sections left out,
    then the sections."""
    preamble = html.p(built_from(ctx), "note")
    preamble += (
        '<p class="note">Every episode and replay, sortable and filterable, with the outcome '
        f"of each run: {html.link('episodes.html', 'episodes.html')}.</p>"
    )
    if ctx.missing:
        preamble += html.p("Missing inputs: " + "; ".join(ctx.missing) + ".", "missing")
    if ctx.errors:
        preamble += html.p("Sections that failed: " + "; ".join(ctx.errors), "missing")
    if left_out:
        preamble += html.p(left_out_text(left_out), "missing")
    return html.page("scpipeline study report", ctx.sections, preamble)


def _summary_md(ctx: Context, left_out: Sequence[tuple[str, str]]) -> str:
    """summary.md: the same header as the page (with the sections left out), then the
    sections' Markdown.

    What comes from the store (the store's location, episode ids, table values, error
    texts) reaches it as text, never as HTML: the Markdown of summary.md has no HTML of its
    own, and :func:`md_text` backslash-escapes every ``<`` that could open a tag and every
    ``&`` that could start an entity (so ``< 30 km/h`` stays as it is, readable as plain
    text); the store's location is a code span, and a header line keeps to one line.
    """
    md = ["# scpipeline study report\n\n"]
    assert ctx.snapshot is not None
    md.append(f"Store {_md_code(ctx.store.uri)}, generation {ctx.snapshot.version}")
    if ctx.as_of is not None:
        md.append(f" (--as-of {ctx.as_of})")
    md.append(f", scpipeline {scpipeline.__version__}.\n\n")
    if ctx.missing:
        md.append("Missing inputs:\n\n" + "".join(f"- {_md_line(m)}\n" for m in ctx.missing) + "\n")
    if ctx.errors:
        items = "".join(f"- {_md_line(e)}\n" for e in ctx.errors)
        md.append("Sections that failed:\n\n" + items + "\n")
    if left_out:
        md.append(md_text(left_out_text(left_out)) + "\n\n")
    if ctx.cases:
        md.append("Fig. 11 cases: " + ", ".join(_md_line(c) for c in ctx.cases) + "\n\n")
    return "".join(md + [md_text(part) for part in ctx.md])


#: A ``<`` that CommonMark could read as the start of raw HTML or an autolink (a tag name,
#: ``/``, ``!`` or ``?`` follows it), and an ``&`` that could start an entity; each after an
#: even run of backslashes (an odd run has escaped it already).
_MD_TAG = re.compile(r"(?<!\\)((?:\\\\)*)<(?=[A-Za-z/!?])")
_MD_ENTITY = re.compile(
    r"(?<!\\)((?:\\\\)*)&(?=#[0-9]{1,7};|#[xX][0-9A-Fa-f]{1,6};|[A-Za-z][A-Za-z0-9]{0,31};)"
)
_MD_QUOTE = re.compile(r"(?m)^( {0,3})>")


def md_text(text: str) -> str:
    """Markdown text in which no raw HTML, entity or block quote gets through: a ``<`` that
    could open a tag or an autolink, an ``&`` that could start an entity and a ``>`` that
    starts a line are backslash-escaped (a renderer shows them as they are); every other
    character, such as the ``<`` of ``< 30 km/h``, stays as written."""
    text = _MD_TAG.sub(lambda m: m.group(1) + "\\<", text)
    text = _MD_ENTITY.sub(lambda m: m.group(1) + "\\&", text)
    return _MD_QUOTE.sub(lambda m: m.group(1) + "\\>", text)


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
