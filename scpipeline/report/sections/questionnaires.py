"""Section "Figs. 12-13": the questionnaire ratings, item by item.

The models of :mod:`scpipeline.report.stats`: the primary mixed model per item (BH across the
items), the simple effects per speed bin (Fig. 12), rank tests as a robustness check and the
Group A/B interaction (Fig. 13); then whether each model converged. A model that cannot be
fitted for one item leaves that item out of that analysis only, and says so.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import pandas as pd

from scpipeline.contract import questionnaire
from scpipeline.report import figures, html, stats, tables3
from scpipeline.report.context import Context

SCOPE = (
    "Ratings are joined to their interactions by episode_id (algorithm and speed bin from "
    "the episodes table, group from the subjects table). Failed interactions and interactions "
    "outside the speed bins are excluded, as are ratings without a matching interaction."
)


def ratings_frame(ctx: Context) -> tuple[pd.DataFrame, list[str], list[str]]:
    """Ratings joined with algorithm / speed bin / group; (frame, items, notes).

    The items are those with at least one numeric rating (as float); the notes say which
    ratings were excluded and why (see ``SCOPE``).
    """
    r, ep = ctx.df("ratings"), ctx.df("episodes")
    notes = []
    keep = ep[["episode_id", "algorithm", "speed_bin"]].copy()
    keep["failed"] = tables3.flag(ep, "failed").to_numpy()
    keep["episode_id"] = keep["episode_id"].astype(str)
    r = r.assign(episode_id=r["episode_id"].astype(str), subject_id=r["subject_id"].astype(str))
    m = r.merge(keep, on="episode_id", how="left")
    n_unmatched = int(m["algorithm"].isna().sum())
    if n_unmatched:
        notes.append(f"{n_unmatched} ratings without a matching interaction: excluded")
    m = m[m["algorithm"].notna()]
    n_failed = int(m["failed"].astype(bool).sum())
    if n_failed:
        notes.append(f"{n_failed} ratings of failed interactions: excluded")
    m = m[~m["failed"].astype(bool)]
    unb = m["speed_bin"].fillna("").astype(str) == ""
    if unb.any():
        notes.append(f"{int(unb.sum())} ratings of interactions outside the speed bins: excluded")
    m = m[~unb].copy()
    m["algorithm"] = m["algorithm"].astype(str)
    m["speed_bin"] = m["speed_bin"].astype(str)
    if ctx.has("subjects", "subject_id", "group"):
        g = ctx.df("subjects")
        gmap = dict(zip(g["subject_id"].astype(str), g["group"].astype(str), strict=False))
        m["group"] = m["subject_id"].map(gmap)
    items = [
        it
        for it in questionnaire.ITEMS
        if it in m.columns and pd.to_numeric(m[it], errors="coerce").notna().any()
    ]
    for it in items:
        m[it] = pd.to_numeric(m[it], errors="coerce").astype(float)
    return m.reset_index(drop=True), items, notes


def render(ctx: Context) -> str:
    """The questionnaire analyses, item by item (see the module docstring)."""
    miss = ctx.need("ratings", "subject_id", "episode_id") or ctx.need(
        "episodes", "episode_id", "algorithm", "speed_bin"
    )
    if miss:
        return miss
    r, items, notes = ratings_frame(ctx)
    out = html.p(SCOPE, "method") + "".join(html.p(n, "note") for n in notes)
    if not items or r.empty or r["algorithm"].nunique() < 2:
        return out + html.p("Not enough ratings (items x algorithms) for the analysis.", "missing")
    out += html.p(
        f"{len(r)} ratings from {r['subject_id'].nunique()} subjects; items analysed on the raw "
        "0-10 scale (worried and confused are negatively keyed: lower is better).",
        "note",
    )
    conv: list[dict[str, Any]] = []
    failed: dict[str, str] = {}

    def attempt(
        model: str, it: str, fn: Callable[[pd.DataFrame, str], Any], d: pd.DataFrame
    ) -> Any:
        try:
            return fn(d, it)
        except Exception as exc:  # a singular fit must not lose the other items
            failed[f"{model}/{it}"] = f"{type(exc).__name__}: {exc}"
            conv.append(
                {
                    "model": model,
                    "item": it,
                    "converged": False,
                    "optimizer": "",
                    "warnings": f"fit failed: {type(exc).__name__}: {exc}",
                    "notes": "item left out of this analysis",
                }
            )
            return None

    # primary analysis (BH across the items that can be fitted)
    try:
        lmm: pd.DataFrame | None = stats.items_lmm(r, items)
        ok_items = list(items)
    except Exception:  # find the items that cannot be fitted, then redo the others
        lmm = None
        ok_items = [
            it for it in items if attempt("items_lmm (primary)", it, stats.item_lmm, r) is not None
        ]
    if not ok_items:
        return out + html.p("No item could be fitted: " + "; ".join(failed.values()), "missing")
    if len(ok_items) < len(items):
        out += html.p(
            "Left out of the primary analysis (fit failed): "
            + ", ".join(i for i in items if i not in ok_items)
            + "; the BH adjustment is over the remaining items.",
            "missing",
        )
    items = ok_items
    if lmm is None:
        lmm = stats.items_lmm(r, items)
    by_item = lmm.drop_duplicates("item").set_index("item")
    for it in items:
        w = by_item.loc[it]
        conv.append(
            {
                "model": "items_lmm (primary)",
                "item": it,
                "converged": bool(w["converged"]),
                "optimizer": "",
                "warnings": w["warnings"],
                "notes": w["notes"],
            }
        )
    by_bin: dict[str, stats.BinAnalysis] = {}
    for it in items:
        b = attempt("item_by_bin (simple effects)", it, stats.item_by_bin, r)
        if b is not None:
            by_bin[it] = b
            conv.append(
                {
                    "model": "item_by_bin (simple effects)",
                    "item": it,
                    "converged": b.converged,
                    "optimizer": b.optimizer,
                    "warnings": "; ".join(b.warnings),
                    "notes": "; ".join(b.notes),
                }
            )
    ranks: dict[str, stats.RankTests] = {}
    for it in items:
        rk = attempt("rank_tests", it, stats.rank_tests, r)
        if rk is not None:
            ranks[it] = rk
    groups: dict[str, stats.GroupModel] = {}
    group_note = ""
    if "group" in r.columns and r["group"].dropna().nunique() >= 2:
        rg = r[r["group"].notna()]
        for it in items:
            g = attempt("item_group_lmm (Group A/B)", it, stats.item_group_lmm, rg)
            if g is not None:
                groups[it] = g
                conv.append(
                    {
                        "model": "item_group_lmm (Group A/B)",
                        "item": it,
                        "converged": g.converged,
                        "optimizer": g.optimizer,
                        "warnings": "; ".join(g.warnings),
                        "notes": "; ".join(g.notes),
                    }
                )
    else:
        group_note = "Group A/B analysis not available: no subjects table or fewer than 2 groups."
    if failed:
        out += html.p(
            "Model fits that failed (items left out of that analysis): "
            + "; ".join(f"{k}: {v}" for k, v in sorted(failed.items())),
            "missing",
        )

    omni = {
        it: (float(by_item.loc[it, "p_omnibus"]), float(by_item.loc[it, "p_omnibus_bh"]))
        for it in items
    }
    summ = []
    for it in items:
        w = by_item.loc[it]
        c = lmm[lmm["item"] == it].set_index("contrast")
        rk = ranks.get(it)
        row: dict[str, Any] = {
            "item": it,
            "chi2": w["chi2"],
            "df": int(w["df"]),
            "p_omnibus": w["p_omnibus"],
            "p_omnibus_bh": w["p_omnibus_bh"],
            "alg_x_bin_p": w["interaction_p"],
        }
        for con in c.index:
            if con.startswith("sc-"):
                row[f"{con} est"] = c.loc[con, "estimate"]
                row[f"{con} p_holm"] = c.loc[con, "p_holm"]
        row.update(
            friedman_p=rk.friedman_p if rk else math.nan,
            kendall_w=rk.kendall_w if rk else math.nan,
            rank_n=rk.n_used if rk else 0,
        )
        row["alg_x_group_p"] = groups[it].interaction_p if it in groups else math.nan
        row["converged"] = all(x["converged"] for x in conv if x["item"] == it)
        summ.append(row)
    summ_df = pd.DataFrame(summ)
    out += "<h3>Summary per item</h3>"
    out += html.p(stats.LMM_METHOD, "method")
    out += html.table(summ_df, digits=4) + ctx.table("questionnaire_summary", summ_df)

    out += "<h3>Fig. 12: per speed bin</h3>"
    if by_bin:
        desc = pd.concat(
            [b.descriptives.assign(item=it) for it, b in by_bin.items()], ignore_index=True
        )
        desc = desc[["item", *[c for c in desc.columns if c != "item"]]]
        simple = pd.concat(
            [b.simple_effects.assign(item=it) for it, b in by_bin.items()], ignore_index=True
        )
        simple = simple[["item", *[c for c in simple.columns if c != "item"]]]
        out += html.p(stats.BY_BIN_METHOD, "method")
        out += ctx.figure("fig12", figures.fig12(by_bin, omni), "Fig. 12")
        out += ctx.table("means_by_bin", desc) + ctx.table("simple_effects_by_bin", simple)
        out += (
            "<details><summary>Means by bin (all items)</summary>" + html.table(desc) + "</details>"
        )
        out += "<details><summary>Simple effects by bin (all items)</summary>"
        out += html.table(simple, digits=4) + "</details>"
    else:
        out += html.p("No item could be analysed by speed bin.", "missing")

    out += "<h3>Primary analysis: all contrasts</h3>"
    out += html.table(lmm.drop(columns=["warnings", "notes"]), digits=4) + ctx.table("lmm", lmm)

    rk_rows = []
    for it, rk in ranks.items():
        pw = rk.pairwise.copy()
        pw.insert(0, "item", it)
        pw["friedman_q"] = rk.friedman_q
        pw["friedman_p"] = rk.friedman_p
        pw["kendall_w"] = rk.kendall_w
        pw["n_used"] = rk.n_used
        pw["n_dropped"] = rk.n_dropped
        pw["dropped_subjects"] = ", ".join(rk.dropped_subjects)
        rk_rows.append(pw)
    out += "<h3>Robustness: rank tests</h3>" + html.p(stats.RANK_METHOD, "method")
    if rk_rows:
        rk_df = pd.concat(rk_rows, ignore_index=True)
        out += html.table(rk_df, digits=4) + ctx.table("rank_tests", rk_df)
    else:
        out += html.p("No rank test could be computed.", "missing")

    out += "<h3>Fig. 13: Group A / B</h3>"
    if groups:
        out += html.p(stats.GROUP_METHOD, "method")
        n_subj = next(iter(groups.values())).n_subjects
        out += html.p(
            "Subjects per group: "
            + ", ".join(f"{g}: {n}" for g, n in n_subj.items())
            + ". The interaction p-values are not adjusted across items.",
            "note",
        )
        out += ctx.figure("fig13", figures.fig13(groups), "Fig. 13")
        g_rows = []
        for it, gm in groups.items():
            base = {
                "item": it,
                "interaction_chi2": gm.interaction_chi2,
                "interaction_df": gm.interaction_df,
                "interaction_p": gm.interaction_p,
                "converged": gm.converged,
            }
            for rr in gm.interaction_contrasts.to_dict("records"):
                g_rows.append({**base, "kind": "interaction", "group": "", **rr})
            for rr in gm.simple_effects.to_dict("records"):
                g_rows.append({**base, "kind": "within_group", **rr})
        g_df = pd.DataFrame(g_rows)
        lead = ["item", "kind", "group", "contrast", "estimate", "se", "z", "p", "p_holm"]
        g_df = g_df[[c for c in lead if c in g_df] + [c for c in g_df if c not in lead]]
        out += html.table(g_df.drop(columns=["a", "b"], errors="ignore"), digits=4)
        out += ctx.table("group_lmm", g_df)
        emm = pd.concat([g.emm.assign(item=it) for it, g in groups.items()], ignore_index=True)
        out += ctx.table("group_emm", emm[["item", *[c for c in emm.columns if c != "item"]]])
    else:
        out += html.p(group_note, "missing")

    conv_df = pd.DataFrame(conv)
    n_bad = int((~conv_df["converged"].astype(bool)).sum())
    out += "<h3>Convergence of every model</h3>"
    out += html.p(
        f"{len(conv_df)} models fitted, {n_bad} not converged"
        + (" (see the warnings)." if n_bad else ": all converged."),
        "note" if not n_bad else "missing",
    )
    out += html.table(conv_df) + ctx.table("convergence", conv_df)

    ctx.md.append(
        "## Questionnaires (primary LMM per item)\n\n"
        + html.md_table(summ_df, digits=4)
        + f"\nModels fitted: {len(conv_df)}, not converged: {n_bad}.\n\n"
    )
    return out
