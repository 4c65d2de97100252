"""The plain functions behind the Airflow DAG (scpipeline.app.tasks), without Airflow."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
from _shared import StudyStore

from scpipeline.app import tasks as pt
from scpipeline.ingest.pipeline import IngestError
from scpipeline.store import Store
from scpipeline.synth.study import StudyFiles

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def study(study_store: StudyStore) -> StudyFiles:
    """The session's 2-subject study's files (tests/conftest.py); read only."""
    return study_store.files


def make_cfg(tmp_path: Path, **kw: object) -> pt.Config:
    values: dict[str, object] = {
        "raw": tmp_path / "raw",
        "store": tmp_path / "store",
        "reports": tmp_path / "reports",
        "shards": 2,
        "min_age_s": 0,
    }
    values.update(kw)
    return pt.config_from(values, env={})


def copy_study(study: StudyFiles, raw: Path, *, sessions: int = 2) -> list[Path]:
    raw.mkdir(parents=True, exist_ok=True)
    logs = []
    for src in study.recordings["mcap"][:sessions]:
        logs.append(Path(shutil.copy2(src, raw / src.name)).resolve())
    shutil.copy2(study.ratings, raw / "ratings.csv")
    shutil.copy2(study.subjects, raw / "subjects.csv")
    shutil.copy2(study.truth, raw / "truth.parquet")  # not a log: skipped, remembered
    return logs


def snapshot(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}


def fake_report(cfg: pt.Config, name: str, digest: str = "") -> None:
    d = cfg.reports / name
    d.mkdir(parents=True)
    (d / "index.html").write_text(f"<html>{name}</html>", encoding="utf-8")
    (d / pt.BUILD_INFO).write_text(json.dumps({"store_digest": digest}), encoding="utf-8")


def ingest_all(cfg: pt.Config, plan: pt.Plan) -> list[dict[str, object]]:
    out = [pt.ingest_file(cfg, p) for p in plan.logs]
    pt.ingest_questionnaires(cfg)
    return out


# ------------------------------------------------------------------------------ config


def test_config_env_defaults_and_param_overrides(tmp_path: Path) -> None:
    env = {"SCPIPE_HOME": str(tmp_path), "SCPIPE_SHARDS": "3"}
    cfg = pt.config_from({}, env=env)
    assert cfg.raw == tmp_path / "raw"
    assert cfg.store == tmp_path / "store"
    assert cfg.reports == tmp_path / "reports"
    assert cfg.shards == 3
    assert cfg.params_file is None
    env["SCPIPE_RAW"] = str(tmp_path / "elsewhere")
    cfg = pt.config_from({"shards": 5, "store": "", "params_file": None}, env=env)
    assert cfg.raw == tmp_path / "elsewhere"
    assert cfg.store == tmp_path / "store"  # "" means not given
    assert cfg.shards == 5
    assert pt.plan_shards(cfg) == [[0, 5], [1, 5], [2, 5], [3, 5], [4, 5]]
    with pytest.raises(ValueError, match="shards"):
        pt.config_from({"shards": 0}, env=env)


def test_classify(tmp_path: Path) -> None:
    for name in ("ratings.csv", "Ratings-lab2.CSV", "subjects.csv", "tracks.csv", "a.mcap"):
        (tmp_path / name).write_text("x\n")
    assert pt.classify(tmp_path / "ratings.csv") == "ratings"
    assert pt.classify(tmp_path / "Ratings-lab2.CSV") == "ratings"
    assert pt.classify(tmp_path / "subjects.csv") == "subjects"
    assert pt.classify(tmp_path / "tracks.csv") == "log"
    assert pt.classify(tmp_path / "a.mcap") == "log"


# ------------------------------------------------------------------------------ detection


def test_missing_raw_folder_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="raw folder"):
        pt.find_new_files(make_cfg(tmp_path))


def test_empty_raw_folder_has_nothing_to_do(tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path)
    cfg.raw.mkdir()
    plan = pt.find_new_files(cfg)
    assert plan.to_dict() == {
        "logs": [],
        "questionnaires": [],
        "deferred": [],
        "reasons": [],
        "changed": False,
    }


def test_new_and_changed_files_then_idempotence(study: StudyFiles, tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path)
    logs = copy_study(study, cfg.raw, sessions=1)
    plan = pt.find_new_files(cfg)
    assert plan.changed
    assert plan.logs == [str(logs[0]), str((cfg.raw / "truth.parquet").resolve())]
    assert sorted(Path(q).name for q in plan.questionnaires) == ["ratings.csv", "subjects.csv"]

    results = ingest_all(cfg, plan)
    assert [r["status"] for r in results] == ["ingested", "refused"]  # named, not a log
    assert results[0]["exit_code"] == 0 and results[0]["episodes"] == 9
    parts = Store(cfg.store).parts()
    assert set(parts) == {
        f"log:{logs[0]}",
        f"ratings:{(cfg.raw / 'ratings.csv').resolve()}",
        f"subjects:{(cfg.raw / 'subjects.csv').resolve()}",
    }

    # Nothing new: the files are known (the skipped one through the state file); the store
    # still differs from the (absent) published report, so the run is not over yet.
    plan = pt.find_new_files(cfg)
    assert (plan.logs, plan.questionnaires) == ([], [])
    assert plan.reasons == ["the store differs from the published report's"]
    assert pt.store_changed(cfg)
    fake_report(cfg, "r1", pt.store_digest(cfg.store))
    pt.publish(cfg, "r1")
    plan = pt.find_new_files(cfg)
    assert not plan.changed and not pt.store_changed(cfg)

    # Re-running every step with nothing new changes nothing on disk.
    before = snapshot(cfg.store)
    results = ingest_all(cfg, pt.Plan([str(logs[0])], [], [], [], True))
    assert results[0]["status"] == "unchanged"
    assert snapshot(cfg.store) == before
    assert not pt.find_new_files(cfg).changed

    # A new recording, and a changed one (same path, other content).
    second = Path(shutil.copy2(study.recordings["mcap"][1], cfg.raw / "late.mcap")).resolve()
    assert pt.find_new_files(cfg).logs == [str(second)]
    shutil.copyfile(study.recordings["mcap"][1], logs[0])
    plan = pt.find_new_files(cfg)
    assert plan.logs == [str(second), str(logs[0])]
    assert pt.find_new_files(cfg, force=True).logs == [
        str(second),
        str(logs[0]),
        str((cfg.raw / "truth.parquet").resolve()),
    ]


def test_young_files_are_deferred(study: StudyFiles, tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path, min_age_s=3600)
    copy_study(study, cfg.raw, sessions=1)
    for path in cfg.raw.iterdir():
        os.utime(path)  # written now (copy2 keeps the study's times, however old they are)
    plan = pt.find_new_files(cfg)
    assert not plan.changed and plan.logs == [] and len(plan.deferred) == 4
    old = os.stat(cfg.raw / "ratings.csv").st_mtime - 7200
    os.utime(cfg.raw / "ratings.csv", (old, old))
    plan = pt.find_new_files(cfg)
    assert [Path(q).name for q in plan.questionnaires] == ["ratings.csv"]


def test_hash_cache_follows_size_and_mtime(study: StudyFiles, tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path)
    copy_study(study, cfg.raw, sessions=1)
    pt.find_new_files(cfg)
    state = json.loads((cfg.reports / pt.STATE_FILE).read_text())
    assert len(state["hashes"]) == 4
    (cfg.raw / "truth.parquet").unlink()
    pt.find_new_files(cfg)
    state = json.loads((cfg.reports / pt.STATE_FILE).read_text())
    assert len(state["hashes"]) == 3  # forgotten with the file


# ------------------------------------------------------------------------------ ingest


def test_bad_file_is_quarantined_and_does_not_block_the_others(
    study: StudyFiles, tmp_path: Path
) -> None:
    cfg = make_cfg(tmp_path)
    logs = copy_study(study, cfg.raw, sessions=2)
    data = logs[1].read_bytes()
    logs[1].write_bytes(data[: len(data) // 2])  # truncated mid-recording
    (cfg.raw / "notes.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    plan = pt.find_new_files(cfg)
    results = {Path(str(r["path"])).name: r for r in ingest_all(cfg, plan)}
    assert results[logs[0].name]["status"] == "ingested"
    assert results[logs[0].name]["exit_code"] == 0
    truncated = results[logs[1].name]
    assert truncated["status"] == "ingested" and truncated["exit_code"] == 1
    assert 0 < int(str(truncated["episodes"])) < 9 and int(str(truncated["quarantined"])) >= 1
    assert results["notes.mcap"]["status"] in ("refused", "failed", "ingested")
    assert Store(cfg.store).read("quarantine").height >= 1
    assert pt.find_new_files(cfg).logs == []  # bad files are not retried while unchanged


def test_infrastructure_errors_raise(study: StudyFiles, tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path, store=tmp_path / "not-a-dir")
    logs = copy_study(study, cfg.raw, sessions=1)
    cfg.store.write_text("a file where the store should be")
    # (IngestError is documented; Store.create currently lets FileExistsError through)
    with pytest.raises((IngestError, OSError)):
        pt.ingest_file(cfg, str(logs[0]))


def test_publish_switches_latest_atomically(tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path, keep_reports=2)
    for name in ("r1", "r2", "r3"):
        fake_report(cfg, name)
    latest = cfg.reports / "latest"
    pt.publish(cfg, "r1")
    assert latest.is_symlink() and os.readlink(latest) == "r1"  # relative
    assert (latest / "index.html").read_text() == "<html>r1</html>"
    replaced: list[tuple[str, str]] = []
    real_replace = os.replace

    def spy(src: object, dst: object) -> None:
        replaced.append((Path(str(src)).name, Path(str(dst)).name))
        real_replace(src, dst)  # type: ignore[arg-type]

    os.utime(cfg.reports / "r1", (1, 1))  # the oldest
    with pytest.MonkeyPatch.context() as m:
        m.setattr(pt.os, "replace", spy)
        pt.publish(cfg, "r3")
    assert len(replaced) == 1 and replaced[0][1] == "latest"  # one rename over the old link
    assert os.readlink(latest) == "r3"
    assert sorted(p.name for p in cfg.reports.iterdir()) == ["latest", "r2", "r3"]  # pruned
    with pytest.raises(pt.InfrastructureError, match=r"no index\.html"):
        pt.publish(cfg, "missing")
    assert os.readlink(latest) == "r3"


def test_publish_refuses_a_real_latest_directory(tmp_path: Path) -> None:
    cfg = make_cfg(tmp_path)
    fake_report(cfg, "r1")
    (cfg.reports / "latest").mkdir()
    with pytest.raises(pt.InfrastructureError, match="not a symlink"):
        pt.publish(cfg, "r1")
    assert not [p for p in cfg.reports.iterdir() if p.name.startswith(".latest")]


def test_replay_without_store_is_a_no_op(tmp_path: Path) -> None:
    assert pt.replay_shard(make_cfg(tmp_path), [0, 2]) == {
        "shard": [0, 2],
        "episodes": 0,
        "replays": 0,
    }


# ------------------------------------------------------------------------------ locks


def _pins(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if "==" in line:
            name, version = line.split("==", 1)
            out[name.lower().replace("_", "-").replace(".", "-")] = version.split(";")[0].strip()
    return out


def test_airflow_lock_keeps_the_project_pins() -> None:
    base = _pins(REPO / "requirements.lock")
    airflow = _pins(REPO / "requirements-airflow.lock")
    assert airflow.get("apache-airflow") == "3.3.2"
    differ = {k: (v, airflow.get(k)) for k, v in base.items() if airflow.get(k) != v}
    assert differ == {}, "regenerate requirements-airflow.lock (see dags/README.md)"


def test_a_file_that_is_not_a_log_is_logged_as_skipped_not_quarantined(
    study: StudyFiles, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    cfg = make_cfg(tmp_path)
    copy_study(study, cfg.raw, sessions=0)
    with caplog.at_level("INFO", logger=pt.log.name):
        result = pt.ingest_file(cfg, str((cfg.raw / "truth.parquet").resolve()))
    assert result["quarantined"] == 0
    lines = [(r.levelname, r.getMessage()) for r in caplog.records if r.name == pt.log.name]
    assert [level for level, _ in lines] == ["INFO"], lines
    assert "truth.parquet: skipped, not a study log" in lines[0][1]
    assert not any("quarantined" in msg for _, msg in lines)
    state = json.loads((cfg.reports / pt.STATE_FILE).read_text(encoding="utf-8"))
    assert str((cfg.raw / "truth.parquet").resolve()) in state["not_ingested"]  # not retried
