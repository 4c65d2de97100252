"""What every section of the report reads from and writes to while the report is built.

The store is read at one version (a :class:`~scpipeline.store.Snapshot`: the latest, or the
one ``--as-of`` names) and its episode-level tables loaded once (``build._load``) into a
:class:`Context`; the per-step tables (``samples``, ``decisions``, ``replay_samples``) are not
loaded but read for the episodes a section asks for (:meth:`Context.steps`), so memory does
not grow with the store. Each section
(:mod:`scpipeline.report.sections`) reads them through it and hands back its HTML, while the
tables, figures and Markdown lines it registers are written out at the end by
:func:`scpipeline.report.build.build_report`. The study's own parameters (the population and
the RSS mode it was simulated with) come from the logs' metadata, kept by ingest in the
``sources`` table: :func:`study_parameters`.
"""

from __future__ import annotations

from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Final

import pandas as pd
import polars as pl

from scpipeline import store as store_pkg
from scpipeline.common import studyparams
from scpipeline.core.params import Params
from scpipeline.report import html
from scpipeline.store import Snapshot, Store
from scpipeline.viz import style

__all__ = ["STUDY_RECORD", "Context", "StudyParameters", "study_parameters"]

#: The metadata record of a log that holds the study's parameters (``common.studyparams``).
STUDY_RECORD: Final = studyparams.STUDY_RECORD
StudyParameters = studyparams.StudyParameters


def study_parameters(sources: pd.DataFrame) -> StudyParameters:
    """The study's parameters from the ``sources`` table (columns ``source``, ``metadata``):
    :func:`scpipeline.common.studyparams.study_parameters` of its rows."""
    if sources.empty or not {"source", "metadata"} <= set(sources.columns):
        return studyparams.study_parameters(None)
    return studyparams.study_parameters(zip(sources["source"], sources["metadata"], strict=True))


@dataclass
class Context:
    """The inputs of the report and everything its sections produce."""

    store: Store
    out_dir: Path
    params: Params
    progress: Callable[[str], None]
    data: dict[str, pd.DataFrame] = field(default_factory=dict)  # store tables, by name
    status: dict[str, str] = field(default_factory=dict)  # "N rows", "missing", ... by table
    missing: list[str] = field(default_factory=list)  # human-readable, for the preamble
    errors: list[str] = field(default_factory=list)  # sections that failed
    tables: dict[str, pd.DataFrame] = field(default_factory=dict)  # written as tables/*.csv
    figures: dict[str, bytes] = field(default_factory=dict)  # written as figures/*.png
    vectors: dict[str, bytes] = field(default_factory=dict)  # written as figures/*.svg
    sections: list[tuple[str, str, str]] = field(default_factory=list)  # anchor, title, HTML
    md: list[str] = field(default_factory=list)  # summary.md, after its header
    cases: list[str] = field(default_factory=list)  # the Fig. 11 episodes
    snapshot: Snapshot | None = None  # the store state read; its versions are recorded
    stepwise: dict[str, int] = field(default_factory=dict)  # per-step tables: rows, not loaded
    case_files: Callable[[str, Path], Path] | None = None  # (episode id, folder) -> file
    as_of: int | None = None  # the generation --as-of asked for (None: the latest)
    #: Where ``params`` comes from, one sentence (``common.studyparams.Choice.said``).
    params_said: str = ""
    #: The stored replays left out as stale (``common.replay_status.split_stale``).
    stale_replays: pd.DataFrame = field(default_factory=pd.DataFrame)

    def step_episodes(self, name: str) -> set[str]:
        """The episode ids that per-step table ``name`` has rows of (read one column, a
        batch at a time)."""
        if self.snapshot is None or not self.stepwise.get(name):
            return set()
        ids: set[str] = set()
        for batch in self.snapshot.batches(name, ["episode_id"]):
            ids.update(batch.get_column("episode_id").cast(pl.Utf8).unique().to_list())
        return ids

    def steps(self, name: str, episode_ids: Collection[str]) -> pl.DataFrame:
        """The rows of per-step table ``name`` of ``episode_ids`` only (their partitions),
        in the store's read order; an empty frame if there are none."""
        if self.snapshot is None or not self.stepwise.get(name):
            return pl.DataFrame()
        where = store_pkg.episode_filter(name, episode_ids)
        return self.snapshot.read(name, where=where)

    @cached_property
    def study(self) -> StudyParameters:
        """The study's parameters, read from its logs' metadata (:func:`study_parameters`)."""
        return study_parameters(self.df("sources"))

    def df(self, name: str) -> pd.DataFrame:
        """Store table ``name`` (an empty frame if it is missing or empty)."""
        return self.data.get(name, pd.DataFrame())

    def has(self, name: str, *cols: str) -> bool:
        """Whether table ``name`` has rows and all of ``cols``."""
        d = self.data.get(name)
        return d is not None and not d.empty and all(c in d.columns for c in cols)

    def need(self, name: str, *cols: str) -> str:
        """'' if table ``name`` has rows and ``cols``; else an HTML 'missing' note."""
        if self.has(name, *cols):
            return ""
        d = self.data.get(name)
        if d is None or d.empty:
            why = f"table '{name}' is {self.status.get(name, 'missing')}"
        else:
            why = f"table '{name}' lacks columns {sorted(set(cols) - set(d.columns))}"
        return html.p(f"Not available: {why}.", "missing")

    def table(self, name: str, df: pd.DataFrame) -> str:
        """Register ``df`` as ``tables/<name>.csv``; the HTML line that names the file."""
        self.tables[name] = df
        return f'<p class="method">CSV: tables/{html.esc(name)}.csv</p>'

    def figure(self, name: str, drawing: style.Drawing | bytes, alt: str, caption: str = "") -> str:
        """Register ``drawing`` as ``figures/<name>.png`` (and ``.svg`` when it has one); the
        embedded figure, its caption and its file names."""
        png = drawing.png if isinstance(drawing, style.Drawing) else drawing
        self.figures[name] = png
        files = f"PNG: figures/{html.esc(name)}.png"
        if isinstance(drawing, style.Drawing):
            self.vectors[name] = drawing.svg
            files += f", SVG: figures/{html.esc(name)}.svg"
        return html.img(png, alt, caption) + f'<p class="method">{files}</p>'
