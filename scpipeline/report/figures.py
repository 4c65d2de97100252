"""Figures of the report (Figs. 10-14, the counterfactual and real-data panels), each as PNG
and SVG (:class:`scpipeline.viz.style.Drawing`).

Matplotlib with the Agg canvas only (no pyplot state), fixed rcParams and a fixed DPI; the
PNG metadata carries no software tag or timestamp, so the same data gives the same bytes.
Strip-plot jitter comes from a fixed-seed generator.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pandas as pd
from matplotlib import ticker
from matplotlib.axes import Axes

from scpipeline.common import outcome_frames
from scpipeline.contract import vocabulary
from scpipeline.report import tables3
from scpipeline.report.stats import mixed, proportions
from scpipeline.viz import style


def _p_text(p: float) -> str:
    if not np.isfinite(p):
        return "p = n/a"
    return "p < 0.001" if p < 0.001 else f"p = {p:.3f}"


def _stars(p: float) -> str:
    if not np.isfinite(p):
        return ""
    return "***" if p < 0.001 else "**" if p < 0.01 else "*" if p < 0.05 else ""


def _box_strip(ax: Axes, groups: Sequence[tuple[str, np.ndarray]], seed: int = 0) -> None:
    """Box plots (no fliers) with jittered points, one position per (algorithm, values)."""
    rng = np.random.default_rng(seed)
    for i, (alg, vals) in enumerate(groups):
        v = vals[np.isfinite(vals)]
        if v.size:
            bp = ax.boxplot(
                [v],
                positions=[i],
                widths=0.55,
                showfliers=False,
                patch_artist=True,
                medianprops={"color": "black"},
            )
            for patch in bp["boxes"]:
                patch.set_facecolor(style.color(alg))
                patch.set_alpha(0.35)
            x = i + rng.uniform(-0.18, 0.18, v.size)
            ax.scatter(x, v, s=9, color=style.color(alg), alpha=0.8, linewidths=0, zorder=3)
            ax.scatter([i], [v.mean()], marker="D", s=18, color="black", zorder=4)
    ax.set_xticks(range(len(groups)))
    ax.set_xlim(-0.6, len(groups) - 0.4)


# --------------------------------------------------------------------------------------------
# Fig. 10
# --------------------------------------------------------------------------------------------


def fig10(lag: pd.DataFrame) -> style.Drawing:
    """L (m), v (m/s) and TTA (s) of the lagging vehicle at the end (docs/model.md section 9),
    by leader, per algorithm.

    ``lag`` is :func:`scpipeline.report.tables3.lagging_frame`. Full stops (TTA = -1) are
    left out of the TTA boxes and counted under each box (``FS``), beside the median TTA;
    the TTA axis is logarithmic above 1 s (:func:`_tta_axis`), so that nothing is clipped.
    """
    algs = (
        outcome_frames.algorithm_levels(lag["algorithm"])
        if len(lag)
        else list(vocabulary.DISPLAY_ORDER)
    )
    with style.figure(10.0, 5.8) as fig:
        axes = fig.subplots(2, 3)
        for r, (key, case, lagger) in enumerate(tables3.LAGGING_CASES):
            sub = lag[lag["leader"] == key]
            for c, (col, ylab) in enumerate(
                (("L", "L (m)"), ("v", "v (m/s)"), ("tta", "TTA (s, log above 1 s)"))
            ):
                ax = axes[r, c]
                groups = [
                    (a, sub.loc[sub["algorithm"] == a, col].to_numpy(dtype=float)) for a in algs
                ]
                _box_strip(ax, groups, seed=10 * r + c)
                ticks = []
                for a in algs:
                    s = sub[sub["algorithm"] == a]
                    t = f"{style.label(a)}\nn={len(s)}"
                    if col == "tta":
                        t += f", FS={int(s['full_stop'].sum())}\n{_median_text(s['tta'])}"
                    ticks.append(t)
                ax.set_xticklabels(ticks)
                ax.set_ylabel(ylab)
                ax.set_title(f"{case}: {lagger} lagging, {col if col != 'tta' else 'TTA'}")
                if col == "tta":
                    _tta_axis(ax, sub[col].to_numpy(dtype=float))
        fig.suptitle(
            "Fig. 10  Lagging vehicle at the end of the interaction (diamond = mean, line = median)"
        )
        fig.tight_layout()
        return style.render(fig)


#: TTA below this many seconds is drawn on a linear scale, above it on a log scale: the
#: boxes of a few seconds stay readable beside a truck that crawled for minutes.
TTA_LINEAR_BELOW_S = 1.0


def _tta_axis(ax: Axes, tta: np.ndarray) -> None:
    """Fig. 10's TTA axis for the panel's TTAs ``tta`` (s, NaN for full stops): symmetric
    log (linear below :data:`TTA_LINEAR_BELOW_S`) from 0 to above the largest, with the
    0.83 s danger threshold."""
    ax.set_yscale("symlog", linthresh=TTA_LINEAR_BELOW_S, linscale=0.6)
    finite = tta[np.isfinite(tta)]
    top = max(float(finite.max()) * 1.6, 2.0) if finite.size else 2.0
    ax.set_ylim(0.0, top)
    ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _pos: f"{v:g}"))
    ax.axhline(0.83, color="red", lw=0.8, ls="--")


def _median_text(values: pd.Series) -> str:
    """``med X s``, the median of the finite TTAs in ``values`` (full stops are NaN), or
    ``no TTA``."""
    v = values.to_numpy(dtype=float)
    v = v[np.isfinite(v)]
    return f"med {float(np.median(v)):.2g} s" if v.size else "no TTA"


# --------------------------------------------------------------------------------------------
# Figs. 12 and 13
# --------------------------------------------------------------------------------------------


def _bars(
    ax: Axes,
    groups: Sequence[str],
    algs: Sequence[str],
    get: Any,
    sig: Mapping[str, Sequence[tuple[str, str, float]]],
) -> None:
    width = 0.8 / max(len(algs), 1)
    top = 10.0
    for gi, g in enumerate(groups):
        xs: dict[str, float] = {}
        for ai, a in enumerate(algs):
            m, lo, hi = get(g, a)
            x = gi - 0.4 + width * (ai + 0.5)
            xs[a] = x
            if np.isfinite(m):
                err = None
                if np.isfinite(lo) and np.isfinite(hi):
                    err = [[max(m - lo, 0.0)], [max(hi - m, 0.0)]]
                ax.bar(
                    x,
                    m,
                    width * 0.95,
                    color=style.color(a),
                    yerr=err,
                    capsize=2,
                    error_kw={"lw": 0.8},
                    label=style.label(a) if gi == 0 else None,
                )
        level = top + 0.3
        for a, b, p in sig.get(g, ()):
            if a in xs and b in xs:
                ax.plot(
                    [xs[a], xs[a], xs[b], xs[b]],
                    [level, level + 0.2, level + 0.2, level],
                    color="black",
                    lw=0.7,
                )
                ax.text(
                    (xs[a] + xs[b]) / 2,
                    level + 0.2,
                    _stars(p),
                    ha="center",
                    va="bottom",
                    fontsize=7,
                )
                level += 0.8
    ax.set_xticks(range(len(groups)))
    ax.set_xticklabels(list(groups))
    ax.set_ylim(0, 13.2)
    ax.set_yticks(range(0, 11, 2))


def _item_panels(
    items: Sequence[str], draw: Callable[[Axes, str], None], title: str
) -> style.Drawing:
    """One panel per questionnaire item (2 x 4), each drawn by ``draw(ax, item)``; the
    first panel's legend names the algorithms."""
    with style.figure(12.0, 6.4) as fig:
        axes = np.asarray(fig.subplots(2, 4, squeeze=False)).ravel()
        for ax, it in zip(axes, items, strict=False):
            draw(ax, it)
        for ax in axes[len(items) :]:
            ax.set_visible(False)
        if items:
            axes[0].legend(loc="upper left", ncol=3, frameon=False)
        fig.suptitle(title)
        fig.tight_layout()
        return style.render(fig)


def _significant(rows: pd.DataFrame, by: str) -> dict[str, list[tuple[str, str, float]]]:
    """The pairs ``(a, b, p_holm)`` with Holm-adjusted p < 0.05, by the value of ``by``."""
    sig: dict[str, list[tuple[str, str, float]]] = {}
    for r in rows.itertuples(index=False):
        if np.isfinite(r.p_holm) and r.p_holm < 0.05:
            sig.setdefault(str(getattr(r, by)), []).append((str(r.a), str(r.b), r.p_holm))
    return sig


def _estimates(
    frame: pd.DataFrame, keys: list[str], value: str
) -> Callable[[str, str], tuple[float, float, float]]:
    """``get(group, algorithm)``: the ``value`` column and its 95 % CI of ``frame``, indexed
    by ``keys`` (group column, algorithm column); NaN where the pair is absent."""
    idx = frame.set_index(keys)

    def get(g: str, a: str) -> tuple[float, float, float]:
        if (g, a) not in idx.index:
            return (math.nan, math.nan, math.nan)
        r = idx.loc[(g, a)]
        return (float(r[value]), float(r["ci_low"]), float(r["ci_high"]))

    return get


def fig12(
    by_bin: Mapping[str, mixed.BinAnalysis],
    omnibus: Mapping[str, tuple[float, float]],
    bin_ranges: Mapping[str, str] | None = None,
) -> style.Drawing:
    """Per item: mean score (95 % CI) per algorithm within each speed bin; brackets mark
    pairs with Holm-adjusted simple-effect p < 0.05; the title gives the LMM omnibus test
    (``omnibus``: item -> (p, p_BH)); ``bin_ranges``: each bin's km/h range, shown under
    its name."""
    ranges = bin_ranges or {}

    def draw(ax: Axes, it: str) -> None:
        desc = by_bin[it].descriptives
        algs = outcome_frames.algorithm_levels(desc["algorithm"])
        bins = [b for b in vocabulary.SPEED_BINS if b in set(desc["speed_bin"])]
        bins += sorted(set(desc["speed_bin"]) - set(bins))
        get = _estimates(desc, ["speed_bin", "algorithm"], "mean")
        _bars(ax, bins, algs, get, _significant(by_bin[it].simple_effects, "speed_bin"))
        ax.set_xticklabels(
            [f"{b}\n{ranges[b].replace(' km/h', '')}" if b in ranges else b for b in bins]
        )
        ax.set_ylabel(f"{it} (0-10)")
        p, pbh = omnibus.get(it, (math.nan, math.nan))
        ax.set_title(f"{it}: LMM {_p_text(p)}, BH {_p_text(pbh)[2:]}")

    return _item_panels(
        list(by_bin),
        draw,
        "Fig. 12  Mean score (0-10, 95 % CI) per speed bin (initial speed, km/h); "
        "* ** ***: Holm-adjusted simple effects p < .05 / .01 / .001",
    )


def fig13(groups: Mapping[str, mixed.GroupModel]) -> style.Drawing:
    """Per item: LMM estimated marginal means (95 % CI) per algorithm in Group A and B;
    brackets: Holm-adjusted within-group pairs p < 0.05; title: algorithm x group test."""

    def draw(ax: Axes, it: str) -> None:
        gm = groups[it]
        emm = gm.emm.assign(group=gm.emm["group"].astype(str))
        algs = outcome_frames.algorithm_levels(emm["algorithm"])
        glev = sorted(set(emm["group"]))
        get = _estimates(emm, ["group", "algorithm"], "emm")
        _bars(ax, glev, algs, get, _significant(gm.simple_effects, "group"))
        ax.set_xticklabels([f"Group {g}" for g in glev])
        ax.set_ylabel(f"{it}, EMM (0-10)")
        ax.set_title(f"{it}: alg x group {_p_text(gm.interaction_p)}")

    return _item_panels(
        list(groups),
        draw,
        "Fig. 13  Group A (sensitive) vs B (normal): EMM (95 % CI); brackets: "
        "within-group Holm p < .05; the group judgement is the interaction test",
    )


# --------------------------------------------------------------------------------------------
# Fig. 14
# --------------------------------------------------------------------------------------------


def fig14(ratios: pd.DataFrame, tests: pd.DataFrame) -> style.Drawing:
    """EEG GR (%) per algorithm, one panel per channel x band (episode values, box + strip);
    titles give the between-algorithm Friedman test (BH)."""
    ok = ratios[ratios["valid"]]
    algs = (
        outcome_frames.algorithm_levels(ok["algorithm"])
        if len(ok)
        else list(vocabulary.DISPLAY_ORDER)
    )
    bands = [b for b in vocabulary.EEG_BANDS if b in set(ok["band"])] + sorted(
        set(ok["band"]) - set(vocabulary.EEG_BANDS)
    )
    chans = [c for c in vocabulary.EEG_CHANNELS if c in set(ok["channel"])] + sorted(
        set(ok["channel"]) - set(vocabulary.EEG_CHANNELS)
    )
    with style.figure(3.2 * max(len(bands), 1) + 0.4, 3.0 * max(len(chans), 1) + 0.5) as fig:
        axes = np.asarray(fig.subplots(max(len(chans), 1), max(len(bands), 1), squeeze=False))
        for i, ch in enumerate(chans):
            for j, band in enumerate(bands):
                ax = axes[i, j]
                sel = ok[(ok["channel"] == ch) & (ok["band"] == band)]
                groups = [
                    (a, sel.loc[sel["algorithm"] == a, "gr"].to_numpy(dtype=float)) for a in algs
                ]
                _box_strip(ax, groups, seed=100 + 10 * i + j)
                ax.set_xticklabels([style.label(a) for a in algs])
                ax.axhline(0.0, color="grey", lw=0.7)
                t = tests[(tests["channel"] == ch) & (tests["band"] == band)]
                fp = float(t["friedman_p_bh"].iloc[0]) if len(t) else math.nan
                ax.set_title(f"{ch} {band}: Friedman BH {_p_text(fp)[2:]}")
                ax.set_ylabel("GR (%)")
        fig.suptitle("Fig. 14  EEG GR = (P_base - P_int) / P_base x 100 % (diamond = mean)")
        fig.tight_layout()
        return style.render(fig)


# --------------------------------------------------------------------------------------------
# Counterfactuals
# --------------------------------------------------------------------------------------------


def fig_counterfactual(summary: pd.DataFrame) -> style.Drawing:
    """Danger / full-stop / collision rates (Wilson 95 % intervals over ``n``): logged vs
    replayed per algorithm x HV mode; each panel's scale fits its rates."""
    modes = summary.loc[summary["source"] == "replay", "hv_mode"].astype(str)
    sources = [("logged", ""), *sorted({("replay", str(m)) for m in modes})]
    algs = outcome_frames.algorithm_levels(summary["algorithm"]) if len(summary) else []
    hatches = ["", "//", "..", "xx"]
    with style.figure(11.0, 4.0) as fig:
        axes = fig.subplots(1, 3)
        for ax, (col, title) in zip(
            axes,
            (
                ("danger_rate", "danger rate"),
                ("full_stop_rate", "full-stop rate"),
                ("collision_rate", "collision rate"),
            ),
            strict=True,
        ):
            width = 0.8 / max(len(sources), 1)
            top = 0.0
            for ai, a in enumerate(algs):
                for si, (src, mode) in enumerate(sources):
                    r = summary[
                        (summary["source"] == src)
                        & (summary["hv_mode"].astype(str) == mode)
                        & (summary["algorithm"] == a)
                    ]
                    if r.empty:
                        continue
                    x = ai - 0.4 + width * (si + 0.5)
                    name = "logged" if src == "logged" else f"replay, HV {mode}"
                    rate, n = float(r[col].iloc[0]), int(r["n"].iloc[0])
                    lo, hi = proportions.wilson_interval(round(rate * n), n)
                    top = max(top, hi if np.isfinite(hi) else rate)
                    ax.bar(
                        x,
                        rate,
                        width * 0.95,
                        color=style.color(a),
                        hatch=hatches[si % len(hatches)],
                        edgecolor="black",
                        lw=0.4,
                        yerr=[[max(rate - lo, 0.0)], [max(hi - rate, 0.0)]],
                        capsize=2,
                        error_kw={"lw": 0.7},
                        label=name if ai == 0 else None,
                    )
            ax.set_xticks(range(len(algs)))
            ax.set_xticklabels([style.label(a) for a in algs])
            ax.set_title(title)
            ax.set_ylabel(f"{title} (share of interactions)")
            ax.set_ylim(0, min(1.0, max(top * 1.15, 0.02)))
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=len(sources), frameon=False)
        fig.suptitle(
            "Counterfactuals: logged vs replayed outcome rates (effective interactions, "
            "Wilson 95 % CI)"
        )
        fig.tight_layout(rect=(0.0, 0.08, 1.0, 1.0))
        return style.render(fig)


def fig_fidelity(values: np.ndarray) -> style.Drawing:
    """Histogram of ``fidelity_m`` of the self-replays (log-spaced bins)."""
    v = values[np.isfinite(values)]
    pos = v[v > 0]
    n_zero = int((v == 0).sum())
    with style.figure(5.0, 3.0) as fig:
        ax = fig.subplots()
        if pos.size:
            # log bins over the values themselves (no floor: deviations of 1e-13 m are real)
            lo = math.floor(math.log10(pos.min()) * 4) / 4
            hi = math.ceil(math.log10(pos.max()) * 4) / 4
            hi = max(hi, lo + 0.25)
            edges = np.logspace(lo, hi, round((hi - lo) * 8) + 1)
            ax.hist(pos, bins=[float(b) for b in edges], color="#555555")
            ax.set_xscale("log")
            ax.xaxis.set_minor_formatter(ticker.NullFormatter())  # labels of decades only
        zeros = f"; {n_zero} exactly 0 m (not drawn)" if n_zero else ""
        ax.set_xlabel("largest deviation from the log, m (log scale)")
        ax.set_ylabel("self-replays")
        ax.set_title(f"Self-replay fidelity: {v.size} replays{zeros}")
        fig.tight_layout()
        return style.render(fig)


def fig_realdata(table: pd.DataFrame) -> style.Drawing:
    """PET per real-data pair: the human's and each algorithm's (both HV modes), AV = the
    yielder. ``table`` is :func:`scpipeline.report.tables3.realdata_table`."""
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
        return style.render(fig)
