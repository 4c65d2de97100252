"""One figure style for everything the tool draws: fixed rcParams, DPI and colours.

Matplotlib with the Agg canvas only (no pyplot state); the PNG metadata carries no software
tag or timestamp, so the same data gives the same bytes.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any, Final, cast

import matplotlib

matplotlib.use("Agg")

import matplotlib as mpl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.layout_engine import PlaceHolderLayoutEngine

from scpipeline.contract import vocabulary

__all__ = [
    "COLORS",
    "DPI",
    "RC",
    "Drawing",
    "color",
    "figure",
    "label",
    "pyplot",
    "render",
    "save_png",
    "to_png",
]

DPI: Final = 100
RC: Final[dict[str, Any]] = {
    "font.family": "DejaVu Sans",
    "font.size": 9,
    "axes.titlesize": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "figure.dpi": DPI,
    "savefig.dpi": DPI,
    "path.simplify": True,
    "svg.hashsalt": "scpipeline",
    "axes.unicode_minus": False,
    "text.usetex": False,
    # No layout engine but the one a figure asks for (fig.tight_layout(), once: _laid_out).
    "figure.autolayout": False,
    "figure.constrained_layout.use": False,
}
#: The colour of each algorithm, everywhere the tool draws one.
COLORS: Final = {"sc": "#1b9e77", "rss": "#7570b3", "nosc": "#d95f02"}
_EXTRA = ("#666666", "#e7298a", "#66a61e", "#e6ab02")


def color(alg: str) -> str:
    """The colour of an algorithm (a fixed one from a small palette for any other name)."""
    if alg in COLORS:
        return COLORS[alg]
    return _EXTRA[sum(map(ord, alg)) % len(_EXTRA)]


def label(alg: str) -> str:
    """How figures name an algorithm (SC, RSS, noSC)."""
    return vocabulary.ALGORITHM_LABELS.get(alg, alg)


@contextmanager
def figure(w: float, h: float) -> Iterator[Figure]:
    """A figure of ``w`` x ``h`` inches drawn with the tool's style."""
    with mpl.rc_context(cast(Any, RC)):
        fig = Figure(figsize=(w, h), dpi=DPI)
        FigureCanvasAgg(fig)
        yield fig


def _laid_out(fig: Figure) -> None:
    """Drop the placeholder engine ``fig.tight_layout()`` leaves behind. The layout is done
    and the placeholder lays out nothing, but savefig draws a figure that has any engine
    once with rendering disabled before it draws it: a third of a report figure's time,
    for the same bytes (docs/performance.md, "The report")."""
    if isinstance(fig.get_layout_engine(), PlaceHolderLayoutEngine):
        fig.set_layout_engine(None)  # None, not "none": that is the placeholder


def to_png(fig: Figure) -> bytes:
    """Deterministic PNG bytes of ``fig`` (no Software tag, fixed DPI)."""
    buf = io.BytesIO()
    with mpl.rc_context(cast(Any, RC)):
        _laid_out(fig)
        fig.savefig(buf, format="png", dpi=DPI, metadata={"Software": None})
    return buf.getvalue()


@dataclass(frozen=True)
class Drawing:
    """One figure as a raster for the page (``png``, at ``DPI``) and as vectors for papers
    (``svg``: text as paths, no date, ids salted by ``RC``: the same data, the same bytes)."""

    png: bytes
    svg: bytes


def render(fig: Figure) -> Drawing:
    """``fig`` as PNG and SVG (:class:`Drawing`)."""
    buf = io.BytesIO()
    with mpl.rc_context(cast(Any, RC)):
        _laid_out(fig)
        fig.savefig(buf, format="svg", metadata={"Date": None, "Creator": None})
    return Drawing(png=to_png(fig), svg=buf.getvalue())


def pyplot() -> ModuleType:
    """``matplotlib.pyplot`` on the Agg canvas (no display needed)."""
    import matplotlib.pyplot as plt

    return plt


def save_png(fig: Any, path: Path) -> None:
    """Save a pyplot figure deterministically (no software/date metadata in the PNG)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with mpl.rc_context(cast(Any, RC)):
        _laid_out(fig)
    fig.savefig(path, dpi=DPI, metadata={"Software": None})
    pyplot().close(fig)
