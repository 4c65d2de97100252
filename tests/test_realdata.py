"""Real-data extension: inD Bendplatz CommonRoad scenarios and INTERACTION CSV.

The files are read from the external test data folder (tests/_external.py; licence: inD
terms, no redistribution: never copied into the repository); tests skip with a reason when
absent.
"""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import _external
import numpy as np
import pytest
from _shared import StudyStore

from scpipeline.core.params import Params
from scpipeline.ingest.commonroad import derive_pairs, read_commonroad
from scpipeline.ingest.pipeline import ingest
from scpipeline.ingest.tracks_csv import read_tracks_csv
from scpipeline.replay import inputs, replay, run
from scpipeline.replay.whatif import episode_whatif
from scpipeline.store import Store

EXTERNAL = _external.EXTERNAL
BENDPLATZ = EXTERNAL / "commonroad-ind-bendplatz"
CSV = EXTERNAL / "interaction-testscenario" / "vehicle_tracks_000.csv"

needs_bendplatz = pytest.mark.skipif(
    not BENDPLATZ.is_dir(), reason=f"inD Bendplatz scenarios not present at {BENDPLATZ}"
)
needs_csv = pytest.mark.skipif(not CSV.is_file(), reason=f"INTERACTION fixture not at {CSV}")

S = "C-DEU_AachenBendplatz-1_"
#: (leader, follower) pairs per scenario, verified against the files (PROVENANCE.md names
#: them; 10054/10055 is not a pair: 10055 enters the recording after the bus has cleared).
EXPECTED = {
    f"{S}141600_T-1679": {("10104", "10103"), ("10106", "10103"), ("10109", "10103")},
    f"{S}141520_T-1599": {("10099", "10096")},
    f"{S}142240_T-2319": {("10165", "10166"), ("10164", "10166")},
    f"{S}1480_T-159": {("10013", "10012")},
    f"{S}14800_T-879": {("10056", "10055")},
    f"{S}14320_T-399": {("10028", "10027")},
}


@pytest.fixture(scope="module")
def real_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("real") / "store"
    summary = ingest([BENDPLATZ], root)
    assert summary.problems == []
    replay(root)
    return root


@needs_bendplatz
def test_bendplatz_pairs_and_human_pet() -> None:
    for f in sorted(BENDPLATZ.glob("*.xml")):
        sid, tracks, problems = read_commonroad(f)
        assert problems == [] and sid in EXPECTED
        eps, pair_problems, _ = derive_pairs(sid, tracks, str(f), Params())
        assert pair_problems == []
        found = {(e.leader, e.follower) for e in eps}
        assert found == EXPECTED[sid], (sid, found)
        for e in eps:
            pet = e.rows.episode["pet_s"]
            assert pet is not None and math.isfinite(pet) and 0.3 < pet < 10.0, (sid, pet)
            assert e.rows.episode["leader"] == "hv"  # the stored AV role is the yielder
            assert e.rows.episode["algorithm"] == "human"
            assert e.rows.episode["subject_id"] == ""


@needs_bendplatz
def test_ingest_stores_paths_crossings_and_licence(real_store: Path) -> None:
    store = Store(real_store)
    eps = store.read("episodes")
    assert eps.height == sum(len(v) for v in EXPECTED.values())
    ids = set(eps["episode_id"].to_list())
    for sid, pairs in EXPECTED.items():
        for lead, foll in pairs:
            assert f"{sid}/{lead}-{foll}" in ids
    assert set(store.read("crossings")["episode_id"].to_list()) == ids
    paths = store.read("paths")
    assert set(paths["role"].unique().to_list()) == {"av", "hv"}
    logs = [e for k, e in store.parts().items() if k.startswith("log:")]
    assert len(logs) == 6
    for entry in logs:
        assert "non-commercial" in entry["licence"]
    assert (eps["speed_limit_kmh"] == 50.0).all()


@needs_bendplatz
def test_replay_both_modes_and_roles(real_store: Path) -> None:
    reps = Store(real_store).read("replays")
    n = Store(real_store).read("episodes").height
    assert reps.height == n * 3 * 2 * 2  # algorithms x HV modes x roles
    assert set(reps["av_replaces"].unique().to_list()) == {"yielder", "leader"}
    assert set(reps["hv_mode"].unique().to_list()) == {"log", "reactive"}
    assert reps["fidelity_m"].is_nan().all()  # no logged algorithm for humans
    valid = reps.filter(reps["invalid_reason"] == "")
    assert valid.height > 0.9 * reps.height
    assert np.isfinite(valid["av_switch_on_dist_m"].to_numpy()).all()


@needs_bendplatz
def test_each_algorithm_on_its_own_replays_the_real_crossings_as_all_in_one_rollout(
    real_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # real_store's small batches ran every algorithm in one rollout (run.replay_each)
    monkeypatch.setattr(run, "EACH_MAX_EPISODES", 0)
    alone = tmp_path / "store"
    ingest([BENDPLATZ], alone)
    replay(alone)
    key = ["episode_id", "algorithm", "hv_mode", "av_replaces"]
    a = Store(alone).read("replays").drop("log_txn").sort(key)
    b = Store(real_store).read("replays").drop("log_txn").sort(key)
    assert a.height == b.height > 0
    assert a.equals(b, null_equal=True)


@needs_bendplatz
def test_whatif_answers_for_a_pair(real_store: Path) -> None:
    ans = episode_whatif(real_store, f"{S}141520_T-1599/10099-10096")
    assert ans["logged"]["algorithm"] == "human"
    modes = {(r["algorithm"], r["hv_mode"]) for r in ans["replays"]}
    assert {("sc", "log"), ("sc", "reactive"), ("rss", "log"), ("nosc", "reactive")} <= modes


@needs_csv
def test_interaction_csv_fixture() -> None:
    sid, tracks, problems = read_tracks_csv(CSV)
    assert problems == [] and len(tracks) == 2
    t2 = next(t for t in tracks if t.vehicle_id == "2")
    # direction from positions (the file's vx is +10 while the car moves towards -x)
    assert abs(abs(float(np.median(t2.heading))) - math.pi) < 1e-3
    eps, _, _ = derive_pairs(sid, tracks, str(CSV), Params())
    # the two cars pass each other in opposite lanes 3 m apart: no crossing pair
    assert eps == []


def test_tracks_csv_crossing_pair(tmp_path: Path) -> None:
    lines = ["track_id,frame_id,timestamp_ms,agent_type,x,y,vx,vy,psi_rad,length,width"]
    for k in range(120):
        t = k * 100
        lines.append(f"1,{k},{t},car,{-40 + 0.8 * k},0,8,0,0,4.5,1.8")  # +x, passes first
        lines.append(f"2,{k},{t},car,0,{-60 + 0.6 * k},0,6,1.5708,4.5,1.8")  # +y, later
    p = tmp_path / "tracks.csv"
    p.write_text("\n".join(lines) + "\n")
    sid, tracks, _ = read_tracks_csv(p)
    eps, _, _ = derive_pairs(sid, tracks, str(p), Params())
    assert [(e.leader, e.follower) for e in eps] == [("1", "2")]
    assert math.isfinite(eps[0].rows.episode["pet_s"])


def test_malformed_xml_is_a_problem(tmp_path: Path) -> None:
    bad = tmp_path / "bad.xml"
    bad.write_text('<?xml version="1.0"?>\n<commonRoad timeStepSize="0.2"><dynamicObstacle id="1">')
    summary = ingest([bad], tmp_path / "store")
    (f,) = summary.files
    assert f.status == "ingested" or f.problems
    assert any(p.startswith(f"{bad}: file: malformed XML") for p in f.problems)
    _, tracks, problems = read_commonroad(bad)
    assert tracks == [] and problems and problems[0].location == "file"


def test_bad_obstacle_is_named(tmp_path: Path) -> None:
    bad = tmp_path / "obst.xml"
    bad.write_text(
        '<commonRoad timeStepSize="0.2"><dynamicObstacle id="7"><type>car</type>'
        "<shape><rectangle><length>4</length><width>x</width></rectangle></shape>"
        "</dynamicObstacle></commonRoad>"
    )
    _, tracks, problems = read_commonroad(bad)
    assert tracks == [] and problems[0].location == "dynamicObstacle 7"


@pytest.mark.slow
@needs_bendplatz
def test_grouped_replay_of_study_and_real_episodes_is_one_load(
    study_store: StudyStore, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Groups across the boundary of the study's and the real-data episodes (two inputs
    # each), read a piece at a time and streamed: the rows of one whole-shard load.
    session = study_store.files.recordings["mcap"][0]  # one subject's 9 episodes
    ingest([session, BENDPLATZ], tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    # One algorithm (against every truck mode): the grouping does not depend on it.
    replay(tmp_path / "a", algorithms=("sc",))
    # Groups of 6 of the 9 + 9 episodes: one of the study's, one across the boundary, one
    # of the real data's (each group is a replay of its own: few groups keep the test short).
    groups = inputs.episode_groups(Store(tmp_path / "b"), (0, 1), 6)
    real = set(Store(tmp_path / "b").read("crossings")["episode_id"].to_list())
    flat = [e for g in groups for e in g]
    assert [e in real for e in flat] == sorted(e in real for e in flat)  # study first
    kinds = [{e in real for e in g} for g in groups]
    assert kinds[0] == {False} and kinds[-1] == {True} and {False, True} in kinds
    monkeypatch.setattr(run, "group_episodes", lambda gb: 6)
    monkeypatch.setattr(run, "LOAD_EPISODES", 4)
    monkeypatch.setattr(run, "FLUSH_BYTES", 1)
    replay(tmp_path / "b", algorithms=("sc",))
    grouped, whole = Store(tmp_path / "b").read("replays"), Store(tmp_path / "a").read("replays")
    assert grouped.equals(whole) and set(whole["episode_id"]) == set(flat)
