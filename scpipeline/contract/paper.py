"""What the paper reports, as data: its Table 3 and the claims a replication checks.

Li, Liu, Pan, Chen, *Safe, efficient and socially-compatible decision of automated vehicles:
a case study of unsignalized intersection driving*, Sec. 4. The study had 24 subjects x
3 speed-limit blocks x 3 algorithms = 216 interactions, 207 of them effective (the others
failed: the truck exceeded the limit by more than 15 km/h). docs/model.md section 12
describes how a study is compared with these numbers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

#: Interactions per algorithm in the paper's design (24 subjects x 3 blocks).
INTERACTIONS_PER_ALGORITHM: Final = 72
#: Subjects, blocks and algorithms of the paper's design.
SUBJECTS: Final = 24


@dataclass(frozen=True)
class Table3Row:
    """One algorithm's row of Table 3: effective cases per speed bin, danger cases in
    Low+LowMid and in Mid+High, full stops, and the failed interactions (not in the table:
    72 minus the effective cases)."""

    total_low: int
    total_lowmid: int
    total_mid: int
    total_high: int
    danger_low_lowmid: int
    danger_mid_high: int
    full_stop: int
    failed: int

    @property
    def effective(self) -> int:
        return self.total_low + self.total_lowmid + self.total_mid + self.total_high


#: Table 3 of the paper, per algorithm.
TABLE3: Final = {
    "nosc": Table3Row(22, 15, 26, 8, 6, 9, 0, 1),
    "rss": Table3Row(20, 12, 27, 9, 0, 11, 16, 4),
    "sc": Table3Row(17, 15, 25, 11, 0, 6, 3, 4),
}

#: The columns of the paper's Table 3, in its order: the effective interactions per speed
#: bin, the danger cases in Low+LowMid and in Mid+High, the full stops.
TABLE3_COLUMNS: Final = (
    "total_low",
    "total_lowmid",
    "total_mid",
    "total_high",
    "danger_low_lowmid",
    "danger_mid_high",
    "full_stop",
)
#: The cells of a Table 3 that a fit or a comparison uses, in order: the paper's columns and
#: the failed interactions (which the paper gives as 72 minus the effective ones).
TABLE3_CELLS: Final = (*TABLE3_COLUMNS, "failed")


@dataclass(frozen=True)
class Claim:
    """One finding of the paper that a study can reproduce or not."""

    id: str
    text: str
    source: str


#: The paper's claims a replication checks (docs/model.md section 12).
CLAIMS: Final = (
    Claim("C1", "SC has the fewest danger cases, and none below 40 km/h.", "Sec. 4.1, Table 3"),
    Claim(
        "C2",
        "noSC has danger cases at low speed (6); RSS has none below 40 km/h and 11 at 40-70 km/h.",
        "Sec. 4.1, Table 3",
    ),
    Claim("C3", "RSS has the most full stops (16), SC few (3), noSC none.", "Table 3"),
    Claim(
        "C4",
        "AV first: the truck's ending speed is lowest with RSS and its mean TTA above 10 s; "
        "with SC the truck's mean TTA is the lowest and its lower bound the highest.",
        "Fig. 10a",
    ),
    Claim(
        "C5",
        "Truck first: the RSS AV is the most conservative (lowest ending speed).",
        "Fig. 10b",
    ),
    Claim("C6", "RSS switches most often between go and not go.", "Sec. 4.1"),
    Claim(
        "C7",
        "In the case study, the SC AV keeps the visibility F high at the end (0.85) where "
        "noSC's and RSS's drop to 0.",
        "Fig. 11",
    ),
    Claim(
        "C8",
        "Questionnaires: SC scores better than noSC on all items but comfort and calm; at "
        "High speed better than both on all items.",
        "Fig. 12",
    ),
)


@dataclass(frozen=True)
class Fig11Case:
    """One case of the paper's Fig. 11: the algorithm's interaction the paper shows, by its
    outcome class (``danger`` or ``safe``) and its TTA at the end (s), among the Mid and
    High speed interactions; and F at the end where the paper gives it."""

    outcome: str
    tta_s: float
    f_end: float | None = None


#: The cases of the paper's Fig. 11 (Sec. 4.2, "Interaction case studies"): noSC's danger
#: case ends with TTA 0.79 s and RSS's with 0.02 s, both with F dropped to 0; SC's safe case
#: ends with TTA 0.95 s and F 0.85.
FIG11_CASES: Final = {
    "nosc": Fig11Case("danger", 0.79, 0.0),
    "rss": Fig11Case("danger", 0.02, 0.0),
    "sc": Fig11Case("safe", 0.95, 0.85),
}
