"""Tests of the report builder (scpipeline.report.build, its sections, tables3, figures, html)."""

from __future__ import annotations

import csv
import html
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import markdown_it
import numpy as np
import pandas as pd
import polars as pl
import pytest

sys.path.insert(0, str(Path(__file__).parent))

import _fake_store
from _fake_store import make_fake_store
from _shared import StoreCopy
from typer.testing import CliRunner

from scpipeline.app.cli import app
from scpipeline.common import outcome_frames, paramfile
from scpipeline.core import params
from scpipeline.core.params import Params
from scpipeline.report import build, tables3
from scpipeline.report.stats import mixed
from scpipeline.store import Store

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
XSS = "<script>alert(1)</script>"
CHROMIUM = Path("/usr/bin/chromium")


# fake_store, fake_report: the session's fake store and its full report (tests/conftest.py).


@pytest.fixture
def report(fake_report: _fake_store.FakeReport) -> build.ReportResult:
    """The session's full report of the fake store (read-only)."""
    return fake_report.result


#: Hostile subject ids: one that is HTML, and ones a spreadsheet would read as formulas.
FORMULAS = ('=HYPERLINK("http://x","y")', "+SUM(1;2)", "-2+3", "@cmd", "\tx", "\ry")
#: The sections that show a store's subject and episode ids, on the page, in summary.md or
#: in their tables (Data, Fig. 11, EEG's agreement per subject, Replication's claims on the
#: cases, Provenance's manifest of the logs); the others show counts, models and figures.
#: Without replays the counterfactuals show none (their cases are those replayed).
HOSTILE_SECTIONS = ("data", "replication", "fig11", "eeg", "provenance")


@pytest.fixture(scope="module")
def hostile(tmp_path_factory: pytest.TempPathFactory) -> build.ReportResult:
    """The report (:data:`HOSTILE_SECTIONS`) of a small fake store whose subject ids are
    :data:`XSS`, the :data:`FORMULAS` and a negative number; its Fig. 11 cases are an
    episode of the HTML subject and one of the first formula subject (so summary.md shows
    them too)."""
    root = tmp_path_factory.mktemp("hostile")
    ids = [XSS, *FORMULAS, "-5"]
    store = make_fake_store(root / "s", seed=5, subject_ids=ids, with_replays=False)
    episodes = Store(store).read("episodes")["episode_id"].to_list()
    cases = [sorted(e for e in episodes if e.startswith(sid))[0] for sid in (XSS, FORMULAS[0])]
    return build.build_report(store, root / "out", cases=cases, sections=HOSTILE_SECTIONS)


def _valid_png(path: Path) -> bool:
    data = path.read_bytes()
    if not data.startswith(PNG_MAGIC) or data[12:16] != b"IHDR":
        return False
    w, h = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    return w > 0 and h > 0 and data.endswith(b"IEND\xaeB`\x82")


# ------------------------------------------------------------------------------ Table 3


def test_table3_equals_independent_recount(fake_store: Path, report: build.ReportResult) -> None:
    ep = Store(fake_store).read("episodes").to_pandas()
    got = pd.read_csv(report.out_dir / "tables" / "table3.csv").set_index("algorithm")
    assert list(got.index) == ["sc", "rss", "nosc"]
    failed = ep["failed"].astype(bool)
    n_failed = ep[failed].groupby("algorithm").size().reindex(got.index, fill_value=0)
    assert (got["failed"] == n_failed).all()
    got = got.reindex(sorted(got.index))
    e = ep[~failed]
    totals = e.groupby(["algorithm", "speed_bin"]).size().unstack(fill_value=0)
    danger = e[e["danger"].astype(bool)].groupby(["algorithm", "speed_bin"]).size()
    danger = danger.unstack(fill_value=0).reindex(index=totals.index, columns=totals.columns)
    danger = danger.fillna(0).astype(int)
    for b, key in (("Low", "low"), ("LowMid", "lowmid"), ("Mid", "mid"), ("High", "high")):
        assert (got[f"total_{key}"] == totals[b]).all()
        assert (got[f"danger_{key}"] == danger[b]).all()
    assert (got["danger_low_lowmid"] == danger["Low"] + danger["LowMid"]).all()
    assert (got["danger_mid_high"] == danger["Mid"] + danger["High"]).all()
    stops = e.groupby("algorithm")["full_stop"].sum()
    assert (got["full_stop"] == stops.reindex(got.index)).all()
    assert (got["n_effective"] == e.groupby("algorithm").size().reindex(got.index)).all()
    rate = e.groupby("algorithm")["danger"].mean().reindex(got.index)
    assert np.allclose(got["danger_rate"], rate)
    assert (got["danger_ci_low"] <= got["danger_rate"]).all()
    assert (got["danger_rate"] <= got["danger_ci_high"]).all()
    tests = pd.read_csv(report.out_dir / "tables" / "table3_tests.csv")
    assert set(zip(tests["outcome"], tests["b"], strict=True)) == {
        ("danger", "rss"), ("danger", "nosc"), ("full_stop", "rss"), ("full_stop", "nosc"),
    }  # fmt: skip
    assert tests["p_value"].between(0, 1).all()


def test_table3_clustered_tests_beside_fisher(fake_store: Path, report: build.ReportResult) -> None:
    """The subject-clustered tests compare the same events as Fisher's, and the report and
    summary.md show them."""
    fisher = pd.read_csv(report.out_dir / "tables" / "table3_tests.csv")
    gee = pd.read_csv(report.out_dir / "tables" / "table3_clustered_tests.csv")
    key = ["outcome", "a", "b", "k_a", "n_a", "k_b", "n_b"]
    assert sorted(map(tuple, gee[key].to_numpy().tolist())) == sorted(
        map(tuple, fisher[key].to_numpy().tolist())
    )
    ep = Store(fake_store).read("episodes").to_pandas()
    assert (gee["subjects"] == ep.loc[~ep["failed"].astype(bool), "subject_id"].nunique()).all()
    ok = gee["note"].isna() | (gee["note"].astype(str) == "")
    assert ok.any()
    assert gee.loc[ok, "p_value"].between(0, 1).all()
    assert (gee.loc[~ok, "p_value"].isna()).all()
    page = (report.out_dir / "index.html").read_text()
    assert "clustered by subject (GEE)" in page
    assert "clustered by subject (GEE" in (report.out_dir / "summary.md").read_text()


def test_outcome_class_and_transitions() -> None:
    ep = pd.DataFrame(
        {
            "episode_id": ["a", "b", "c", "d"],
            "algorithm": ["rss", "rss", "sc", "nosc"],
            "danger": [True, False, False, True],
            "full_stop": [False, True, False, True],
            "failed": [False, False, False, True],
        }
    )
    assert list(outcome_frames.outcome_class(ep)) == ["danger", "full_stop", "safe", "danger"]
    rp = pd.DataFrame(
        {
            "episode_id": ["a", "a", "b", "c", "d"],
            "algorithm": ["sc", "sc", "sc", "sc", "sc"],
            "hv_mode": ["log", "reactive", "log", "log", "log"],
            "invalid_reason": ["", "", "", "bad", ""],
            "danger": [False, True, False, False, False],
            "full_stop": [False, False, False, False, False],
        }
    )
    tr = outcome_frames.transition_table(ep, rp)
    pos = tr[tr["n"] > 0]
    got = set(
        zip(pos["hv_mode"], pos["logged_algorithm"], pos["logged_class"], pos["replayed_class"],
            pos["n"], strict=True)
    )  # fmt: skip
    # c is invalid, d is a failed interaction: both excluded
    assert got == {
        ("log", "rss", "danger", "safe", 1),
        ("log", "rss", "full_stop", "safe", 1),
        ("reactive", "rss", "danger", "danger", 1),
    }
    # every class pair present per (algorithm, hv_mode, logged algorithm)
    assert len(tr) == 2 * 9


# ------------------------------------------------------------------------------ full build


def test_counterfactuals_count_what_they_leave_out() -> None:
    """Each replayed cell says n valid of n_total; the paired comparison keeps only the
    interactions valid for every algorithm; every replay left out is named with why."""
    ep = pd.DataFrame(
        {
            "episode_id": ["a", "b", "c", "d"],
            "algorithm": ["sc", "rss", "nosc", "sc"],
            "danger": [False, True, False, False],
            "full_stop": [False, False, True, False],
            "failed": [False, False, False, True],
        }
    )
    runs = [(e, alg) for e in "abcd" for alg in ("sc", "rss")]
    bad = {("b", "sc"): "logged truck trajectory ends before the interaction does"}
    rp = pd.DataFrame(
        {
            "episode_id": [e for e, _ in runs],
            "algorithm": [alg for _, alg in runs],
            "hv_mode": "log",
            "invalid_reason": [bad.get(r, "") for r in runs],
            "danger": [e == "a" and alg == "rss" for e, alg in runs],
            "full_stop": False,
        }
    )
    summ = tables3.counterfactual_summary(ep, rp).set_index(["source", "algorithm"])
    assert summ.loc[("replay", "sc"), ["n", "n_total", "n_invalid"]].tolist() == [2, 3, 1]
    assert summ.loc[("replay", "rss"), ["n", "n_total", "n_invalid"]].tolist() == [3, 3, 0]
    assert summ.loc[("replay", "rss"), "danger_rate"] == pytest.approx(1 / 3)
    paired = tables3.counterfactual_paired(ep, rp).set_index("algorithm")
    assert (paired["n"] == 2).all() and (paired["n_episodes"] == 3).all()  # a and c
    assert paired.loc["rss", "danger_rate"] == pytest.approx(1 / 2)
    stale = pd.DataFrame(
        {"episode_id": ["e"], "algorithm": ["sc"], "hv_mode": ["log"], "why": ["needs a replay"]}
    )
    gone = tables3.excluded_replays(ep, rp, stale)
    assert list(zip(gone["episode_id"], gone["algorithm"], strict=True)) == [
        ("b", "sc"), ("d", "rss"), ("d", "sc"), ("e", "sc"),
    ]  # fmt: skip
    assert gone["why"].iloc[0] == bad[("b", "sc")]
    assert gone["why"].iloc[1].startswith("the logged interaction failed")


def test_replays_of_two_parameter_sets_are_refused_or_shown_apart(
    fake_store: Path, store_copy: StoreCopy, tmp_path: Path
) -> None:
    """A report does not pool replays of two parameter sets: it refuses, naming both and
    the ways out, before writing anything; with allow_mixed each set has its own tables."""
    root = store_copy(fake_store)
    st = Store(root)
    other = "ffff0000ffff0000"
    rp = st.read("replays").with_columns(
        pl.when(pl.col("hv_mode") == "reactive")
        .then(pl.lit(other))
        .otherwise(pl.col("params_hash"))
        .alias("params_hash")
    )
    st.write_part("replays", {"replays": rp}, {"kind": "replay"})
    with pytest.raises(build.ReportMixedError) as err:
        build.build_report(root, tmp_path / "refused")
    msg = str(err.value)
    assert "abcd1234abcd1234" in msg and other in msg
    assert "scpipe replay" in msg and "--allow-mixed" in msg
    assert not (tmp_path / "refused" / "index.html").exists()
    res = build.build_report(
        root, tmp_path / "apart", allow_mixed=True, sections=("counterfactuals",)
    )
    tables_dir = res.out_dir / "tables"
    effective = st.read("episodes").filter(~pl.col("failed"))["episode_id"].to_list()
    assert not (tables_dir / "counterfactuals.csv").exists()
    for h in ("abcd1234abcd1234", other):
        summ = pd.read_csv(tables_dir / f"counterfactuals_{h}.csv", keep_default_na=False)
        replayed = summ[summ["source"] == "replay"]
        modes = set(rp.filter(pl.col("params_hash") == h)["hv_mode"])
        assert set(replayed["hv_mode"]) == modes and (h == other) == (modes == {"reactive"})
        mine = rp.filter((pl.col("params_hash") == h) & pl.col("episode_id").is_in(effective))
        assert replayed["n_total"].sum() == mine.height
    page = (res.out_dir / "index.html").read_text()
    assert "2 parameter sets" in page and f"Parameter set {other}" in page


def test_report_builds_with_every_section(report: build.ReportResult) -> None:
    assert report.errors == ()
    assert report.index_html.is_file() and report.summary_md.is_file()
    names = {p.name for p in report.figures}
    for f in ("fig10", "fig11", "fig12", "fig13", "fig14", "counterfactuals", "fidelity"):
        assert f"{f}.png" in names
    for p in report.figures:
        assert p.is_file() and _valid_png(p), p
    tables = {p.name for p in report.tables}
    for t in ("table3", "lmm", "rank_tests", "group_lmm", "means_by_bin", "transitions", "eeg"):
        assert f"{t}.csv" in tables
    text = report.index_html.read_text()
    assert "This section failed" not in text
    assert "Not available" not in text
    assert text.count('src="data:image/png;base64,') == len(report.figures)
    assert len(report.cases) == 3
    assert "Agreement rate" in text and "scpipeline version" in text
    assert "hv_safety_form" in text and "table1_form" in text
    # convergence stated for every model
    conv = pd.read_csv(report.out_dir / "tables" / "convergence.csv")
    assert len(conv) == 3 * 8 and "converged" in conv.columns
    # the known rating effect shows: SC above noSC on 'safe'
    lmm = pd.read_csv(report.out_dir / "tables" / "lmm.csv")
    row = lmm[(lmm["item"] == "safe") & (lmm["contrast"] == "sc-nosc")].iloc[0]
    assert row["estimate"] > 0.5 and row["p_holm"] < 0.05
    # transitions sum to the valid replays of effective episodes
    tr = pd.read_csv(report.out_dir / "tables" / "transitions.csv")
    assert (tr["n"] >= 0).all()
    # html escaping of quarantine reasons from the data
    assert "non-monotonic stamp &lt;b&gt;" in text


# ------------------------------------------------------------------------------ sections


def _section_html(page: str, anchor: str) -> str:
    """The ``<section>`` of ``anchor`` on ``page``."""
    m = re.search(rf'<section id="{anchor}">.*?</section>', page, re.S)
    assert m is not None, anchor
    return m.group(0)


def _md_part(md: str, heading: str) -> str:
    """The part of summary.md under ``## heading`` (to the next such heading)."""
    start = md.index(f"\n## {heading}\n")
    end = md.find("\n## ", start + 1)
    return md[start : end + 1 if end >= 0 else len(md)]


def test_a_section_built_alone_is_as_in_the_full_build(
    fake_store: Path, report: build.ReportResult, tmp_path: Path
) -> None:
    """Counterfactuals show the cases Fig. 11 chooses: built without Fig. 11, they are the
    same; the page and summary.md say which sections were left out, and how to build them."""
    shown = ("counterfactuals", "table3")  # not in page order: shown in page order
    r = build.build_report(
        fake_store, tmp_path / "r", sections=shown, case_files=_fake_store.case_file
    )
    assert r.errors == () and r.cases == report.cases
    page, full = r.index_html.read_text(), report.index_html.read_text()
    assert re.findall(r'<section id="([^"]+)"', page) == ["table3", "counterfactuals"]
    for anchor in shown:
        assert _section_html(page, anchor) == _section_html(full, anchor)
    tables = {p.name: p.read_bytes() for p in r.tables}
    full_tables = {p.name: p.read_bytes() for p in report.tables}
    assert {"table3.csv", "cases.csv", "counterfactuals.csv"} <= set(tables)
    assert set(tables) < set(full_tables) and "lmm.csv" not in tables
    for name, data in tables.items():
        assert data == full_tables[name], name
    figures = {p.name: p.read_bytes() for p in r.figures}
    assert {"counterfactuals.png", "fidelity.png"} <= set(figures)
    assert all(data == (report.out_dir / "figures" / n).read_bytes() for n, data in figures.items())
    assert sorted(p.name for p in (r.out_dir / "mcap").iterdir()) == sorted(
        p.name for p in (report.out_dir / "mcap").iterdir()
    )
    assert r.episodes_html.read_bytes() == report.episodes_html.read_bytes()
    md, full_md = r.summary_md.read_text(), report.summary_md.read_text()
    for heading in ("Table 3", "Counterfactuals"):
        assert _md_part(md, heading) == _md_part(full_md, heading)
    assert "## Figs. 12-13" not in md and "## Provenance" not in md
    said = (
        "Sections left out of this build (--section table3 --section counterfactuals): "
        + "; ".join(f"{t} ({a})" for a, t in build.SECTIONS if a not in shown)
        + ". scpipe report without --section builds every section; --section NAME "
        "(repeatable) builds the ones named."
    )

    def header(text: str) -> str:  # what it was built from, the missing inputs ...
        return text[text.index("<h1>") : text.index("<nav>")]

    assert header(page) == header(full) + f'<p class="missing">{html.escape(said)}</p>'
    assert said in md
    assert "Sections left out" not in full and "Sections left out" not in full_md


def test_an_unknown_section_is_an_error_before_writing(fake_store: Path, tmp_path: Path) -> None:
    earlier = tmp_path / "earlier"  # a previous report, whose tables a build replaces
    (earlier / "tables").mkdir(parents=True)
    (earlier / build.MARKER).write_text("")
    (earlier / "tables" / "table3.csv").write_text("earlier")
    with pytest.raises(build.ReportSectionError) as err:
        build.build_report(fake_store, earlier, sections=["table3", "fig99", "Data"])
    msg = str(err.value)
    assert msg.startswith("--section fig99, Data: no such section of the report; ")
    assert msg.endswith("the sections are " + ", ".join(build.SECTION_NAMES))
    assert sorted(p.name for p in earlier.rglob("*")) == [build.MARKER, "table3.csv", "tables"]
    assert (earlier / "tables" / "table3.csv").read_text() == "earlier"


def test_the_sections_left_out_are_named_in_page_order() -> None:
    assert build.left_out_text([]) == ""  # a full build says nothing
    said = build.left_out_text(build.SECTIONS)  # sections=(): the header and episodes.html
    assert said.startswith("Sections left out of this build (no section): Data (data); ")
    assert "; Provenance (provenance). scpipe report without --section builds" in said
    assert build.check_sections(()) == () and build.check_sections(None) == build.SECTION_NAMES
    assert build.check_sections(["provenance", "data", "data"]) == ("data", "provenance")


def test_scpipe_report_section_builds_the_sections_named(fake_store: Path, tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "r"
    cmd = ["report", "--store", str(fake_store), "--out", str(out)]
    res = runner.invoke(app, [*cmd, "--section", "table3", "--section", "data"])
    assert res.exit_code == 0, res.output
    page = (out / "index.html").read_text()
    assert re.findall(r'<section id="([^"]+)"', page) == ["data", "table3"]
    assert (
        "Sections left out of this build (--section data --section table3): Replication "
        "(replication);" in (out / "summary.md").read_text()
    )
    tables = {p.name for p in (out / "tables").iterdir()}
    assert "table3.csv" in tables and not tables & {"lmm.csv", "manifest.csv", "eeg.csv"}
    bad = runner.invoke(app, ["report", "--store", str(fake_store), "--out", str(tmp_path / "b"),
                              "--section", "nope"])  # fmt: skip
    assert bad.exit_code == 2
    lines = bad.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: --section nope: no such section")
    assert not (tmp_path / "b").exists()


@pytest.mark.slow
def test_a_failed_secondary_fit_leaves_out_that_item_only(
    fake_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real = mixed.item_by_bin

    def singular_for_safe(d: pd.DataFrame, item: str, **kw: Any) -> mixed.BinAnalysis:
        if item == "safe":
            raise np.linalg.LinAlgError("Singular matrix")
        return real(d, item, **kw)

    monkeypatch.setattr(mixed, "item_by_bin", singular_for_safe)
    r = build.build_report(fake_store, tmp_path / "r", sections=("questionnaires",))
    assert r.errors == ()
    text = r.index_html.read_text()
    assert "item_by_bin (simple effects)/safe: LinAlgError: Singular matrix" in text
    conv = pd.read_csv(r.out_dir / "tables" / "convergence.csv", keep_default_na=False)
    assert len(conv) == 3 * 8  # still one row per model and item
    bad = conv[~conv["converged"].astype(bool)]
    assert list(zip(bad["model"], bad["item"], strict=True)) == [
        ("item_by_bin (simple effects)", "safe")
    ]
    assert bad["warnings"].iloc[0] == "fit failed: LinAlgError: Singular matrix"
    assert "1 not converged" in text
    means = pd.read_csv(r.out_dir / "tables" / "means_by_bin.csv")
    assert "safe" not in set(means["item"]) and means["item"].nunique() == 7
    summary = pd.read_csv(r.out_dir / "tables" / "questionnaire_summary.csv").set_index("item")
    assert not summary.loc["safe", "converged"] and summary["converged"].sum() == 7
    assert "group_lmm.csv" in {p.name for p in r.tables}


@pytest.mark.slow
def test_a_failed_primary_fit_leaves_the_item_out_of_every_analysis(
    fake_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_all, real_one = mixed.items_lmm, mixed.item_lmm

    def items_lmm(d: pd.DataFrame, items: list[str], **kw: Any) -> pd.DataFrame:
        if "worried" in items:
            raise ValueError("worried cannot be fitted")
        return real_all(d, items, **kw)

    def item_lmm(d: pd.DataFrame, item: str, **kw: Any) -> mixed.ItemModel:
        if item == "worried":
            raise ValueError("worried cannot be fitted")
        return real_one(d, item, **kw)

    monkeypatch.setattr(mixed, "items_lmm", items_lmm)
    monkeypatch.setattr(mixed, "item_lmm", item_lmm)
    r = build.build_report(fake_store, tmp_path / "r", sections=("questionnaires",))
    assert r.errors == ()
    text = r.index_html.read_text()
    assert "Left out of the primary analysis (fit failed): worried;" in text
    lmm = pd.read_csv(r.out_dir / "tables" / "lmm.csv")
    assert "worried" not in set(lmm["item"]) and lmm["item"].nunique() == 7
    conv = pd.read_csv(r.out_dir / "tables" / "convergence.csv", keep_default_na=False)
    # the failed primary fit first, then three models for each of the other items
    assert list(conv.iloc[0][["model", "item"]]) == ["items_lmm (primary)", "worried"]
    assert len(conv) == 1 + 3 * 7
    assert set(conv.loc[conv["item"] == "worried", "model"]) == {"items_lmm (primary)"}


def test_no_item_fitted_is_said_in_place(
    fake_store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def never(d: pd.DataFrame, item: object, **kw: Any) -> None:
        raise ValueError("no fit")

    monkeypatch.setattr(mixed, "items_lmm", never)
    monkeypatch.setattr(mixed, "item_lmm", never)
    r = build.build_report(fake_store, tmp_path / "r", sections=("questionnaires",))
    assert r.errors == ()
    assert "No item could be fitted: ValueError: no fit;" in r.index_html.read_text()
    assert "lmm.csv" not in {p.name for p in r.tables}


def test_parameter_block_reads_back_as_the_parameter_set(report: build.ReportResult) -> None:
    text = report.index_html.read_text()
    m = re.search(r"<summary>Full parameter set \(TOML\)</summary><pre>(.*?)</pre>", text, re.S)
    assert m is not None
    block = html.unescape(m.group(1))
    assert block == paramfile.dumps(Params())  # what `scpipe params show` prints
    assert params.from_dict(tomllib.loads(block)) == Params()
    said = "Parameters: the defaults (the store records no parameter set)"
    assert f"{said}; hash {paramfile.params_hash(Params())}." in text


@pytest.mark.slow
def test_fig11_explicit_cases(fake_store: Path, tmp_path: Path) -> None:
    ep = Store(fake_store).read("episodes").to_pandas()
    ids = [*ep["episode_id"][:2]]
    r = build.build_report(fake_store, tmp_path / "r", cases=ids, sections=("fig11",))
    assert r.cases == tuple(ids)
    assert "cases requested on the command line" in r.index_html.read_text()


@pytest.mark.slow
def test_byte_identical_builds(
    fake_store: Path, report: build.ReportResult, tmp_path: Path
) -> None:
    r2 = _fake_store.build_fake_report(fake_store, tmp_path / "again").result  # as report

    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in root.rglob("*") if p.is_file()}

    a, b = files(report.out_dir), files(r2.out_dir)
    assert sorted(a) == sorted(b)
    for k in a:
        assert a[k] == b[k], k


@pytest.mark.slow
def test_missing_cells_build_and_say_so(tmp_path: Path) -> None:
    store = make_fake_store(
        tmp_path / "s", seed=3, n_subjects=6, drop_rss_for=("S05",), with_eeg=False,
        with_replays=False, with_quarantine=False,
    )  # fmt: skip
    r = build.build_report(store, tmp_path / "out")
    assert r.errors == ()
    text = r.index_html.read_text()
    assert "eeg_bandpower: missing" in " ".join(r.missing)
    assert "replays: missing" in " ".join(r.missing)
    assert "Not available: table &#x27;eeg_bandpower&#x27; is missing" in text
    assert "Not available: table &#x27;replays&#x27; is missing" in text
    assert "Subjects missing an algorithm: S05" in text
    assert "Missing inputs" in r.summary_md.read_text()
    # An empty quarantine is not a missing input.
    assert not any(m.startswith("quarantine") for m in r.missing)
    assert "no quarantined data" in text
    t3 = pd.read_csv(r.out_dir / "tables" / "table3.csv")
    assert len(t3) == 3
    for p in r.figures:
        assert _valid_png(p)
    assert "fig14.png" not in {p.name for p in r.figures}
    # every embedded <img> has a file counterpart
    assert text.count("<img ") == len(r.figures)


def test_empty_store_builds(tmp_path: Path) -> None:
    Store.create(tmp_path / "empty")
    r = build.build_report(tmp_path / "empty", tmp_path / "out")
    assert r.errors == ()
    assert "episodes: missing" in r.missing
    assert r.index_html.read_text().count("Not available") >= 5


@pytest.mark.slow
def test_html_escaping(hostile: build.ReportResult) -> None:
    r = hostile
    assert r.errors == ()
    assert any(c.startswith(XSS) for c in r.cases)  # a Fig. 11 case: in summary.md too
    text = r.index_html.read_text()
    assert XSS not in text
    for anchor in ("data", "replication", "fig11", "provenance"):  # each shows the id
        assert html.escape(XSS) in _section_html(text, anchor), anchor
    assert "<script" not in text.lower()
    runs = r.episodes_html.read_text()  # the browser: a row per episode, its subject id
    assert XSS not in runs and html.escape(XSS) in runs
    md = r.summary_md.read_text()
    for entity in ("&lt;", "&gt;", "&amp;"):  # text, never entities
        assert entity not in md
    rendered = markdown_it.MarkdownIt("commonmark").enable("table").render(md)
    assert "<script" not in rendered  # summary.md has no HTML of its own
    assert html.escape(XSS) in rendered  # the id is there, as text


def test_summary_md_header_keeps_store_text_as_text(tmp_path: Path) -> None:
    root = tmp_path / "<img src=x onerror=alert(1)>`x"
    Store.create(root)
    r = build.build_report(root, tmp_path / "out")
    md = r.summary_md.read_text()
    span = f"``{Store(root).uri}``"  # a code span of the store's whole location
    assert f"Store {span}, generation " in md
    assert "<img" not in md.replace(span, "")
    assert "- episodes: missing" in md


@pytest.mark.slow
def test_csv_cells_that_start_like_formulas_are_neutralised(hostile: build.ReportResult) -> None:
    r = hostile
    with (r.out_dir / "tables" / "subjects_summary.csv").open(newline="") as f:
        cells = {c for row in csv.reader(f) for c in row}
    for cell in FORMULAS:
        shown = "'" + cell.replace("\r", "\n")  # a carriage return would split the row
        assert cell not in cells and shown in cells, cell
    assert "-5" in cells  # a number stays a number
    for name in ("eeg_agreement", "fig11_cases", "manifest"):  # the other tables of ids
        with (r.out_dir / "tables" / f"{name}.csv").open(newline="") as f:
            cells = {c for row in csv.reader(f) for c in row}
        assert any(c.startswith("'" + FORMULAS[0][:10]) for c in cells), name
    for path in r.tables:
        with path.open(newline="") as f:
            for row in csv.reader(f):
                for cell in row:
                    assert not cell.startswith(("=", "+", "@", "\t", "\r")), (path.name, cell)
                    if cell.startswith("-"):
                        float(cell)  # only numbers start with a minus


def test_csv_safe() -> None:
    for number in ("-1", "-0.5", "+3", "-1e-05", "-inf", "+NaN", "12", "-.5"):
        assert build.csv_safe(number) == number
    for text in ("=1+2", "+a", "-a", "-1+2", "@SUM(A1)", "\t=1", "- 1"):
        assert build.csv_safe(text) == "'" + text
    assert build.csv_safe("\r=1") == "'\n=1"
    assert build.csv_safe("a\r\nb\rc") == "a\nb\nc"
    assert build.csv_safe("sc-rss") == "sc-rss" and build.csv_safe("") == ""


# ------------------------------------------------------------------------------ browser


@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_images_load_in_headless_chromium(report: build.ReportResult, tmp_path: Path) -> None:
    # A copy of the page with a script that records each image's naturalWidth in the DOM.
    probe = tmp_path / "probe.html"
    script = (
        "<script>window.addEventListener('load',function(){var o=[];"
        "document.querySelectorAll('img').forEach(function(i){o.push(i.complete&&"
        "i.naturalWidth>0?'ok':'bad')});document.body.setAttribute('data-imgs',o.join(','));"
        "});</script>"
    )
    probe.write_text(report.index_html.read_text().replace("</body>", script + "</body>"))
    profile = tmp_path / "profile"
    cmd = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", f"--user-data-dir={profile}", "--virtual-time-budget=10000",
        "--dump-dom", probe.as_uri(),
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    m = re.search(r'data-imgs="([^"]*)"', out.stdout)
    assert m is not None, out.stderr[-2000:]
    states = m.group(1).split(",")
    assert len(states) == len(report.figures)
    assert all(s == "ok" for s in states), states
    shutil.rmtree(profile, ignore_errors=True)


@pytest.mark.slow
def test_as_of_rebuilds_the_earlier_report(
    fake_store: Path, report: build.ReportResult, tmp_path: Path
) -> None:
    store_dir = tmp_path / "store"
    shutil.copytree(fake_store, store_dir)
    store = Store(store_dir)
    generation = store.snapshot().version
    versions = pd.read_csv(report.out_dir / "tables" / "store_versions.csv")
    assert versions.iloc[0].to_dict() == {"table": "_parts", "version": generation}
    assert set(versions["table"]) >= {"episodes", "samples", "decisions"}
    store.remove_part("ratings.csv")  # a later change the earlier report must not see
    # the sections that write the tables compared (a section built alone is as in a full
    # build: test_a_section_built_alone_is_as_in_the_full_build)
    shown = ("table3", "questionnaires", "provenance")
    then = build.build_report(store_dir, tmp_path / "then", as_of=generation, sections=shown)
    now = build.build_report(store_dir, tmp_path / "now", sections=("questionnaires",))
    for name in ("table3.csv", "means_by_bin.csv", "manifest.csv"):
        before = (report.out_dir / "tables" / name).read_bytes()
        assert (then.out_dir / "tables" / name).read_bytes() == before, name
    assert not (now.out_dir / "tables" / "means_by_bin.csv").is_file() or (
        (now.out_dir / "tables" / "means_by_bin.csv").read_bytes()
        != (report.out_dir / "tables" / "means_by_bin.csv").read_bytes()
    )
    assert any("ratings" in m for m in now.missing)


# ------------------------------------------------------------------------------ as a reader


def test_every_figure_has_an_svg_beside_its_png(report: build.ReportResult) -> None:
    for png in report.figures:
        svg = png.with_suffix(".svg")
        assert svg.is_file(), svg
        head = svg.read_bytes()[:400]
        assert b"<svg" in head or b"<?xml" in head
        assert f"SVG: figures/{svg.name}" in report.index_html.read_text()


def test_captions_units_and_collapsed_sections(report: build.ReportResult) -> None:
    text = report.index_html.read_text()
    # Fig. 11's caption names both reasons for F = 0 and says which the shown cases reach
    assert "blind zone (F = 0)" in text and "outside the driver&#x27;s field of view" in text
    assert re.search(r"Of the 3 cases shown, \d enters? the blind zone and \d leaves? ", text)
    # Table 3 in the paper's words, with the bins' km/h ranges and the collisions
    for heading in ("Low (&lt; 30 km/h)", "Mid ([40, 50) km/h)", "High (&gt;= 50 km/h)"):
        assert heading in text
    assert "<th>collisions</th>" in text.replace(' class=""', "")
    assert "total_lowmid</th>" not in text
    assert "High [50, 70]" not in text
    # long tables and the manifest are collapsed
    for summary in ("Group A / B contrasts (", "Parts of the store (", "Every model ("):
        assert f"<details><summary>{summary}" in text
    assert "@media print" in text
    t3 = pd.read_csv(report.out_dir / "tables" / "table3.csv")
    assert "collision" in t3.columns


def test_fidelity_histogram_is_not_floored(tmp_path: Path) -> None:
    from matplotlib.figure import Figure

    from scpipeline.report import figures

    captured: list[Figure] = []
    real = figures.style.render

    def keep(fig: Figure) -> figures.style.Drawing:
        captured.append(fig)
        return real(fig)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(figures.style, "render", keep)
        figures.fig_fidelity(np.array([2.3e-13, 4.1e-12, 1e-12, 0.0]))
    ax = captured[0].axes[0]
    lo, hi = ax.get_xlim()
    assert lo <= 2.3e-13 and hi >= 4.1e-12 and hi < 1e-10
    assert "1 exactly 0 m" in ax.get_title() and "4 replays" in ax.get_title()


def test_a_laid_out_figure_is_drawn_once_per_format_with_matplotlibs_own_bytes() -> None:
    import io

    import matplotlib as mpl
    from matplotlib.figure import Figure

    from scpipeline.viz import style

    def drawn() -> Figure:
        with style.figure(4, 3) as fig:
            ax = fig.subplots()
            ax.plot([0, 1, 2], [3, 1, 2], label="a")
            ax.set_title("a title")
            ax.legend(loc="best")
            fig.tight_layout()
            return fig

    fig = drawn()
    draws = 0
    real = Figure.draw

    def counted(self: Figure, renderer: Any) -> None:
        nonlocal draws
        draws += 1
        real(self, renderer)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Figure, "draw", counted)
        mine = style.render(fig)
    assert draws == 2  # one PNG, one SVG: no draw with rendering disabled before each
    # matplotlib's own savefig of the same figure, its placeholder engine kept
    theirs = drawn()
    assert theirs.get_layout_engine() is not None
    png, svg = io.BytesIO(), io.BytesIO()
    with mpl.rc_context(style.RC):
        theirs.savefig(png, format="png", dpi=style.DPI, metadata={"Software": None})
        theirs.savefig(svg, format="svg", metadata={"Date": None, "Creator": None})
    assert mine.png == png.getvalue() and mine.svg == svg.getvalue()


def test_report_refuses_a_file_and_a_foreign_folder(fake_store: Path, tmp_path: Path) -> None:
    f = tmp_path / "README.md"
    f.write_text("mine")
    with pytest.raises(build.ReportPathError, match="is a file"):
        build.build_report(fake_store, f)
    foreign = tmp_path / "foreign"
    (foreign / "figures").mkdir(parents=True)
    (foreign / "figures" / "mine.png").write_bytes(b"keep")
    with pytest.raises(build.ReportPathError, match="no previous report"):
        build.build_report(fake_store, foreign)
    assert (foreign / "figures" / "mine.png").read_bytes() == b"keep"
    assert f.read_text() == "mine"


def test_unknown_case_is_an_error_before_writing(fake_store: Path, tmp_path: Path) -> None:
    with pytest.raises(build.ReportCaseError, match="session-S99/01"):
        build.build_report(fake_store, tmp_path / "r", cases=["session-S99/01"])
    assert not (tmp_path / "r" / "index.html").exists()


@pytest.mark.slow
def test_case_files_are_linked_from_the_counterfactuals(
    fake_store: Path, report: build.ReportResult, tmp_path: Path
) -> None:
    # `report` was built with _fake_store.case_file, which writes the case's id into its file
    text = _section_html(report.index_html.read_text(), "counterfactuals")
    assert len(report.cases) == 3
    for eid in report.cases:
        name = eid.replace("/", "_") + ".mcap"
        data = (report.out_dir / "mcap" / name).read_bytes()
        assert data == _fake_store.CASE_FILE_BYTES + eid.encode()
        assert f'<a href="mcap/{name}">' in text
    # a rebuild without them replaces the set
    again = tmp_path / "r"
    shutil.copytree(report.out_dir, again)
    r2 = build.build_report(fake_store, again, sections=("counterfactuals",))
    assert not list((r2.out_dir / "mcap").glob("*.mcap"))
    assert 'href="mcap/' not in r2.index_html.read_text()


def test_report_progress_counts_every_step(fake_report: _fake_store.FakeReport) -> None:
    calls = fake_report.progress  # those of the build of `report`
    totals = {t for _, _, t in calls}
    assert len(totals) == 1
    (total,) = totals
    assert [d for _, d, _ in calls] == list(range(total + 1))
    assert "Counterfactuals" in [s for s, _, _ in calls]


@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
@pytest.mark.parametrize("layout", ["screen", "print"])
def test_page_in_headless_chromium_at_1400_px_and_in_print(
    report: build.ReportResult, tmp_path: Path, layout: str
) -> None:
    # The print rules applied on screen (headless screenshots have no print emulation):
    # the page must then be no wider than an A4 page (794 px) and show the collapsed tables.
    page = report.index_html.read_text()
    width = 1400
    if layout == "print":
        page, width = page.replace("@media print{", "@media all{"), 794
    script = (
        "<script>window.addEventListener('load',function(){"
        "document.body.setAttribute('data-w',document.documentElement.scrollWidth);"
        "var o=0;document.querySelectorAll('details table').forEach(function(t){"
        "if(t.checkVisibility()){o++}});"
        "document.body.setAttribute('data-open',o);});</script>"
    )
    probe = tmp_path / "probe.html"
    probe.write_text(page.replace("</body>", script + "</body>"))
    profile = tmp_path / "profile"
    cmd = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
        "--hide-scrollbars",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
        "--no-first-run", f"--user-data-dir={profile}", f"--window-size={width},2000",
        "--virtual-time-budget=10000", "--dump-dom", probe.as_uri(),
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
    m = re.search(r'data-w="(\d+)" data-open="(\d+)"', out.stdout)
    assert m is not None, out.stderr[-2000:]
    assert int(m.group(1)) <= width  # nothing sticks out of the page
    n_details = page.count("<details>")
    assert n_details >= 4
    if layout == "print":
        assert int(m.group(2)) == page.count("<details><summary>") - page.count(
            "<details><summary>Full parameter set"
        )
    else:
        assert int(m.group(2)) == 0  # collapsed on screen
    shutil.rmtree(profile, ignore_errors=True)
