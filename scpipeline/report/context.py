"""What every section of the report reads from and writes to while the report is built.

The store's tables are loaded once (``build._load``) into a :class:`Context`; each section
(:mod:`scpipeline.report.sections`) reads them through it and hands back its HTML, while the
tables, figures and Markdown lines it registers are written out at the end by
:func:`scpipeline.report.build.build_report`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import polars as pl

from scpipeline.core.params import Params
from scpipeline.report import html
from scpipeline.store import Store
from scpipeline.viz import style

__all__ = ["Context"]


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
    samples: pl.DataFrame | None = None  # kept as polars: large, filtered on demand
    case_files: Callable[[str, Path], Path] | None = None  # (episode id, folder) -> file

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
