"""Section "Provenance": what the report was built from (the store's manifest and the Delta
version of every table read, the parameter set with its errata switches, docs/model.md
section 10) and what ingestion rejected."""

from __future__ import annotations

import json
from typing import Any

import pandas as pd

import scpipeline
from scpipeline.common import paramfile
from scpipeline.core import params
from scpipeline.report import html
from scpipeline.report.context import Context


def render(ctx: Context) -> str:
    """The manifest, the parameters and the quarantine."""
    assert ctx.snapshot is not None
    man = ctx.snapshot.manifest()
    kinds = part_kinds(man.get("parts", {}))
    out = html.p(
        f"scpipeline version {scpipeline.__version__}; store {ctx.store.uri}, generation "
        f"{man.get('generation')} (the version of _parts read), {_parts_text(kinds)}.",
        "note",
    )
    mdf = _manifest_table(man)
    out += "<h3>Manifest</h3>" + html.details(
        f"Parts of the store ({_parts_text(kinds)})", html.table(mdf)
    )
    out += ctx.table("manifest", mdf)
    vdf = _versions_table(ctx)
    out += "<h3>Table versions read</h3>" + html.p(VERSIONS_NOTE, "method")
    out += html.table(vdf) + ctx.table("store_versions", vdf)
    errata = _errata_table(ctx.params)
    ph = paramfile.params_hash(ctx.params)
    out += "<h3>Parameters</h3>" + html.p("Errata choices:", "note") + html.table(errata)
    out += html.p(f"Parameter-set hash: {ph} (compare with the replays' params_hash).", "note")
    if ctx.params_said:  # where the set comes from: the store's record, a file, the defaults
        out += html.p(ctx.params_said[:1].upper() + ctx.params_said[1:] + ".", "note")
    out += "<details><summary>Full parameter set (TOML)</summary>"
    out += html.pre(paramfile.dumps(ctx.params)) + "</details>"
    out += "<h3>Quarantine</h3>" + _quarantine(ctx)
    ctx.md.append(
        "## Provenance\n\n"
        f"- scpipeline {scpipeline.__version__}\n- generation {man.get('generation')}, "
        f"{_parts_text(kinds)}\n- errata: "
        + ", ".join(f"{r.parameter} = {r.value}" for r in errata.itertuples())
        + f"\n- params hash {ph}"
        + "\n"
    )
    return out


def part_kinds(parts: dict[str, Any]) -> dict[str, int]:
    """How many parts of each kind the store holds: a part's kind is its key up to the first
    ``:`` (``log`` for an ingested log, whose row is in table sources; ``ratings``,
    ``subjects``, ``replay``...)."""
    kinds: dict[str, int] = {}
    for key in parts:
        kind = str(key).split(":", 1)[0] if ":" in str(key) else "other"
        kinds[kind] = kinds.get(kind, 0) + 1
    return dict(sorted(kinds.items()))


def _parts_text(kinds: dict[str, int]) -> str:
    """``27 parts: 24 log, 1 ratings, 1 replay, 1 subjects``."""
    total = sum(kinds.values())
    return (
        f"{total} parts: " + ", ".join(f"{n} {k}" for k, n in kinds.items())
        if total
        else "no parts"
    )


VERSIONS_NOTE = (
    "The Delta Lake version of each store table this report read; the generation is the "
    "version of the part table (_parts). scpipe report --as-of GENERATION rebuilds this "
    "report from the same versions (until scpipe store vacuum removes their files)."
)


def _versions_table(ctx: Context) -> pd.DataFrame:
    """One row per table read: its Delta version (``_parts``: the generation)."""
    assert ctx.snapshot is not None
    rows = [("_parts", ctx.snapshot.version)]
    rows += sorted(ctx.snapshot.versions().items())
    return pd.DataFrame(rows, columns=["table", "version"])


def _manifest_table(man: dict[str, Any]) -> pd.DataFrame:
    """One row per source of the store: its hash, its rows per table, the rest of its entry."""
    rows = []
    for key in sorted(man.get("parts", {})):
        e = man["parts"][key]
        extra = {k: v for k, v in e.items() if k not in ("files", "rows", "sha256")}
        rows.append(
            {
                "source": key,
                "sha256": str(e.get("sha256", "")),
                "rows": ", ".join(f"{t}={n}" for t, n in sorted(e.get("rows", {}).items())),
                "entry": json.dumps(extra, sort_keys=True, ensure_ascii=True) if extra else "",
            }
        )
    return pd.DataFrame(rows, columns=["source", "sha256", "rows", "entry"])


def _errata_table(tree: params.Params) -> pd.DataFrame:
    """The switches between the paper's printed formulas and the tool's reading of them."""
    g = tree.game
    return pd.DataFrame(
        [
            ("game.hv_safety_form", g.hv_safety_form, "Eq. 11 form"),
            ("game.efficiency_form", g.efficiency_form, "Eqs. 9/12 efficiency form"),
            ("game.table1_form", g.table1_form, "Table 1 cell (AV Yield, HV Not Yield)"),
            ("game.visibility_at", g.visibility_at, "F at predicted or current positions"),
        ],
        columns=["parameter", "value", "what"],
    )


def _quarantine(ctx: Context) -> str:
    """What ingestion rejected: counts per source and the first lines."""
    if not ctx.has("quarantine", "source"):
        return html.p(
            f"Quarantine: {ctx.status.get('quarantine', 'missing')} (nothing rejected "
            "or not recorded).",
            "note",
        )
    q = ctx.df("quarantine")
    counts = q.groupby(q["source"].astype(str)).size().rename("n").reset_index()
    out = html.table(counts) + ctx.table("quarantine_summary", counts)
    return out + html.p(f"First lines (of {len(q)}):", "note") + html.table(q.head(20))
