"""Tests of the report's Replication section (scpipeline.report.replication, its section) and
of the study's parameters travelling from the logs' metadata through ingest to the report."""

from __future__ import annotations

import dataclasses
import html
import json
import math
import sys
from pathlib import Path
from typing import Any

import markdown_it
import numpy as np
import pandas as pd
import polars as pl
import pytest

sys.path.insert(0, str(Path(__file__).parent))

import _recordings as rec

from scpipeline.common import paramfile, table3
from scpipeline.contract import paper, tables, vocabulary
from scpipeline.core.params import Params
from scpipeline.ingest.pipeline import ingest
from scpipeline.report import build, context, replication
from scpipeline.report.sections import replication as section
from scpipeline.store import Store

HOSTILE = '<script>alert("pop")</script>|x'
BIN_SPEED = {"Low": 20.0, "LowMid": 35.0, "Mid": 45.0, "High": 60.0}
SESSIONS = ("S01-1", "S02-1")
#: The Fig. 11 cases of the fixture (one per algorithm, see ``_store``).
CASES = tuple(f"{SESSIONS[0]}/{i:02d}" for i in range(3))


def _params_toml(name: str, response: str, fitted: bool) -> str:
    p = Params()
    pop = dataclasses.replace(p.population, name=name)
    if fitted:
        pop = dataclasses.replace(pop, fit_target="paper", fit_deviance=21.5, fit_p_value=0.4)
    rss = dataclasses.replace(p.rss, response=response)
    return paramfile.dumps(dataclasses.replace(p, population=pop, rss=rss))


def _metadata(name: str, response: str = "per_step", fitted: bool = True) -> str:
    rec_ = {"params_toml": _params_toml(name, response, fitted), "population": name}
    return json.dumps({"scpipe": rec_})


def _episode(rng: np.random.Generator, sess: str, i: int, alg: str) -> dict[str, Any]:
    b = str(rng.choice([*vocabulary.SPEED_BINS, ""]))  # "" = outside the bins
    stop = bool(rng.random() < 0.3)
    leader = str(rng.choice(["av", "hv"]))
    return {
        "episode_id": f"{sess}/{i:02d}",
        "session_id": sess,
        "subject_id": sess[:3],
        "episode_index": i,
        "algorithm": alg,
        "speed_limit_kmh": 70.0,
        "source": f"/data/{sess}.mcap",
        "speed_bin": b or None,
        "initial_speed_kmh": BIN_SPEED.get(b, 80.0),
        "danger": bool(rng.random() < 0.3) and not stop,
        "danger_valid": bool(rng.random() < 0.9),
        "full_stop": stop,
        "full_stop_valid": True,
        "full_stop_by": ("hv" if leader == "av" else "av") if stop else "none",
        "full_stop_by_valid": True,
        "failed": bool(rng.random() < 0.1),
        "failed_valid": True,
        "leader": leader,
        "leader_valid": True,
        "lag_speed_mps": float(rng.uniform(0.0, 10.0)),
        "lag_speed_mps_valid": True,
        "tta_s": -1.0 if stop else float(rng.uniform(0.0, 12.0)),
        "tta_s_valid": True,
        "decision_switches": int(rng.integers(0, 4)),
        "decision_switches_valid": True,
        "f_end": float(rng.uniform(0.0, 1.0)),
        "f_end_valid": True,
    }


def _store(root: Path, metadata: tuple[str, ...]) -> Path:
    """Two sessions of 36 interactions each (12 per algorithm, seeded) and their sources
    rows. The first three episodes are the Fig. 11 cases: SC keeps F high, the others drop
    it to 0, as every danger case of theirs does; SC has a danger case in every effective
    interaction (claim 1 cannot hold, and SC has no safe case for claim 7's share)."""
    rng = np.random.default_rng(3)
    store = Store.create(root)
    for s, (sess, meta) in enumerate(zip(SESSIONS, metadata, strict=True)):
        rows = [_episode(rng, sess, i, vocabulary.ALGORITHMS[i % 3]) for i in range(36)]
        for r in rows:
            if r["algorithm"] == "sc":
                r.update(danger=True, danger_valid=True, full_stop=False, failed=False)
            elif r["danger"]:  # noSC's and RSS's danger cases drop F to 0 (claim 7's shares)
                r.update(f_end=0.0)
        if s == 0:
            for r, f in zip(rows[:3], (0.9, 0.0, 0.0), strict=True):  # sc, nosc, rss
                r.update(f_end=f, speed_bin="High", initial_speed_kmh=60.0)
        src = {"source": f"/data/{sess}.mcap", "format": "mcap", "metadata": meta}
        store.write_part(
            f"log:/data/{sess}.mcap",
            {
                "episodes": tables.table("episodes").frame(rows),
                "sources": tables.table("sources").frame([src]),
            },
            {"sha256": f"{s:064x}"},
        )
    return root


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    meta = _metadata(HOSTILE)
    return _store(tmp_path_factory.mktemp("store") / "s", (meta, meta))


@pytest.fixture(scope="module")
def report(store: Path, tmp_path_factory: pytest.TempPathFactory) -> build.ReportResult:
    return build.build_report(store, tmp_path_factory.mktemp("out") / "r", cases=list(CASES))


def _flag(name: str) -> pl.Expr:
    return pl.col(name).fill_null(False) & pl.col(f"{name}_valid").fill_null(False)


def test_the_replication_table_recounts_from_the_store(
    store: Path, report: build.ReportResult
) -> None:
    ep = Store(store).read("episodes")
    eff = ~_flag("failed")
    low = pl.col("speed_bin").is_in(["Low", "LowMid"])
    high = pl.col("speed_bin").is_in(["Mid", "High"])
    counts = ep.group_by("algorithm").agg(
        **{
            f"total_{vocabulary.SPEED_BIN_KEYS[b]}": (eff & (pl.col("speed_bin") == b)).sum()
            for b in vocabulary.SPEED_BINS
        },
        danger_low_lowmid=(eff & _flag("danger") & low).sum(),
        danger_mid_high=(eff & _flag("danger") & high).sum(),
        full_stop=(eff & _flag("full_stop")).sum(),
        failed=_flag("failed").sum(),
        n_all=pl.len(),
        n_effective=eff.sum(),
        n_low=(eff & low).sum(),
        n_high=(eff & high).sum(),
    )
    got = pd.read_csv(report.out_dir / "tables" / "replication_table3.csv")
    assert len(got) == len(vocabulary.ALGORITHMS) * len(paper.TABLE3_CELLS)
    of_col = {"all": "n_all", "effective": "n_effective", "low": "n_low", "high": "n_high"}
    for row in counts.iter_rows(named=True):
        mine = got[got["algorithm"] == row["algorithm"]].set_index("cell")
        for cell in paper.TABLE3_CELLS:
            assert mine.at[cell, "study"] == row[cell], (row["algorithm"], cell)
            n = row[of_col[mine.at[cell, "of"]]]
            assert mine.at[cell, "study_n"] == n
            p_row = paper.TABLE3[row["algorithm"]]
            p_n = {
                "all": paper.INTERACTIONS_PER_ALGORITHM,
                "effective": p_row.effective,
                "low": p_row.total_low + p_row.total_lowmid,
                "high": p_row.total_mid + p_row.total_high,
            }[mine.at[cell, "of"]]
            e = getattr(p_row, cell) / p_n * n
            assert mine.at[cell, "expected"] == pytest.approx(e)
            floor = max(e, table3.EXPECTED_FLOOR)
            residual = (row[cell] - floor) / math.sqrt(floor)
            assert mine.at[cell, "residual"] == pytest.approx(residual, rel=1e-8)
            lo, hi = mine.at[cell, "rate_ci_low"], mine.at[cell, "rate_ci_high"]
            assert lo <= row[cell] / n <= hi and (lo == 0.0) == (row[cell] == 0)
    # unbinned, failed and invalid rows are in the store: the counting rule had work to do
    assert ep.filter(pl.col("speed_bin").is_null()).height > 0
    assert ep.filter(_flag("failed")).height > 0
    assert ep.filter(~pl.col("danger_valid")).height > 0


def test_a_claim_that_does_not_hold_is_shown_as_not_holding(report: build.ReportResult) -> None:
    claims = pd.read_csv(report.out_dir / "tables" / "replication.csv").set_index("id")
    assert list(claims.index) == [c.id for c in paper.CLAIMS]
    assert list(claims.columns[:3]) == ["paper", "study", "holds"]
    assert claims.at["C1", "holds"] == "no"  # SC has a danger case in every interaction
    assert claims.at["C7", "holds"] == "yes"  # the cases: SC 0.9, noSC 0, RSS 0
    text = report.index_html.read_text()
    sect = text[text.index('<section id="replication">') :]
    sect = sect[: sect.index("</section>")]
    c1 = sect[sect.rindex("<tr>", 0, sect.index("C1: ")) :]
    c1 = c1[: c1.index("</tr>")]
    assert c1.startswith('<tr><td class="s">does not hold</td>')  # the verdict first
    k = claims.at["C1", "study"].split(",")[0]  # "danger SC <k>"
    assert html.escape(k) in c1


def test_claims_follow_the_data() -> None:
    rows = [_episode(np.random.default_rng(i), "S09-1", i, a) for i in range(30)
            for a in vocabulary.ALGORITHMS]  # fmt: skip
    ep = tables.table("episodes").frame(rows).to_pandas()
    ep["episode_id"] = [f"S09-1/{i:03d}" for i in range(len(ep))]
    ep["failed"] = False
    ep["danger_valid"] = True
    sc = ep["algorithm"] == "sc"
    ep["danger"] = ~sc
    assert replication.check_claims(ep, None, [])[0].holds is True
    ep["danger"] = True  # SC ties the others: not the fewest
    c1 = replication.check_claims(ep, None, [])[0]
    assert c1.holds is False and f"danger SC {int(sc.sum())}," in c1.study
    c3 = replication.check_claims(ep, None, [])[2]
    rss = ep[(ep["algorithm"] == "rss") & ep["full_stop"]]
    by = rss["full_stop_by"]
    assert f"RSS {int((by == 'av').sum())} / {int((by == 'hv').sum())}" in c3.study
    c3 = replication.check_claims(ep.drop(columns=["full_stop_by"]), None, [])[2]
    assert "stopped by" not in c3.study and "which vehicle stopped" in c3.note
    c7 = replication.check_claims(ep.drop(columns=["f_end", "f_end_valid"]), None, [])[6]
    assert c7.holds is None and "f_end" in c7.note


def test_the_section_states_population_rss_mode_and_fit(report: build.ReportResult) -> None:
    text = report.index_html.read_text()
    assert '<section id="replication">' in text
    assert text.index('<section id="replication">') < text.index('<section id="table3">')
    sect = text[text.index('<section id="replication">') :]
    sect = sect[: sect.index("</section>")]
    assert f"Population in force: {html.escape(HOSTILE)}." in sect
    assert "RSS response mode in force: per_step." in sect
    assert ">fit_deviance<" in sect and ">21.5<" in sect
    assert "synthetic study" in sect  # claim 8 follows the ratings model, and says so
    assert "S01-1.mcap, S02-1.mcap" in sect


def test_a_hostile_population_name_is_escaped(report: build.ReportResult) -> None:
    text = report.index_html.read_text()
    assert HOSTILE not in text and "<script" not in text.lower()
    assert html.escape(HOSTILE) in text
    md = report.summary_md.read_text()
    # summary.md prints it as text: the table's pipe escaped, no raw HTML
    assert "Population in force: " + build.md_text(HOSTILE.replace("|", "\\|")) in md
    rendered = markdown_it.MarkdownIt("commonmark").enable("table").render(md)
    assert "<script" not in rendered.lower() and html.escape(HOSTILE) in rendered
    assert "## Replication" in md and "| C1: " in md


def test_sources_that_disagree_or_lack_the_record_are_named() -> None:
    a, b = _metadata("paper"), _metadata("other", response="blame_time")
    frame = pd.DataFrame(
        {
            "source": ["/d/S01.mcap", "/d/S02.mcap", "/d/S03.mcap", "/d/S04.bag"],
            "metadata": [a, a, b, "{}"],
        }
    )
    study = context.study_parameters(frame)
    assert study.tree is None and study.synthetic
    assert "disagree" in study.problem
    for name in ("S01.mcap", "S02.mcap", "S03.mcap", "S04.bag", "'paper'", "'other'"):
        assert name in study.problem
    agree = context.study_parameters(frame.iloc[:2])
    assert agree.problem == "" and agree.population == "paper"
    assert agree.tree is not None and agree.tree["rss"]["response"] == "per_step"
    none = context.study_parameters(frame.iloc[3:])
    assert not none.synthetic and "S04.bag" in none.problem
    assert "no sources table" in context.study_parameters(pd.DataFrame()).problem


def test_a_report_of_disagreeing_sources_says_so(tmp_path: Path) -> None:
    root = _store(tmp_path / "s", (_metadata("paper"), _metadata("other")))
    r = build.build_report(root, tmp_path / "out", cases=list(CASES), sections=("replication",))
    text = r.index_html.read_text()
    assert "Population in force: not known." in text
    assert "the sources disagree" in text and "S01-1.mcap" in text and "S02-1.mcap" in text
    assert r.errors == ()


def test_ingest_keeps_the_logs_metadata(tmp_path: Path) -> None:
    sess = rec.build_session(plan=rec.DEFAULT_PLAN[:1], eeg=False)
    meta = {"params_toml": _params_toml(HOSTILE, "blame_time", False), "population": HOSTILE}
    path = rec.output_path(tmp_path / sess.session_id, "mcap")
    rec.write_recording(path, "mcap", rec.iter_messages(sess.messages), profile_metadata=meta)
    ingest([path], tmp_path / "store")
    src = Store(tmp_path / "store").read("sources")
    assert src.height == 1 and src["source"][0] == str(path.absolute())
    assert json.loads(src["metadata"][0]) == {"scpipe": meta}
    study = context.study_parameters(src.to_pandas())
    assert study.problem == "" and study.population == HOSTILE
    assert section._rss_mode(study) == "blame_time" and section._fit(study) is None
