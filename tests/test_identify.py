"""Identifying each subject's truck driver (scpipeline.replay.identify, ``scpipe
identify``) and replaying it (the ``identified`` and ``true`` truck modes, closed-loop from
spawn), on a small simulated and ingested study.

What 9 episodes of one subject inform, and the tolerances tested here (measured on the demo
study, docs/model.md section 8.2): ``v_des`` (per episode) within 0.6 m/s in the median,
``a_run`` (per block, where the run-up bound holds the truck back) within 0.15 m/s^2,
``b_yield`` (per block, where the truck yielded) within 0.05 m/s^2, and ``g_0`` within
0.4 s on average. ``tau_detect``, ``rho`` and ``g_crit`` move the
truck only through a few discrete events per episode (when the AV is noticed, when the
driver decides, whether a gap is taken), and 9 episodes do not pin them down: they are not
tested for recovery.
"""

from __future__ import annotations

import dataclasses
import functools
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pytest
from typer.testing import CliRunner

from scpipeline.app.cli import app
from scpipeline.common import paramfile, studyparams
from scpipeline.core.params import Params
from scpipeline.ingest.pipeline import ingest
from scpipeline.ingest.truth import PART as TRUTH_PART
from scpipeline.ingest.truth import ingest_truth
from scpipeline.replay import closedloop, identify, inputs, paramset, replay, run
from scpipeline.report.sections import drivers
from scpipeline.store import Store
from scpipeline.synth import study

P = Params()
runner = CliRunner()


@pytest.fixture(scope="module")
def study_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("identify")
    study.simulate_study(root / "study", n_subjects=3, seed=11, formats=("mcap",))
    ingest([root / "study"], root / "store")
    ingest_truth(root / "study" / "truth.parquet", root / "store")
    identify.identify(root / "store", params=P)
    return root


def _copy(study_dir: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "store"
    shutil.copytree(study_dir / "store", dst)
    return dst


def _truth(study_dir: Path) -> pl.DataFrame:
    return pl.read_parquet(study_dir / "study" / "truth.parquet")


def test_informed_traits_are_recovered_within_their_tolerances(study_dir: Path) -> None:
    got = Store(study_dir / "store").read("driver_traits")
    assert got.height == 27 and got["subject_id"].n_unique() == 3
    both = got.join(_truth(study_dir), on="episode_id", suffix="_true")
    assert both.height == 27

    def err(name: str) -> np.ndarray:
        return np.abs((both[name] - both[f"{name}_true"]).to_numpy())

    assert np.median(err("v_des_mps")) < 0.6
    # A block's a_run shows only where the run-up bound holds the truck back, b_yield only
    # where the truck yielded: those blocks are recovered (in the others the prior keeps
    # the trait near its centre, with a standard error near the prior's sd).
    d = P.driver
    for name, tol in (("a_run_mps2", 0.15), ("b_yield_mps2", 0.05)):
        trait = next(t for t in identify.drivers.TRAITS if t.column == name)
        sd = trait.prior(d)[1]
        informed = (both[f"{name}_se"] < identify.INFORMED_SHARE * sd).to_numpy()
        assert informed.sum() >= 6, name
        assert err(name)[informed].max() < tol, name
    per_subject = both.group_by("subject_id").agg(
        (pl.col("g_0_s") - pl.col("g_0_s_true")).abs().first()
    )
    assert float(per_subject["g_0_s"].to_numpy().mean()) < 0.4
    # Every trait within the population's bounds, with a standard error no larger than the
    # prior's sd, and the fit's error and provenance in the row.
    for tr in identify.drivers.TRAITS:
        lo, hi = tr.bounds(d)
        assert got[tr.column].is_between(lo - 1e-9, hi + 1e-9).all(), tr.column
        assert (got[f"{tr.column}_se"] <= tr.prior(d)[1] + 1e-9).all(), tr.column
    assert (got["episodes"] == 9).all() and (got["block_episodes"] == 3).all()
    assert (got["method"] == identify.METHOD).all()
    assert got["speed_rmse_mps"].is_between(0, 5).all()
    assert got["go_agreement"].is_between(0, 1).all()


def test_identification_never_reads_the_truth_and_a_subject_is_its_own(
    study_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same subject identified alone, from a store whose truth is gone and with every
    read of the truth refused, gets the same row as with the other subjects beside it.
    (A short search, both times: what is tested is what a subject's search reads and
    draws, not how far it goes; the recovery test above runs the full one.)"""
    short = identify.Settings(replicates=2, popsize=2, maxiter=1)
    d = _copy(study_dir, tmp_path)
    identify.identify(d, params=P, settings=short)
    beside = Store(d).read("driver_traits").filter(pl.col("subject_id") == "S02")
    store = Store(d)
    assert "driver_truth" in store.tables()
    store.remove_part(TRUTH_PART)
    store.remove_part("identify:S02")
    real_read = pl.read_parquet

    def no_truth(source: object, *args: object, **kwargs: object) -> pl.DataFrame:
        assert "truth" not in str(source), f"identify read {source}"
        return real_read(source, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(pl, "read_parquet", no_truth)
    identify.identify(d, params=P, subjects=["S02"], settings=short)
    alone = Store(d).read("driver_traits").filter(pl.col("subject_id") == "S02")
    assert alone.height == 9
    assert alone.sort("episode_id").equals(beside.sort("episode_id"))


def test_a_subject_with_too_few_episodes_is_told_and_gets_no_row(
    study_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d = _copy(study_dir, tmp_path)
    monkeypatch.setattr(identify, "MIN_EPISODES", 10)
    said: list[str] = []
    with pytest.raises(ValueError, match="no subject has 10 usable logged episodes"):
        identify.identify(d, params=P, say=said.append)
    assert said == [
        f"subject {s}: 9 usable episode(s), at least 10 needed; not identified"
        for s in ("S01", "S02", "S03")
    ]
    # The earlier rows of subjects that can no longer be identified are gone.
    assert "driver_traits" not in Store(d).tables()


def test_identify_command_refuses_an_unknown_subject_and_a_missing_store(
    study_dir: Path, tmp_path: Path
) -> None:
    res = runner.invoke(app, ["identify", "--store", str(tmp_path / "none")])
    assert res.exit_code == 2 and res.output.strip().splitlines()[-1].startswith("error:")
    d = _copy(study_dir, tmp_path)
    res = runner.invoke(app, ["identify", "--store", str(d), "--subject", "S99"])
    assert res.exit_code == 2
    assert res.output.strip().splitlines()[-1] == (
        "error: no logged episodes of subject(s) S99 in the store"
    )


def test_replays_drive_the_identified_and_true_drivers_from_spawn(
    study_dir: Path, tmp_path: Path
) -> None:
    d = _copy(study_dir, tmp_path)
    summary = replay(d, algorithms=["sc"], params=P)
    rows = Store(d).read("replays")
    # By default every mode the store can drive.
    assert sorted(set(rows["hv_mode"])) == ["identified", "log", "reactive", "true"]
    assert summary.replays == 27 * 4
    for mode in closedloop.DRIVER_MODES:
        mine = rows.filter(pl.col("hv_mode") == mode)
        assert mine.height == 27 and not mine["invalid_reason"].str.starts_with("no ").any()
    # The identified driver is the stored one: its traits reach the core.
    one = inputs.load_episodes(Store(d), P, drivers_of=("identified", "true"))
    traits = closedloop.driver_traits(one, "identified", P)
    stored = Store(d).read("driver_traits").sort("episode_id")
    assert one.episode_id == stored["episode_id"].to_list()
    np.testing.assert_array_equal(traits.g_0, stored["g_0_s"].to_numpy())
    np.testing.assert_array_equal(traits.v_des, stored["v_des_mps"].to_numpy())
    truth = _truth(study_dir).sort("episode_id")
    np.testing.assert_array_equal(
        closedloop.driver_traits(one, "true", P).rho, truth["rho_s"].to_numpy()
    )
    # The closed-loop replays of the logged algorithm keep the truck's speed error.
    errors = Store(d).read("replay_drivers")
    assert sorted(errors.group_by("hv_mode").len().rows()) == [
        (m, 9) for m in sorted(closedloop.DRIVER_MODES)
    ]
    assert (errors["algorithm"] == "sc").all()
    assert errors["hv_speed_rmse_mps"].is_between(0, 10).all()
    # The report's self-consistency table counts them, mode by mode.
    table = drivers.self_consistency(
        Store(d).read("episodes").to_pandas(), rows.to_pandas(), errors.to_pandas()
    )
    assert list(table["hv_mode"]) == [m for m in closedloop.DRIVER_MODES for _ in range(2)]
    assert list(table["algorithm"]) == ["SC", "all"] * 3
    assert (table["n"] == 9).all() and (table["reproduced"] <= table["n"]).all()
    np.testing.assert_allclose(table["share"], table["reproduced"] / table["n"])
    assert table["median_speed_rmse_mps"].notna().all()
    rec = drivers.recovery(
        Store(d).read("driver_traits").to_pandas(), Store(d).read("driver_truth").to_pandas()
    )
    assert list(rec["trait"]) == [
        "v_des_mps",
        "tau_detect_s",
        "rho_s",
        "g_crit_s",
        "g_0_s",
        "a_run_mps2",
        "b_yield_mps2",
    ]
    assert list(rec["n"]) == [27, 3, 3, 3, 3, 9, 9]


def test_a_closed_loop_replay_is_handed_on_from_switch_on(study_dir: Path) -> None:
    """The rollout of a replay from spawn starts at the logged switch-on state, like a
    replay from switch-on, with the driver already aware when it noticed the AV before."""
    eid = Store(study_dir / "store").read("episodes")["episode_id"].sort()[0]
    one = inputs.load_episodes(Store(study_dir / "store"), P, only=[eid], drivers_of={"identified"})
    logged, _, _ = run.replay_batch(one, "sc", "log", P)
    closed, _, _ = run.replay_batch(one, "sc", "identified", P)
    for r in (logged, closed):
        assert int(r.k_switch[0]) == 0
    np.testing.assert_allclose(closed.hv_s[0, 0], logged.hv_s[0, 0])
    np.testing.assert_allclose(closed.hv_v[0, 0], logged.hv_v[0, 0])
    assert closed.valid[0].sum() > 1


def test_an_episode_without_its_driver_is_flagged_not_replayed_as_another(
    study_dir: Path, tmp_path: Path
) -> None:
    d = _copy(study_dir, tmp_path)
    Store(d).remove_part("identify:S01")
    replay(d, algorithms=["rss"], hv_modes=["identified"], params=P)
    rows = Store(d).read("replays")
    flagged = rows.filter(pl.col("invalid_reason").str.starts_with("no identified driver"))
    assert sorted(set(flagged["episode_id"].str.slice(0, 11))) == ["session-S01"]
    assert flagged.height == 9


def test_a_truth_without_the_drivers_is_refused_naming_the_file_and_column(
    study_dir: Path, tmp_path: Path
) -> None:
    old = tmp_path / "truth.parquet"
    _truth(study_dir).drop("g_crit_s").write_parquet(old)
    d = _copy(study_dir, tmp_path)
    with pytest.raises(ValueError, match=r"truth.parquet: no column 'g_crit_s'"):
        ingest_truth(old, d)
    res = runner.invoke(
        app,
        [
            "ingest",
            str(study_dir / "study" / "ratings.csv"),
            "--store",
            str(d),
            "--truth",
            str(old),
        ],
    )
    assert res.exit_code == 2
    assert res.output.strip().splitlines()[-1].startswith(f"error: {old}: no column 'g_crit_s'")


def test_identify_command_searches_within_the_store_recorded_parameters(
    study_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Like `scpipe replay`, `scpipe identify` takes the store's recorded parameter set (a
    study's population sets the search's bounds and priors), not the defaults. Here the
    store is made to record a set whose assertiveness range is narrow. What is tested is
    where the search looks, not how well it finds: it runs one short generation."""
    d = _copy(study_dir, tmp_path)
    narrow = dataclasses.replace(P, driver=dataclasses.replace(P.driver, g_0_s=(0.6, 0.9)))
    recorded = studyparams.Choice(narrow, "store", "parameters: the store's recorded set")
    monkeypatch.setattr(paramset, "choose", lambda store, path=None: recorded)
    short = functools.partial(identify.Settings, replicates=2, popsize=2, maxiter=1)
    monkeypatch.setattr(identify, "Settings", short)
    res = runner.invoke(app, ["identify", "--store", str(d), "--subject", "S02"])
    assert res.exit_code == 0, res.output
    rows = Store(d).read("driver_traits").filter(pl.col("subject_id") == "S02")
    assert rows.height == 9
    assert (rows["params_hash"] == paramfile.params_hash(narrow)).all()
    assert rows["g_0_s"].is_between(0.6, 0.9).all()


def test_identify_command_exits_1_when_a_subject_is_skipped(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The command's exit status and lines follow the library's summary (here a stand-in:
    a study where one subject has too few episodes is slow to make)."""
    Store.create(tmp_path / "store")
    msg = "subject S03: 2 usable episode(s), at least 3 needed; not identified"

    def fake(store: object, **kw: Any) -> identify.IdentifySummary:
        kw["say"](msg)
        return identify.IdentifySummary(2, 18, {"S03": msg}, "abcd")

    monkeypatch.setattr(identify, "identify", fake)
    res = runner.invoke(app, ["identify", "--store", str(tmp_path / "store")])
    assert res.exit_code == 1
    assert res.output.splitlines() == [
        msg,
        "2 subjects identified (18 episode rows), 1 skipped; parameters abcd",
    ]
