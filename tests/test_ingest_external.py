"""Ingest over every file and bag folder of the external test data (none is a study log).

No exception may escape; each file is reported (skipped: not a log / not a study log with the
topics found, or failed with a one-line reason); nothing is written for them but a quarantine
row for a file named as a log that holds none; the store stays valid.
"""

from __future__ import annotations

from pathlib import Path

import _external
import pytest

from scpipeline.ingest.pipeline import expand_paths, ingest
from scpipeline.ingest.readers import detect
from scpipeline.store import Store

EXTERNAL = _external.EXTERNAL

pytestmark = pytest.mark.skipif(
    not EXTERNAL.is_dir(), reason=f"external test data not present at {EXTERNAL}"
)


def test_expansion_finds_every_file_and_bag() -> None:
    sources = expand_paths([EXTERNAL])
    assert sources
    bags = [s for s in sources if s.is_dir()]
    # the rosbag2 folders are single sources, their storage files are not listed again
    assert all(detect(b) == "ros2-dir" for b in bags)
    for b in bags:
        assert not any(s.parent == b for s in sources)
    files = {p.resolve() for p in EXTERNAL.rglob("*") if p.is_file() and not p.name.startswith(".")}
    covered = {s for s in sources if s.is_file()} | {
        f for f in files if any(b in f.parents for b in bags)
    }
    assert covered == files
    # a folder of separate recordings is walked, not taken for a split bag
    names = {s.name for s in sources}
    assert {"out.bag", "test_sample_0_6.mcap", "rosbag2_test", "reindex_multiple_files"} <= names


def test_external_files_are_reported_not_ingested(tmp_path: Path) -> None:
    """No external file is a study log; only real-traffic scenarios (CommonRoad XML with
    crossing pairs) may become episodes, each with its licence in the manifest."""
    root = tmp_path / "store"
    summary = ingest([EXTERNAL], root)
    assert summary.files
    realdata = []
    for f in summary.files:
        if f.status == "ingested":
            path = Path(f.path)
            assert path.suffix == ".xml" and path.parent.name.startswith("commonroad-"), path
            realdata.append(f)
            continue
        assert f.status in ("skipped", "failed"), (f.path, f.status)
        assert f.reason
        if f.status == "skipped" and f.reason.startswith("not a study log"):
            assert "no /episode/event topic; topics found: " in f.reason
        if f.status == "failed":
            assert all(p.startswith(f"{f.path}: ") for p in f.problems)
    # The six Bendplatz scenarios all have crossing pairs.
    assert sum(Path(f.path).parent.name == "commonroad-ind-bendplatz" for f in realdata) == 6
    assert summary.episodes == sum(f.episodes for f in realdata) > 0
    store = Store(root)
    parts = store.parts()
    # A file named as a log that holds none is data lost: a quarantine row says so.
    lost = {f"log:{f.path}" for f in summary.files if f.rows == {"quarantine": 1}}
    assert all(f.status == "failed" for f in summary.files if f"log:{f.path}" in lost)
    assert len(parts) == len(realdata) + len(lost)
    for key, entry in parts.items():
        if key not in lost:
            assert entry.get("realdata") is True and entry.get("licence")
    episodes = store.read("episodes")
    assert set(episodes["algorithm"].to_list()) == {"human"}
    print()
    for line in summary.lines():
        print(line)
