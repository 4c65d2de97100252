"""The questionnaire after each interaction (the paper's Appendix B) and the subjects'
self-assessment: items, keying, CSV columns and the Group A/B rule.

Ingest reads the two CSV files by these definitions, the synthetic study writes them, and
the report analyses them; none defines them again.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Final

import numpy as np

if TYPE_CHECKING:
    import pandas as pd

#: The 8 items, scored 0-10, in the questionnaire's order (q1 ... q8).
ITEMS: Final = (
    "safe",
    "comfortable",
    "worried",
    "satisfied",
    "relaxed",
    "confused",
    "calm",
    "happy",
)
#: Negatively keyed items: a higher score is a worse experience (reverse-coded as 10 - x).
NEGATIVE_ITEMS: Final = ("worried", "confused")
#: The items the paper's EEG agreement compares with (comfort, satisfaction, relaxation,
#: happiness: items 2, 4, 5 and 8).
VALENCE_ITEMS: Final = ("comfortable", "satisfied", "relaxed", "happy")
#: Column names ``q1`` ... ``q8`` accepted for the items.
ITEM_ALIASES: Final = {f"q{i}": item for i, item in enumerate(ITEMS, start=1)}

#: The subjects' self-assessment scores (0-10) that decide the group.
SELF_ASSESSMENT_COLUMNS: Final = (
    "driving_ability",
    "aggressive_style",
    "anger_proneness",
    "careless_driving",
)

#: Columns of ``ratings.csv``.
RATINGS_COLUMNS: Final = ("subject_id", "episode_id", *ITEMS)
#: Required and optional columns of ``subjects.csv``, and the order it is written in.
SUBJECTS_REQUIRED: Final = ("subject_id", *SELF_ASSESSMENT_COLUMNS)
SUBJECTS_OPTIONAL: Final = ("age", "sex", "years_licensed", "group")
SUBJECTS_ORDER: Final = (
    "subject_id",
    "age",
    "sex",
    "years_licensed",
    *SELF_ASSESSMENT_COLUMNS,
    "group",
)


@dataclass(frozen=True)
class GroupThresholds:
    """Self-assessment cut-offs (scores 0-10) that put a subject in Group A ("sensitive").

    A if ``driving_ability <= t_ability`` or ``aggressive_style >= t_aggr`` or
    ``anger_proneness >= t_anger`` or ``careless_driving >= t_careless``.
    """

    t_ability: int = 4
    t_aggr: int = 6
    t_anger: int = 6
    t_careless: int = 6

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= 10:
                raise ValueError(f"{f.name} must be an integer 0-10, got {value!r}")


DEFAULT_THRESHOLDS: Final = GroupThresholds()


def derive_group(df: pd.DataFrame, thresholds: GroupThresholds = DEFAULT_THRESHOLDS) -> pd.Series:
    """Group ``"A"`` (sensitive) or ``"B"`` per row of a self-assessment table.

    A row is A if any of the four conditions of :class:`GroupThresholds` holds; a missing
    score meets no condition. Raises ``KeyError`` naming any missing score column.
    """
    import pandas as pd  # here, not at import: every store user reads this module's columns

    t = thresholds
    missing = [c for c in SELF_ASSESSMENT_COLUMNS if c not in df.columns]
    if missing:
        raise KeyError(f"self-assessment columns missing: {', '.join(missing)}")

    def num(column: str) -> pd.Series:
        return pd.to_numeric(df[column], errors="coerce").astype(float)

    is_a = (
        (num("driving_ability") <= t.t_ability).fillna(False)
        | (num("aggressive_style") >= t.t_aggr).fillna(False)
        | (num("anger_proneness") >= t.t_anger).fillna(False)
        | (num("careless_driving") >= t.t_careless).fillna(False)
    )
    return pd.Series(
        np.where(is_a.to_numpy(dtype=bool), "A", "B"), index=df.index, name="group", dtype="str"
    )
