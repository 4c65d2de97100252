"""The report as a researcher reads it: the replication in words, the case rule and claim
7's shares, the episode browser (episodes.html, in headless Chromium), summary.md as plain
Markdown, the page at 1400 px, and the header of an --as-of report."""

from __future__ import annotations

import html
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import markdown_it
import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).parent))

import _fake_store
from _shared import StoreCopy

from scpipeline.contract import paper, tables, vocabulary
from scpipeline.report import build, explain, replication
from scpipeline.report.sections import case_study
from scpipeline.report.stats import proportions
from scpipeline.store import Store
from scpipeline.viz import interaction

CHROMIUM = Path("/usr/bin/chromium")
XSS = "<script>alert(1)</script>"

# fake_store, fake_report: the session's fake store and its full report, whose Fig. 11 cases
# have stand-in MCAP files (tests/conftest.py). A store's hostile strings on the page, in
# episodes.html and summary.md: test_report.py's test_html_escaping.


@pytest.fixture
def report(fake_report: _fake_store.FakeReport) -> build.ReportResult:
    """The session's full report of the fake store (read-only)."""
    return fake_report.result


def _chromium(page: Path, tmp_path: Path, width: int = 1400) -> str:
    """The DOM of ``page`` after its scripts ran, in headless Chromium."""
    profile = tmp_path / "profile"
    cmd = [
        str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
        "--no-first-run", "--disable-background-networking", "--disable-component-update",
        "--disable-sync", "--hide-scrollbars", f"--user-data-dir={profile}",
        f"--window-size={width},2000", "--virtual-time-budget=10000", "--dump-dom",
        page.as_uri(),
    ]  # fmt: skip
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=180, check=False)
    shutil.rmtree(profile, ignore_errors=True)
    return out.stdout + "\n" + out.stderr[-2000:]


# ------------------------------------------------------------------------------ episodes.html


def _rows(text: str) -> list[list[str]]:
    """The cells' text of every row of the browser's table."""
    body = text.split("<tbody>", 1)[1].split("</tbody>", 1)[0]
    return [
        [html.unescape(re.sub(r"<[^>]+>", "", c)) for c in re.findall(r"<td[^>]*>(.*?)</td>", r)]
        for r in re.findall(r"<tr>(.*?)</tr>", body)
    ]


def test_the_browser_has_a_row_per_run_and_its_links_resolve(
    fake_store: Path, report: build.ReportResult
) -> None:
    text = report.episodes_html.read_text()
    store = Store(fake_store)
    ep, rp = store.read("episodes").to_pandas(), store.read("replays").to_pandas()
    rows = _rows(text)
    assert len(rows) == len(ep) + len(rp)
    logged = [r for r in rows if r[2] == "logged"]
    assert sorted(r[0] for r in logged) == sorted(ep["episode_id"])
    invalid = rp[rp["invalid_reason"].fillna("") != ""]
    assert sum(r[7] == "invalid" for r in rows) == len(invalid) > 0
    hrefs = set(re.findall(r'href="([^"]+)"', text))
    assert "index.html#fig11" in hrefs and 'id="fig11"' in report.index_html.read_text()
    for href in hrefs:
        target = report.out_dir / html.unescape(href).split("#", 1)[0]
        assert target.is_file(), href
    mcaps = {h for h in hrefs if h.startswith("mcap/")}
    assert len(mcaps) == len(report.cases) == 3
    for case in report.cases:  # every run of a Fig. 11 case links the figure and its file
        mine = [r for r in rows if r[0] == case]
        assert mine and all(r[-2] == "Fig. 11" and r[-1] == "MCAP" for r in mine)
    others = [r for r in rows if r[0] not in report.cases]
    assert all(r[-2] == "whatif --plot" and r[-1] == "whatif --mcap" for r in others)
    assert '<a href="episodes.html">' in report.index_html.read_text()


@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_the_browser_filters_and_sorts_in_headless_chromium(
    report: build.ReportResult, tmp_path: Path
) -> None:
    text = report.episodes_html.read_text()
    rows = _rows(text)
    words = ("rss/reactive", "danger")
    expected = sum(all(w in " ".join(r).lower() for w in words) for r in rows)
    assert 0 < expected < len(rows)
    tta = [float(r[8]) for r in rows if re.fullmatch(r"-?\d+\.\d+", r[8])]
    # Type into the filter, click the TTA heading twice, click a whatif cell: the script
    # writes what it then sees into attributes of the body, which the dumped DOM shows.
    probe = (
        "<script>window.addEventListener('load',function(){var b=document.body,"
        "box=document.getElementById('filter');box.value='" + " ".join(words).upper() + "';"
        "box.dispatchEvent(new Event('input'));"
        "var shown=function(){return Array.prototype.filter.call(document.querySelectorAll("
        "'#runs tbody tr'),function(r){return r.offsetParent!==null;});};"
        "b.setAttribute('data-n',shown().length);b.setAttribute('data-count',"
        "document.getElementById('count').textContent);box.value='';"
        "box.dispatchEvent(new Event('input'));var th=document.querySelectorAll('#runs th')[8];"
        "th.click();b.setAttribute('data-asc',shown()[0].cells[8].dataset.v);th.click();"
        "b.setAttribute('data-desc',shown()[0].cells[8].dataset.v);"
        "document.querySelector('code.cmd').click();"
        "b.setAttribute('data-cmd',document.getElementById('cmd').textContent);});</script>"
    )
    page = tmp_path / "episodes.html"
    page.write_text(text.replace("</body>", probe + "</body>"))
    dom = _chromium(page, tmp_path)
    m = re.search(r'data-n="(\d+)" data-count="([^"]*)" data-asc="([^"]*)" data-desc="([^"]*)"'
                  r' data-cmd="([^"]*)"', dom)  # fmt: skip
    assert m is not None, dom[-2000:]
    assert int(m.group(1)) == expected
    assert m.group(2) == f"{expected} of {len(rows)} runs"
    assert float(m.group(3)) == pytest.approx(min(tta), abs=0.006)
    stops = any(r[8] == "full stop" for r in rows)  # a stopped truck never arrives: last
    assert float(m.group(4)) == (1e308 if stops else pytest.approx(max(tta), abs=0.006))
    assert html.unescape(m.group(5)).startswith("scpipe whatif --store ")
    assert html.unescape(m.group(5)).endswith(".png")


# ------------------------------------------------------------------------------ summary.md


def html_md(text: str) -> str:
    """``text`` as the report puts a store's string into summary.md (a cell's escapes)."""
    from scpipeline.report import html as report_html

    return report_html.md_cell(text)


def test_summary_md_is_plain_markdown_without_entities(report: build.ReportResult) -> None:
    md = report.summary_md.read_text()
    for entity in ("&lt;", "&gt;", "&amp;"):
        assert entity not in md
    assert "Low (< 30 km/h)" in md and "High (>= 50 km/h)" in md
    rendered = markdown_it.MarkdownIt("commonmark").enable("table").render(md)
    assert "<script" not in rendered
    # a store's string that holds HTML reaches a reader of the rendered Markdown as text
    for text in (XSS, "a & b &amp; <b>x</b>", "\\<img src=x>", "> quoted"):
        line = markdown_it.MarkdownIt("commonmark").render(build.md_text(html_md(text)))
        assert line.strip() == f"<p>{html.escape(text, quote=False)}</p>", text
    assert "Of the paper's 8 claims" in md and "does not hold:" in md


# ------------------------------------------------------------------------------ the page


@pytest.mark.skipif(not CHROMIUM.exists(), reason="/usr/bin/chromium is not installed")
def test_replication_and_table_3_fit_a_1400_px_window(
    report: build.ReportResult, tmp_path: Path
) -> None:
    probe = (
        "<script>window.addEventListener('load',function(){var o=[];"
        "document.querySelectorAll('#replication .scroll, #table3 .scroll').forEach(function(d)"
        "{if(d.scrollWidth>d.clientWidth+1){o.push(d.querySelector('th').textContent)}});"
        "var th=document.querySelector('#replication table.wrap th');"
        "document.body.setAttribute('data-wide',o.join('|')+'.');"
        "document.body.setAttribute('data-first',th.textContent);});</script>"
    )
    page = tmp_path / "index.html"
    page.write_text(report.index_html.read_text().replace("</body>", probe + "</body>"))
    dom = _chromium(page, tmp_path)
    m = re.search(r'data-wide="([^"]*)" data-first="([^"]*)"', dom)
    assert m is not None, dom[-2000:]
    assert m.group(1) == ".", f"tables wider than their column: {m.group(1)}"


def test_the_claims_table_leads_with_the_verdict_and_the_fit_seeds_are_counted(
    tmp_path: Path,
) -> None:
    from test_report_replication import HOSTILE, _metadata, _store

    meta = _metadata(HOSTILE)
    shown = ("data", "replication", "provenance")
    r = build.build_report(_store(tmp_path / "s", (meta, meta)), tmp_path / "r", sections=shown)
    text = r.index_html.read_text()
    sect = text[text.index('<section id="replication">') :].split("</section>", 1)[0]
    claims = sect.split("<h3>The paper's claims</h3>")[1]
    heads = re.findall(r"<th(?:\s[^>]*)?>(.*?)</th>", claims)
    assert heads[:2] == ["verdict", "claim"]
    assert "What the study reproduces, and what it does not" in sect
    # Data and Provenance count the logs alike: the sources rows are the log parts
    sources = Store(tmp_path / "s").read("sources").height
    assert f'<td class="s">{sources} rows (one per ingested log)</td>' in text
    assert re.search(
        rf"generation \d+ \(the version of _parts read\), \d+ parts: {sources} log", text
    )


# ------------------------------------------------------------------------------ in words


def _comparison(**study: int) -> pd.DataFrame:
    """A Table 3 comparison in which every cell has the paper's expected count except the
    ``study`` ones (``ALG__CELL=count``)."""
    episodes = pd.DataFrame(columns=["algorithm", "speed_bin", "danger", "full_stop"])
    comp = replication.table3_comparison(episodes)
    comp["study_n"] = comp["paper_n"]
    comp["study"] = comp["paper"]
    for key, k in study.items():
        alg, cell = key.split("__")
        comp.loc[(comp["algorithm"] == alg) & (comp["cell"] == cell), "study"] = k
    comp["expected"] = comp["paper"].astype(float)
    lo_hi = [proportions.poisson_interval(int(k), 0.95) for k in comp["study"]]
    comp["count_ci_low"] = [lo for lo, _ in lo_hi]
    comp["count_ci_high"] = [hi for _, hi in lo_hi]
    comp["expected_inside"] = (comp["count_ci_low"] <= comp["expected"]) & (
        comp["expected"] <= comp["count_ci_high"]
    )
    floor = comp["expected"].clip(lower=0.5)
    comp["residual"] = (comp["study"] - floor) / np.sqrt(floor)
    return comp


def _claim(cid: str, holds: bool | None, why: str = "", note: str = "") -> Any:
    return replication.ClaimResult(cid, "text", "p", "s", holds, "", note, why)


def test_the_reading_is_written_from_the_numbers() -> None:
    comp = _comparison(rss__full_stop=4)
    dev = replication.comparison_deviance(comp)
    fit = {"fit_target": "paper", "fit_deviance": "71.5", "fit_p_value": "0.0",
           "fit_command": "scpipe fit --budget design=4,validation=16,bootstrap=48"}  # fmt: skip
    results = [
        _claim("C3", False, "RSS's full-stop rate (6 %) is not the highest"),
        _claim("C5", True),
        _claim("C6", False, "RSS switches 0.00"),
        _claim("C8", None),
    ]
    r = explain.read(results, comp, dev, fit)
    assert "reproduces 23" in r.cells and "misses 1: RSS full stops 4 against 16.0" in r.cells
    assert f"deviance {dev:.1f}" in r.cells
    assert "on 16 held-out studies is 71.5" in r.fit and "none of 48 studies" in r.fit
    assert "does not produce" in r.fit
    assert r.claims == "Of the paper's 4 claims, 1 holds, 2 do not and 1 is undecided."
    failing = dict(r.failing)
    assert set(failing) == {"C3", "C6"}
    assert failing["C3"].startswith("RSS's full-stop rate (6 %) is not the highest.")
    assert "RSS full stops 4 against 16.0 expected (residual -3.0)" in failing["C3"]
    assert "rests on no Table 3 cell" in failing["C6"]
    # the same claim on cells within the study's interval: the draw, not the model
    near = explain.read(results, _comparison(rss__full_stop=14), dev, fit)
    assert "within the study's 95 % interval" in dict(near.failing)["C3"]
    assert "reproduces 24" in near.cells
    # a fit that produces its target says so
    lucky = explain.read(results, comp, dev, {**fit, "fit_p_value": "0.4"})
    assert "can produce" in lucky.fit and "none of" not in lucky.fit
    assert explain.read(results, comp, dev, None).fit == ""


# ------------------------------------------------------------------------------ claim 7


def _episodes(rows: list[dict[str, Any]]) -> pd.DataFrame:
    base = {"failed": False, "failed_valid": True, "danger_valid": True, "full_stop": False,
            "full_stop_valid": True, "tta_s_valid": True, "f_end_valid": True,
            "speed_bin": "Mid", "initial_speed_kmh": 45.0}  # fmt: skip
    full = [{**base, "episode_id": f"e{i:02d}", **r} for i, r in enumerate(rows)]
    return tables.table("episodes").frame(full).to_pandas()


def test_the_cases_are_chosen_by_outcome_as_the_paper_chose_them() -> None:
    ep = _episodes([
        {"algorithm": "nosc", "danger": True, "tta_s": 0.5},
        {"algorithm": "nosc", "danger": True, "tta_s": 0.78},  # nearest 0.79 s
        {"algorithm": "nosc", "danger": False, "tta_s": 0.79},  # safe: not a noSC case
        {"algorithm": "rss", "danger": True, "tta_s": 0.03},  # nearest 0.02 s, but invalid
        {"algorithm": "rss", "danger": True, "tta_s": 0.2},
        {"algorithm": "rss", "danger": True, "tta_s": 0.02, "speed_bin": "Low"},  # not Mid+High
        {"algorithm": "sc", "danger": False, "tta_s": 1.4},
        {"algorithm": "sc", "danger": False, "tta_s": 0.97},  # nearest 0.95 s
        {"algorithm": "sc", "danger": True, "tta_s": 0.95},  # danger: not SC's case
    ])  # fmt: skip
    replays = pd.DataFrame({"episode_id": ["e03", "e04"], "invalid_reason": ["ends early", ""]})
    ids = set(ep["episode_id"])
    chosen, how = case_study.select_cases(ep, ids, replays)
    assert chosen == ["e07", "e04", "e01"]  # SC, RSS, noSC
    assert "SC e07 (safe, TTA 0.97 s" in how
    assert case_study.select_cases(ep, ids, None)[0] == ["e07", "e03", "e01"]
    assert case_study.select_cases(ep, ids - {"e07"}, None)[0][0] == "e06"  # samples needed
    for alg, case in paper.FIG11_CASES.items():
        assert f"{vocabulary.ALGORITHM_LABELS[alg]} the {case.outcome} case nearest" in (
            case_study.CASE_RULE
        )


def test_claim_7_is_decided_on_the_cases_and_on_shares() -> None:
    rows = []
    for alg in ("nosc", "rss"):
        rows += [{"algorithm": alg, "danger": True, "tta_s": 0.5, "f_end": 0.0}] * 3
        rows += [{"algorithm": alg, "danger": True, "tta_s": 0.5, "f_end": 0.8}]
    rows += [{"algorithm": "sc", "danger": False, "tta_s": 1.0, "f_end": 0.9}] * 3
    rows += [{"algorithm": "sc", "danger": False, "tta_s": 1.0, "f_end": 0.2}]
    rows += [{"algorithm": "sc", "danger": False, "tta_s": 3.0, "f_end": 0.0}] * 5  # not close
    ep = _episodes(rows)
    cases = ["e08", "e00", "e04"]  # SC 0.9, noSC 0, RSS 0
    c7 = replication.check_claims(ep, None, cases)[6]
    assert c7.holds is True, c7.why
    assert "SC's safe close cases (0.83 <= TTA < 1.5 s) ending with F >= 0.5: 3/4" in c7.study
    assert "danger cases ending with F = 0: SC 0/0, RSS 3/4, noSC 3/4" in c7.study
    assert "F when the first vehicle reaches the conflict area" in c7.study
    # one pick against the shares: the verdict follows both, and says which part fails
    c7 = replication.check_claims(ep, None, ["e08", "e03", "e04"])[6]
    assert c7.holds is False and c7.why == "noSC's case ends with F 0.80, not 0"
    ep.loc[ep["algorithm"] == "rss", "f_end"] = 0.7
    c7 = replication.check_claims(ep, None, ["e08", "e00"])[6]  # RSS has no case
    assert c7.holds is False and c7.why == "only 0 of RSS's 4 danger cases end with F = 0 (0 %)"


def test_claim_4_reports_medians_and_a_mean_pulled_up() -> None:
    rows = []
    for alg, ttas in (("sc", [2.0, 2.5, 3.0, 400.0]), ("rss", [11.0, 12.0, 13.0, 14.0]),
                      ("nosc", [5.0, 6.0, 7.0, 8.0])):  # fmt: skip
        for t in ttas:
            rows.append({"algorithm": alg, "danger": False, "tta_s": t, "leader": "av",
                         "leader_valid": True, "lag_speed_mps": 3.0 if alg == "rss" else 5.0,
                         "lag_speed_mps_valid": True})  # fmt: skip
    c4 = replication.check_claims(_episodes(rows), None, [])[3]
    assert "median TTA (s) SC 2.75, RSS 12.50, noSC 6.50" in c4.study
    assert c4.holds is False
    assert "SC's mean TTA (101.88 s) is not the lowest: RSS 12.50 s, noSC 6.50 s" in c4.why
    assert "(median 2.75 s; its largest value, 400 s, pulls the mean up)" in c4.why


# ------------------------------------------------------------------------------ headers


def test_the_header_names_the_store_and_the_generation_of_an_as_of_report(
    fake_store: Path, store_copy: StoreCopy, tmp_path: Path
) -> None:
    store_dir = store_copy(fake_store)
    store = Store(store_dir)
    then = store.snapshot().version
    store.remove_part("ratings.csv")
    now = store.snapshot().version
    # the header is the same for every choice of sections: the quickest one
    r = build.build_report(store_dir, tmp_path / "r", as_of=then, sections=("data",))
    text = r.index_html.read_text()
    assert (
        f"Study report of the store {store.uri} at generation {then} (--as-of {then}: the "
        f"store as it was then; the store is now at generation {now})"
    ) in text
    assert f"generation {then} (--as-of {then})" in r.summary_md.read_text()


def test_the_legend_names_only_what_is_drawn() -> None:
    t = np.arange(0.0, 3.0, 0.5)
    samples = pd.DataFrame({"t_s": t, "av_dist": 2.0 - t, "hv_dist": 5.0 - t,
                            "visibility": [1.0, 0.9, 0.8, 0.7, 0.6, 0.5],
                            "in_blind_zone": [False] * 6})  # fmt: skip
    case = {"episode": {"algorithm": "sc"}, "samples": samples}
    labels = interaction.legend_labels([interaction.shown_of(case)])
    assert interaction.BLIND_LABEL not in labels and interaction.UNSEEN_LABEL not in labels
    assert interaction.F_END_LABEL in labels  # F at the end: the sample at t = 2 s
    hidden = samples.assign(in_blind_zone=[False, False, True, True, False, False])
    hidden["visibility"] = [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    labels = interaction.legend_labels([interaction.shown_of({**case, "samples": hidden})])
    assert interaction.BLIND_LABEL in labels and interaction.UNSEEN_LABEL in labels
