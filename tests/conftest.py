"""Fixtures shared by the test modules.

The shared data is built once per run, by the first test process (a pytest-xdist worker,
or the one process without ``-n``) that asks for it, under the run's base folder; the
other workers wait for it and use that folder (``_built_once``):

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
``--dist`` distributes the tests by work stealing, and the modules that hold a test marked
``slow`` run first (``pytest_collection_modifyitems``).
"""

from __future__ import annotations

import fcntl
import os
import pickle
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TypeVar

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


T = TypeVar("T")


def _built_once(factory: pytest.TempPathFactory, name: str, build: Callable[[Path], T]) -> T:
    """``build(folder)``, run once per test run: the worker that asks first builds into
    ``<run's base folder>/<name>`` holding ``<name>.lock`` and leaves the value beside it
    (pickled); a worker asking later (or meanwhile: it waits for the lock) takes that value.
    Without xdist the process's own temporary folder is used. A failed build leaves
    nothing, so the next worker to ask builds (and fails) on its own."""
    if os.environ.get("PYTEST_XDIST_WORKER") is None:
        return build(factory.mktemp(name))
    base = factory.getbasetemp().parent  # the run's, shared by its workers
    root, value = base / name, base / f"{name}.pickle"
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if value.exists():
            result: T = pickle.loads(value.read_bytes())
            return result
        try:
            root.mkdir()
            result = build(root)
        except BaseException:
            shutil.rmtree(root, ignore_errors=True)
            raise
        value.write_bytes(pickle.dumps(result))
        return result


@pytest.hookimpl(tryfirst=True)
def pytest_cmdline_main(config: pytest.Config) -> None:
    """``-n N`` without ``--dist``: work stealing, so that a worker out of tests takes half
    of another's queue and a run does not end with one worker on the long end-to-end tests
    while the other waits (xdist's default, ``load``, keeps what it sent to a worker)."""
    if config.getoption("numprocesses", None) and config.getoption("dist", "no") == "no":
        config.option.dist = "worksteal"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The modules that hold a test marked ``slow`` first, each module's tests together and
    in their order. Work stealing splits the list in two, runs each half from its front and
    gives an idle worker the back of the other's queue: with the long tests at the front
    and stolen tests taken from the back, what is left to share at the end is short tests.
    In file order, a run could end with one worker on a module of long tests while the
    other had nothing left (41 s in one run; docs/performance.md, "The test suite")."""
    slow = {item.path for item in items if item.get_closest_marker("slow") is not None}
    items.sort(key=lambda item: item.path not in slow)  # stable


def _build_study_store(root: Path) -> StudyStore:
    files = study.simulate_study(
        root / "study", n_subjects=STUDY_SUBJECTS, seed=STUDY_SEED, formats=("mcap",)
    )
    summary = ingest(
        files.recordings["mcap"], root / "ingested", ratings=files.ratings, subjects=files.subjects
    )
    assert summary.exit_code == 0, summary.problems
    shutil.copytree(root / "ingested", root / "store")
    return StudyStore(root, files, summary, replay(root / "store"))


@pytest.fixture(scope="session")
def study_store(tmp_path_factory: pytest.TempPathFactory) -> StudyStore:
    """The shared study (about 10 s on an idle machine): 18 episodes, 108 replays."""
    shared = _built_once(tmp_path_factory, "shared-study", _build_study_store)
    _share("study_store", shared.root)
    return shared


@pytest.fixture(scope="session")
def fake_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The report tests' fake store (24 subjects, seed 0, replays, EEG and a quarantine)."""
    root = _built_once(tmp_path_factory, "shared-fake", lambda d: make_fake_store(d / "fake"))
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
    shared = _built_once(
        tmp_path_factory,
        "shared-report",
        lambda d: _fake_store.build_fake_report(fake_store, d / "report"),
    )
    _share("fake_report", shared.result.out_dir)
    return shared
