"""The Airflow DAG dags/scpipe_regenerate.py: it parses, and ``dag.test()`` runs it end to end.

Airflow is an optional extra (``pip install -r requirements-airflow.lock``; ``make test`` does
it unless SCPIPE_SKIP_AIRFLOW is set). Its environment must be set before the first
``import airflow``: a temporary AIRFLOW_HOME (SQLite metadata DB), no example DAGs, our DAG
folder. Airflow is imported by the first test that needs it, not when the module is
collected: importing it takes about 5 s, which every test process paid, and one runs these
tests.
"""

from __future__ import annotations

import atexit
import csv
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest
from _shared import StudyStore

REPO = Path(__file__).resolve().parents[1]
DAGS = REPO / "dags"
DAG_ID = "scpipe_regenerate"

_HOME = Path(tempfile.mkdtemp(prefix="scpipe-airflow-"))
atexit.register(shutil.rmtree, _HOME, ignore_errors=True)
os.environ["AIRFLOW_HOME"] = str(_HOME / "airflow")
os.environ["AIRFLOW__CORE__LOAD_EXAMPLES"] = "False"
os.environ["AIRFLOW__CORE__DAGS_FOLDER"] = str(DAGS)
os.environ["AIRFLOW__CORE__UNIT_TEST_MODE"] = "False"
# The DAG file reads these when it is parsed (the asset's path and the params' defaults).
os.environ["SCPIPE_HOME"] = str(_HOME / "scpipe")
os.environ["SCPIPE_SHARDS"] = "2"
os.environ["SCPIPE_MIN_AGE_S"] = "0"

if TYPE_CHECKING:
    from airflow.models import DagBag


def _dagbag() -> DagBag:
    """The DAG folder parsed (the test is skipped where Airflow is not installed)."""
    pytest.importorskip(
        "airflow",
        reason="apache-airflow is the optional extra 'airflow' (pip install -r "
        "requirements-airflow.lock; make test installs it unless SCPIPE_SKIP_AIRFLOW is set)",
    )
    from airflow.models import DagBag

    bag = DagBag(dag_folder=str(DAGS))
    assert bag.import_errors == {}
    return bag


@pytest.fixture(scope="module")
def first_parse() -> tuple[DagBag, bool]:
    """The DAG folder parsed before any test of this process made the metadata DB (every
    test here asks for it first, whatever their order), and whether the DB exists then."""
    bag = _dagbag()
    return bag, (_HOME / "airflow" / "airflow.db").exists()


def test_dag_folder_imports_without_errors(first_parse: tuple[DagBag, bool]) -> None:
    bag, db_after_parsing = first_parse
    assert sorted(bag.dags) == [DAG_ID]
    dag = bag.dags[DAG_ID]  # (bag.get_dag queries the metadata DB)
    assert set(dag.task_ids) == {
        "find_new_files",
        "anything_new",
        "recordings",
        "ingest_file",
        "ingest_questionnaires",
        "store_changed",
        "plan_shards",
        "replay_shard",
        "build_report",
        "publish",
    }
    assert dag.max_active_runs == 1
    # the store takes concurrent writers: the mapped ingests are not serialised
    assert dag.get_task("ingest_file").max_active_tis_per_dagrun is None
    assert all(t.retries == 2 for t in dag.tasks)
    assert type(dag.timetable).__name__ == "AssetOrTimeSchedule"
    assert set(dag.params.keys()) >= {"raw", "store", "reports", "shards", "force"}
    assert not db_after_parsing  # parsing needs no DB


def _snapshot(root: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_symlink():
            out[rel] = ("link", os.readlink(p))
        elif p.name.endswith(".lock"):  # opening a Store takes (and empties) its lock
            out[rel] = p.read_bytes()
        elif p.is_file():
            out[rel] = (p.stat().st_mtime_ns, p.read_bytes())
    return out


def _states(dr: Any) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for ti in dr.get_task_instances():
        out.setdefault(ti.task_id, set()).add(str(ti.state))
    return out


@pytest.mark.slow
def test_dag_runs_end_to_end_and_reruns_as_a_no_op(
    first_parse: tuple[DagBag, bool], study_store: StudyStore
) -> None:
    from scpipeline.store import Store

    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "airflow", "db", "migrate"],
        check=True,
        capture_output=True,
        env=os.environ.copy(),
    )
    t_migrate = time.perf_counter() - t0
    base = _HOME / "scpipe"
    shutil.copytree(study_store.study, base / "raw")  # simulate_study(n_subjects=2, seed=5)
    study = study_store.files
    conf = {"raw": str(base / "raw"), "store": str(base / "store"), "reports": str(base / "rep")}
    dag = _dagbag().dags[DAG_ID]

    t0 = time.perf_counter()
    dr = dag.test(run_conf=conf)
    t_first = time.perf_counter() - t0
    assert dr.state == "success", _states(dr)
    states = _states(dr)
    assert states["ingest_file"] == {"success"}  # 2 sessions + truth.parquet (skipped)
    assert states["replay_shard"] == {"success"}
    assert states["publish"] == {"success"}

    reports = base / "rep"
    latest = reports / "latest"
    assert latest.is_symlink()
    index = (latest / "index.html").read_text(encoding="utf-8")
    assert f"{study.n_episodes} rows" in index  # the Data section's episodes table
    with open(latest / "tables" / "subjects_summary.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["subject_id"] for r in rows] == ["S01", "S02"]
    counted = sum(int(v) for r in rows for k, v in r.items() if k in ("n_sc", "n_nosc", "n_rss"))
    assert counted == study.n_episodes == 18
    parts = Store(base / "store").parts()
    assert {k for k in parts if k.startswith("replay:")} == {"replay:0/2", "replay:1/2"}

    # Nothing new: the run short-circuits after find_new_files; nothing on disk changes.
    before = (_snapshot(base / "store"), _snapshot(reports))
    t0 = time.perf_counter()
    dr2 = dag.test(run_conf=conf)
    t_second = time.perf_counter() - t0
    assert dr2.state == "success"
    states = _states(dr2)
    assert states["find_new_files"] == {"success"}
    assert states["anything_new"] == {"success"}
    assert states["build_report"] == {"skipped"}, states
    assert states["publish"] == {"skipped"}, states
    assert (_snapshot(base / "store"), _snapshot(reports)) == before
    print(
        f"\nairflow db migrate {t_migrate:.1f} s, first dag.test {t_first:.1f} s, "
        f"second (nothing new) {t_second:.1f} s"
    )
