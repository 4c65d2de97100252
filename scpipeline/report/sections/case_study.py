"""Section "Fig. 11": one interaction per algorithm, drawn from its stored samples."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd

from scpipeline.common import outcome_frames
from scpipeline.report import html
from scpipeline.report.context import Context
from scpipeline.viz import interaction

#: The speed bins the cases are chosen from.
CASE_BINS: tuple[str, ...] = ("High", "Mid")
CASE_RULE = (
    "Automatic case selection: among the effective interactions in the High and Mid speed bins "
    "that have samples, the set of one episode per algorithm whose initial speeds are closest "
    "to each other (smallest max - min); ties broken by the episode ids (smallest first, in "
    "algorithm order)."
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
    ids = ctx.step_episodes("samples")
    notes: list[str] = []
    if requested:
        chosen, notes = _requested_cases(ctx.df("episodes"), requested, ids)
        how = "cases requested on the command line"
    else:
        chosen, how = select_cases(ctx.df("episodes"), ids)
        how = CASE_RULE + f" Chosen: {how}."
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


def _caption(cases: list[dict[str, Any]]) -> str:
    """The figure's caption, saying which of the shaded states the shown cases reach."""
    blind = unseen = 0
    for c in cases:
        s = c["samples"]
        hidden = s["in_blind_zone"].fillna(False).to_numpy(dtype=bool)
        blind += int(hidden.any())
        unseen += int(interaction.out_of_view(s["visibility"].to_numpy(float), hidden).any())
    n = len(cases)
    return (
        f"{interaction.CAPTION} Of the {n} cases shown, {blind} enter the blind zone and "
        f"{unseen} leave the field of view; where F falls to 0 without grey shading, the AV "
        "has left the driver's field of view, not entered the blind zone."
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


def select_cases(episodes: pd.DataFrame, ids_with_samples: set[str]) -> tuple[list[str], str]:
    """The episodes ``CASE_RULE`` picks (one per algorithm) and how close their speeds are."""
    ep = outcome_frames.effective(episodes)
    ep = ep[ep["episode_id"].astype(str).isin(ids_with_samples)]
    ep = ep[ep["speed_bin"].fillna("").astype(str).isin(CASE_BINS)]
    v = outcome_frames.value(ep, "initial_speed_kmh")
    ep = ep[np.isfinite(v)].assign(_v=v[np.isfinite(v)])
    algs = outcome_frames.algorithm_levels(ep["algorithm"].astype(str)) if len(ep) else []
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
