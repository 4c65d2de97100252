"""`scpipe demo`: simulate (compact, 24 subjects) -> ingest -> replay -> report, in one go."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from scpipeline.core.params import Params
from scpipeline.ingest.pipeline import ProgressEvent, ingest
from scpipeline.ingest.truth import ingest_truth
from scpipeline.replay import replay
from scpipeline.replay.identify import identify
from scpipeline.report.build import build_report
from scpipeline.synth.study import simulate_study

__all__ = ["DemoResult", "run_demo"]

MARKER = ".scpipe-demo"


@dataclass(frozen=True)
class DemoResult:
    index_html: Path
    seconds: dict[str, float]
    episodes: int
    replays: int
    fidelity_max_m: float
    problems: list[str]


def _prepare(out: Path) -> None:
    """A fresh output folder; a previous demo's folder (with its marker) is replaced, any
    other non-empty folder is refused."""
    if out.exists() and any(out.iterdir()):
        if not (out / MARKER).exists():
            raise FileExistsError(f"{out} exists, is not empty and is not a previous demo output")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / MARKER).write_text("output of scpipe demo; safe to delete\n")


def _files_done(
    progress: Callable[[str, int, int], None] | None,
) -> Callable[[ProgressEvent], None] | None:
    """Ingest's per-file events as ``progress("ingest", files done, files)``: one call per
    file, when it is done (a file's start is not progress)."""
    if progress is None:
        return None

    def on_event(ev: ProgressEvent) -> None:
        if ev.kind == "end":
            progress("ingest", ev.index + 1, ev.n_files)

    return on_event


def run_demo(
    out: Path,
    *,
    subjects: int = 24,
    seed: int = 0,
    workers: int = 2,
    params: Params | None = None,
    say: Callable[[str], None] = print,
    progress: Callable[[str, int, int], None] | None = None,
) -> DemoResult:
    """Run the whole pipeline on a synthetic study in ``out`` (study/, store/, report/)."""
    params = params or Params()
    _prepare(out)
    seconds: dict[str, float] = {}
    t0 = time.perf_counter()
    say(f"1/5 simulate: {subjects} subjects, compact protocol, seed {seed}")
    files = simulate_study(
        out / "study",
        n_subjects=subjects,
        seed=seed,
        formats=("mcap",),
        protocol="compact",
        workers=workers,
        params=params,
        progress=progress,
    )
    seconds["simulate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("2/5 ingest: recordings, questionnaires and the study's true drivers into the store")
    summary = ingest(
        files.recordings["mcap"],
        out / "store",
        ratings=files.ratings,
        subjects=files.subjects,
        params=params,
        progress=_files_done(progress),
        workers=workers,
    )
    ingest_truth(files.truth, out / "store")
    seconds["ingest"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("3/5 identify: each subject's truck driver from its logged episodes")
    identify(out / "store", params=params, workers=workers, progress=progress)
    seconds["identify"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("4/5 replay: sc, nosc, rss x HV log, reactive, identified, true on every episode")
    rep = replay(out / "store", params=params, workers=workers, progress=progress)
    seconds["replay"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    say("5/5 report: tables, figures, statistics")
    result = build_report(out / "store", out / "report", params=params, progress=progress)
    seconds["report"] = time.perf_counter() - t0
    return DemoResult(
        index_html=result.index_html,
        seconds=seconds,
        episodes=summary.episodes,
        replays=rep.replays,
        fidelity_max_m=rep.fidelity_max_m,
        problems=list(summary.problems) + [f"report section failed: {e}" for e in result.errors],
    )
