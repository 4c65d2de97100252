"""Section "Counterfactuals": the logged interactions replayed under each algorithm."""

from __future__ import annotations

import pandas as pd

from scpipeline.common import outcome_frames
from scpipeline.contract import vocabulary
from scpipeline.report import figures, html, tables3
from scpipeline.report.context import Context

METHOD = (
    "Replays of the logged interactions under each algorithm, with the logged (non-reactive) "
    "HV or the reactive truck-driver model. Only valid replays (empty invalid_reason) of "
    "effective interactions count. " + vocabulary.OUTCOME_CLASS_RULE
)


def render(ctx: Context) -> str:
    """Logged vs replayed outcomes, the transitions between outcome classes, the fidelity of
    the self-replays and the invalid replays."""
    miss = ctx.need("replays", "episode_id", "algorithm", "hv_mode") or ctx.need(
        "episodes", "episode_id", "algorithm"
    )
    if miss:
        return miss
    ep, rp = ctx.df("episodes"), ctx.df("replays")
    out = html.p(METHOD, "method")
    hashes = sorted(set(rp.get("params_hash", pd.Series(dtype=str)).astype(str)))
    versions = sorted(set(rp.get("version", pd.Series(dtype=str)).astype(str)))
    out += html.p(
        f"Replay params_hash: {', '.join(hashes)}; version: {', '.join(versions)}.", "note"
    )
    summ = tables3.counterfactual_summary(ep, rp)
    out += "<h3>Logged vs replayed outcomes</h3>"
    out += ctx.figure("counterfactuals", figures.fig_counterfactual(summ), "Counterfactual rates")
    out += html.table(summ) + ctx.table("counterfactuals", summ)
    out += "<h3>Transitions (logged class -> replayed class)</h3>"
    out += _transitions(ctx, outcome_frames.transition_table(ep, rp))
    out += "<h3>The Fig. 11 cases, logged and replayed</h3>" + _cases(ctx, ep, rp)
    out += "<h3>Fidelity of the self-replays</h3>" + _fidelity(ctx, rp)
    out += "<h3>Invalid replays by reason</h3>"
    inv = tables3.invalid_replay_counts(rp)
    n_inv = int(inv["n"].sum()) if len(inv) else 0
    out += html.p(f"{n_inv} of {len(rp)} replays invalid.", "note")
    if len(inv):
        out += html.table(inv) + ctx.table("invalid_replays", inv)
    ctx.md.append(
        "## Counterfactuals\n\n" + html.md_table(summ) + f"\nInvalid replays: {n_inv}.\n\n"
    )
    return out


def _transitions(ctx: Context, tr: pd.DataFrame) -> str:
    """The transition counts, one column per replayed class; in summary.md, what became of
    RSS's logged danger cases under SC."""
    if tr.empty:
        return html.p("No valid replay matches an effective interaction.", "missing")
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
    out = html.p("Rows: replayed algorithm, HV mode, logged algorithm, logged class.", "note")
    out += html.table(wide, digits=0) + ctx.table("transitions", tr)
    rss_d = tr[
        (tr["logged_algorithm"] == "rss")
        & (tr["logged_class"] == "danger")
        & (tr["algorithm"] == "sc")
    ]
    if len(rss_d):
        ctx.md.append(
            "Logged RSS danger cases replayed under SC:\n\n"
            + html.md_table(rss_d[["hv_mode", "replayed_class", "n", "share"]])
            + "\n"
        )
    return out


def _cases(ctx: Context, ep: pd.DataFrame, rp: pd.DataFrame) -> str:
    """One row per case of Fig. 11: its logged outcome class and each replay's (invalid
    replays say so), and with ``ctx.case_files`` a link to the case's file (MCAP)."""
    if not ctx.cases:
        return html.p("No case is shown in Fig. 11.", "note")
    ids = [str(c) for c in ctx.cases]
    ep = ep[ep["episode_id"].astype(str).isin(ids)]
    rp = rp[rp["episode_id"].astype(str).isin(ids)]
    logged = dict(zip(ep["episode_id"].astype(str), outcome_frames.outcome_class(ep), strict=True))
    replayed = rp.assign(
        run=rp["algorithm"].astype(str) + "/" + rp["hv_mode"].astype(str),
        cls=outcome_frames.outcome_class(rp),
    )
    if "invalid_reason" in replayed.columns:
        bad = replayed["invalid_reason"].fillna("").astype(str) != ""
        replayed.loc[bad, "cls"] = "invalid"
    runs = sorted(set(replayed["run"]))
    rows = []
    links = []
    for eid in ids:
        row: dict[str, str] = {"episode_id": eid, "logged": str(logged.get(eid, ""))}
        mine = replayed[replayed["episode_id"].astype(str) == eid]
        row.update(dict(zip(mine["run"], mine["cls"].astype(str), strict=True)))
        rows.append({k: row.get(k, "–") for k in ["episode_id", "logged", *runs]})
        if ctx.case_files is not None:
            path = ctx.case_files(eid, ctx.out_dir / "mcap")
            links.append(html.link(f"mcap/{path.name}", f"{eid}: mcap/{path.name}"))
    table = pd.DataFrame(rows)
    out = html.p("Outcome class of each Fig. 11 case as logged and as replayed.", "note")
    out += html.table(table) + ctx.table("cases", table)
    if links:
        out += html.p(
            "Each case as a Foxglove / Lichtblick file (the logged run and every replay; "
            "open with the layout data_schema/foxglove/whatif-layout.json):",
            "method",
        )
        out += "<ul>" + "".join(f"<li>{a}</li>" for a in links) + "</ul>"
    else:
        out += html.p(
            "scpipe report --mcap-cases writes each case as a Foxglove file beside the report.",
            "method",
        )
    return out


def _fidelity(ctx: Context, rp: pd.DataFrame) -> str:
    """How far the self-replays (algorithm = logged algorithm, HV log) drift from the log."""
    fid = tables3.fidelity_summary(rp)
    if fid.empty:
        return html.p("No self-replay (algorithm = logged algorithm, HV log).", "missing")
    sr = tables3.self_replays(rp)
    vals = pd.to_numeric(sr["fidelity_m"], errors="coerce").to_numpy(dtype=float)
    out = ctx.figure("fidelity", figures.fig_fidelity(vals), "Fidelity")
    return out + html.table(fid, digits=4) + ctx.table("fidelity", fid)
