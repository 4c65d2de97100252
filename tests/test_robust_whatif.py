"""``whatif --where`` takes one condition on the episodes' columns, and nothing else."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import polars as pl
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from _fake_store import make_fake_store

from scpipeline.contract import tables
from scpipeline.replay import whatif
from scpipeline.replay.whatif import WhatIfError
from scpipeline.store import Store, StoreError

SECRET = "TOPSECRET-7f3a"


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fake_store(tmp_path_factory.mktemp("store") / "s", seed=2, n_subjects=4)


@pytest.fixture(scope="module")
def secret(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("secret") / "secret.csv"
    path.write_text(f"column_1\n{SECRET}\n")
    return path


@pytest.mark.parametrize(
    ("where", "expected"),
    [
        ("algorithm = 'rss'", pl.col("algorithm") == "rss"),
        ("algorithm = 'rss' AND danger", (pl.col("algorithm") == "rss") & pl.col("danger")),
        ("lower(algorithm) IN ('sc', 'nosc')", pl.col("algorithm").is_in(["sc", "nosc"])),
        ("speed_limit_kmh BETWEEN 40 AND 50", pl.col("speed_limit_kmh").is_between(40, 50)),
        ("NOT (danger OR full_stop)", ~(pl.col("danger") | pl.col("full_stop"))),
        ("\"episode_id\" LIKE 'S01%'", pl.col("episode_id").str.starts_with("S01")),
        ("algorithm = 'a--b' OR algorithm = 'x;y'", pl.lit(False)),
    ],
)
def test_conditions_on_the_columns_choose_the_episodes(
    store: Path, where: str, expected: pl.Expr
) -> None:
    eps = Store(store).read("episodes")
    answer = whatif.set_whatif(store, where)
    assert [e["episode_id"] for e in answer["episodes"]] == (
        eps.filter(expected)["episode_id"].to_list()
    )


@pytest.mark.parametrize(
    ("where", "why"),
    [
        ("episode_id IN (SELECT column_1 FROM read_csv('{secret}'))", "SELECT is not allowed"),
        ("(SELECT count(*) FROM read_csv('{secret}')) > 0", "SELECT is not allowed"),
        ("EXISTS (SELECT 1 FROM read_csv('{secret}'))", "EXISTS is not allowed"),
        ("read_csv('{secret}') IS NOT NULL", "function read_csv() is not allowed"),
        ("read_parquet('{secret}') IS NOT NULL", "function read_parquet() is not allowed"),
        ("scan_csv('{secret}') IS NULL", "function scan_csv() is not allowed"),
        ("\"read_csv\"('{secret}') IS NULL", 'unknown column "read_csv"'),
        ("algorithm = 'rss'; SELECT * FROM read_csv('{secret}')", "';' is not allowed"),
        ("algorithm = 'rss' -- AND danger", "comments are not allowed"),
        ("algorithm = 'rss' /* x */", "comments are not allowed"),
        ("replays.algorithm = 'rss'", "'.' is not allowed"),
        ("hv_mode = 'log'", "unknown column 'hv_mode'"),
        ("nosuch > 1", "unknown column 'nosuch'"),
        ("algorithm = 'rss", "a string literal is not closed"),
        ("algorithm = 'x' UNION SELECT 1", "UNION is not allowed"),
    ],
)
def test_anything_else_is_refused_in_one_line_without_reading_a_file(
    store: Path, secret: Path, where: str, why: str
) -> None:
    where = where.replace("{secret}", str(secret))
    with pytest.raises(WhatIfError) as err:
        whatif.set_whatif(store, where)
    text = str(err.value)
    assert text.startswith(f"cannot evaluate --where {where!r}: ")
    assert why in text
    assert "\n" not in text and SECRET not in text


def test_the_filter_alone_refuses_before_polars_parses(secret: Path) -> None:
    columns = ["episode_id", "algorithm"]
    with pytest.raises(WhatIfError, match="SELECT is not allowed"):
        whatif.where_filter(f"episode_id IN (SELECT * FROM read_csv('{secret}'))", columns)
    expr = whatif.where_filter("upper(algorithm) = 'RSS'", columns)
    assert expr.meta.root_names() == ["algorithm"]


def test_one_episode_reads_its_partitions_only(store: Path, tmp_path: Path) -> None:
    # Every other bucket's files of episodes and replays unreadable (their size and end
    # marker kept, so only reading them tells): the answer for one episode is unchanged.
    eid = Store(store).read("episodes")["episode_id"][0]
    before = whatif.episode_whatif(store, eid)
    assert before["replays"]
    damaged = tmp_path / "s"
    shutil.copytree(store, damaged)
    mine = f"{tables.BUCKET}={tables.bucket_of(eid)}"
    for table in ("episodes", "replays"):
        for f in (damaged / table).glob(f"{tables.BUCKET}=*/*.parquet"):
            if f.parent.name != mine:
                f.write_bytes(bytes(f.stat().st_size - 4) + b"PAR1")
    with pytest.raises(StoreError):
        Store(damaged).read("episodes")
    assert whatif.episode_whatif(damaged, eid) == before


def test_a_set_counts_its_invalid_replays_and_refuses_mixed_sets(
    store: Path, tmp_path: Path
) -> None:
    """``--where`` says how many replays it left out as invalid (each with its reason), and
    does not pool replays of two parameter sets unless asked to show them apart."""
    answer = whatif.set_whatif(store, "algorithm = 'sc'")
    reps = Store(store).read("replays")
    sc_ids = Store(store).read("episodes").filter(pl.col("algorithm") == "sc")["episode_id"]
    mine = reps.filter(pl.col("episode_id").is_in(sc_ids.to_list()))
    bad = mine.filter(pl.col("invalid_reason") != "")
    assert bad.height, "the fake store should hold invalid replays"
    inv = answer["invalid"]
    assert (inv["n"], inv["of"]) == (bad.height, mine.height)
    assert sum(r["n"] for r in inv["by_run"]) == bad.height
    assert {r["invalid_reason"] for r in inv["replays"]} == set(bad["invalid_reason"])
    mixed = tmp_path / "mixed"
    shutil.copytree(store, mixed)
    other = "ffff0000ffff0000"
    rp = reps.with_columns(
        pl.when(pl.col("hv_mode") == "reactive")
        .then(pl.lit(other))
        .otherwise(pl.col("params_hash"))
        .alias("params_hash")
    )
    Store(mixed).write_part("replays", {"replays": rp}, {"kind": "replay"})
    with pytest.raises(WhatIfError, match=f"2 parameter sets.*{other}.*--allow-mixed"):
        whatif.set_whatif(mixed, "algorithm = 'sc'")
    apart = whatif.set_whatif(mixed, "algorithm = 'sc'", allow_mixed=True)
    assert sorted(apart["params_hashes"]) == sorted(["abcd1234abcd1234", other])
    by_set = {(t["params_hash"], t["hv_mode"]) for t in apart["transitions"]}
    assert by_set == {(h, m) for h, m in rp.select("params_hash", "hv_mode").unique().iter_rows()}
    assert {m for h, m in by_set if h == other} == {"reactive"}
