"""Decision codes of the per-step ``decision`` record (shared by the rollout and metrics)."""

from __future__ import annotations

DEC_NONE, DEC_GO, DEC_YIELD, DEC_AEB = -1, 0, 1, 2
DECISION_NAMES = {DEC_GO: "go", DEC_YIELD: "yield", DEC_AEB: "aeb"}
