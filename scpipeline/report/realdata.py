"""Report section for real-data episodes (issue 9): what the human did, what each algorithm
would have done (both HV modes, both roles), PET and TTA side by side."""

from __future__ import annotations

from typing import Any

import numpy as np
import pandas as pd

from scpipeline.report import html as H
from scpipeline.viz import style

__all__ = ["realdata_figure", "realdata_table", "section"]


def realdata_table(episodes: pd.DataFrame, replays: pd.DataFrame) -> pd.DataFrame:
    """One row per (episode, av_replaces): human leader/PET/TTA, then PET and TTA of each
    algorithm x HV mode (invalid replays as NaN)."""
    human = episodes[episodes["algorithm"] == "human"]
    if human.empty:
        return pd.DataFrame()
    rows: list[dict[str, Any]] = []
    rp = replays if "av_replaces" in replays.columns else pd.DataFrame(columns=["episode_id"])
    for ep in human.itertuples(index=False):
        eid = str(ep.episode_id)
        for role in ("yielder", "leader"):
            row: dict[str, Any] = {
                "episode_id": eid,
                "av_replaces": role,
                "human_pet_s": ep.pet_s,
                "human_tta_s": ep.tta_s,
            }
            sel = rp[(rp["episode_id"] == eid) & (rp["av_replaces"] == role)]
            for r in sel.itertuples(index=False):
                key = f"{r.algorithm}_{r.hv_mode}"
                ok = not str(r.invalid_reason)
                row[f"{key}_leader"] = r.leader if ok else None
                row[f"{key}_pet_s"] = r.pet_s if ok else np.nan
                row[f"{key}_tta_s"] = r.tta_s if ok else np.nan
                row[f"{key}_collision"] = bool(r.collision) if ok else None
            rows.append(row)
    return pd.DataFrame(rows)


def realdata_figure(table: pd.DataFrame) -> bytes:
    """PET per pair: the human's and each algorithm's (both HV modes), AV = the yielder."""
    t = table[table["av_replaces"] == "yielder"].reset_index(drop=True)
    keys = [c[: -len("_pet_s")] for c in t.columns if c.endswith("_pet_s") and c != "human_pet_s"]
    with style.figure(11.0, 3.8) as fig:
        ax = fig.subplots(1, 1)
        x = np.arange(len(t))
        width = 0.8 / (len(keys) + 1)
        series = [("human", t["human_pet_s"])] + [(k, t[f"{k}_pet_s"]) for k in keys]
        for i, (name, vals) in enumerate(series):
            v = pd.to_numeric(vals, errors="coerce").replace([np.inf, -np.inf], np.nan)
            ax.bar(x + i * width, v.to_numpy(dtype=float), width, label=name)
        ax.set_xticks(x + 0.4)
        ax.set_xticklabels([str(e).split("/")[-1] for e in t["episode_id"]], rotation=30)
        ax.set_ylabel("PET, s")
        ax.set_title("Real-data pairs: human PET vs replayed (AV replaces the yielder)")
        ax.legend(fontsize=6, ncol=4)
        return style.to_png(fig)


def section(ctx: Any) -> str:
    """The report section (``ctx`` is build's context)."""
    ep, rp = ctx.df("episodes"), ctx.df("replays")
    if ep.empty or "algorithm" not in ep.columns or not (ep["algorithm"] == "human").any():
        return H.p("No real-data (human) episodes in the store.", "missing")
    table = realdata_table(ep, rp)
    out = H.p(
        "Crossing pairs of real recorded vehicles (inD / CommonRoad, INTERACTION CSV). The "
        "human row is the recording replayed by the core (algorithm 'log'); each algorithm "
        "takes the place of the yielding vehicle (av_replaces = yielder) or of the leader, "
        "against the other's recorded trajectory (HV log) or the reactive driver model. "
        "PET = post-encroachment time; TTA = time-to-arrive of the lagging vehicle at the end "
        "(-1: full stop). Invalid replays are blank.",
        "method",
    )
    out += ctx.figure("realdata_pet", realdata_figure(table), "Real-data PET")
    short = table[[c for c in table.columns if not c.endswith(("_collision", "_leader"))]]
    out += H.table(short) + ctx.table("realdata", table)
    return str(out)
