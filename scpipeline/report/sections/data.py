"""Section "Data": the status of every store table and the interactions per subject."""

from __future__ import annotations

import pandas as pd

from scpipeline.common import outcome_frames
from scpipeline.contract import tables
from scpipeline.report import html
from scpipeline.report.context import Context


def render(ctx: Context) -> str:
    """The table of store tables, then one row per subject (interactions per algorithm)."""
    rows = [(t, ctx.status.get(t, "missing")) for t in tables.TABLE_NAMES]
    if ctx.has("sources"):  # one row per ingested log: the provenance counts every part
        rows = [(t, f"{st} (one per ingested log)" if t == "sources" else st) for t, st in rows]
    out = html.table(pd.DataFrame(rows, columns=["table", "status"]))
    if ctx.missing:
        out += html.p("Missing or empty inputs (the sections that need them say so):", "missing")
        out += html.ul(ctx.missing)
    miss = ctx.need("episodes", "subject_id", "algorithm")
    if miss:
        return out + miss
    per, algs = _per_subject(ctx)
    incomplete = per[(per[[f"n_{a}" for a in algs]] == 0).any(axis=1)]["subject_id"].tolist()
    out += "<h3>Interactions per subject</h3>"
    if incomplete:
        out += html.p(f"Subjects missing an algorithm: {', '.join(incomplete)}.", "note")
    out += "<details><summary>Table (one row per subject)</summary>" + html.table(per)
    out += "</details>" + ctx.table("subjects_summary", per)
    return out


def _per_subject(ctx: Context) -> tuple[pd.DataFrame, list[str]]:
    """One row per subject: ``n_<algorithm>`` interactions, ``n_failed``, and the group and
    ``n_ratings`` where those tables exist; and the algorithms, in report order."""
    ep = ctx.df("episodes")
    algs = outcome_frames.algorithm_levels(ep["algorithm"].astype(str))
    per = (
        ep.assign(subject_id=ep["subject_id"].astype(str), algorithm=ep["algorithm"].astype(str))
        .groupby(["subject_id", "algorithm"])
        .size()
        .unstack("algorithm", fill_value=0)
        .reindex(columns=algs, fill_value=0)
    )
    per.columns = [f"n_{a}" for a in algs]
    per["n_failed"] = (
        ep.assign(f=outcome_frames.flag(ep, "failed")).groupby("subject_id")["f"].sum()
    )
    per = per.reset_index()
    if ctx.has("subjects", "subject_id", "group"):
        g = ctx.df("subjects")
        gmap = dict(zip(g["subject_id"].astype(str), g["group"].astype(str), strict=False))
        per.insert(1, "group", per["subject_id"].map(gmap).fillna(""))
    if ctx.has("ratings", "subject_id"):
        per["n_ratings"] = (
            (per["subject_id"].map(ctx.df("ratings")["subject_id"].astype(str).value_counts()))
            .fillna(0)
            .astype(int)
        )
    return per.sort_values("subject_id").reset_index(drop=True), algs
