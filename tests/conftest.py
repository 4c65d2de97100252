"""Fixtures shared by the test modules.

Each test process (a pytest-xdist worker, or the one process without ``-n``) builds the
shared data once, under its own ``tmp_path_factory`` folder:

- ``study_store``: a small study (2 subjects, seed 5, MCAP, default parameters) simulated,
  ingested with its questionnaires, and replayed under every algorithm and HV mode
  (tests/_shared.py: ``StudyStore``);
- ``fake_store``: the report tests' realistic fake store (tests/_fake_store.py, seed 0).

They are read-only for the tests: a test that writes into a store takes a copy
(``store_copy``). A test that changed a shared folder anyway fails at its teardown, so no
test can depend on what another test, run before it, left behind.

Hypothesis runs derandomised (the same examples on every run, so a run is reproducible and
never fails by chance), without deadlines, example database or the timing health check
(they depend on the machine's load and on earlier runs): its "ci" profile.
``--hypothesis-profile=default`` draws new examples on each run. ``-n N`` without
``--dist`` distributes the tests by work stealing.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from _fake_store import make_fake_store
from _shared import STUDY_SEED, STUDY_SUBJECTS, StoreCopy, StudyStore, listing
from hypothesis import settings

from scpipeline.ingest.pipeline import ingest
from scpipeline.replay import replay
from scpipeline.synth import study

# Hypothesis' own "ci" profile: derandomize=True, deadline=None, database=None,
# suppress_health_check=[HealthCheck.too_slow].
settings.load_profile("ci")

#: The shared folders built so far in this process (fixture name -> folder), and their
#: listings when built.
_SHARED: dict[str, Path] = {}
_LISTINGS: dict[str, list[tuple[str, int, int]]] = {}


def _share(name: str, root: Path) -> None:
    _SHARED[name] = root
    _LISTINGS[name] = listing(root)


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config: pytest.Config) -> None:
    """``-n N`` without ``--dist``: work stealing, so that a worker out of tests takes half
    of another's queue and a run does not end with one worker on the long end-to-end tests
    while the other waits (xdist's default, ``load``, keeps what it sent to a worker)."""
    if config.getoption("numprocesses", None) and config.getoption("dist", "no") == "no":
        config.option.dist = "worksteal"


@pytest.fixture(scope="session")
def study_store(tmp_path_factory: pytest.TempPathFactory) -> StudyStore:
    """The shared study (about 10 s on an idle machine): 18 episodes, 108 replays."""
    root = tmp_path_factory.mktemp("shared-study")
    files = study.simulate_study(
        root / "study", n_subjects=STUDY_SUBJECTS, seed=STUDY_SEED, formats=("mcap",)
    )
    summary = ingest(
        files.recordings["mcap"], root / "ingested", ratings=files.ratings, subjects=files.subjects
    )
    assert summary.exit_code == 0, summary.problems
    shutil.copytree(root / "ingested", root / "store")
    shared = StudyStore(root, files, summary, replay(root / "store"))
    _share("study_store", root)
    return shared


@pytest.fixture(scope="session")
def fake_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report tests' fake store (24 subjects, seed 0, replays, EEG and a quarantine)."""
    root = make_fake_store(tmp_path_factory.mktemp("shared-fake") / "fake")
    _share("fake_store", root)
    return root


@pytest.fixture(autouse=True)
def _shared_folders_stay_as_they_were(request: pytest.FixtureRequest) -> Iterator[None]:
    """After a test that used a shared folder: the folder is as it was built."""
    yield
    for name, root in _SHARED.items():
        if name in request.fixturenames and listing(root) != _LISTINGS[name]:
            _LISTINGS[name] = listing(root)  # one failure per change, not one per test after
            pytest.fail(
                f"{request.node.nodeid} changed the shared {name} at {root}: "
                "a test that writes takes a copy (store_copy)",
                pytrace=False,
            )


@pytest.fixture
def store_copy(tmp_path: Path) -> StoreCopy:
    """Copies of shared folders in the test's own ``tmp_path`` (for a test that writes)."""
    return StoreCopy(tmp_path)


# The report tests' shared full report (its helpers live in tests/_fake_store.py).
import _fake_store  # noqa: E402


@pytest.fixture(scope="session")
def fake_report(
    fake_store: Path, tmp_path_factory: pytest.TempPathFactory
) -> _fake_store.FakeReport:
    """The full report of ``fake_store`` (every section; stand-in MCAP files of its Fig. 11
    cases, ``_fake_store.case_file``) and its build's progress calls: read-only, as the
    stores are (a test that rebuilds it builds into a folder of its own)."""
    out = tmp_path_factory.mktemp("shared-report") / "report"
    shared = _fake_store.build_fake_report(fake_store, out)
    _share("fake_report", shared.result.out_dir)
    return shared
