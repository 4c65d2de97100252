"""A matplotlib drawing of what a `whatif --mcap` file shows in Foxglove (for the README).

Not a screenshot of Foxglove: the same runs, drawn with the same geometry as the file
(:mod:`scpipeline.viewer.scene`: boxes, conflict area, blind zones) and colours, as the
layout arranges them: the scene from above at three instants, the Plot panels (one series
per run) and the AV's decisions of every run.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Polygon

from scpipeline.core.params import Params
from scpipeline.viewer import layout, scene
from scpipeline.viewer.runs import EpisodeScene, Run, episode_scene
from scpipeline.viz import style

__all__ = ["draw_preview", "preview_episode"]

#: Distances (m) of the logged run to the conflict area at which the scene is drawn.
NEAR_M = (25.0, 10.0, 0.0)
_DECISION_COLORS = {"none": "#dddddd", "go": "#4daf4a", "yield": "#377eb8", "aeb": "#e41a1c"}


def _label(run: Run) -> str:
    name = style.label(run.algorithm)
    return f"logged ({name})" if run.hv_mode == "" else f"{name} {run.hv_mode}"


def _footprint(x: float, y: float, c: float, s: float, length: float, width: float) -> np.ndarray:
    """Corners of a box whose front-bumper centre is ``(x, y)``, heading ``(c, s)``."""
    uv = np.array([(0, width / 2), (-length, width / 2), (-length, -width / 2), (0, -width / 2)])
    return np.column_stack(scene.to_world(x, y, c, s, uv))


def _instants(ep: EpisodeScene) -> list[float]:
    """When the nearer of the logged AV and truck is :data:`NEAR_M` from the conflict
    area (s from spawn; the last logged sample if it never gets there)."""
    logged = ep.runs[0]
    near = np.minimum(logged.av_dist, logged.hv_dist)
    out = []
    for d in NEAR_M:
        at = np.flatnonzero(near <= d)
        out.append(float(logged.t[at[0]] if at.size else logged.t[-1]))
    return out


def _top_view(ax: Axes, ep: EpisodeScene, t: float) -> None:
    cr = ep.crossing
    dims = {
        "av": (float(cr.av_length[0]), float(cr.av_width[0])),
        "hv": (float(cr.hv_length[0]), float(cr.hv_width[0])),
    }
    area = scene.conflict_area(cr)
    ax.add_patch(Polygon(area, closed=True, color="#e0a030", alpha=0.35, lw=0))
    outline = scene.blind_zone_outline(ep.cab)
    shown = [area]
    for run in ep.runs:
        k = int(np.clip(np.searchsorted(run.t, t + 1e-9, side="right") - 1, 0, run.t.size - 1))
        color = scene.run_color(run.algorithm, run.hv_mode)
        hv, av = run.hv, run.av
        zone = np.column_stack(scene.to_world(hv.x[k], hv.y[k], hv.cos[k], hv.sin[k], outline))
        ax.add_patch(
            Polygon(zone, closed=True, fc=color, alpha=0.45 if run.hidden[k] else 0.12, lw=0)
        )
        ax.add_patch(Polygon(zone, closed=True, fill=False, ec=color, lw=0.8))
        box = _footprint(hv.x[k], hv.y[k], hv.cos[k], hv.sin[k], *dims["hv"])
        ax.add_patch(Polygon(box, closed=True, fc="#202020", alpha=0.35, ec=color, lw=1.0))
        shown.append(box)
        box = _footprint(av.x[k], av.y[k], av.cos[k], av.sin[k], *dims["av"])
        ax.add_patch(Polygon(box, closed=True, fc=color, alpha=0.9, ec="black", lw=0.5))
        shown += [box, zone]
    pts = np.concatenate(shown)
    mid = (pts.min(axis=0) + pts.max(axis=0)) / 2
    half = float(np.max(pts.max(axis=0) - pts.min(axis=0))) / 2 + 4.0
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_aspect("equal")
    t_on = ep.t_switch_on_s - ep.t_spawn_s
    ax.set_title(f"t = {t:.2f} s from spawn ({t - t_on:+.2f} s from switch-on)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _decisions(ax: Axes, runs: list[Run]) -> None:
    for i, run in enumerate(runs):
        # One bar per stretch of equal decisions, each lasting until the next stretch.
        starts = np.flatnonzero(np.r_[True, run.decision[1:] != run.decision[:-1]])
        ends = np.r_[run.t[starts[1:]], run.t[-1]]
        for a, t1 in zip(starts, ends, strict=True):
            color = _DECISION_COLORS.get(str(run.decision[a]), "#999999")
            ax.barh(i, t1 - run.t[a], left=run.t[a], height=0.7, color=color, lw=0)
    ax.set_yticks(range(len(runs)), [_label(r) for r in runs])
    ax.invert_yaxis()
    ax.set_xlabel("t from spawn (s)")
    ax.set_title("AV decision (grey: none, green: go, blue: yield, red: AEB)")


def draw_preview(ep: EpisodeScene, path: Path) -> Path:
    """Draw ``ep`` to the PNG ``path``: three top views, six plots, the decisions."""
    with style.figure(15, 13.5) as fig:
        grid = fig.add_gridspec(4, 3, height_ratios=[1.35, 1, 1, 0.8])
        for j, t in enumerate(_instants(ep)):
            _top_view(fig.add_subplot(grid[0, j]), ep, t)
        for i, (_, field, title) in enumerate(layout.QUANTITIES):
            ax = fig.add_subplot(grid[1 + i // 3, i % 3])
            for run in ep.runs:
                y = {
                    "av_speed_kmh": run.av_speed * 3.6,
                    "hv_speed_kmh": run.hv_speed * 3.6,
                    "av_dist_m": run.av_dist,
                    "hv_dist_m": run.hv_dist,
                    "av_cmd_mps2": run.av_cmd,
                    "visibility": run.visibility,
                }[field]
                color = scene.run_color(run.algorithm, run.hv_mode)
                ax.plot(run.t, y, color=color, lw=1.2, label=_label(run))
            ax.set_title(title)
            ax.set_xlabel("t from spawn (s)")
            if i == 0:
                ax.legend(ncols=2, loc="lower left")
        _decisions(fig.add_subplot(grid[3, :]), ep.runs)
        fig.suptitle(
            f"whatif --mcap {ep.episode_id}: what the Foxglove layout shows, drawn with "
            "matplotlib (not a Foxglove screenshot)"
        )
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(style.to_png(fig))
    return path


def preview_episode(store_dir: Path | str, episode_id: str, path: Path, params: Params) -> Path:
    """:func:`draw_preview` of one episode of the store."""
    return draw_preview(episode_scene(store_dir, episode_id, params), path)
