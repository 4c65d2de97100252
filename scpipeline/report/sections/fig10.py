"""Section "Fig. 10": distance, speed and TTA of the lagging vehicle at the end."""

from __future__ import annotations

from scpipeline.common import outcome_frames
from scpipeline.report import figures, html, tables3
from scpipeline.report.context import Context

METHOD = (
    "Effective interactions with a leader. AV first: the HV's L, v and TTA at the end; HV "
    "first: the AV's. TTA boxes leave out the full stops (TTA = -1 is a flag, not a time); "
    "FS under each box counts them, beside the median TTA. The TTA axis is linear up to 1 s "
    "and logarithmic above, so that a truck that crawled to the conflict area (a TTA of "
    "minutes) is shown without flattening the boxes. Dashed red line: the 0.83 s danger "
    "threshold. Diamond: the mean, which such a value pulls far above the median (the table "
    "gives both)."
)


def render(ctx: Context) -> str:
    """Fig. 10 and its statistics per algorithm and leader."""
    miss = ctx.need("episodes", "algorithm", "leader", "lag_distance_m", "lag_speed_mps", "tta_s")
    if miss:
        return miss
    ep = ctx.df("episodes")
    lag = tables3.lagging_frame(ep)
    eff = outcome_frames.effective(ep)
    n_none = int((eff["leader"].fillna("none").astype(str) == "none").sum())
    out = html.p(METHOD, "method")
    if n_none:
        out += html.p(
            f"{n_none} effective interactions never ended (no leader): not shown.", "note"
        )
    out += ctx.figure("fig10", figures.fig10(lag), "Fig. 10")
    st = tables3.lagging_stats(ep)
    out += html.table(st) + ctx.table("fig10", st)
    return out
