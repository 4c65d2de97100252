"""Section "Counterfactuals": the logged interactions replayed under each algorithm."""

from __future__ import annotations

import pandas as pd

from scpipeline.common import outcome_frames, replay_status
from scpipeline.contract import vocabulary
from scpipeline.report import figures, html, tables3
from scpipeline.report.context import Context

METHOD = (
    "Replays of the logged interactions under each algorithm, with the logged (non-reactive) "
    "HV or the reactive truck-driver model. Only valid replays (empty invalid_reason) of "
    "effective interactions count: each cell says n valid of n_total, and every replay left "
    "out is named below. " + vocabulary.OUTCOME_CLASS_RULE
)
PAIRED_METHOD = (
    "The replayed algorithms on the same interactions: per HV mode, only the effective "
    "interactions whose replay is valid for every algorithm compared, so that no algorithm "
    "is judged on a subset the others are not."
)


def render(ctx: Context) -> str:
    """Logged vs replayed outcomes (each parameter set apart when the store holds several),
    the transitions between outcome classes, the fidelity of the self-replays and every
    replay left out."""
    miss = ctx.need("replays", "episode_id", "algorithm", "hv_mode") or ctx.need(
        "episodes", "episode_id", "algorithm"
    )
    if miss and ctx.stale_replays.empty:
        return miss
    if miss:  # every stored replay is stale: say which need a replay
        ctx.md.append("## Counterfactuals\n\n")
        stale = html.p(
            "Not available: every stored replay is stale (made from a log ingested again "
            "since); scpipe replay brings them back.",
            "missing",
        )
        return stale + "<h3>Replays left out</h3>" + _excluded(ctx, ctx.df("episodes"), None)
    ep, rp = ctx.df("episodes"), ctx.df("replays")
    out = html.p(METHOD, "method")
    hashes = replay_status.params_hashes(rp)
    versions = sorted(set(rp.get("version", pd.Series(dtype=str)).astype(str)))
    out += html.p(
        f"Replay params_hash: {', '.join(hashes)}; version: {', '.join(versions)}.", "note"
    )
    ctx.md.append("## Counterfactuals\n\n")
    if len(hashes) > 1:
        out += html.p(
            f"The replays were made under {len(hashes)} parameter sets: each set's results "
            "are shown apart, never pooled (scpipe replay under one set makes them one).",
            "missing",
        )
        for h in hashes:
            mine = rp[rp["params_hash"].astype(str) == h]
            out += f"<h3>Parameter set {html.esc(h)} ({len(mine)} replays)</h3>"
            ctx.md.append(f"Parameter set {h}:\n\n")
            out += _results(ctx, ep, mine, f"_{h}", "h4")
    else:
        out += _results(ctx, ep, rp, "", "h3")
    out += "<h3>The Fig. 11 cases, logged and replayed</h3>" + _cases(ctx, ep, rp, len(hashes) > 1)
    out += "<h3>Replays left out</h3>" + _excluded(ctx, ep, rp)
    return out


def _results(ctx: Context, ep: pd.DataFrame, rp: pd.DataFrame, suffix: str, h: str) -> str:
    """The outcome tables of the replays ``rp`` of one parameter set (tables and figures
    named with ``suffix``; ``h``: the heading tag of its parts)."""
    summ = tables3.counterfactual_summary(ep, rp)
    out = f"<{h}>Logged vs replayed outcomes</{h}>"
    out += ctx.figure(
        f"counterfactuals{suffix}", figures.fig_counterfactual(summ), "Counterfactual rates"
    )
    out += html.p("n = valid replays of the effective interactions, of n_total.", "note")
    out += html.table(summ) + ctx.table(f"counterfactuals{suffix}", summ)
    paired = tables3.counterfactual_paired(ep, rp)
    out += f"<{h}>The algorithms on the same interactions</{h}>"
    out += html.p(PAIRED_METHOD, "method")
    caption = []
    for mode, g in paired.groupby("hv_mode", sort=True):
        n, of = int(g["n"].iloc[0]), int(g["n_episodes"].iloc[0])
        caption.append(
            f"HV {mode}: compared on the {n} interactions valid for every algorithm "
            f"({of - n} of {of} left out)"
        )
    if caption:
        out += html.p("; ".join(caption) + ".", "note")
    out += html.table(paired) + ctx.table(f"counterfactuals_paired{suffix}", paired)
    out += f"<{h}>Transitions (logged class -> replayed class)</{h}>"
    out += _transitions(ctx, outcome_frames.transition_table(ep, rp), suffix)
    out += f"<{h}>Fidelity of the self-replays</{h}>" + _fidelity(ctx, rp, suffix)
    ctx.md.append(
        html.md_table(summ)
        + ("\n" + "; ".join(caption) + ".\n" if caption else "")
        + "\n"
        + html.md_table(paired)
        + "\n"
    )
    return out


def _excluded(ctx: Context, ep: pd.DataFrame, rp: pd.DataFrame | None) -> str:
    """Every replay left out, named (invalid, of a failed interaction, or stale), the
    invalid ones counted by reason, and the invalid share against the logged truck
    (``rp`` None: no current replay)."""
    if rp is None:
        rp = pd.DataFrame(columns=["episode_id", "algorithm", "hv_mode", "invalid_reason"])
    inv = tables3.invalid_replay_counts(rp)
    n_inv = int(inv["n"].sum()) if len(inv) else 0
    reason = rp["invalid_reason"].fillna("").astype(str) if "invalid_reason" in rp else None
    on_log = rp["hv_mode"].astype(str) == vocabulary.LOG_DECIDER
    n_log = int(on_log.sum())
    inv_log = int((on_log & (reason != "")).sum()) if reason is not None else 0
    share = f"{100.0 * inv_log / n_log:.1f} %" if n_log else "n/a"
    out = html.p(
        f"{n_inv} of {len(rp)} replays invalid; against the logged truck {inv_log} of "
        f"{n_log} ({share}).",
        "note",
    )
    if len(inv):
        out += html.table(inv) + ctx.table("invalid_replays", inv)
    stale = ctx.stale_replays
    if not stale.empty:
        out += html.p(
            f"{len(stale)} stored replays are left out as stale (made from a log ingested "
            "again since, or of an episode no longer in the store): scpipe replay brings "
            "them back.",
            "missing",
        )
    gone = tables3.excluded_replays(ep, rp, stale)
    if gone.empty:
        out += html.p("No replay is left out.", "note")
    else:
        listed = html.table(gone) + ctx.table("excluded_replays", gone)
        out += html.details(f"The {len(gone)} replays left out, each with why", listed)
    ctx.md.append(
        f"Invalid replays: {n_inv} of {len(rp)}; against the logged truck {inv_log} of "
        f"{n_log} ({share}). Replays left out: {len(gone)}"
        + (f", {len(stale)} of them stale (need a replay)" if not stale.empty else "")
        + " (tables/excluded_replays.csv).\n\n"
    )
    return out


def _transitions(ctx: Context, tr: pd.DataFrame, suffix: str) -> str:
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
    out += html.table(wide, digits=0) + ctx.table(f"transitions{suffix}", tr)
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


def _cases(ctx: Context, ep: pd.DataFrame, rp: pd.DataFrame, mixed: bool = False) -> str:
    """One row per case of Fig. 11: its logged outcome class and each replay's (invalid
    replays say so), and with ``ctx.case_files`` a link to the case's file (MCAP)."""
    if not ctx.cases:
        return html.p("No case is shown in Fig. 11.", "note")
    ids = [str(c) for c in ctx.cases]
    ep = ep[ep["episode_id"].astype(str).isin(ids)]
    rp = rp[rp["episode_id"].astype(str).isin(ids)]
    logged = dict(zip(ep["episode_id"].astype(str), outcome_frames.outcome_class(ep), strict=True))
    run = rp["algorithm"].astype(str) + "/" + rp["hv_mode"].astype(str)
    if mixed:  # one column per run and parameter set
        run = run + " [" + rp["params_hash"].astype(str) + "]"
    replayed = rp.assign(
        run=run,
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


def _fidelity(ctx: Context, rp: pd.DataFrame, suffix: str) -> str:
    """How far the self-replays (algorithm = logged algorithm, HV log) drift from the log."""
    fid = tables3.fidelity_summary(rp)
    if fid.empty:
        return html.p("No self-replay (algorithm = logged algorithm, HV log).", "missing")
    sr = tables3.self_replays(rp)
    vals = pd.to_numeric(sr["fidelity_m"], errors="coerce").to_numpy(dtype=float)
    out = ctx.figure(f"fidelity{suffix}", figures.fig_fidelity(vals), "Fidelity")
    return out + html.table(fid, digits=4) + ctx.table(f"fidelity{suffix}", fid)
