"""The command line against what it must not trust or must not load: hostile store strings and
`--where` conditions (built here, at test time), the exit codes of refused input, and the
modules a command imports."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

sys.path.insert(0, str(Path(__file__).parent))

import _recordings as rec
from _fake_store import make_fake_store

from scpipeline.app.cli import app
from scpipeline.replay import whatif

runner = CliRunner()

#: Subject ids (and so episode ids) that would break or forge lines if printed raw.
FORGED = "S01\nerror: forged"
ESCAPE = "S02\x1b[2J\u202e"


@pytest.fixture(scope="module")
def hostile_store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fake_store(
        tmp_path_factory.mktemp("hostile") / "s",
        subject_ids=[FORGED, ESCAPE],
        with_eeg=False,
        with_replays=False,
        with_quarantine=False,
    )


def _refusal(output: str) -> str:
    """The one line of a refused command (the test fails on anything else)."""
    lines = output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), output[:500]
    return lines[0]


def test_episode_ids_are_printed_escaped(hostile_store: Path) -> None:
    res = runner.invoke(app, ["episodes", "--store", str(hostile_store)])
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    assert len(lines) == 1 + 18 + 1  # heading, 2 subjects x 9 episodes, count
    assert not any(line.startswith("error:") for line in lines)
    assert "\x1b" not in res.output and "\u202e" not in res.output
    assert any(line.startswith("S01\\nerror: forged-sess/") for line in lines)
    assert any(line.startswith("S02\\x1b[2J\\u202e-sess/") for line in lines)
    # the JSON keeps them as they are
    res = runner.invoke(app, ["episodes", "--store", str(hostile_store), "--json"])
    ids = {r["episode_id"] for r in json.loads(res.output)}
    assert f"{FORGED}-sess/00" in ids and f"{ESCAPE}-sess/00" in ids


def test_whatif_of_an_episode_prints_its_id_escaped(hostile_store: Path) -> None:
    res = runner.invoke(app, ["whatif", "--store", str(hostile_store), f"{FORGED}-sess/00"])
    assert res.exit_code == 0, res.output
    assert res.output.splitlines()[0].startswith("episode S01\\nerror: forged-sess/00 ")
    assert not any(line.startswith("error:") for line in res.output.splitlines())
    res = runner.invoke(app, ["whatif", "--store", str(hostile_store), "no\nsuch"])
    assert res.exit_code == 2 and "'no\\nsuch'" in _refusal(res.output)


@pytest.mark.parametrize(
    "where, why",
    [
        (" OR ".join(["danger"] * 12_000), "characters long; at most 10,000"),
        (" OR ".join(["danger"] * 3_000), "characters long; at most 10,000"),
        ("initial_speed_kmh" + " + 1" * 2_000 + " > 0", "operators"),
        ("(" * 40 + "danger" + ")" * 40, "parentheses nested 40 deep; at most 32"),
    ],
    ids=["12000-or-terms", "3000-or-terms", "2000-operators", "40-parentheses"],
)
def test_where_beyond_the_limits_is_refused_in_one_short_line(
    hostile_store: Path, where: str, why: str
) -> None:
    for cmd in (["episodes"], ["whatif"]):
        res = runner.invoke(app, [*cmd, "--store", str(hostile_store), "--where", where])
        assert res.exit_code == 2, (cmd, res.output[:300])
        line = _refusal(res.output)
        assert why in line and len(line) < 300, line
        assert line.startswith("error: cannot evaluate --where '")


def test_where_up_to_the_limits_runs(hostile_store: Path) -> None:
    terms = " OR ".join(["initial_speed_kmh > 0"] * 75)  # 149 operators
    nested = "(" * whatif.WHERE_MAX_DEPTH + "danger OR NOT danger" + ")" * whatif.WHERE_MAX_DEPTH
    for where in (terms, nested):
        res = runner.invoke(app, ["episodes", "--store", str(hostile_store), "--where", where])
        assert res.exit_code == 0, res.output[:300]
        assert res.output.splitlines()[-1].startswith("18 episodes where ")


def test_store_commands_refuse_a_missing_store_with_exit_code_2(tmp_path: Path) -> None:
    nope = str(tmp_path / "nope")
    for cmd in (["store", "vacuum"], ["store", "optimize"], ["store", "versions"]):
        res = runner.invoke(app, [*cmd, "--store", nope])
        assert res.exit_code == 2, (cmd, res.output)
        line = _refusal(res.output)
        assert "no store at" in line and "Store.create" not in line
    res = runner.invoke(app, ["store", "migrate", nope, str(tmp_path / "new")])
    assert res.exit_code == 2 and "not a store of the old layout" in _refusal(res.output)
    res = runner.invoke(app, ["fit", "--target-store", nope])
    assert res.exit_code == 2 and "no store at" in _refusal(res.output)


_PROBE = """
import json, sys
from scpipeline.app.cli import app
sys.argv = ["scpipe", *json.loads(sys.argv[1])]
try:
    app()
except SystemExit:
    pass
print(json.dumps(sorted(sys.modules)), file=sys.stderr)
"""


def _modules_after(args: list[str]) -> set[str]:
    """The modules a ``scpipe ARGS`` process has loaded when the command is done."""
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, json.dumps(args)],
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    )
    return set(json.loads(out.stderr.strip().splitlines()[-1]))


#: What a command that neither draws nor builds a report never loads.
HEAVY = ("matplotlib", "statsmodels", "patsy", "scpipeline.report", "scpipeline.viz")


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if m.startswith(HEAVY))


def test_version_loads_no_library(tmp_path: Path) -> None:
    modules = _modules_after(["--version"])
    assert "scpipeline.app.cli" in modules
    assert not _heavy(modules)
    assert not {"numpy", "pandas", "polars", "scipy", "deltalake"} & modules


def test_episodes_loads_neither_matplotlib_statsmodels_nor_the_report(
    hostile_store: Path,
) -> None:
    modules = _modules_after(["episodes", "--store", str(hostile_store)])
    assert "scpipeline.replay.whatif" in modules and "polars" in modules  # it did run
    assert not _heavy(modules), _heavy(modules)


def test_sim_loads_matplotlib_only_to_draw(tmp_path: Path) -> None:
    modules = _modules_after(["sim", "--json"])
    assert "scpipeline.explore.sim" in modules and not _heavy(modules), _heavy(modules)
    png = tmp_path / "fig11.png"
    assert "matplotlib" in _modules_after(["sim", "--plot", str(png)]) and png.is_file()


def test_ingest_of_a_log_without_eeg_loads_no_eeg_filters(tmp_path: Path) -> None:
    """scipy.signal (about a second to import) is loaded by the EEG band power when a log
    has EEG (tests/test_eeg.py, tests/test_ingest.py), not by every process that imports
    ingest."""
    log = rec.write_session(rec.build_session(plan=rec.DEFAULT_PLAN[:1], eeg=False), tmp_path)
    modules = _modules_after(["ingest", str(log), "--store", str(tmp_path / "store")])
    assert "scpipeline.ingest.eeg" in modules and (tmp_path / "store" / "episodes").is_dir()
    assert "scipy.signal" not in modules
