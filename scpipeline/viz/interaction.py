"""The paper's Fig. 11: one interaction per column (distances, speeds, AV command, F).

One drawing for the report's case study (:func:`fig11`, from stored samples) and for
``sim --plot`` and ``whatif --plot`` (:func:`interaction_figure`, from rollout arrays, under
a title of their own; more than three runs are drawn one per row).
F is the visibility probability (docs/model.md section 3); grey spans are the steps the AV
spends in the truck driver's blind zone (section 2), orange spans those it spends outside the
driver's field of view (F = 0 by Eq. 4 without the blind zone).
"""

from __future__ import annotations

import math
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle

from scpipeline.core import geometry, rollout, types
from scpipeline.core.params import Params
from scpipeline.viz import style

__all__ = [
    "CAPTION",
    "CASE_STUDY_TITLE",
    "RUNS_TITLE",
    "InteractionTrace",
    "Shown",
    "case_title",
    "fig11",
    "interaction_figure",
    "legend_labels",
    "out_of_view",
    "shown_of",
    "trace_cases",
    "trace_of",
]


@dataclass(frozen=True)
class InteractionTrace:
    """One interaction's time series (all (T,)); ``t`` in s from switch-on.

    ``title`` names the run (e.g. "replay, HV log"); ``algorithm`` picks the colour.
    """

    title: str
    algorithm: str
    t: np.ndarray
    av_dist: np.ndarray  # distance L to the conflict area, m
    hv_dist: np.ndarray
    av_speed: np.ndarray  # m/s
    hv_speed: np.ndarray
    av_cmd: np.ndarray  # the decider's commanded acceleration, m/s^2
    av_accel: np.ndarray  # the AV's actual acceleration, m/s^2
    visibility: np.ndarray  # F in [0, 1]
    hidden: np.ndarray  # bool: the AV is in the blind zone
    tta_s: float | None = None  # TTA at the end, s (-1: full stop)
    initial_speed_kmh: float | None = None
    danger: bool | None = None
    full_stop: bool | None = None
    #: Why the run is not a valid counterfactual ("": it is): drawn greyed and hatched.
    invalid_reason: str = ""
    #: How long the run went on past the logged truck's last sample (its extension), s.
    extrapolated_s: float = 0.0


def _intervals(t: np.ndarray, mask: np.ndarray) -> list[tuple[float, float]]:
    out: list[tuple[float, float]] = []
    start: float | None = None
    for ti, m in zip(t, mask, strict=True):
        if m and start is None:
            start = float(ti)
        elif not m and start is not None:
            out.append((start, float(ti)))
            start = None
    if start is not None:
        out.append((start, float(t[-1])))
    return out


#: The shading of Fig. 11: the AV in the truck driver's blind zone (F = 0 by docs/model.md
#: section 2) and the AV outside the driver's field of view (F = 0 by Eq. 4, section 3).
BLIND_ZONE_COLOR = "#8c8c8c"
OUT_OF_VIEW_COLOR = "#f0b45a"
CAPTION = (
    "Fig. 11. One interaction per column, times from the AV's switch-on (dotted line) to the "
    "first vehicle reaching the conflict area (dashed), the end of the interaction, and the "
    "post-end window after it. Rows: distance L to the conflict area (m), speed (km/h), the "
    "AV's acceleration and its decider's command (m/s²), and the visibility probability F of "
    "the AV to the truck driver; the dot on the dashed line is F at the end (f_end, the F of "
    "claim C7), whatever F does afterwards. Shaded: grey, the AV is in the truck driver's "
    "blind zone (F = 0); orange, the AV is outside the driver's field of view (more than "
    "A_max/2 from every attention direction, so F = 0 by Eq. 4)."
)
#: The report's title of Fig. 11; ``sim --plot`` and ``whatif --plot`` name their own runs.
CASE_STUDY_TITLE = "Fig. 11  Case study: distances, speeds, AV acceleration and visibility F"
RUNS_TITLE = "Distances, speeds, AV acceleration and visibility F of each run"
#: Up to this many interactions are drawn one per column (as the paper's Fig. 11); more,
#: one per row, so that each panel keeps its size.
MAX_COLUMNS = 3


def out_of_view(visibility: np.ndarray, hidden: np.ndarray) -> np.ndarray:
    """Steps where F = 0 although the AV is not in the blind zone (outside the field of
    view): ``visibility`` (T,) in [0, 1], ``hidden`` (T,) bool."""
    f = np.nan_to_num(np.asarray(visibility, dtype=float), nan=1.0)
    return (f <= 0.0) & ~np.asarray(hidden, dtype=bool)


#: How an invalid run is drawn: its lines in this grey, each panel hatched.
INVALID_COLOR = "#9a9a9a"


def case_title(case: Mapping[str, Any]) -> str:
    """The title of a case's column (``case["episode"]``: the outcome it shows): what a
    figure's reader compares with the table beside it."""
    ep = case["episode"]
    return _title(ep, str(ep.get("algorithm", "")))


def _title(ep: Mapping[str, Any], alg: str, sep: str = "\n") -> str:
    """``SC: id`` / ``v0 = .., TTA = ..``; a full stop's TTA (the flag -1) is not a time;
    an invalid run says so and why, a run on the logged truck's extension for how long."""
    reason = str(ep.get("invalid_reason") or "")
    if reason:  # its outcome is not a counterfactual's: not shown, as in the tables
        head = f"{style.label(alg)}: {ep.get('episode_id', '')}"
        return f"{head}{sep}" + textwrap.fill(f"INVALID: {reason}", 44)
    text = _outcome_title(ep, alg, sep)
    ext = ep.get("extrapolated_s")
    if ext is not None and np.isfinite(ext) and float(ext) > 0:
        text += f"{sep}truck log extended {float(ext):.2f} s"
    return text


def _outcome_title(ep: Mapping[str, Any], alg: str, sep: str) -> str:
    """``SC: id`` / ``v0 = .., TTA = ..``; a stop's TTA (the flag -1) is not a time, and a
    stop is a full stop only where the run's ``full_stop`` says so (one forced by AEB, or
    before the end, is not), as in the tables."""
    tta = ep.get("tta_s")
    full_stop = bool(ep.get("full_stop"))
    if full_stop or (tta is not None and np.isfinite(tta) and tta < 0):
        tta_s = "none (full stop)" if full_stop else "none (stopped)"
    elif tta is None or not np.isfinite(tta):
        tta_s = "n/a"
    else:
        tta_s = f"{float(tta):.2f} s"
    v0 = ep.get("initial_speed_kmh")
    v0_s = "n/a" if v0 is None or not np.isfinite(v0) else f"{float(v0):.1f} km/h"
    danger = ", danger" if bool(ep.get("danger")) else ""
    return f"{style.label(alg)}: {ep.get('episode_id', '')}{sep}v0 = {v0_s}, TTA = {tta_s}{danger}"


@dataclass(frozen=True)
class Shown:
    """What one drawn interaction shows, for the legend: the AV in the blind zone, the AV
    out of the field of view, and F at the end marked."""

    blind: bool
    unseen: bool
    f_end: bool


def shown_of(case: Mapping[str, Any]) -> Shown:
    """What :func:`fig11` draws of one case (a dict as it takes): whether the AV enters the
    blind zone, leaves the field of view, and whether F at the end can be marked."""
    s: pd.DataFrame = case["samples"].sort_values("t_s")
    blind = s["in_blind_zone"].fillna(False).to_numpy(dtype=bool)
    f = s["visibility"].to_numpy(dtype=float)
    reach = (s["av_dist"].to_numpy(float) <= 0) | (s["hv_dist"].to_numpy(float) <= 0)
    f_end = _f_end(case["episode"], f, int(np.argmax(reach)) if reach.any() else None)
    return Shown(bool(blind.any()), bool(out_of_view(f, blind).any()), bool(np.isfinite(f_end)))


BLIND_LABEL = "AV in the blind zone"
UNSEEN_LABEL = "AV out of the field of view"
F_END_LABEL = "F at the end (first vehicle reaches the conflict area)"


def legend_labels(shown: Sequence[Shown]) -> list[str]:
    """The legend's entries: the runs' lines, then only the shading and the marker that
    some drawn interaction of ``shown`` has."""
    labels = ["AV (colour of its algorithm)", "HV (truck)", "AV command"]
    for on, label in (
        (any(s.blind for s in shown), BLIND_LABEL),
        (any(s.unseen for s in shown), UNSEEN_LABEL),
        (any(s.f_end for s in shown), F_END_LABEL),
    ):
        if on:
            labels.append(label)
    return labels


def _handle(label: str) -> Any:
    """The legend handle of an entry of :func:`legend_labels`."""
    if label == BLIND_LABEL:
        return Patch(color=BLIND_ZONE_COLOR, alpha=0.35, label=label)
    if label == UNSEEN_LABEL:
        return Patch(color=OUT_OF_VIEW_COLOR, alpha=0.35, label=label)
    if label == F_END_LABEL:
        return Line2D([], [], color="black", marker="o", ls="", ms=5, label=label)
    if label == "HV (truck)":
        return Line2D([], [], color="black", lw=1.4, label=label)
    if label == "AV command":
        return Line2D([], [], color="black", lw=0.8, drawstyle="steps-post", label=label)
    return Line2D([], [], color="#333333", label=label)


def _legend(fig: Any, ncol: int, height: float, shown: Sequence[Shown]) -> float:
    """One legend under the panels (none over the data); the fraction of the height it
    takes."""
    handles = [_handle(label) for label in legend_labels(shown)]
    rows = math.ceil(len(handles) / ncol)
    fig.legend(handles=handles, loc="lower center", ncol=ncol, frameon=False)
    return (0.22 * rows + 0.1) / height


def fig11(cases: Sequence[Mapping[str, Any]], *, title: str = CASE_STUDY_TITLE) -> style.Drawing:
    """Interactions side by side: one column per case (dict with ``episode``: the episodes
    row as a dict, ``samples`` and ``decisions`` frames), rows distances, speeds, AV
    command/accel, F; more than :data:`MAX_COLUMNS` cases, one row per case instead."""
    n = max(len(cases), 1)
    by_row = n > MAX_COLUMNS
    if by_row:
        width, height = 13.0, 2.2 * n + 1.4
    else:
        width, height = 3.4 * n + 0.6, 8.8
    with style.figure(width, height) as fig:
        grid = np.asarray(
            fig.subplots(n, 4, squeeze=False) if by_row else fig.subplots(4, n, squeeze=False)
        )
        shown = []
        for j, case in enumerate(cases):
            last = j == len(cases) - 1
            shown.append(_column(grid[j, :] if by_row else grid[:, j], case, by_row, last))
        fig.suptitle(textwrap.fill(title, max(int(width * 13), 40)))
        ncol = 3 if n == 2 else 2 if n == 1 else 6 if by_row else 4
        bottom = _legend(fig, ncol, height, shown)
        # the top 0.4 in is the title's: tight_layout does not make room for a suptitle
        fig.tight_layout(rect=(0.0, bottom, 1.0, 1.0 - (0.4 / height if by_row else 0.0)))
        return style.render(fig)


def _f_end(ep: Mapping[str, Any], f: np.ndarray, end: int | None) -> float:
    """F at the end of the interaction: the episode's ``f_end`` where it has one, else the
    sample at the end step ``end`` (NaN without an end)."""
    value = ep.get("f_end")
    if value is not None and np.isfinite(float(value)):
        return float(value)
    return float(f[end]) if end is not None else math.nan


def _column(axes: np.ndarray, case: Mapping[str, Any], by_row: bool, last: bool) -> Shown:
    """One case's four panels (``axes`` (4,): a column, or a row with ``by_row``); ``last``:
    the bottom row of panels, which names the time axis."""
    ep: Mapping[str, Any] = case["episode"]
    s: pd.DataFrame = case["samples"].sort_values("t_s")
    d: pd.DataFrame = case["decisions"]
    t = s["t_s"].to_numpy(dtype=float)
    blind = s["in_blind_zone"].fillna(False).to_numpy(dtype=bool)
    unseen = out_of_view(s["visibility"].to_numpy(dtype=float), blind)
    reach = (s["av_dist"].to_numpy(float) <= 0) | (s["hv_dist"].to_numpy(float) <= 0)
    end = int(np.argmax(reach)) if reach.any() else None
    t_end = float(t[end]) if end is not None else math.nan
    alg = str(ep.get("algorithm", ""))
    invalid = bool(ep.get("invalid_reason"))
    for ax in axes:
        if invalid:  # not a valid counterfactual: hatched across, its lines grey
            ax.set_facecolor("#f2f2f2")
            ax.add_patch(
                Rectangle((0, 0), 1, 1, transform=ax.transAxes, fill=False, hatch="//",
                          edgecolor="#c8c8c8", lw=0, zorder=0)
            )  # fmt: skip
        for mask, colour in ((blind, BLIND_ZONE_COLOR), (unseen, OUT_OF_VIEW_COLOR)):
            for a0, a1 in _intervals(t, mask):
                ax.axvspan(a0, a1, color=colour, alpha=0.35, lw=0)
        ax.axvline(0.0, color="black", lw=0.7, ls=":")
        if np.isfinite(t_end):
            ax.axvline(t_end, color="red", lw=0.7, ls="--")
    colour = INVALID_COLOR if invalid else style.color(alg)
    ax = axes[0]
    ax.plot(t, s["av_dist"], color=colour)
    ax.plot(t, s["hv_dist"], color="black", lw=1.4)
    ax.axhline(0.0, color="grey", lw=0.6)
    ax.set_ylabel("distance L to conflict (m)")
    if by_row:
        ax.set_title(_title(ep, alg, sep="; "), loc="left")
    else:
        ax.set_title(_title(ep, alg))
    ax = axes[1]
    ax.plot(t, s["av_speed"] * 3.6, color=colour)
    ax.plot(t, s["hv_speed"] * 3.6, color="black", lw=1.4)
    ax.set_ylabel("speed (km/h)")
    ax = axes[2]
    ax.plot(t, s["av_accel"], color=colour)
    if len(d) and "accel_cmd" in d.columns:
        dd = d.sort_values("t_s")
        ax.step(dd["t_s"], dd["accel_cmd"], where="post", color="black", lw=0.8)
    ax.set_ylabel("AV accel (m/s²)")
    ax = axes[3]
    f = s["visibility"].to_numpy(dtype=float)
    ax.plot(t, f, color=colour)
    f_end = _f_end(ep, f, end)
    if np.isfinite(t_end) and np.isfinite(f_end):
        ax.plot([t_end], [f_end], marker="o", ms=5, color="black", zorder=5)
        ax.annotate(
            f"F at end {f_end:.2f}", (t_end, f_end), xytext=(-4, 6 if f_end < 0.8 else -12),
            textcoords="offset points", ha="right", fontsize=7,
        )  # fmt: skip
    ax.set_ylim(-0.05, 1.05)
    ax.set_ylabel("visibility F (0-1)")
    for a in axes if by_row else axes[3:]:
        if last or not by_row:
            a.set_xlabel("t since switch-on (s)")
    return shown_of(case)


def trace_of(
    r: types.Rollout,
    i: int,
    crossing: geometry.Crossing,
    params: Params,
    title: str,
    algorithm: str,
    outcome: dict[str, Any] | None = None,
    *,
    from_switch_on: bool = True,
) -> InteractionTrace:
    """Episode ``i`` of a rollout as a plot trace (times from switch-on)."""
    valid = r.valid[i]
    k0 = max(int(r.k_switch[i]), 0) if from_switch_on else 0
    sel = np.flatnonzero(valid)
    sel = sel[sel >= k0]
    sub = crossing.take(np.array([i]))
    av_s = r.av_s[i : i + 1, sel]
    hv_s = r.hv_s[i : i + 1, sel]
    f, _, hidden = rollout.visibility_now(sub, av_s, hv_s, params)
    outcome = outcome or {}
    return InteractionTrace(
        title=title,
        algorithm=algorithm,
        tta_s=outcome.get("tta_s"),
        initial_speed_kmh=outcome.get("initial_speed_kmh"),
        t=(sel - k0) * r.dt,
        av_dist=sub.av_distance(av_s)[0],
        hv_dist=sub.hv_distance(hv_s)[0],
        av_speed=r.av_v[i, sel],
        hv_speed=r.hv_v[i, sel],
        av_cmd=r.av_cmd[i, sel],
        av_accel=r.av_a[i, sel],
        visibility=f[0],
        hidden=hidden[0],
    )


def interaction_figure(
    traces: Sequence[InteractionTrace], path: Path, *, title: str = RUNS_TITLE
) -> Path:
    """The drawing of Fig. 11 for ``traces`` (L, v, AV command and acceleration, F), one
    column per interaction or, beyond :data:`MAX_COLUMNS`, one row per interaction, under
    ``title`` (it names the runs: it is not the report's case study), written as a PNG to
    ``path`` (its directory created); returns ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(fig11(trace_cases(traces), title=title).png)
    return path


def trace_cases(traces: Sequence[InteractionTrace]) -> list[dict[str, Any]]:
    """The :func:`fig11` cases of ``traces`` (one column each; :func:`case_title` their
    titles)."""
    return [
        {
            "episode": {
                "episode_id": tr.title,
                "algorithm": tr.algorithm,
                "tta_s": tr.tta_s,
                "initial_speed_kmh": tr.initial_speed_kmh,
                "danger": tr.danger,
                "full_stop": tr.full_stop,
                "invalid_reason": tr.invalid_reason,
                "extrapolated_s": tr.extrapolated_s,
            },
            "samples": pd.DataFrame(
                {
                    "t_s": tr.t,
                    "av_dist": tr.av_dist,
                    "hv_dist": tr.hv_dist,
                    "av_speed": tr.av_speed,
                    "hv_speed": tr.hv_speed,
                    "av_accel": tr.av_accel,
                    "visibility": tr.visibility,
                    "in_blind_zone": tr.hidden.astype(bool),
                }
            ),
            "decisions": pd.DataFrame({"t_s": tr.t, "accel_cmd": tr.av_cmd}),
        }
        for tr in traces
    ]
