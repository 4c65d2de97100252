"""Section "Fig. 11": one interaction per algorithm, drawn from its stored samples."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from scpipeline.common import outcome_frames
from scpipeline.contract import paper, vocabulary
from scpipeline.report import html
from scpipeline.report.context import Context
from scpipeline.viz import interaction

#: The speed bins the cases are chosen from.
CASE_BINS: tuple[str, ...] = ("High", "Mid")
CASE_RULE = (
    "Automatic case selection, as the paper chose its cases: among the effective "
    "interactions in the Mid and High speed bins that have samples and no invalid replay "
    "(the what-if figure and MCAP file of a case show every replay), for each algorithm the "
    "interaction of the paper's case's outcome whose TTA at the end is nearest the paper's: "
    + "; ".join(
        f"{vocabulary.ALGORITHM_LABELS[a]} the {c.outcome} case nearest {c.tta_s:g} s"
        for a, c in paper.FIG11_CASES.items()
    )
    + "; ties broken by the episode id (smallest first)."
)
#: The episodes-table columns listed under the figure.
CASE_COLUMNS = (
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
    "f_end",
    "blind_zone_time_s",
    "decision_switches",
)


def render(ctx: Context, requested: Sequence[str] | None) -> str:
    """Fig. 11 of the ``requested`` episodes (default: chosen by ``CASE_RULE``)."""
    miss = ctx.need("episodes", "episode_id", "algorithm")
    if miss:
        return miss
    if not ctx.stepwise.get("samples"):
        return html.p(f"Not available: table 'samples' is {ctx.status.get('samples')}.", "missing")
    chosen, how, notes = _choose(ctx, requested)
    ctx.cases = chosen
    out = html.p(how, "method") + "".join(html.p(n, "missing") for n in notes)
    if not chosen:
        return out + html.p("No case to show.", "missing")
    cases, info = _cases(ctx, chosen)
    if not ctx.stepwise.get("decisions"):
        out += html.p("Table 'decisions' missing: the AV command is not drawn.", "missing")
    out += ctx.figure("fig11", interaction.fig11(cases), "Fig. 11", _caption(cases))
    out += html.table(info) + ctx.table("fig11_cases", info)
    return out


def chosen_cases(ctx: Context, requested: Sequence[str] | None) -> list[str]:
    """The episodes :func:`render` shows (none when it has nothing to draw them from),
    chosen without drawing them: for a report that leaves this section out."""
    if not ctx.has("episodes", "episode_id", "algorithm") or not ctx.stepwise.get("samples"):
        return []
    return _choose(ctx, requested)[0]


def _choose(ctx: Context, requested: Sequence[str] | None) -> tuple[list[str], str, list[str]]:
    """The cases, how they were chosen and a note for each requested one left out."""
    ids = ctx.step_episodes("samples")
    if requested:
        chosen, notes = _requested_cases(ctx.df("episodes"), requested, ids)
        return chosen, "cases requested on the command line", notes
    chosen, how = select_cases(ctx.df("episodes"), ids, ctx.df("replays"))
    return chosen, CASE_RULE + f" Chosen: {how}.", []


def _caption(cases: list[dict[str, Any]]) -> str:
    """The figure's caption, saying which of the shaded states the shown cases reach."""
    shown = [interaction.shown_of(c) for c in cases]
    blind, unseen = sum(s.blind for s in shown), sum(s.unseen for s in shown)
    return (
        f"{interaction.CAPTION} Of the {len(cases)} cases shown, {blind} "
        f"{'enters' if blind == 1 else 'enter'} the blind zone and {unseen} "
        f"{'leaves' if unseen == 1 else 'leave'} the field of view; where F falls to 0 without "
        "grey shading, the AV has left the driver's field of view, not entered the blind zone."
    )


def _requested_cases(
    episodes: pd.DataFrame, requested: Sequence[str], ids_with_samples: set[str]
) -> tuple[list[str], list[str]]:
    """The requested episodes that can be drawn, and a note for each that cannot."""
    known = set(episodes["episode_id"].astype(str))
    chosen = [c for c in requested if c in known and c in ids_with_samples]
    notes: list[str] = []
    for c in requested:
        if c not in known:
            notes.append(f"requested case {c} is not in the episodes table")
        elif c not in ids_with_samples:
            notes.append(f"requested case {c} has no samples")
    return chosen, notes


def select_cases(
    episodes: pd.DataFrame, ids_with_samples: set[str], replays: pd.DataFrame | None = None
) -> tuple[list[str], str]:
    """The episodes ``CASE_RULE`` picks (one per algorithm of ``paper.FIG11_CASES`` that has
    a candidate, in report order) and what they are; ``replays``: the ``replays`` table
    (its invalid replays rule their episodes out; None: no replays to check)."""
    ep = outcome_frames.effective(episodes)
    ep = ep[ep["episode_id"].astype(str).isin(ids_with_samples)]
    ep = ep[ep["speed_bin"].fillna("").astype(str).isin(CASE_BINS)]
    if replays is not None and len(replays) and "invalid_reason" in replays.columns:
        bad = replays[replays["invalid_reason"].fillna("").astype(str) != ""]
        ep = ep[~ep["episode_id"].astype(str).isin(set(bad["episode_id"].astype(str)))]
    tta = outcome_frames.value(ep, "tta_s")
    ep = ep.assign(_cls=outcome_frames.outcome_class(ep).to_numpy(), _tta=tta.to_numpy())
    ep = ep[np.isfinite(ep["_tta"]) & (ep["_tta"] >= 0)]
    chosen, said = [], []
    for alg in vocabulary.DISPLAY_ORDER:
        case = paper.FIG11_CASES.get(alg)
        if case is None:
            continue
        cand = ep[(ep["algorithm"].astype(str) == alg) & (ep["_cls"] == case.outcome)]
        label = vocabulary.ALGORITHM_LABELS[alg]
        if cand.empty:
            said.append(f"{label} none (no {case.outcome} case)")
            continue
        cand = cand.assign(_gap=(cand["_tta"] - case.tta_s).abs().round(9))
        best = cand.sort_values(["_gap", "episode_id"]).iloc[0]
        chosen.append(str(best["episode_id"]))
        said.append(
            f"{label} {best['episode_id']} ({case.outcome}, TTA {best['_tta']:.2f} s, of "
            f"{len(cand)} candidates)"
        )
    return chosen, "; ".join(said)


def _cases(ctx: Context, chosen: list[str]) -> tuple[list[dict[str, Any]], pd.DataFrame]:
    """The drawing's input per case (episode row, samples, decisions) and the table of cases
    (only the chosen episodes' samples and decisions are read)."""
    ep, dec = ctx.df("episodes"), ctx.steps("decisions", chosen).to_pandas()
    sel = ctx.steps("samples", chosen).to_pandas()
    cases = []
    rows = []
    for c in chosen:
        e = ep[ep["episode_id"].astype(str) == c].iloc[0].to_dict()
        s = sel[sel["episode_id"].astype(str) == c]
        d = dec[dec["episode_id"].astype(str) == c] if "episode_id" in dec.columns else dec
        cases.append({"episode": e, "samples": s, "decisions": d})
        rows.append({k: e.get(k) for k in CASE_COLUMNS})
    return cases, pd.DataFrame(rows)
