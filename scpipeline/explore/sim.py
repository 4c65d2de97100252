"""One scenario of the paper's protocol (what `scpipe sim` runs)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from scpipeline.core import metrics, rollout, scenario
from scpipeline.core.params import Params
from scpipeline.core.rollout import Rollout
from scpipeline.viz.interaction import InteractionTrace

__all__ = ["ScenarioResult", "run_scenario", "trace_of"]


@dataclass(frozen=True)
class ScenarioResult:
    algorithm: str
    outcome: dict[str, Any]
    trace: InteractionTrace


def trace_of(
    r: Rollout,
    i: int,
    crossing: Any,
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


def run_scenario(
    algorithms: list[str],
    speed_kmh: float,
    limit_kmh: float,
    hv_mode: str,
    seed: int,
    params: Params,
) -> list[ScenarioResult]:
    """Run the same scenario (same seed, so the same truck driver) once per algorithm."""
    results: list[ScenarioResult] = []
    for alg in algorithms:
        crossing, start = scenario.paper_start(speed_kmh, limit_kmh, params, n=1)
        r = rollout.rollout(
            crossing,
            start,
            algorithm=alg,
            hv_mode=hv_mode,
            params=params,
            seeds=np.array([seed]),
        )
        out = metrics.compute(r, crossing, params, start.speed_limit_kmh)
        row = out.row(0)
        title = f"simulated, truck {hv_mode}, seed {seed}"
        results.append(ScenarioResult(alg, row, trace_of(r, 0, crossing, params, title, alg, row)))
    return results
