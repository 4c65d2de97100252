"""Every `scpipe` command through typer's CliRunner: exit codes and output."""

from __future__ import annotations

import json
import re
import shutil
import tomllib
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from _shared import StoreCopy, StudyStore
from typer.testing import CliRunner

from scpipeline.app.cli import app
from scpipeline.common import paramfile
from scpipeline.report.sections import case_study
from scpipeline.store import Store

runner = CliRunner()


@pytest.fixture
def demo_dir(study_store: StudyStore) -> Path:
    """The session's 2-subject study as a demo leaves it: study/ (the files) and store/
    (ingested and replayed); read only (tests/conftest.py)."""
    return study_store.root


@pytest.mark.slow
def test_demo_runs_the_whole_pipeline(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    res = runner.invoke(app, ["demo", "--out", str(out), "--subjects", "1", "--workers", "1"])
    assert res.exit_code == 0, res.output
    # 3 algorithms x 4 truck modes (log, reactive, identified, true) per episode; failed
    # interactions (the preset's speeding in the slow block) are not replayed.
    found = re.search(r"(\d+) episodes, (\d+) replays", res.output)
    assert found is not None, res.output
    episodes, replays = int(found.group(1)), int(found.group(2))
    failed = pl.read_delta(str(out / "store" / "episodes"))["failed"].fill_null(False).sum()
    assert episodes == 9 and replays == 12 * (episodes - failed)
    assert f"report: {(out / 'report' / 'index.html').resolve()}" in res.output


def test_params_show_with_the_paper_population() -> None:
    res = runner.invoke(app, ["params", "show", "--population", "paper"])
    assert res.exit_code == 0
    data = tomllib.loads(res.output)
    preset = paramfile.load_population("paper")
    assert data["population"]["name"] == "paper"
    assert data["rss"]["response"] == preset.rss.response  # the fitted mode, whichever it is
    assert data["population"]["fit_command"] == preset.population.fit_command
    res = runner.invoke(app, ["params", "show", "--population", "/nonexistent/pop.toml"])
    assert res.exit_code == 2 and "pop.toml" in res.output


def test_params_show_is_valid_toml_of_the_defaults() -> None:
    res = runner.invoke(app, ["params", "show"])
    assert res.exit_code == 0
    data = tomllib.loads(res.output)
    assert data["visibility"]["p_min"] == 0.3
    assert data["game"]["lambda"] == 0.2


def test_a_store_knows_its_parameter_set(tmp_path: Path) -> None:
    """params show --store prints the set the study recorded (the one replay, report and
    whatif use), saying so; params show alone says it prints the defaults; replay with no
    option on a store of the paper population (as the demo's) reproduces its replays
    exactly."""
    study_dir, store = tmp_path / "study", tmp_path / "made"
    for argv in (
        ["simulate", "--out", str(study_dir), "--subjects", "1", "--seed", "3"],
        ["ingest", str(study_dir), "--store", str(store)],
        ["replay", "--store", str(store), "--hv", "log", "--algorithms", "sc"],  # one is enough
    ):
        res = runner.invoke(app, argv)
        assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["params", "show", "--store", str(store)])
    assert res.exit_code == 0, res.output
    first = res.output.splitlines()[0]
    assert first.startswith("# parameters: the store's recorded set") and "'paper'" in first
    (tmp_path / "shown.toml").write_text(res.output)
    recorded = paramfile.load(tmp_path / "shown.toml")
    data = tomllib.loads(res.output)
    assert data["population"]["name"] == "paper"
    stored = Store(store).read("replays")
    (phash,) = set(stored["params_hash"].to_list())
    assert phash in first and paramfile.params_hash(recorded) == phash
    res = runner.invoke(app, ["params", "show"])
    assert (
        res.output.startswith("# parameters: the defaults") and "--population paper" in res.output
    )
    res = runner.invoke(app, ["params", "show", "--store", str(store), "--population", "paper"])
    assert res.exit_code == 2 and res.output.startswith("error: give --store or --population")
    copy = tmp_path / "store"
    shutil.copytree(store, copy)
    res = runner.invoke(app, ["replay", "--store", str(copy), "--hv", "log", "--algorithms", "sc"])
    assert res.exit_code == 0, res.output
    assert "the store's recorded set (population 'paper'" in res.output and phash in res.output
    key = ["episode_id", "algorithm", "hv_mode", "av_replaces"]
    again = Store(copy).read("replays").sort(key)
    assert again.equals(stored.sort(key), null_equal=True)


def test_params_override_and_invalid_value(tmp_path: Path) -> None:
    good = tmp_path / "p.toml"
    good.write_text("[visibility]\np_min = 0.5\n")
    res = runner.invoke(app, ["params", "show", "--params", str(good)])
    assert res.exit_code == 0 and tomllib.loads(res.output)["visibility"]["p_min"] == 0.5
    bad = tmp_path / "bad.toml"
    bad.write_text("[cab]\nh_e = 1.0\n")
    res = runner.invoke(app, ["sim", "--params", str(bad)])
    assert res.exit_code == 2
    assert "cab.h_e" in res.output and "> h_sm" in res.output
    assert "Traceback" not in res.output


def test_sim_compare_json_and_plot(tmp_path: Path) -> None:
    png = tmp_path / "fig11.png"
    res = runner.invoke(
        app, ["sim", "--compare", "--speed-kmh", "50", "--seed", "1", "--json", "--plot", str(png)]
    )
    assert res.exit_code == 0, res.output
    out = json.loads(res.output)
    assert set(out) == {"sc", "nosc", "rss"}
    for o in out.values():
        assert {"tta_s", "full_stop", "danger", "leader"} <= set(o)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    res = runner.invoke(app, ["sim", "--algorithm", "xyz"])
    assert res.exit_code == 2 and "sc, nosc or rss" in res.output


def test_ingest_again_is_unchanged_and_json(demo_dir: Path, tmp_path: Path) -> None:
    store = tmp_path / "store"
    files = sorted((demo_dir / "study").glob("*.mcap"))
    # a population's parameters (the paper preset) for both ingests
    shown = runner.invoke(app, ["params", "show", "--population", "paper"])
    assert shown.exit_code == 0
    params = tmp_path / "paper.toml"
    params.write_text(shown.output, encoding="utf-8")
    args = ["ingest", *map(str, files), "--store", str(store), "--params", str(params)]
    first = runner.invoke(app, args)
    assert first.exit_code == 0, first.output
    before = Store(store).manifest()
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    assert summary["files"] and all(f["status"] == "unchanged" for f in summary["files"])
    assert Store(store).manifest() == before


def test_ingest_of_a_non_log_reports_it(tmp_path: Path) -> None:
    junk = tmp_path / "notes.txt"
    junk.write_bytes(b"\x00\x01 not a log")
    res = runner.invoke(app, ["ingest", str(junk), "--store", str(tmp_path / "s")])
    assert "not a log" in res.output
    assert "Traceback" not in res.output


def test_replay_json_and_bad_shard(demo_dir: Path, store_copy: StoreCopy) -> None:
    store = store_copy(demo_dir / "store")
    res = runner.invoke(app, ["replay", "--store", str(store), "--json", "--algorithms", "sc"])
    assert res.exit_code == 0, res.output
    summary = json.loads(res.output)
    # Failed interactions (the preset's speeding in the slow block) are not replayed.
    failed = pl.read_delta(str(demo_dir / "store" / "episodes"))["failed"].fill_null(False).sum()
    assert summary["episodes"] == 18 - failed and summary["replays"] == (18 - failed) * 2
    res = runner.invoke(app, ["replay", "--store", str(store), "--shard", "3/2"])
    assert res.exit_code == 2 and "0 <= I < N" in res.output
    res = runner.invoke(app, ["replay", "--store", str(store), "--memory-gb", "0.2"])
    assert res.exit_code == 2
    assert res.output.startswith("error: a memory budget of 0.2 GB (--memory-gb) is too small")


def test_whatif_one_episode_and_a_set(demo_dir: Path, tmp_path: Path) -> None:
    store = demo_dir / "store"
    eid = Store(store).read("episodes").sort("episode_id")["episode_id"][0]
    png = tmp_path / "w.png"
    res = runner.invoke(app, ["whatif", "--store", str(store), eid, "--plot", str(png)])
    assert res.exit_code == 0, res.output
    assert f"episode {eid}" in res.output and "sc/reactive" in res.output
    assert png.stat().st_size > 0
    res = runner.invoke(app, ["whatif", "--store", str(store), eid, "--json"])
    answer = json.loads(res.output)
    assert answer["logged"]["episode_id"] == eid and len(answer["replays"]) == 3 * 2
    res = runner.invoke(app, ["whatif", "--store", str(store), "--where", "algorithm = 'rss'"])
    assert res.exit_code == 0, res.output
    n_rss = Store(store).read("episodes").filter(pl.col("algorithm") == "rss").height
    assert f"{n_rss} episodes where algorithm = 'rss'" in res.output
    res = runner.invoke(app, ["whatif", "--store", str(store), "--where", "nonsense ((("])
    assert res.exit_code == 2 and "cannot evaluate --where" in res.output
    res = runner.invoke(app, ["whatif", "--store", str(store), "no/such"])
    assert res.exit_code == 2 and "no episode 'no/such'" in res.output


def test_report_command(demo_dir: Path, tmp_path: Path) -> None:
    # One section (test_report_mcap_cases builds the whole report of this store).
    out = tmp_path / "rep"
    res = runner.invoke(
        app,
        ["report", "--store", str(demo_dir / "store"), "--out", str(out), "--section", "table3"],
    )
    assert res.exit_code == 0, res.output
    assert (out / "index.html").exists() and (out / "tables" / "table3.csv").exists()
    res = runner.invoke(app, ["report", "--store", str(tmp_path / "none"), "--out", str(out)])
    assert res.exit_code == 2 and "no store at" in res.output


def test_demo_refuses_a_foreign_folder(tmp_path: Path) -> None:
    (tmp_path / "mine.txt").write_text("keep")
    res = runner.invoke(app, ["demo", "--out", str(tmp_path), "--subjects", "1"])
    assert res.exit_code == 2 and "not a previous demo output" in res.output
    assert (tmp_path / "mine.txt").read_text() == "keep"


@pytest.mark.slow
def test_calibrate_and_sensitivity_small(tmp_path: Path) -> None:
    out = tmp_path / "p.toml"
    res = runner.invoke(
        app,
        ["calibrate", "--samples", "30", "--candidates", "3", "--seed", "2", "--workers", "1",
         "--out", str(out)],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    assert out.with_suffix(".pareto.png").exists()
    res = runner.invoke(app, ["sim", "--params", str(out), "--json"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(
        app, ["sensitivity", "visibility.p_min=0.2:0.8:2", "--samples", "20", "--workers", "1"]
    )
    assert res.exit_code == 0, res.output
    assert res.output.count("visibility.p_min") == 6  # 2 values x 3 algorithms
    res = runner.invoke(app, ["sensitivity", "visibility.p_min=0.9"])
    assert res.exit_code == 2 and "visibility.p_min=0.9" in res.output


def test_version_and_flags_in_help() -> None:
    import scpipeline

    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0 and res.output.strip() == f"scpipeline {scpipeline.__version__}"
    res = runner.invoke(app, ["sim", "--help"])
    assert res.exit_code == 0
    assert "--compare" in res.output and "<bool>" not in res.output
    assert "bool" not in res.output.split("--compare", 1)[1].split("\n", 1)[0]


def test_sim_failed_run_and_bad_numbers() -> None:
    res = runner.invoke(app, ["sim", "--speed-kmh", "50", "--limit-kmh", "30"])
    assert res.exit_code == 1
    assert "failed interaction (sc)" in res.output and "30 km/h limit" in res.output
    assert "failed" in res.output.splitlines()[0] or "leader" in res.output  # the table too
    res = runner.invoke(app, ["sim", "--limit-kmh", "-5"])
    assert res.exit_code == 2 and "--limit-kmh must be in (0, 200]" in res.output
    for cmd in (["replay", "--store", "x"], ["demo"], ["calibrate"]):
        res = runner.invoke(app, [*cmd, "--workers", "0"])
        assert res.exit_code == 2 and "--workers" in res.output, cmd


def test_store_commands_without_a_store(tmp_path: Path) -> None:
    for cmd in (["replay"], ["whatif", "x"], ["episodes"], ["report", "--out", str(tmp_path)]):
        res = runner.invoke(app, [*cmd, "--store", str(tmp_path / "none")])
        assert res.exit_code == 2, cmd
        assert "no store at" in res.output and "Store.create" not in res.output


def test_store_commands_refuse_an_old_layout_store_with_the_migrate_hint(tmp_path: Path) -> None:
    old = tmp_path / "old"
    old.mkdir()
    (old / "manifest.json").write_text('{"parts": {}}')
    out = tmp_path / "report"
    for cmd in (["replay"], ["whatif", "x"], ["episodes"], ["report", "--out", str(out)]):
        res = runner.invoke(app, [*cmd, "--store", str(old)])
        assert res.exit_code == 2, (cmd, res.output)
        assert "scpipe store migrate" in res.output and "Traceback" not in res.output, cmd


def test_report_into_a_file_a_foreign_folder_or_with_an_unknown_case(
    demo_dir: Path, tmp_path: Path
) -> None:
    store = str(demo_dir / "store")
    readme = tmp_path / "README.md"
    readme.write_text("mine")
    res = runner.invoke(app, ["report", "--store", store, "--out", str(readme)])
    assert res.exit_code == 2 and "is a file" in res.output and "Traceback" not in res.output
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    res = runner.invoke(app, ["report", "--store", store, "--out", str(tmp_path / "mine")])
    assert res.exit_code == 2 and "no previous report" in res.output
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"
    res = runner.invoke(
        app, ["report", "--store", store, "--out", str(tmp_path / "r"), "--case", "session-S99/01"]
    )
    assert res.exit_code == 2 and "--case session-S99/01: no such episode" in res.output
    assert not (tmp_path / "r" / "index.html").exists()


@pytest.mark.slow
def test_report_mcap_cases(demo_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "rep"
    # The cases are chosen as for a full build; the counterfactual section links their files.
    args = ["--out", str(out), "--mcap-cases", "--section", "counterfactuals"]
    res = runner.invoke(app, ["report", "--store", str(demo_dir / "store"), *args])
    assert res.exit_code == 0, res.output
    files = sorted((out / "mcap").glob("*.mcap"))
    # One file per case the report picks by outcome (an algorithm without a candidate of
    # its outcome in this small study has none).
    s = Store(demo_dir / "store")
    with_samples = set(s.read("samples")["episode_id"].unique().to_list())
    chosen, _ = case_study.select_cases(
        s.read("episodes").to_pandas(), with_samples, s.read("replays").to_pandas()
    )
    assert 1 <= len(files) == len(chosen)
    text = (out / "index.html").read_text()
    for f in files:
        assert f'<a href="mcap/{f.name}">' in text
        assert f.read_bytes()[:8] == b"\x89MCAP0\r\n"
    assert "report: written" in res.output  # the report's progress (stderr is not a tty)


@pytest.mark.slow
def test_whatif_set_plot_and_short_errors(demo_dir: Path, tmp_path: Path) -> None:
    store = str(demo_dir / "store")
    # two episodes (one figure each, the figures are the slow part)
    where = "algorithm = 'rss' AND speed_limit_kmh = 20"
    eps = Store(demo_dir / "store").read("episodes")
    n_rss = eps.filter(pl.col("algorithm") == "rss", pl.col("speed_limit_kmh") == 20).height
    assert n_rss == 2
    res = runner.invoke(
        app, ["whatif", "--store", store, "--where", where, "--plot", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    pngs = sorted(tmp_path.glob("*.png"))
    assert len(pngs) == n_rss and all(p.stat().st_size > 0 for p in pngs)
    assert sum(line.startswith("figure: ") for line in res.output.splitlines()) == n_rss
    # the transition table: every column as wide as its widest cell
    lines = res.output.splitlines()
    head = lines[1]
    assert head.split() == [
        "algorithm", "hv_mode", "logged_algorithm", "logged_class", "replayed_class", "n", "share",
    ]  # fmt: skip
    assert lines[2].index("rss") == head.index("logged_algorithm")
    res = runner.invoke(app, ["whatif", "--store", store, "--where", "nonexistent_col = 1"])
    assert res.exit_code == 2
    assert res.output.strip().splitlines() == [
        "error: cannot evaluate --where 'nonexistent_col = 1': unknown column "
        "'nonexistent_col' (not a column of the episodes table)"
    ]
    res = runner.invoke(app, ["whatif", "--store", store, "--where", "algorith = 'sc'"])
    assert res.exit_code == 2 and "did you mean algorithm?" in res.output


def test_whatif_invalid_replays_are_footnotes(capsys: pytest.CaptureFixture[str]) -> None:
    from scpipeline.app import cli

    logged = {"algorithm": "sc", "tta_s": 3.0, "danger": False}
    bad = {"algorithm": "sc", "hv_mode": "log", "tta_s": 9.99, "invalid_reason": "ends early"}
    good = {"algorithm": "rss", "hv_mode": "log", "tta_s": 2.5, "invalid_reason": ""}
    cli._print_whatif({"episode_id": "e1", "logged": logged, "replays": [bad, good]})
    out = capsys.readouterr().out
    assert "9.99" not in out and "2.50" in out and "3.00" in out
    assert "yes [1]" in out and "[1] sc/log: ends early" in out
    assert max(len(line) for line in out.splitlines()[:-1]) < 60  # the reason is not a cell


def test_episodes_command(demo_dir: Path) -> None:
    store = str(demo_dir / "store")
    res = runner.invoke(app, ["episodes", "--store", store])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0].split()[:4] == ["episode", "subject", "algorithm", "bin"]
    assert lines[-1] == "18 episodes"
    res = runner.invoke(
        app, ["episodes", "--store", store, "--where", "algorithm = 'rss'", "--json"]
    )
    rows = json.loads(res.output)
    assert rows and all(r["algorithm"] == "rss" for r in rows)
    assert {"episode_id", "speed_bin", "outcome", "replays", "invalid_replays"} <= set(rows[0])
    assert all(r["replays"] + r["invalid_replays"] == 6 for r in rows)
    assert [r["episode_id"] for r in rows] == sorted(r["episode_id"] for r in rows)


def test_episodes_counts_the_valid_replays_and_filters_on_them(demo_dir: Path) -> None:
    store = str(demo_dir / "store")
    reps = Store(store).read("replays").to_pandas()
    valid = reps[reps["invalid_reason"].fillna("") == ""].groupby("episode_id").size()
    res = runner.invoke(app, ["episodes", "--store", store, "--json"])
    rows = {r["episode_id"]: r for r in json.loads(res.output)}
    assert {e: r["replays"] for e, r in rows.items()} == {e: int(valid.get(e, 0)) for e in rows}
    res = runner.invoke(app, ["episodes", "--store", store, "--where", "replays > 5", "--json"])
    assert res.exit_code == 0, res.output
    assert sorted(r["episode_id"] for r in json.loads(res.output)) == sorted(
        e for e, r in rows.items() if r["replays"] > 5
    )
    res = runner.invoke(app, ["episodes", "--help"])
    assert res.exit_code == 0
    columns = " ".join(res.output.split("Columns a --where condition may use:", 1)[1].split())
    for col in ("speed_bin", "danger", "tta_s", "f_end", "replays", "invalid_replays"):
        assert f" {col}," in f" {columns}".replace(".", ","), col


def test_json_output_is_strict_json_without_nan(demo_dir: Path) -> None:
    def strict(text: str) -> object:
        def refuse(name: str) -> None:
            raise AssertionError(f"{name} is not JSON")

        return json.loads(text, parse_constant=refuse)

    store = str(demo_dir / "store")
    res = runner.invoke(app, ["whatif", "--store", store, "--where", "NOT failed", "--json"])
    assert res.exit_code == 0, res.output
    answer = strict(res.output)
    assert isinstance(answer, dict) and answer["transitions"]
    eid = answer["episodes"][0]["episode_id"]
    for cmd in (["whatif", "--store", store, eid], ["episodes", "--store", store]):
        res = runner.invoke(app, [*cmd, "--json"])
        assert res.exit_code == 0, res.output
        strict(res.output)
    res = runner.invoke(app, ["sim", "--compare", "--json", "--speed-kmh", "30"])
    strict(res.output)
    # what the commands print goes through one encoder: no value JSON lacks gets out
    from scpipeline.app import options

    text = options.json_text(
        {"share": float("nan"), "pet_s": [float("inf"), -float("inf")], "n": np.int64(3)}
    )
    assert strict(text) == {"share": None, "pet_s": ["inf", "-inf"], "n": 3}


def test_a_mistyped_option_is_one_error_line_with_the_close_match(demo_dir: Path) -> None:
    store = str(demo_dir / "store")
    cases = {
        ("episodes", "--stor", store): "error: scpipe episodes: no such option --stor "
        "(did you mean --store?); see scpipe episodes --help",
        ("report", "--store", store, "--out", "x", "--mcap-case"): "error: scpipe report: no "
        "such option --mcap-case (did you mean --mcap-cases?); see scpipe report --help",
        ("store", "versions", "--store", store, "--jsn"): "error: scpipe store versions: no "
        "such option --jsn (did you mean --json?); see scpipe store versions --help",
    }
    for args, line in cases.items():
        res = runner.invoke(app, list(args), prog_name="scpipe")
        assert res.exit_code == 2, args
        assert res.output.splitlines() == [line], res.output
    for args in (["report", "--store", store], ["sim", "--speed-kmh", "fast"], ["nosuch"]):
        res = runner.invoke(app, args, prog_name="scpipe")
        assert res.exit_code == 2, args
        lines = res.output.splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: scpipe"), res.output
        assert "Usage:" not in res.output and "--help" in lines[0]
    res = runner.invoke(app, ["store"], prog_name="scpipe")  # a bare group shows its help
    assert "Usage: scpipe store" in res.output and "versions" in res.output


def test_store_versions_names_the_generation_and_the_commit_times(demo_dir: Path) -> None:
    store = Store(demo_dir / "store")
    res = runner.invoke(app, ["store", "versions", "--store", str(demo_dir / "store")])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    generation = store.snapshot().version
    assert re.fullmatch(
        rf"generation {generation} at \d{{4}}-\d\d-\d\d \d\d:\d\d:\d\d UTC "
        r"\(the version of _parts\)",
        lines[0],
    ), lines[0]
    assert f"  {generation - 1} at " in res.output  # the earlier ones, for --as-of
    versions = store.versions()
    for table in ("episodes", "replays"):
        assert any(line.startswith(f"  {table}: {versions[table]} at ") for line in lines)
    res = runner.invoke(app, ["store", "versions", "--store", str(demo_dir / "store"), "--json"])
    assert json.loads(res.output) == versions


def test_sim_says_what_it_ran() -> None:
    res = runner.invoke(
        app, ["sim", "--speed-kmh", "45", "--limit-kmh", "50", "--hv", "constant", "--seed", "7"]
    )
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert lines[0] == (
        "initial speed 45 km/h, limit 50 km/h, truck constant, seed 7, population default"
    )
    assert any(line.startswith("AV peak decel (m/s^2) ") for line in lines)


def test_whatif_explains_a_negative_pet_without_a_collision(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from scpipeline.app import cli

    logged = {"algorithm": "rss", "pet_s": -0.11, "collision": True}
    apart = {"algorithm": "sc", "hv_mode": "log", "pet_s": -0.08, "collision": False}
    later = {"algorithm": "sc", "hv_mode": "reactive", "pet_s": 2.1, "collision": False}
    cli._print_whatif({"episode_id": "e1", "logged": logged, "replays": [apart, later]})
    lines = capsys.readouterr().out.splitlines()
    assert lines[-1].startswith("pet_s < 0 without a collision (sc/log): both vehicles were in")
    cli._print_whatif({"episode_id": "e1", "logged": logged, "replays": [later]})
    assert "pet_s < 0" not in capsys.readouterr().out


def test_whatif_says_why_an_episode_has_no_replays(capsys: pytest.CaptureFixture[str]) -> None:
    from scpipeline.app import cli

    failed = {"algorithm": "sc", "failed": True, "tta_s": 2.5}
    cli._print_whatif({"episode_id": "e1", "logged": failed, "replays": []})
    out = capsys.readouterr().out.splitlines()
    assert any(line.startswith("no replays: the interaction failed") for line in out), out
    cli._print_whatif({"episode_id": "e1", "logged": {**failed, "failed": False}, "replays": []})
    out = capsys.readouterr().out.splitlines()
    assert "no replays: none stored (scpipe replay adds them)" in out
    later = {"algorithm": "sc", "hv_mode": "log", "pet_s": 2.1, "collision": False}
    cli._print_whatif({"episode_id": "e1", "logged": failed, "replays": [later]})
    assert "no replays" not in capsys.readouterr().out
