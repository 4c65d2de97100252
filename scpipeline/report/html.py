"""Minimal, self-contained HTML (and Markdown) rendering for the report.

Every value that comes from the data goes through :func:`esc` (``html.escape`` with quotes);
the only markup not escaped is the fixed structure produced here. Figures are embedded as
``data:image/png;base64`` URIs, the CSS is inline: the page is readable offline.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
import pandas as pd

CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0;color:#222;
background:#fafafa;line-height:1.4}
main{max-width:1200px;margin:0 auto;padding:1em 2em 4em;background:#fff}
h1{font-size:1.6em;margin-bottom:.2em}h2{border-bottom:2px solid #ddd;padding-bottom:.2em;
margin-top:2em}h3{margin-top:1.4em}
table{border-collapse:collapse;margin:.6em 0 1em;font-size:.85em}
th,td{border:1px solid #ccc;padding:.2em .5em;text-align:right;vertical-align:top}
th{background:#f0f0f0}td{white-space:nowrap}td.s,th.s{text-align:left}
table.wrap td{white-space:normal}table.wrap td.s{min-width:7em;max-width:44em}
.scroll{overflow-x:auto;max-width:100%}
figure{margin:1em 0}figure img{max-width:100%;height:auto;border:1px solid #eee;
box-sizing:border-box}
figcaption{font-size:.85em;color:#555}
.note{background:#fff8e1;border-left:4px solid #f0b400;padding:.4em .8em;margin:.6em 0}
.missing{background:#fdecea;border-left:4px solid #d93025;padding:.4em .8em;margin:.6em 0}
.method{font-size:.85em;color:#444;background:#f6f8fa;padding:.4em .8em;border-radius:4px}
pre{background:#f6f8fa;padding:.6em;overflow-x:auto;font-size:.8em}
nav ul{columns:2;font-size:.9em}
details{margin:.6em 0}summary{cursor:pointer;color:#1a4f8b}
@media print{body{background:#fff;font-size:9pt}main{max-width:none;padding:0}
.scroll{overflow:visible}table{font-size:7pt;page-break-inside:auto;table-layout:fixed;
width:100%}tr{page-break-inside:avoid}
th,td{padding:.1em .25em;overflow-wrap:anywhere;white-space:normal}
figure{page-break-inside:avoid}nav{display:none}
details::details-content{content-visibility:visible;display:block}
pre{white-space:pre-wrap}}
"""


def esc(x: Any) -> str:
    """HTML-escape ``str(x)`` (quotes too)."""
    return html.escape(str(x), quote=True)


def fmt(v: Any, digits: int = 3) -> str:
    """Display text of a cell: integers as is, floats to ``digits`` significant decimals,
    p-like small values in scientific notation, NaN/None as an en dash."""
    if v is None:
        return "–"
    if isinstance(v, bool | np.bool_):
        return "yes" if bool(v) else "no"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        if math.isnan(f):
            return "–"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        if f != 0 and abs(f) < 10 ** (-digits):
            return f"{f:.2e}"
        if f == round(f) and abs(f) < 1e12 and digits == 0:
            return str(int(f))
        return f"{f:.{digits}f}"
    try:
        if pd.isna(v):
            return "–"
    except (TypeError, ValueError):
        pass
    return str(v)


def table(
    df: pd.DataFrame,
    *,
    digits: int = 3,
    max_rows: int | None = None,
    index: bool = False,
    wrap: bool = False,
) -> str:
    """An HTML table of ``df`` (escaped); text columns left-aligned; ``wrap``: long text
    cells wrap (for tables of sentences), where other tables keep each cell on one line."""
    if df is None or (df.empty and len(df.columns) == 0):
        return '<p class="note">(empty)</p>'
    d = df.reset_index() if index else df
    shown = d if max_rows is None else d.head(max_rows)
    text_cols = {c for c in d.columns if d[c].dtype == object or str(d[c].dtype) == "str"}
    # a heading may break after an underscore (danger_ci_low), so that numeric columns
    # stay narrow and a wide table fits the page
    head = "".join(
        f'<th class="{"s" if c in text_cols else ""}">{esc(c).replace("_", "_<wbr>")}</th>'
        for c in d.columns
    )
    body = []
    for row in shown.itertuples(index=False):
        cells = "".join(
            f'<td class="{"s" if c in text_cols else ""}">{esc(fmt(v, digits))}</td>'
            for c, v in zip(d.columns, row, strict=True)
        )
        body.append(f"<tr>{cells}</tr>")
    more = ""
    if max_rows is not None and len(d) > max_rows:
        more = f'<p class="note">{len(d) - max_rows} more rows in the CSV.</p>'
    cls = ' class="wrap"' if wrap else ""
    return (
        f'<div class="scroll"><table{cls}><thead><tr>{head}</tr></thead>'
        f"<tbody>{''.join(body)}</tbody></table></div>{more}"
    )


def img(png: bytes, alt: str, caption: str = "") -> str:
    """A figure with the PNG embedded as a data URI."""
    uri = "data:image/png;base64," + base64.b64encode(png).decode("ascii")
    cap = f"<figcaption>{esc(caption)}</figcaption>" if caption else ""
    return f'<figure><img src="{uri}" alt="{esc(alt)}">{cap}</figure>'


def p(text: str, cls: str = "") -> str:
    """A paragraph of escaped ``text``; ``cls``: note, missing or method (see ``CSS``)."""
    c = f' class="{esc(cls)}"' if cls else ""
    return f"<p{c}>{esc(text)}</p>"


def link(href: str, text: str) -> str:
    """A link to a file of the report (``href`` relative, no scheme, escaped)."""
    if ":" in href or href.startswith(("/", "\\")) or ".." in href.split("/"):
        raise ValueError(f"not a relative link inside the report: {href!r}")
    return f'<a href="{esc(href)}">{esc(text)}</a>'


def details(summary: str, inner: str) -> str:
    """``inner`` HTML collapsed under the escaped ``summary`` (opened by a click; printed
    in full)."""
    return f"<details><summary>{esc(summary)}</summary>{inner}</details>"


def ul(items: Iterable[str]) -> str:
    """A bulleted list, each item escaped."""
    return "<ul>" + "".join(f"<li>{esc(i)}</li>" for i in items) + "</ul>"


def pre(text: str) -> str:
    """Preformatted escaped ``text``."""
    return f"<pre>{esc(text)}</pre>"


def page(title: str, sections: Sequence[tuple[str, str, str]], preamble: str = "") -> str:
    """The whole document; ``sections`` are ``(anchor, heading, inner_html)``."""
    nav = "".join(f'<li><a href="#{esc(a)}">{esc(h)}</a></li>' for a, h, _ in sections)
    body = "".join(f'<section id="{esc(a)}"><h2>{esc(h)}</h2>{inner}</section>'
                   for a, h, inner in sections)  # fmt: skip
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        '<meta name="viewport" content="width=device-width, initial-scale=1">'
        f"<title>{esc(title)}</title><style>{CSS}</style></head><body><main>"
        f"<h1>{esc(title)}</h1>{preamble}<nav><ul>{nav}</ul></nav>{body}</main></body></html>\n"
    )


# --------------------------------------------------------------------------------------------
# Markdown (summary.md)
# --------------------------------------------------------------------------------------------


def md_cell(v: Any, digits: int = 3) -> str:
    """A Markdown table cell (or a line of text): :func:`fmt`, with backslashes and pipes
    escaped (a renderer shows them as they are) and newlines as spaces."""
    return fmt(v, digits).replace("\\", "\\\\").replace("|", "\\|").replace("\n", " ")


def md_table(df: pd.DataFrame, digits: int = 3) -> str:
    """A GitHub-flavoured Markdown table of ``df``."""
    if df is None or df.empty:
        return "(empty)\n"
    cols = [str(c) for c in df.columns]
    lines = ["| " + " | ".join(md_cell(c) for c in cols) + " |", "|" + "---|" * len(cols)]
    for row in df.itertuples(index=False):
        lines.append("| " + " | ".join(md_cell(v, digits) for v in row) + " |")
    return "\n".join(lines) + "\n"
