"""Section "The drivers": how well each closed-loop truck reproduces the logged
interactions (the self-consistency of the counterfactuals), each subject's identified
driver with its uncertainty, and, in a synthetic study, the identified traits beside the
true ones (docs/model.md section 8.2)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from scpipeline.common import outcome_frames
from scpipeline.contract import vocabulary
from scpipeline.report import html
from scpipeline.report.context import Context

__all__ = ["recovery", "render", "self_consistency", "subject_traits"]

METHOD = (
    "Each effective logged interaction replayed with its own logged algorithm against a "
    "reactive truck driver, from spawn (the driver perceives the logged AV and decides "
    "before switch-on; the truck is handed over at switch-on): with mid-range traits "
    "(reactive), with its subject's traits identified from the subject's own logged "
    "episodes (identified: scpipe identify) and, in a synthetic study, with the "
    "simulator's own traits (true, the ceiling: the replays draw their own driver noise). "
    "An outcome class is reproduced when the replay's equals the logged one; "
    + vocabulary.OUTCOME_CLASS_RULE
)
#: The closed-loop truck modes, in the order shown.
MODES = ("reactive", "identified", "true")
#: The traits shown per subject, and the block traits (per speed limit).
SUBJECT_TRAITS = ("delta", "tau_detect_s", "rho_s", "g_crit_s", "g_0_s")
BLOCK_TRAITS = ("a_run_mps2", "b_yield_mps2")


def self_consistency(
    ep: pd.DataFrame, rp: pd.DataFrame, speeds: pd.DataFrame | None = None
) -> pd.DataFrame:
    """Per closed-loop truck mode and logged algorithm (and ``all``): the valid replays of
    the logged algorithm, the number and share whose outcome class is the logged one, that
    share per logged class, the median |TTA error| (s; both vehicles moving) and the median
    RMS truck-speed error from switch-on (m/s; ``speeds``: the ``replay_drivers`` rows)."""
    eff = outcome_frames.effective(ep)
    rp = outcome_frames.valid_replays(rp)
    if eff.empty or rp.empty:
        return pd.DataFrame()
    logged = pd.DataFrame(
        {
            "episode_id": eff["episode_id"].astype(str),
            "logged_class": outcome_frames.outcome_class(eff).to_numpy(),
            "tta_log": pd.to_numeric(eff["tta_s"], errors="coerce").to_numpy(),
        }
    )
    own = rp[(rp["algorithm"] == rp["logged_algorithm"]) & rp["hv_mode"].isin(MODES)]
    m = pd.DataFrame(
        {
            "episode_id": own["episode_id"].astype(str).to_numpy(),
            "hv_mode": own["hv_mode"].astype(str).to_numpy(),
            "algorithm": own["algorithm"].astype(str).to_numpy(),
            "replayed_class": outcome_frames.outcome_class(own).to_numpy(),
            "tta": pd.to_numeric(own["tta_s"], errors="coerce").to_numpy(),
        }
    ).merge(logged, on="episode_id", how="inner")
    if m.empty:
        return pd.DataFrame()
    key = ["episode_id", "algorithm", "hv_mode"]
    if speeds is not None and not speeds.empty:
        sp = speeds[[*key, "hv_speed_rmse_mps"]].astype({k: str for k in key})
        m = m.merge(sp.drop_duplicates(key), on=key, how="left")
        m["speed"] = pd.to_numeric(m["hv_speed_rmse_mps"], errors="coerce")
    else:
        m["speed"] = np.nan
    m["same"] = m["replayed_class"] == m["logged_class"]
    # TTA is -1 for a full stop (no lagging vehicle moving): compared where both move.
    both = (m["tta"] >= 0) & (m["tta_log"] >= 0)
    m["tta_err"] = np.where(both, (m["tta"] - m["tta_log"]).abs(), np.nan)
    rows = []
    for mode in [x for x in MODES if x in set(m["hv_mode"])]:
        for alg in [*vocabulary.DISPLAY_ORDER, "all"]:
            s = m[(m["hv_mode"] == mode) & ((m["algorithm"] == alg) | (alg == "all"))]
            if s.empty:
                continue
            row = {
                "hv_mode": mode,
                "algorithm": vocabulary.ALGORITHM_LABELS.get(alg, alg),
                "n": len(s),
                "reproduced": int(s["same"].sum()),
                "share": float(s["same"].mean()),
            }
            for cls in vocabulary.OUTCOME_CLASSES:
                c = s[s["logged_class"] == cls]
                row[f"share_{cls}"] = float(c["same"].mean()) if len(c) else np.nan
            row["median_tta_error_s"] = float(s["tta_err"].median())
            row["median_speed_rmse_mps"] = float(s["speed"].median())
            rows.append(row)
    return pd.DataFrame(rows)


def subject_traits(dt: pd.DataFrame) -> pd.DataFrame:
    """One row per identified subject: each subject trait and each block's ``a_run`` and
    ``b_yield`` with its standard error, the traits the data inform, and the fit."""
    rows = []
    for sid, g in dt.groupby("subject_id", sort=True):
        first = g.iloc[0]
        row: dict[str, object] = {"subject_id": sid, "episodes": int(first["episodes"])}
        for t in SUBJECT_TRAITS:
            row[t] = float(first[t])
            row[f"{t}_se"] = float(first[f"{t}_se"])
        for lim, b in g.groupby("speed_limit_kmh", sort=True):
            for t in BLOCK_TRAITS:
                row[f"{t}@{lim:g}"] = float(b[t].iloc[0])
                row[f"{t}@{lim:g}_se"] = float(b[f"{t}_se"].iloc[0])
        row["identified"] = str(first["identified"])
        row["speed_rmse_mps"] = float(first["speed_rmse_mps"])
        row["go_agreement"] = float(first["go_agreement"])
        rows.append(row)
    return pd.DataFrame(rows)


def recovery(dt: pd.DataFrame, truth: pd.DataFrame) -> pd.DataFrame:
    """Per trait: the identified value against the true one, over the subjects (subject
    traits), the subject x blocks (block traits) or the episodes (``v_des``): the median
    and 90th percentile of |error|, the true values' sd (what a guess at the population's
    centre would miss by), and the share of true values within 2 standard errors."""
    both = dt.merge(truth, on="episode_id", suffixes=("", "_true"))
    if both.empty:
        return pd.DataFrame()
    rows = []
    levels = {"v_des_mps": ["episode_id"]}
    levels.update({t: ["subject_id"] for t in SUBJECT_TRAITS if t != "delta"})
    levels.update({t: ["subject_id", "speed_limit_kmh"] for t in BLOCK_TRAITS})
    for t, key in levels.items():
        g = both.drop_duplicates(key)
        err = (g[t] - g[f"{t}_true"]).abs()
        within = err <= 2 * g[f"{t}_se"]
        informed = g["identified"].astype(str).str.split(",").apply(lambda xs, t=t: t in xs)
        rows.append(
            {
                "trait": t,
                "n": len(g),
                "median_abs_error": float(err.median()),
                "p90_abs_error": float(err.quantile(0.9)),
                "true_sd": float(g[f"{t}_true"].std()),
                "within_2se": float(within.mean()),
                "informed_share": float(informed.mean()) if t != "v_des_mps" else 1.0,
            }
        )
    return pd.DataFrame(rows)


def render(ctx: Context) -> str:
    """The self-consistency table, the per-subject traits and, with a truth, the recovery."""
    out = html.p(METHOD, "method")
    ep, rp = ctx.df("episodes"), ctx.df("replays")
    consistency = pd.DataFrame()
    if not ep.empty and not rp.empty and "hv_mode" in rp.columns:
        consistency = self_consistency(ep, rp, ctx.df("replay_drivers"))
    out += "<h3>Self-consistency: the logged algorithm replayed against each driver</h3>"
    if consistency.empty:
        out += html.p("No closed-loop replays of the logged algorithms (scpipe replay).", "note")
    else:
        out += html.table(consistency) + ctx.table("driver_consistency", consistency)
        ctx.md.append(
            "## The drivers\n\nLogged outcome class reproduced by the logged algorithm "
            "against each driver:\n\n"
            + html.md_table(consistency[["hv_mode", "algorithm", "n", "reproduced", "share"]])
            + "\n"
        )
    dt = ctx.df("driver_traits")
    out += "<h3>Each subject's identified driver</h3>"
    if dt.empty:
        return out + html.p("No identified drivers: run scpipe identify.", "note")
    traits = subject_traits(dt)
    out += html.p(
        "Traits with their standard errors (_se): speed keeping and yielding from the "
        "logged trace (least squares), the decision traits from each trait's profile of the "
        "fit's objective; a trait whose standard error is near the prior's sd is one the "
        "subject's episodes do not inform (not in 'identified'). "
        f"Method: {dt['method'].iloc[0]}.",
        "note",
    )
    out += html.table(traits, max_rows=30) + ctx.table("driver_subjects", traits)
    truth = ctx.df("driver_truth")
    if truth.empty:
        return out
    rec = recovery(dt, truth)
    out += "<h3>Identified against true traits (synthetic study)</h3>"
    out += html.table(rec) + ctx.table("driver_recovery", rec)
    ctx.md.append("Identified against true traits:\n\n" + html.md_table(rec) + "\n")
    return out
