"""The paper's Fig. 11 (one interaction: distances, speeds, AV command, F with blind-zone
intervals shaded), drawn from plain arrays so that `sim`, `whatif` and the report share it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

__all__ = ["InteractionTrace", "interaction_figure", "save_png"]


@dataclass(frozen=True)
class InteractionTrace:
    """One interaction's time series (all (T,)); ``t`` in s from switch-on."""

    title: str
    t: np.ndarray
    av_dist: np.ndarray
    hv_dist: np.ndarray
    av_speed: np.ndarray
    hv_speed: np.ndarray
    av_cmd: np.ndarray
    av_accel: np.ndarray
    visibility: np.ndarray
    hidden: np.ndarray


def save_png(fig: plt.Figure, path: Path) -> None:
    """Save deterministically (no software/date metadata in the PNG)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)


def _shade(ax: plt.Axes, t: np.ndarray, mask: np.ndarray) -> None:
    if not mask.any():
        return
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(int), [0]])))
    for a, b in zip(edges[::2], edges[1::2], strict=True):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", lw=0)


def interaction_figure(traces: Sequence[InteractionTrace], path: Path) -> Path:
    """Fig. 11: one column per interaction, four rows (L, v, command, F)."""
    plt.rcParams.update({"font.size": 8, "svg.hashsalt": "scpipeline"})
    n = max(len(traces), 1)
    fig, axes = plt.subplots(4, n, figsize=(4.2 * n, 7.5), squeeze=False, sharex="col")
    for j, tr in enumerate(traces):
        col = axes[:, j]
        col[0].plot(tr.t, tr.av_dist, label="L_AV", color="tab:blue")
        col[0].plot(tr.t, tr.hv_dist, label="L_HV", color="tab:red")
        col[0].axhline(0, color="k", lw=0.5)
        col[0].set_ylabel("distance to conflict area (m)")
        col[0].set_title(tr.title)
        col[0].legend(loc="upper right")
        col[1].plot(tr.t, tr.av_speed * 3.6, label="AV", color="tab:blue")
        col[1].plot(tr.t, tr.hv_speed * 3.6, label="HV", color="tab:red")
        col[1].set_ylabel("speed (km/h)")
        col[1].legend(loc="upper right")
        col[2].plot(tr.t, tr.av_cmd, label="command", color="tab:green")
        col[2].plot(tr.t, tr.av_accel, label="actual", color="tab:blue", lw=0.8)
        col[2].set_ylabel("AV acceleration (m/s²)")
        col[2].legend(loc="upper right")
        _shade(col[3], tr.t, tr.hidden)
        col[3].plot(tr.t, tr.visibility, color="tab:purple")
        col[3].set_ylim(-0.05, 1.05)
        col[3].set_ylabel("visibility F (blind zone shaded)")
        col[3].set_xlabel("time since switch-on (s)")
    fig.tight_layout()
    save_png(fig, path)
    return path
