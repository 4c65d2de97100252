"""The paper's Fig. 11: one interaction per column (distances, speeds, AV command, F).

One drawing for the report's case study (:func:`fig11`, from stored samples) and for
``sim --plot`` and ``whatif --plot`` (:func:`interaction_figure`, from rollout arrays).
F is the visibility probability (docs/model.md section 3); the grey spans are the steps the
AV spends in the truck driver's blind zone (section 2).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from scpipeline.core import geometry, rollout
from scpipeline.core.params import Params
from scpipeline.viz import style

__all__ = ["InteractionTrace", "fig11", "interaction_figure", "trace_of"]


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


def fig11(cases: Sequence[Mapping[str, Any]]) -> bytes:
    """Case study: one column per case (dict with ``episode``: the episodes row as a dict,
    ``samples`` and ``decisions`` frames); rows: distances, speeds, AV command/accel, F."""
    n = max(len(cases), 1)
    with style.figure(3.4 * n + 0.6, 8.4) as fig:
        axes = np.asarray(fig.subplots(4, n, squeeze=False))
        for j, case in enumerate(cases):
            ep: Mapping[str, Any] = case["episode"]
            s: pd.DataFrame = case["samples"].sort_values("t_s")
            d: pd.DataFrame = case["decisions"]
            t = s["t_s"].to_numpy(dtype=float)
            blind = s["in_blind_zone"].fillna(False).to_numpy(dtype=bool)
            spans = _intervals(t, blind)
            reach = (s["av_dist"].to_numpy(float) <= 0) | (s["hv_dist"].to_numpy(float) <= 0)
            t_end = float(t[np.argmax(reach)]) if reach.any() else math.nan
            alg = str(ep.get("algorithm", ""))
            tta = ep.get("tta_s")
            tta_s = "n/a" if tta is None or not np.isfinite(tta) else f"{float(tta):.2f} s"
            v0 = ep.get("initial_speed_kmh")
            v0_s = "n/a" if v0 is None or not np.isfinite(v0) else f"{float(v0):.1f} km/h"
            for i in range(4):
                ax = axes[i, j]
                for a0, a1 in spans:
                    ax.axvspan(a0, a1, color="grey", alpha=0.25, lw=0)
                ax.axvline(0.0, color="black", lw=0.7, ls=":")
                if np.isfinite(t_end):
                    ax.axvline(t_end, color="red", lw=0.7, ls="--")
            ax = axes[0, j]
            ax.plot(t, s["av_dist"], color=style.color(alg), label="L_AV")
            ax.plot(t, s["hv_dist"], color="black", label="L_HV")
            ax.axhline(0.0, color="grey", lw=0.6)
            ax.set_ylabel("distance to conflict (m)")
            ax.set_title(
                f"{style.label(alg)}: {ep.get('episode_id', '')}\nv0 = {v0_s}, TTA = {tta_s}"
                + (", full stop" if bool(ep.get("full_stop")) else "")
                + (", danger" if bool(ep.get("danger")) else "")
            )
            ax.legend(loc="upper right")
            ax = axes[1, j]
            ax.plot(t, s["av_speed"] * 3.6, color=style.color(alg), label="AV")
            ax.plot(t, s["hv_speed"] * 3.6, color="black", label="HV")
            ax.set_ylabel("speed (km/h)")
            ax.legend(loc="upper right")
            ax = axes[2, j]
            ax.plot(t, s["av_accel"], color=style.color(alg), label="AV accel")
            if len(d) and "accel_cmd" in d.columns:
                dd = d.sort_values("t_s")
                ax.step(
                    dd["t_s"],
                    dd["accel_cmd"],
                    where="post",
                    color="black",
                    lw=0.8,
                    label="AV command",
                )
            ax.set_ylabel("AV accel (m/s²)")
            ax.legend(loc="lower left")
            ax = axes[3, j]
            ax.plot(t, s["visibility"], color=style.color(alg))
            ax.set_ylim(-0.05, 1.05)
            ax.set_ylabel("visibility F")
            ax.set_xlabel("t since switch-on (s)")
        fig.suptitle(
            "Fig. 11  Case study (grey: AV in the HV driver's blind zone; dotted: switch-on; "
            "dashed: end)"
        )
        fig.tight_layout()
        return style.to_png(fig)


def trace_of(
    r: rollout.Rollout,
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


def interaction_figure(traces: Sequence[InteractionTrace], path: Path) -> Path:
    """Fig. 11 of ``traces``, one column per interaction (L, v, AV command and acceleration,
    F), written as a PNG to ``path`` (its directory created); returns ``path``."""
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
