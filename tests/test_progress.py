"""The progress bars of long commands (scpipeline.app.progress)."""

from __future__ import annotations

import io

from scpipeline.app import progress


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_clock_text() -> None:
    assert progress.clock_text(0) == "0:00"
    assert progress.clock_text(75.4) == "1:15"
    assert progress.clock_text(3725) == "1:02:05"


def test_terminal_bar_has_elapsed_time_eta_and_one_line_per_phase() -> None:
    out, clock = io.StringIO(), _Clock()
    bar = progress.Bar("demo", stream=out, clock=clock, tty=True)
    for k in range(5):
        clock.t = 2.0 * k
        bar("simulate", k, 4)
    bar("write", 1, 4)  # a new phase: the count went back
    text = out.getvalue()
    assert "demo: simulate [" in text and " 1/4 0:02, ETA 0:06" in text
    assert " 4/4 0:08, done\x1b[K\n" in text
    assert text.count("\n") == 1  # the unfinished 'write' phase has no newline yet
    assert "\rdemo: write [" in text


def test_label_is_not_repeated_and_logs_get_one_line_per_phase() -> None:
    out, clock = io.StringIO(), _Clock()
    bar = progress.Bar("calibrate", stream=out, clock=clock, tty=False)
    for k in range(1, 9):
        clock.t = float(k)
        bar("calibrate", k, 8)
    # the first item's work began when the bar was made (t = 0), not at its call (t = 1)
    assert out.getvalue() == "calibrate 8/8 in 0:08\n"


def test_stages_within_one_phase_share_its_clock() -> None:
    out, clock = io.StringIO(), _Clock()
    bar = progress.Bar("report", stream=out, clock=clock, tty=False)
    for k, stage in enumerate(["loading", "Data", "Table 3", "written"]):
        clock.t = 10.0 * k
        bar(stage, k, 3)
    assert out.getvalue() == "report: written 3/3 in 0:30\n"


def test_a_step_that_reports_only_when_done_is_timed_from_the_previous_one() -> None:
    # replay reports once, at its end: its line must show the time it took, not 0:00
    out, clock = io.StringIO(), _Clock()
    bar = progress.Bar("demo", stream=out, clock=clock, tty=False)
    clock.t = 5.0
    bar("ingest", 0, 2)
    clock.t = 20.0
    bar("ingest", 2, 2)
    clock.t = 56.0
    bar("replay", 216, 216)
    clock.t = 60.0
    bar("report", 0, 3)
    clock.t = 81.0
    bar("written", 3, 3)
    assert out.getvalue().splitlines() == [
        "demo: ingest 2/2 in 0:15",
        "demo: replay 216/216 in 0:36",
        "demo: written 3/3 in 0:21",
    ]


def test_a_bar_whose_only_call_is_its_end_counts_from_its_creation() -> None:
    out, clock = io.StringIO(), _Clock()
    clock.t = 100.0
    bar = progress.Bar("replay", stream=out, clock=clock, tty=True)
    clock.t = 113.0
    bar("replay", 216, 216)
    assert out.getvalue().endswith(" 216/216 0:13, done\x1b[K\n")
