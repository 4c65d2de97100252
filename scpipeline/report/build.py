"""Build the study report from a store (PIPELINE.md, "Report").

``build_report(store_dir, out_dir)`` writes::

    out_dir/index.html        self-contained (figures as data URIs, inline CSS)
    out_dir/summary.md        the headline numbers in Markdown
    out_dir/tables/*.csv      every table shown (and a few more)
    out_dir/figures/*.png     every figure shown

Any store table may be missing or empty: the sections that need it say so and the rest is
built. A section that fails unexpectedly is reported in place (with the error) instead of
aborting the build. Outputs are deterministic: same store and parameters, same bytes (no
timestamps, no absolute paths, fixed float formatting, deterministic PNGs).
"""

from __future__ import annotations

import json
import math
import re
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import polars as pl

import scpipeline
from scpipeline.contract import questionnaire, tables, vocabulary
from scpipeline.core import params as P
from scpipeline.core.params import Params
from scpipeline.report import figures as F
from scpipeline.report import html as H
from scpipeline.report import realdata, stats
from scpipeline.report import tables3 as T
from scpipeline.report.context import Context
from scpipeline.store import Store, StoreError
from scpipeline.viz import interaction

CASE_BINS: tuple[str, ...] = ("High", "Mid")
CASE_RULE = (
    "Automatic case selection: among the effective interactions in the High and Mid speed bins "
    "that have samples, the set of one episode per algorithm whose initial speeds are closest "
    "to each other (smallest max - min); ties broken by the episode ids (smallest first, in "
    "algorithm order)."
)
QUESTIONNAIRE_SCOPE = (
    "Ratings are joined to their interactions by episode_id (algorithm and speed bin from "
    "the episodes table, group from the subjects table). Failed interactions and interactions "
    "outside the speed bins are excluded, as are ratings without a matching interaction."
)
EEG_SCOPE = (
    "Band-power rows flagged invalid are treated as missing power (so the episode counts as "
    "invalid); failed interactions are excluded."
)
_NAME_RE = re.compile(r"[a-z0-9][a-z0-9_]*\.(csv|png)")
_CSV_FLOAT = "%.10g"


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
    """A file name for the report that is not a safe plain name inside the output dir."""


def _safe_path(out_dir: Path, sub: str, name: str) -> Path:
    if _NAME_RE.fullmatch(name) is None or sub not in ("tables", "figures"):
        raise ReportPathError(f"unsafe report file name {sub}/{name!r}")
    base = (out_dir / sub).resolve()
    path = (base / name).resolve()
    if path.parent != base:
        raise ReportPathError(f"report file {name!r} escapes {base}")
    return path


def _load(ctx: Context) -> None:
    for t in tables.TABLE_NAMES:
        try:
            df = ctx.store.read(t)
        except StoreError as exc:
            ctx.status[t] = f"unreadable ({exc})"
            ctx.missing.append(f"{t}: unreadable ({exc})")
            continue
        if df.width == 0 or df.height == 0:
            absent = tables.table(t).absent
            ctx.status[t] = absent or ("missing" if df.width == 0 else "empty")
            if not absent:
                ctx.missing.append(f"{t}: {ctx.status[t]}")
            continue
        if t in ("samples", "replay_samples"):
            # large: kept as polars and filtered on demand (replay_samples is not used)
            ctx.status[t] = f"{df.height} rows"
            if t == "samples":
                ctx.samples = df
            continue
        ctx.data[t] = df.to_pandas()
        ctx.status[t] = f"{df.height} rows"


def _section(ctx: Context, anchor: str, title: str, fn: Callable[[Context], str]) -> None:
    ctx.progress(title)
    try:
        inner = fn(ctx)
    except Exception as exc:  # a broken section must not break the report
        msg = f"{title}: {type(exc).__name__}: {exc}"
        ctx.errors.append(msg)
        tb = traceback.format_exception_only(type(exc), exc)
        inner = H.p(f"This section failed: {''.join(tb).strip()}", "missing")
    ctx.sections.append((anchor, title, inner))


# --------------------------------------------------------------------------------------------
# Sections
# --------------------------------------------------------------------------------------------


def _sec_data(ctx: Context) -> str:
    rows = [(t, ctx.status.get(t, "missing")) for t in tables.TABLE_NAMES]
    out = H.table(pd.DataFrame(rows, columns=["table", "status"]))
    if ctx.missing:
        out += H.p("Missing or empty inputs (the sections that need them say so):", "missing")
        out += H.ul(ctx.missing)
    miss = ctx.need("episodes", "subject_id", "algorithm")
    if miss:
        return out + miss
    ep = ctx.df("episodes")
    algs = T.algorithm_levels(ep["algorithm"].astype(str))
    per = (
        ep.assign(subject_id=ep["subject_id"].astype(str), algorithm=ep["algorithm"].astype(str))
        .groupby(["subject_id", "algorithm"])
        .size()
        .unstack("algorithm", fill_value=0)
        .reindex(columns=algs, fill_value=0)
    )
    per.columns = [f"n_{a}" for a in algs]
    per["n_failed"] = ep.assign(f=T.flag(ep, "failed")).groupby("subject_id")["f"].sum()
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
    per = per.sort_values("subject_id").reset_index(drop=True)
    incomplete = per[(per[[f"n_{a}" for a in algs]] == 0).any(axis=1)]["subject_id"].tolist()
    out += "<h3>Interactions per subject</h3>"
    if incomplete:
        out += H.p(f"Subjects missing an algorithm: {', '.join(incomplete)}.", "note")
    out += "<details><summary>Table (one row per subject)</summary>" + H.table(per)
    out += "</details>" + ctx.table("subjects_summary", per)
    return out


def _sec_table3(ctx: Context) -> str:
    miss = ctx.need("episodes", "algorithm", "danger", "full_stop")
    if miss:
        return miss
    t3 = T.table3(ctx.df("episodes"))
    tests = T.table3_tests(t3)
    out = H.p(T.TABLE3_METHOD, "method")
    show = t3[
        [
            "algorithm",
            "total_low",
            "total_lowmid",
            "total_mid",
            "total_high",
            "danger_low_lowmid",
            "danger_mid_high",
            "full_stop",
            "failed",
            "n_effective",
        ]
    ]
    out += "<h3>Table 3 (paper layout)</h3>" + H.table(show, digits=0)
    rates = t3[
        [
            "algorithm",
            "n_effective",
            "danger",
            "danger_rate",
            "danger_ci_low",
            "danger_ci_high",
            "full_stop",
            "full_stop_rate",
            "full_stop_ci_low",
            "full_stop_ci_high",
            "danger_low",
            "danger_lowmid",
            "danger_mid",
            "danger_high",
            "total_unbinned",
            "n_outcome_invalid",
        ]
    ]
    out += "<h3>Rates (Wilson 95 % CI) and danger per bin</h3>" + H.table(rates)
    out += ctx.table("table3", t3)
    out += "<h3>SC against each other algorithm (exact tests)</h3>"
    if tests.empty:
        out += H.p("No test: SC or a comparison algorithm is absent.", "missing")
    else:
        out += H.p(
            "Fisher's exact test, two-sided, on the effective interactions; odds ratio = "
            "conditional MLE with exact 95 % CI; Holm over the comparisons of one outcome.",
            "method",
        )
        out += H.table(tests.drop(columns=["method"]), digits=4)
        out += ctx.table("table3_tests", tests)
    ctx.md.append("## Table 3\n\n" + H.md_table(show) + "\n")
    ctx.md.append(
        "Rates (Wilson 95 % CI):\n\n"
        + H.md_table(
            t3[
                [
                    "algorithm",
                    "n_effective",
                    "danger_rate",
                    "danger_ci_low",
                    "danger_ci_high",
                    "full_stop_rate",
                    "full_stop_ci_low",
                    "full_stop_ci_high",
                ]
            ]
        )
        + "\n"
    )
    if not tests.empty:
        ctx.md.append(
            "SC vs others (Fisher exact, Holm per outcome):\n\n"
            + H.md_table(
                tests[
                    [
                        "outcome",
                        "a",
                        "b",
                        "k_a",
                        "n_a",
                        "k_b",
                        "n_b",
                        "p_value",
                        "p_holm",
                        "odds_ratio",
                    ]
                ],
                digits=4,
            )
            + "\n"
        )
    return out


def _sec_fig10(ctx: Context) -> str:
    miss = ctx.need("episodes", "algorithm", "leader", "lag_distance_m", "lag_speed_mps", "tta_s")
    if miss:
        return miss
    ep = ctx.df("episodes")
    lag = T.lagging_frame(ep)
    eff = T.effective(ep)
    n_none = int((eff["leader"].fillna("none").astype(str) == "none").sum())
    out = H.p(
        "Effective interactions with a leader. AV first: the HV's L, v and TTA at the end; HV "
        "first: the AV's. TTA boxes leave out the full stops (TTA = -1 is a flag, not a time); "
        "FS under each box counts them. Dashed red line: the 0.83 s danger threshold.",
        "method",
    )
    if n_none:
        out += H.p(f"{n_none} effective interactions never ended (no leader): not shown.", "note")
    out += ctx.figure("fig10", F.fig10(lag), "Fig. 10")
    st = T.lagging_stats(ep)
    out += H.table(st) + ctx.table("fig10", st)
    return out


def _select_cases(ctx: Context, ids_with_samples: set[str]) -> tuple[list[str], str]:
    ep = T.effective(ctx.df("episodes"))
    ep = ep[ep["episode_id"].astype(str).isin(ids_with_samples)]
    ep = ep[ep["speed_bin"].fillna("").astype(str).isin(CASE_BINS)]
    v = T.value(ep, "initial_speed_kmh")
    ep = ep[np.isfinite(v)].assign(_v=v[np.isfinite(v)])
    algs = T.algorithm_levels(ep["algorithm"].astype(str)) if len(ep) else []
    cands = []
    for a in algs:
        s = ep[ep["algorithm"].astype(str) == a].sort_values("episode_id")
        cands.append((s["episode_id"].astype(str).to_numpy(), s["_v"].to_numpy(float)))
    if not cands:
        return [], "no effective High/Mid interaction with samples"
    sizes = [len(c[0]) for c in cands]
    if math.prod(sizes) > 5_000_000:  # keep the exhaustive search bounded
        cands = [(ids[:150], vs[:150]) for ids, vs in cands]
    grids = np.ix_(*[c[1] for c in cands])
    hi = lo = grids[0]
    for g in grids[1:]:
        hi, lo = np.maximum(hi, g), np.minimum(lo, g)
    spread = np.round(np.asarray(hi - lo, dtype=float), 9)
    # C-order flat index of the first minimum = smallest ids in algorithm order
    flat = int(np.flatnonzero(spread.ravel() == spread.min())[0])
    idx = np.unravel_index(flat, spread.shape)
    chosen = [str(c[0][i]) for c, i in zip(cands, idx, strict=True)]
    return chosen, f"initial-speed spread {float(spread.min()):.2f} km/h"


def _sec_fig11(ctx: Context, requested: Sequence[str] | None) -> str:
    miss = ctx.need("episodes", "episode_id", "algorithm")
    if miss:
        return miss
    samples = ctx.samples
    if samples is None:
        return H.p(f"Not available: table 'samples' is {ctx.status.get('samples')}.", "missing")
    ids = set(samples.get_column("episode_id").cast(pl.Utf8).unique().to_list())
    ep = ctx.df("episodes")
    notes = []
    if requested:
        known = set(ep["episode_id"].astype(str))
        chosen = [c for c in requested if c in known and c in ids]
        for c in requested:
            if c not in known:
                notes.append(f"requested case {c} is not in the episodes table")
            elif c not in ids:
                notes.append(f"requested case {c} has no samples")
        how = "cases requested on the command line"
    else:
        chosen, how = _select_cases(ctx, ids)
        how = CASE_RULE + f" Chosen: {how}."
    ctx.cases = chosen
    out = H.p(how, "method") + "".join(H.p(n, "missing") for n in notes)
    if not chosen:
        return out + H.p("No case to show.", "missing")
    sel = samples.filter(pl.col("episode_id").cast(pl.Utf8).is_in(chosen)).to_pandas()
    dec = ctx.df("decisions")
    cases = []
    rows = []
    for c in chosen:
        e = ep[ep["episode_id"].astype(str) == c].iloc[0].to_dict()
        s = sel[sel["episode_id"].astype(str) == c]
        d = dec[dec["episode_id"].astype(str) == c] if "episode_id" in dec.columns else dec
        cases.append({"episode": e, "samples": s, "decisions": d})
        rows.append(
            {
                k: e.get(k)
                for k in (
                    "episode_id",
                    "subject_id",
                    "algorithm",
                    "speed_bin",
                    "initial_speed_kmh",
                    "leader",
                    "tta_s",
                    "danger",
                    "full_stop",
                    "aeb",
                    "f_min",
                    "blind_zone_time_s",
                    "decision_switches",
                )
            }
        )
    if dec.empty:
        out += H.p("Table 'decisions' missing: the AV command is not drawn.", "missing")
    out += ctx.figure("fig11", interaction.fig11(cases), "Fig. 11")
    info = pd.DataFrame(rows)
    out += H.table(info) + ctx.table("fig11_cases", info)
    return out


def _ratings_frame(ctx: Context) -> tuple[pd.DataFrame, list[str], list[str]]:
    """Ratings joined with algorithm / speed bin / group; (frame, items, notes)."""
    r, ep = ctx.df("ratings"), ctx.df("episodes")
    notes = []
    keep = ep[["episode_id", "algorithm", "speed_bin"]].copy()
    keep["failed"] = T.flag(ep, "failed").to_numpy()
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


def _sec_questionnaires(ctx: Context) -> str:
    miss = ctx.need("ratings", "subject_id", "episode_id") or ctx.need(
        "episodes", "episode_id", "algorithm", "speed_bin"
    )
    if miss:
        return miss
    r, items, notes = _ratings_frame(ctx)
    out = H.p(QUESTIONNAIRE_SCOPE, "method") + "".join(H.p(n, "note") for n in notes)
    if not items or r.empty or r["algorithm"].nunique() < 2:
        return out + H.p("Not enough ratings (items x algorithms) for the analysis.", "missing")
    out += H.p(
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
        return out + H.p("No item could be fitted: " + "; ".join(failed.values()), "missing")
    if len(ok_items) < len(items):
        out += H.p(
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
        out += H.p(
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
    out += H.p(stats.LMM_METHOD, "method")
    out += H.table(summ_df, digits=4) + ctx.table("questionnaire_summary", summ_df)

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
        out += H.p(stats.BY_BIN_METHOD, "method")
        out += ctx.figure("fig12", F.fig12(by_bin, omni), "Fig. 12")
        out += ctx.table("means_by_bin", desc) + ctx.table("simple_effects_by_bin", simple)
        out += "<details><summary>Means by bin (all items)</summary>" + H.table(desc) + "</details>"
        out += "<details><summary>Simple effects by bin (all items)</summary>"
        out += H.table(simple, digits=4) + "</details>"
    else:
        out += H.p("No item could be analysed by speed bin.", "missing")

    out += "<h3>Primary analysis: all contrasts</h3>"
    out += H.table(lmm.drop(columns=["warnings", "notes"]), digits=4) + ctx.table("lmm", lmm)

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
    out += "<h3>Robustness: rank tests</h3>" + H.p(stats.RANK_METHOD, "method")
    if rk_rows:
        rk_df = pd.concat(rk_rows, ignore_index=True)
        out += H.table(rk_df, digits=4) + ctx.table("rank_tests", rk_df)
    else:
        out += H.p("No rank test could be computed.", "missing")

    out += "<h3>Fig. 13: Group A / B</h3>"
    if groups:
        out += H.p(stats.GROUP_METHOD, "method")
        n_subj = next(iter(groups.values())).n_subjects
        out += H.p(
            "Subjects per group: "
            + ", ".join(f"{g}: {n}" for g, n in n_subj.items())
            + ". The interaction p-values are not adjusted across items.",
            "note",
        )
        out += ctx.figure("fig13", F.fig13(groups), "Fig. 13")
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
        out += H.table(g_df.drop(columns=["a", "b"], errors="ignore"), digits=4)
        out += ctx.table("group_lmm", g_df)
        emm = pd.concat([g.emm.assign(item=it) for it, g in groups.items()], ignore_index=True)
        out += ctx.table("group_emm", emm[["item", *[c for c in emm.columns if c != "item"]]])
    else:
        out += H.p(group_note, "missing")

    conv_df = pd.DataFrame(conv)
    n_bad = int((~conv_df["converged"].astype(bool)).sum())
    out += "<h3>Convergence of every model</h3>"
    out += H.p(
        f"{len(conv_df)} models fitted, {n_bad} not converged"
        + (" (see the warnings)." if n_bad else ": all converged."),
        "note" if not n_bad else "missing",
    )
    out += H.table(conv_df) + ctx.table("convergence", conv_df)

    ctx.md.append(
        "## Questionnaires (primary LMM per item)\n\n"
        + H.md_table(summ_df, digits=4)
        + f"\nModels fitted: {len(conv_df)}, not converged: {n_bad}.\n\n"
    )
    return out


def _eeg_frame(ctx: Context) -> pd.DataFrame:
    bp = ctx.df("eeg_bandpower").copy()
    bp["power"] = pd.to_numeric(bp["power"], errors="coerce").astype(float)
    if "valid" in bp.columns:
        bp.loc[~bp["valid"].astype("boolean").fillna(False).astype(bool), "power"] = np.nan
    if ctx.has("episodes", "episode_id"):
        ep = ctx.df("episodes")
        failed = set(ep.loc[T.flag(ep, "failed"), "episode_id"].astype(str))
        bp = bp[~bp["episode_id"].astype(str).isin(failed)]
    bp["subject_id"] = bp["subject_id"].astype(str)
    bp["algorithm"] = bp["algorithm"].astype(str)
    return bp.reset_index(drop=True)


def _sec_eeg(ctx: Context) -> str:
    miss = ctx.need(
        "eeg_bandpower",
        "subject_id",
        "episode_id",
        "algorithm",
        "channel",
        "band",
        "stage",
        "power",
    )
    if miss:
        return miss
    bp = _eeg_frame(ctx)
    out = H.p(EEG_SCOPE, "method") + H.p(stats.EEG_METHOD, "method")
    tests = stats.eeg_tests(bp)
    ratios = stats.eeg_episode_ratios(bp)
    out += ctx.figure("fig14", F.fig14(ratios, tests), "Fig. 14")
    out += H.table(tests, digits=4) + ctx.table("eeg", tests)
    out += "<h3>EEG / questionnaire agreement</h3>"
    if ctx.has("ratings", "subject_id", "episode_id") and ctx.has("episodes", "algorithm"):
        r, items, _ = _ratings_frame(ctx)
        need = [it for it in questionnaire.VALENCE_ITEMS if it in items]
        if len(need) == len(questionnaire.VALENCE_ITEMS) and not r.empty:
            ag = stats.eeg_questionnaire_agreement(bp, r)
            out += H.p("Rule: " + ag.rule, "method")
            out += H.p(
                f"Agreement rate {H.fmt(ag.rate)} = {ag.n_agree} / {ag.n_groups} data groups "
                f"({ag.n_excluded} excluded: a zero or missing valence).",
                "note",
            )
            out += ctx.table("eeg_agreement", ag.table)
            ctx.md.append(
                f"## EEG\n\nEEG/questionnaire agreement: {H.fmt(ag.rate)} "
                f"({ag.n_agree}/{ag.n_groups} groups, {ag.n_excluded} excluded). Rule: "
                f"{ag.rule}\n\n"
            )
        else:
            out += H.p("Not available: the valence items are missing from the ratings.", "missing")
    else:
        out += H.p("Not available: ratings or episodes missing.", "missing")
    return out


def _sec_counterfactuals(ctx: Context) -> str:
    miss = ctx.need("replays", "episode_id", "algorithm", "hv_mode") or ctx.need(
        "episodes", "episode_id", "algorithm"
    )
    if miss:
        return miss
    ep, rp = ctx.df("episodes"), ctx.df("replays")
    out = H.p(
        "Replays of the logged interactions under each algorithm, with the logged (non-reactive) "
        "HV or the reactive truck-driver model. Only valid replays (empty invalid_reason) of "
        "effective interactions count. " + vocabulary.OUTCOME_CLASS_RULE,
        "method",
    )
    hashes = sorted(set(rp.get("params_hash", pd.Series(dtype=str)).astype(str)))
    versions = sorted(set(rp.get("version", pd.Series(dtype=str)).astype(str)))
    out += H.p(f"Replay params_hash: {', '.join(hashes)}; version: {', '.join(versions)}.", "note")
    summ = T.counterfactual_summary(ep, rp)
    out += "<h3>Logged vs replayed outcomes</h3>"
    out += ctx.figure("counterfactuals", F.fig_counterfactual(summ), "Counterfactual rates")
    out += H.table(summ) + ctx.table("counterfactuals", summ)
    tr = T.transition_table(ep, rp)
    out += "<h3>Transitions (logged class -> replayed class)</h3>"
    if tr.empty:
        out += H.p("No valid replay matches an effective interaction.", "missing")
    else:
        wide = tr.pivot_table(
            index=["algorithm", "hv_mode", "logged_algorithm", "logged_class"],
            columns="replayed_class",
            values="n",
            aggfunc="sum",
            fill_value=0,
            sort=False,
        ).reset_index()
        wide.columns.name = None
        wide = wide.rename(columns={c: f"-> {c}" for c in vocabulary.OUTCOME_CLASSES})
        out += H.p("Rows: replayed algorithm, HV mode, logged algorithm, logged class.", "note")
        out += H.table(wide, digits=0) + ctx.table("transitions", tr)
        rss_d = tr[
            (tr["logged_algorithm"] == "rss")
            & (tr["logged_class"] == "danger")
            & (tr["algorithm"] == "sc")
        ]
        if len(rss_d):
            ctx.md.append(
                "Logged RSS danger cases replayed under SC:\n\n"
                + H.md_table(rss_d[["hv_mode", "replayed_class", "n", "share"]])
                + "\n"
            )
    out += "<h3>Fidelity of the self-replays</h3>"
    fid = T.fidelity_summary(rp)
    if fid.empty:
        out += H.p("No self-replay (algorithm = logged algorithm, HV log).", "missing")
    else:
        sr = T.self_replays(rp)
        vals = pd.to_numeric(sr["fidelity_m"], errors="coerce").to_numpy(dtype=float)
        out += ctx.figure("fidelity", F.fig_fidelity(vals), "Fidelity")
        out += H.table(fid, digits=4) + ctx.table("fidelity", fid)
    out += "<h3>Invalid replays by reason</h3>"
    inv = T.invalid_replay_counts(rp)
    n_inv = int(inv["n"].sum()) if len(inv) else 0
    out += H.p(f"{n_inv} of {len(rp)} replays invalid.", "note")
    if len(inv):
        out += H.table(inv) + ctx.table("invalid_replays", inv)
    ctx.md.append("## Counterfactuals\n\n" + H.md_table(summ) + f"\nInvalid replays: {n_inv}.\n\n")
    return out


def _toml_like(params: Params) -> str:
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, list | tuple):
            return "[" + ", ".join(val(x) for x in v) + "]"
        return repr(v)

    lines = []
    for sec, values in P.to_dict(params).items():
        lines.append(f"[{sec}]")
        lines += [f"{k} = {val(v)}" for k, v in values.items()]
        lines.append("")
    return "\n".join(lines)


def _params_hash(params: Params) -> str:
    try:
        from scpipeline.common import paramfile
    except ImportError:  # pragma: no cover - paramfile is optional here
        return ""
    return str(paramfile.params_hash(params))


def _sec_provenance(ctx: Context) -> str:
    man = ctx.store.manifest()
    out = H.p(
        f"scpipeline version {scpipeline.__version__}; store '{ctx.store.root.name}', manifest "
        f"generation {man.get('generation')}, {len(man.get('parts', {}))} parts.",
        "note",
    )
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
    mdf = pd.DataFrame(rows, columns=["source", "sha256", "rows", "entry"])
    out += "<h3>Manifest</h3>" + H.table(mdf) + ctx.table("manifest", mdf)
    g = ctx.params.game
    errata = pd.DataFrame(
        [
            ("game.hv_safety_form", g.hv_safety_form, "Eq. 11 form"),
            ("game.efficiency_form", g.efficiency_form, "Eqs. 9/12 efficiency form"),
            ("game.table1_form", g.table1_form, "Table 1 cell (AV Yield, HV Not Yield)"),
            ("game.visibility_at", g.visibility_at, "F at predicted or current positions"),
        ],
        columns=["parameter", "value", "what"],
    )
    ph = _params_hash(ctx.params)
    out += "<h3>Parameters</h3>" + H.p("Errata choices:", "note") + H.table(errata)
    if ph:
        out += H.p(f"Parameter-set hash: {ph} (compare with the replays' params_hash).", "note")
    out += "<details><summary>Full parameter set (TOML)</summary>"
    out += H.pre(_toml_like(ctx.params)) + "</details>"
    out += "<h3>Quarantine</h3>"
    if ctx.has("quarantine", "source"):
        q = ctx.df("quarantine")
        counts = q.groupby(q["source"].astype(str)).size().rename("n").reset_index()
        out += H.table(counts) + ctx.table("quarantine_summary", counts)
        out += H.p(f"First lines (of {len(q)}):", "note") + H.table(q.head(20))
    else:
        out += H.p(
            f"Quarantine: {ctx.status.get('quarantine', 'missing')} (nothing rejected "
            "or not recorded).",
            "note",
        )
    ctx.md.append(
        "## Provenance\n\n"
        f"- scpipeline {scpipeline.__version__}\n- manifest generation {man.get('generation')}, "
        f"{len(rows)} sources\n- errata: "
        + ", ".join(f"{r.parameter} = {r.value}" for r in errata.itertuples())
        + (f"\n- params hash {ph}" if ph else "")
        + "\n"
    )
    return out


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    text = df.to_csv(index=False, lineterminator="\n", float_format=_CSV_FLOAT)
    path.write_text(text, encoding="utf-8")


def build_report(
    store_dir: Path,
    out_dir: Path,
    *,
    cases: Sequence[str] | None = None,
    params: Params | None = None,
    progress: Callable[[str], None] | None = None,
) -> ReportResult:
    """Build the report of the store at ``store_dir`` into ``out_dir`` (created).

    ``cases``: episode ids for Fig. 11 (default: chosen automatically, see ``CASE_RULE``).
    ``params``: the parameter set to record in the provenance (default ``Params()``).
    ``progress``: called with each section's title as it starts.
    Files of a previous build that this build does not write are left in place except the
    ``tables/*.csv`` and ``figures/*.png`` files, which are replaced as a set.
    """
    store = Store(Path(store_dir))
    out_dir = Path(out_dir)
    ctx = Context(
        store=store,
        out_dir=out_dir,
        params=params if params is not None else Params(),
        progress=progress or (lambda _s: None),
    )
    ctx.progress("loading the store")
    _load(ctx)
    _section(ctx, "data", "Data", _sec_data)
    _section(ctx, "table3", "Table 3: safety and efficiency", _sec_table3)
    _section(ctx, "fig10", "Fig. 10: lagging vehicle at the end", _sec_fig10)
    _section(ctx, "fig11", "Fig. 11: case study", lambda c: _sec_fig11(c, cases))
    _section(ctx, "questionnaires", "Figs. 12-13: questionnaires", _sec_questionnaires)
    _section(ctx, "eeg", "Fig. 14: EEG", _sec_eeg)
    _section(ctx, "counterfactuals", "Counterfactuals", _sec_counterfactuals)
    _section(ctx, "realdata", "Real-data episodes", realdata.section)
    _section(ctx, "provenance", "Provenance", _sec_provenance)

    ctx.progress("writing")
    for sub in ("tables", "figures"):
        d = out_dir / sub
        d.mkdir(parents=True, exist_ok=True)
        for old in sorted(d.glob("*.csv" if sub == "tables" else "*.png")):
            old.unlink()
    table_paths = []
    for name, df in sorted(ctx.tables.items()):
        path = _safe_path(out_dir, "tables", f"{name}.csv")
        _write_csv(path, df)
        table_paths.append(path)
    fig_paths = []
    for name, png in sorted(ctx.figures.items()):
        path = _safe_path(out_dir, "figures", f"{name}.png")
        path.write_bytes(png)
        fig_paths.append(path)

    preamble = H.p(
        f"Study report built from store '{store.root.name}' by scpipeline "
        f"{scpipeline.__version__}.",
        "note",
    )
    if ctx.missing:
        preamble += H.p("Missing inputs: " + "; ".join(ctx.missing) + ".", "missing")
    if ctx.errors:
        preamble += H.p("Sections that failed: " + "; ".join(ctx.errors), "missing")
    index = out_dir / "index.html"
    index.write_text(H.page("scpipeline study report", ctx.sections, preamble), encoding="utf-8")

    md = ["# scpipeline study report\n\n"]
    md.append(f"Store `{store.root.name}`, scpipeline {scpipeline.__version__}.\n\n")
    if ctx.missing:
        md.append("Missing inputs:\n\n" + "".join(f"- {m}\n" for m in ctx.missing) + "\n")
    if ctx.errors:
        md.append("Sections that failed:\n\n" + "".join(f"- {e}\n" for e in ctx.errors) + "\n")
    if ctx.cases:
        md.append("Fig. 11 cases: " + ", ".join(ctx.cases) + "\n\n")
    md += ctx.md
    summary = out_dir / "summary.md"
    summary.write_text("".join(md), encoding="utf-8")
    return ReportResult(
        out_dir=out_dir,
        index_html=index,
        summary_md=summary,
        tables=tuple(table_paths),
        figures=tuple(fig_paths),
        missing=tuple(ctx.missing),
        errors=tuple(ctx.errors),
        cases=tuple(ctx.cases),
    )
