"""The parameter set of a store, read from it: the study's recorded set (the ``sources``
table) and the sets its stored replays were made with (the replay parts' entries).

The rules are :mod:`scpipeline.common.studyparams`'; this module reads what they need
through the store, so that ``replay``, ``whatif`` and the viewer use one set per store.
"""

from __future__ import annotations

from pathlib import Path

from scpipeline.common import paramfile, studyparams
from scpipeline.core.params import Params
from scpipeline.store import Snapshot, Store

__all__ = ["choose", "replay_extension", "replay_params", "stored_sets", "study"]


def _snapshot(store: Store | Snapshot) -> Snapshot:
    return store if isinstance(store, Snapshot) else store.snapshot()


def study(store: Store | Snapshot) -> studyparams.StudyParameters:
    """The study's parameters as the store's ``sources`` table records them."""
    snap = _snapshot(store)
    if "sources" not in snap.tables():
        return studyparams.study_parameters(None)
    src = snap.read("sources", ["source", "metadata"])
    return studyparams.study_parameters(src.iter_rows())


def choose(store: Store | Snapshot, path: Path | None = None) -> studyparams.Choice:
    """The parameter set a command uses on ``store``: its recorded set with the file
    ``path`` laid over it (:func:`scpipeline.common.studyparams.choose`)."""
    return studyparams.choose(study(store), path)


def stored_sets(store: Store | Snapshot) -> dict[str, str | None]:
    """``{params_hash: params_toml or None}`` of the store's replay parts."""
    return studyparams.replay_sets(_snapshot(store).parts())


def replay_params(
    store: Store | Snapshot, params_hash: str, known: tuple[Params, ...] = ()
) -> Params | None:
    """The parameter set of hash ``params_hash`` the stored replays were made with: from the
    replay part that records it, else the first of ``known`` with that hash (None: the
    store does not say, and none of ``known`` is it)."""
    toml = stored_sets(store).get(params_hash)
    if toml is not None:
        p = studyparams.from_toml(toml, f"the replays' parameter set {params_hash}")
        if paramfile.params_hash(p) == params_hash:
            return p
    return next((p for p in known if paramfile.params_hash(p) == params_hash), None)


def replay_extension(store: Store | Snapshot, params_hash: str) -> float | None:
    """How far past its log the logged truck continued in the replays of ``params_hash``
    (s, their part's ``extend_s``; None: the part does not record it, or the parts
    disagree)."""
    found = {
        float(e["extend_s"])
        for k, e in _snapshot(store).parts().items()
        if k.startswith("replay:")
        and e.get("params_hash") == params_hash
        and isinstance(e.get("extend_s"), int | float)
    }
    return found.pop() if len(found) == 1 else None
