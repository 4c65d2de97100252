"""The replication in words (docs/model.md section 12): what the study reproduces of the
paper's Table 3, what it does not, what the population's fit says about it, and a sentence
per claim that does not hold.

Every sentence is written from the numbers the report computes (the cell-by-cell comparison
of :func:`scpipeline.report.replication.table3_comparison`, the claims of
:func:`~scpipeline.report.replication.check_claims` and the fit's fields the study's logs
carry): none is fixed prose about one set of results, so a refitted population or another
study reads true.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import pandas as pd

from scpipeline.common import table3
from scpipeline.contract import vocabulary
from scpipeline.report import replication

__all__ = ["CLAIM_CELLS", "Reading", "read"]

#: The Table 3 cells each claim rests on (the others rest on none: Fig. 10, the switches,
#: Fig. 11 and the questionnaires are not what the population is fitted to).
CLAIM_CELLS: Final[Mapping[str, tuple[tuple[str, str], ...]]] = {
    "C1": tuple(
        (a, c) for a in vocabulary.DISPLAY_ORDER for c in ("danger_low_lowmid", "danger_mid_high")
    ),
    "C2": (("nosc", "danger_low_lowmid"), ("rss", "danger_low_lowmid"), ("rss", "danger_mid_high")),
    "C3": tuple((a, "full_stop") for a in vocabulary.DISPLAY_ORDER),
}
#: How the sentences name a Table 3 cell.
CELL_NAMES: Final = {
    "total_low": "interactions in Low",
    "total_lowmid": "interactions in LowMid",
    "total_mid": "interactions in Mid",
    "total_high": "interactions in High",
    "danger_low_lowmid": "danger below 40 km/h",
    "danger_mid_high": "danger at 40-70 km/h",
    "full_stop": "full stops",
    "failed": "failed interactions",
}
#: A bootstrap p-value below this says the model does not produce the fit's target.
P_REJECT: Final = 0.05


@dataclass(frozen=True)
class Reading:
    """The replication in words: ``cells`` (what of Table 3 is reproduced and what is
    not), ``fit`` (what the population's fit says; "" when it was not fitted), ``claims``
    (how many hold) and ``failing``: one ``(claim id, sentence)`` per claim that does not
    hold."""

    cells: str
    fit: str
    claims: str
    failing: tuple[tuple[str, str], ...]


def _cell(row: pd.Series) -> str:
    """``RSS full stops 4 against 16.9 expected (residual -3.1)``."""
    label = vocabulary.ALGORITHM_LABELS.get(str(row["algorithm"]), str(row["algorithm"]))
    return (
        f"{label} {CELL_NAMES.get(str(row['cell']), str(row['cell']))} {int(row['study'])} "
        f"against {float(row['expected']):.1f} expected (residual {float(row['residual']):+.1f})"
    )


def _missed(comparison: pd.DataFrame) -> pd.DataFrame:
    """The cells whose expected count (the paper's rate times the study's base) lies outside
    the exact 95 % Poisson interval of the study's count, largest residual first."""
    cmp = comparison[comparison["study_n"] > 0]
    out = cmp[~cmp["expected_inside"].astype(bool)]
    out = out.assign(_r=out["residual"].abs())
    return out.sort_values(["_r", "algorithm", "cell"], ascending=[False, True, True])


def _term(row: pd.Series) -> float:
    """The cell's term of the Poisson deviance (``table3.poisson_deviance`` of one cell)."""
    key = (str(row["algorithm"]), str(row["cell"]))
    return table3.poisson_deviance({key: float(row["study"])}, {key: float(row["expected"])})


def _cells_sentence(comparison: pd.DataFrame, deviance: float) -> str:
    cmp = comparison[comparison["study_n"] > 0]
    missed = _missed(comparison)
    n, k = len(cmp), len(missed)
    head = (
        f"Of the paper's {len(comparison)} Table 3 cells, the study reproduces {n - k} (the "
        "count the paper's rate predicts lies inside the exact 95 % Poisson interval of the "
        "study's count)"
    )
    if n < len(comparison):
        head += f"; {len(comparison) - n} have no interaction to count"
    if not k:
        return head + f"; the deviance from the paper's rates is {deviance:.1f}."
    share = sum(_term(r) for _, r in missed.iterrows())
    return (
        f"{head} and misses {k}: " + "; ".join(_cell(r) for _, r in missed.iterrows())
        + f". These {k} cells carry {share:.1f} of the deviance {deviance:.1f} from the "
        f"paper's rates; the other {n - k} cells {deviance - share:.1f}."
    )  # fmt: skip


def _budget(command: str, key: str) -> int | None:
    """The ``KEY=N`` of the fit command's ``--budget`` (None if it does not give it)."""
    m = re.search(rf"--budget\s+\S*\b{re.escape(key)}=(\d+)", command)
    return int(m.group(1)) if m else None


def _fit_sentence(fit: Mapping[str, str], deviance: float) -> str:
    """What the population's fit says (``fit``: its ``fit_*`` fields as text)."""
    target = fit.get("fit_target", "")
    try:
        fit_dev, p = float(fit.get("fit_deviance", "nan")), float(fit.get("fit_p_value", "nan"))
    except ValueError:
        return (
            f"The population was fitted to the Table 3 of {target}; its fit's figures do not parse."
        )
    command = fit.get("fit_command", "")
    n_val, n_boot = _budget(command, "validation"), _budget(command, "bootstrap")
    held = f" on {n_val} held-out studies" if n_val else " on its held-out studies"
    if n_boot and math.isfinite(p):
        far = round(p * n_boot)
        share = f"{'none' if far == 0 else far} of {n_boot} studies simulated from it"
        share += f" {'is' if far <= 1 else 'are'} as far from their expected table as the target"
        share += f" (bootstrap p-value {p:g})"
    else:
        share = f"its bootstrap p-value is {p:g}"
    if math.isfinite(p) and p < P_REJECT:
        verdict = (
            "so the model, at its best fit, does not produce the target's table: the cells "
            "and claims that rest on what it misses fail whatever the draw"
        )
    else:
        verdict = (
            "so the target is a table the fitted model can produce: a miss here may be this "
            "study's draw"
        )
    return (
        f"The population was fitted to the Table 3 of '{target}': its deviance from it"
        f"{held} is {fit_dev:.1f}, and {share}, {verdict}. This study, one draw of the "
        f"fitted model, is {deviance:.1f} from the paper's rates."
    )


def _claim_sentence(
    r: replication.ClaimResult, comparison: pd.DataFrame, fitted: bool, model_misses: bool
) -> str:
    """One failing claim: what the study's figures miss of it, and whether that lies in
    Table 3 cells the model misses, in cells within the study's noise, or beyond Table 3."""
    what = r.why or "its figures do not meet it"
    cells = CLAIM_CELLS.get(r.id)
    if r.note and r.id == "C8":
        return f"{what}; {r.note}."
    if not cells:
        beyond = "the population was fitted to Table 3 only" if fitted else "nothing was fitted"
        return (
            f"{what}. It rests on no Table 3 cell ({beyond}): it tests what the model does "
            "beyond its fit."
        )
    keys = set(cells)
    mine = comparison[[(str(a), str(c)) in keys for a, c in
                       zip(comparison["algorithm"], comparison["cell"], strict=True)]]  # fmt: skip
    missed = _missed(mine)
    if missed.empty:
        return (
            f"{what}. Every Table 3 cell it rests on is within the study's 95 % interval of "
            "the paper's: the difference is within what one study of this size varies by."
        )
    why = " (the fitted model misses the paper's table, see above)" if model_misses else ""
    return (
        f"{what}. Table 3 cells it rests on that the study misses{why}: "
        + "; ".join(_cell(row) for _, row in missed.iterrows())
        + "."
    )


def read(
    results: Sequence[replication.ClaimResult],
    comparison: pd.DataFrame,
    deviance: float,
    fit: Mapping[str, str] | None,
) -> Reading:
    """The replication in words from its numbers: ``results`` (the claims), ``comparison``
    (:func:`replication.table3_comparison`), its ``deviance`` and the population's fit
    fields (None: not fitted)."""
    holds = sum(r.holds is True for r in results)
    fails = [r for r in results if r.holds is False]
    undecided = sum(r.holds is None for r in results)
    claims = (
        f"Of the paper's {len(results)} claims, {holds} {'holds' if holds == 1 else 'hold'}, "
        f"{len(fails)} {'does' if len(fails) == 1 else 'do'} not and {undecided} "
        f"{'is' if undecided == 1 else 'are'} undecided."
    )
    fit_text = "" if fit is None else _fit_sentence(fit, deviance)
    try:
        model_misses = fit is not None and float(fit.get("fit_p_value", "nan")) < P_REJECT
    except ValueError:
        model_misses = False
    failing = tuple(
        (r.id, _claim_sentence(r, comparison, fit is not None, model_misses)) for r in fails
    )
    return Reading(_cells_sentence(comparison, deviance), fit_text, claims, failing)
