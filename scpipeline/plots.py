"""The paper's Fig. 11 for interactions given as plain arrays (`sim --plot`, `whatif --plot`).

The drawing itself is the report's (:func:`scpipeline.report.figures.fig11`): one figure,
one implementation; this module only turns rollout arrays into its input.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

__all__ = ["InteractionTrace", "interaction_figure", "save_png"]


@dataclass(frozen=True)
class InteractionTrace:
    """One interaction's time series (all (T,)); ``t`` in s from switch-on.

    ``title`` names the run (e.g. "replay, HV log"); ``algorithm`` picks the colour.
    """

    title: str
    algorithm: str
    t: np.ndarray
    av_dist: np.ndarray
    hv_dist: np.ndarray
    av_speed: np.ndarray
    hv_speed: np.ndarray
    av_cmd: np.ndarray
    av_accel: np.ndarray
    visibility: np.ndarray
    hidden: np.ndarray
    tta_s: float | None = None
    initial_speed_kmh: float | None = None


def save_png(fig: plt.Figure, path: Path) -> None:
    """Save a pyplot figure deterministically (no software/date metadata in the PNG)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100, metadata={"Software": None})
    plt.close(fig)


def interaction_figure(traces: Sequence[InteractionTrace], path: Path) -> Path:
    """Fig. 11: one column per interaction (L, v, AV command and acceleration, F)."""
    from scpipeline.report.figures import fig11

    cases = [
        {
            "episode": {
                "episode_id": tr.title,
                "algorithm": tr.algorithm,
                "tta_s": tr.tta_s,
                "initial_speed_kmh": tr.initial_speed_kmh,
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
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(fig11(cases))
    return path
