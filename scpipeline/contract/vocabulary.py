"""Names and codes shared by the core, ingest, replay, report and the command line.

Each is defined here and nowhere else (docs/architecture.md, "The contract").
"""

from __future__ import annotations

from typing import Final

import numpy as np

#: The paper's three AV decision algorithms, in the order loops, replays and logs use.
ALGORITHMS: Final = ("sc", "nosc", "rss")
#: The order tables and figures of the report list them in.
DISPLAY_ORDER: Final = ("sc", "rss", "nosc")
#: How the report writes their names.
ALGORITHM_LABELS: Final = {"sc": "SC", "rss": "RSS", "nosc": "noSC"}
#: The AV "decider" that follows a given (logged) trajectory instead of deciding.
LOG_DECIDER: Final = "log"
#: Everything that can drive the AV in a rollout.
DECIDERS: Final = (*ALGORITHMS, LOG_DECIDER)

#: Sources of the truck in a rollout: its logged trajectory (open loop), the reactive
#: truck-driver model (docs/model.md section 8), or constant speed.
HV_MODES: Final = ("log", "reactive", "constant")
#: The truck sources a replay of a logged episode uses: its log, or the reactive driver
#: with mid-range traits, its subject's identified traits (``scpipe identify``) or a
#: synthetic study's true traits (docs/model.md section 8.2).
REPLAY_HV_MODES: Final = ("log", "reactive", "identified", "true")

#: Decision codes of the per-step ``decision`` record.
DEC_NONE: Final = -1
DEC_GO: Final = 0
DEC_YIELD: Final = 1
DEC_AEB: Final = 2
#: The name of each decision a decider takes (the log schema's ``/av/decision`` values).
DECISION_NAMES: Final = {DEC_GO: "go", DEC_YIELD: "yield", DEC_AEB: "aeb"}
#: Per-step decision labels, indexed by ``code - DEC_NONE`` ("none": not switched on).
DECISION_LABELS: Final = ("none", "go", "yield", "aeb")


def decision_labels(codes: np.ndarray) -> np.ndarray:
    """The label (object array) of each per-step decision code."""
    return np.asarray(DECISION_LABELS, dtype=object)[np.asarray(codes).astype(np.int64) - DEC_NONE]


#: Speed bins of the initial speed (edges: ``metrics.speed_bin_edges_kmh``).
SPEED_BINS: Final = ("Low", "LowMid", "Mid", "High")
#: The bins' names in column names (``total_low`` ...).
SPEED_BIN_KEYS: Final = {"Low": "low", "LowMid": "lowmid", "Mid": "mid", "High": "high"}
#: The study's speed-limit blocks, km/h (Lowspd, Midspd, Highspd).
SPEED_LIMITS_KMH: Final = (20.0, 45.0, 70.0)

#: Outcome classes of an interaction (``OUTCOME_CLASS_RULE``).
OUTCOME_CLASSES: Final = ("danger", "full_stop", "safe")
OUTCOME_CLASS_RULE: Final = (
    "Outcome class of an interaction: 'danger' if danger (AEB engaged or 0 <= TTA < 0.83 s), "
    "else 'full_stop' if the full-stop flag is set (the lagging vehicle stopped, TTA = -1; "
    "under metrics.full_stop_rule 'courtesy' never after AEB), else 'safe'; 'unknown' when "
    "neither the danger nor the full-stop flag is valid."
)

#: At or below this speed a vehicle counts as stopped: it has no arrival time, the RSS AV
#: holds its stop, AEB's command is 0, m/s.
STOPPED_SPEED_MPS: Final = 1e-9

#: EEG bands in Hz, half-open ``[lo, hi)`` (the paper, Sec. 4.4 "HV driver EEG").
EEG_BANDS: Final = {"theta": (4.0, 8.0), "alpha": (8.0, 13.0), "beta": (13.0, 30.0)}
#: The EEG channels of the study.
EEG_CHANNELS: Final = ("Fz", "Cz")
