"""Section "Real-data episodes": real recorded crossing pairs, what the human did and what
each algorithm would have done in either role (both HV modes), PET and TTA side by side."""

from __future__ import annotations

from scpipeline.report import figures, html, tables3
from scpipeline.report.context import Context

METHOD = (
    "Crossing pairs of real recorded vehicles (inD / CommonRoad, INTERACTION CSV). The "
    "human row is the recording replayed by the core (algorithm 'log'); each algorithm "
    "takes the place of the yielding vehicle (av_replaces = yielder) or of the leader, "
    "against the other's recorded trajectory (HV log) or the reactive driver model. "
    "PET = post-encroachment time; TTA = time-to-arrive of the lagging vehicle at the end "
    "(-1: full stop). Invalid replays are blank."
)


def render(ctx: Context) -> str:
    """The PET figure and the table of the real-data pairs (``tables3.realdata_table``)."""
    ep, rp = ctx.df("episodes"), ctx.df("replays")
    if ep.empty or "algorithm" not in ep.columns or not (ep["algorithm"] == "human").any():
        # not an error: a study without recorded traffic (the demo) has none
        return html.p(
            "No real-data (human) episodes in the store: ingest CommonRoad or INTERACTION "
            "recordings (scpipe ingest) to compare the algorithms with human drivers.",
            "note",
        )
    table = tables3.realdata_table(ep, rp)
    out = html.p(METHOD, "method")
    out += ctx.figure("realdata_pet", figures.fig_realdata(table), "Real-data PET")
    short = table[[c for c in table.columns if not c.endswith(("_collision", "_leader"))]]
    return out + html.table(short) + ctx.table("realdata", table)
