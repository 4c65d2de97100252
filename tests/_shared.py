"""The types of the shared fixtures of tests/conftest.py (for the tests' annotations)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from scpipeline.ingest.pipeline import IngestSummary
from scpipeline.replay import ReplaySummary
from scpipeline.synth.study import StudyFiles

#: The shared study's size and seed: ``simulate_study(n_subjects=STUDY_SUBJECTS,
#: seed=STUDY_SEED, formats=("mcap",))`` with the default parameters and one worker.
STUDY_SUBJECTS = 2
STUDY_SEED = 5


@dataclasses.dataclass(frozen=True)
class StudyStore:
    """The shared study of a test process, in ``root``: ``study/`` (the files of
    ``simulate_study``), ``ingested/`` (their store, no replays) and ``store/`` (a copy of
    it, replayed: 18 episodes x 3 algorithms x 2 HV modes). Read-only for the tests."""

    root: Path
    files: StudyFiles
    ingest_summary: IngestSummary
    replay_summary: ReplaySummary

    @property
    def study(self) -> Path:
        return self.root / "study"

    @property
    def ingested(self) -> Path:
        return self.root / "ingested"

    @property
    def replayed(self) -> Path:
        return self.root / "store"


@dataclasses.dataclass(frozen=True)
class StoreCopy:
    """``store_copy(src, name)``: a copy of the folder ``src`` as ``<tmp_path>/<name>``."""

    tmp_path: Path

    def __call__(self, src: Path, name: str = "store") -> Path:
        dst = self.tmp_path / name
        shutil.copytree(src, dst)
        return dst


def arrays(x: object, name: str = "") -> dict[str, np.ndarray]:
    """Every array of a per-episode value (nested dataclasses and tuples flattened), by
    path."""
    if isinstance(x, np.ndarray):
        return {name: x}
    if isinstance(x, tuple):
        return {k: v for i, y in enumerate(x) for k, v in arrays(y, f"{name}[{i}]").items()}
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {
            k: v
            for f in dataclasses.fields(x)
            for k, v in arrays(getattr(x, f.name), f"{name}.{f.name}").items()
        }
    return {}


def listing(root: Path) -> list[tuple[str, int, int]]:
    """Every file under ``root``: relative path, size (bytes), modification time (ns)."""
    out = []
    for p in root.rglob("*"):
        if p.is_file():
            st = p.stat()
            out.append((p.relative_to(root).as_posix(), st.st_size, st.st_mtime_ns))
    return sorted(out)


def modules_loaded_by(code: str, *args: str) -> set[str]:
    """The modules loaded once ``code`` (with ``args`` as ``sys.argv[1:]``) has run in a
    fresh interpreter (it must succeed)."""
    tail = "\nimport json as _json, sys as _sys\nprint(_json.dumps(sorted(_sys.modules)))\n"
    run = subprocess.run(
        [sys.executable, "-c", code + tail, *args], capture_output=True, text=True, check=False
    )
    assert run.returncode == 0, run.stderr
    return set(json.loads(run.stdout.strip().splitlines()[-1]))
