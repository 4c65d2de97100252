"""`scpipe simulate`: the synthetic study, read back with the libraries' own readers."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from _shared import STUDY_SEED, STUDY_SUBJECTS, StudyStore
from mcap.reader import make_reader
from typer.testing import CliRunner

from scpipeline.app.cli import app
from scpipeline.ingest import questionnaires
from scpipeline.synth import study

N_SUBJECTS = 2


@pytest.fixture(scope="module")
def small_study(tmp_path_factory: pytest.TempPathFactory) -> study.StudyFiles:
    out = tmp_path_factory.mktemp("study") / "s"
    return study.simulate_study(out, n_subjects=N_SUBJECTS, seed=3, formats=("mcap", "ros1"))


def _mcap_messages(path: Path) -> list[tuple[str, int, dict[str, object]]]:
    with path.open("rb") as f:
        reader = make_reader(f)
        return [
            (ch.topic, msg.log_time, json.loads(msg.data))
            for _, ch, msg in reader.iter_messages(log_time_order=True)
        ]


def test_files_and_counts(small_study: study.StudyFiles) -> None:
    assert small_study.n_episodes == 9 * N_SUBJECTS
    assert len(small_study.recordings["mcap"]) == N_SUBJECTS
    assert len(small_study.recordings["ros1"]) == N_SUBJECTS
    truth = pd.read_parquet(small_study.truth)
    assert len(truth) == 9 * N_SUBJECTS
    # 3 algorithms x 3 speed limits per subject, each exactly once.
    cells = truth.groupby(["subject_id", "algorithm", "speed_limit_kmh"]).size()
    assert (cells == 1).all() and len(cells) == 9 * N_SUBJECTS


def test_session_protocol(small_study: study.StudyFiles) -> None:
    msgs = _mcap_messages(small_study.recordings["mcap"][0])
    topics = Counter(t for t, _, _ in msgs)
    assert topics["/hv/geometry"] == 1
    events = [m for t, _, m in msgs if t == "/episode/event"]
    assert [e["kind"] for e in events] == ["spawn", "switch_on", "end", "done"] * 9
    # Log times are nondecreasing and stamps match them.
    times = [ns for _, ns, _ in msgs]
    assert times == sorted(times)
    for t, ns, m in msgs[:2000]:
        assert abs(float(m["stamp"]) * 1e9 - ns) < 1e3, t
    # 50 Hz states: consecutive /hv/state stamps are 0.02 s apart within a block.
    hv = np.array([m["stamp"] for t, _, m in msgs if t == "/hv/state"])
    steps = np.round(np.diff(hv) / 0.02).astype(int)
    assert (steps[steps < 100] == 1).all()
    # 10 Hz decisions during each interaction, from switch-on to done.
    dec = [m for t, _, m in msgs if t == "/av/decision"]
    assert dec and {d["decision"] for d in dec} <= {"yield", "go", "aeb"}
    # At switch-on the truck is within one step of 100 m from the conflict area.
    for ev in (e for e in events if e["kind"] == "switch_on"):
        state = min(
            (m for t, _, m in msgs if t == "/hv/state" and m["stamp"] >= ev["stamp"] - 1e-9),
            key=lambda m: m["stamp"],
        )
        assert 99.5 < -float(state["x"]) <= 100.0


def test_ratings_and_subjects_validate(small_study: study.StudyFiles) -> None:
    truth = pd.read_parquet(small_study.truth)
    subj, problems = questionnaires.read_subjects(small_study.subjects)
    assert problems == []
    assert set(subj["group"]) <= {"A", "B"}
    rat, problems = questionnaires.read_ratings(
        small_study.ratings,
        known_subjects=set(subj["subject_id"]),
        known_episodes=set(truth["episode_id"]),
    )
    assert problems == []
    assert len(rat) == len(truth)


@pytest.mark.slow
def test_deterministic_whatever_the_workers(study_store: StudyStore, tmp_path: Path) -> None:
    a = study_store.files  # simulated with workers=1
    n, seed = STUDY_SUBJECTS, STUDY_SEED
    b = study.simulate_study(tmp_path / "b", n_subjects=n, seed=seed, formats=("mcap",), workers=2)
    for pa, pb in zip(a.recordings["mcap"], b.recordings["mcap"], strict=True):
        assert pa.read_bytes() == pb.read_bytes()
    assert a.ratings.read_bytes() == b.ratings.read_bytes()
    assert a.subjects.read_bytes() == b.subjects.read_bytes()
    c = study.simulate_study(tmp_path / "c", n_subjects=n, seed=seed + 1, formats=("mcap",))
    assert c.recordings["mcap"][0].read_bytes() != a.recordings["mcap"][0].read_bytes()


def test_refuses_non_empty_folder(tmp_path: Path) -> None:
    (tmp_path / "x").write_text("keep me")
    with pytest.raises(FileExistsError):
        study.simulate_study(tmp_path, n_subjects=1)
    assert (tmp_path / "x").read_text() == "keep me"


def test_cli_simulate(tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app, ["simulate", "--out", str(tmp_path / "s"), "--subjects", "1", "--format", "ros2"]
    )
    assert res.exit_code == 0, res.output
    assert "9 interactions of 1 subjects" in res.output
    res = CliRunner().invoke(app, ["simulate", "--out", str(tmp_path / "t"), "--format", "zip"])
    assert res.exit_code == 2
    assert "unknown format 'zip'" in res.output
