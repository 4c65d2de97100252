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
    assert out.getvalue() == "calibrate 8/8 in 0:07\n"


def test_stages_within_one_phase_share_its_clock() -> None:
    out, clock = io.StringIO(), _Clock()
    bar = progress.Bar("report", stream=out, clock=clock, tty=False)
    for k, stage in enumerate(["loading", "Data", "Table 3", "written"]):
        clock.t = 10.0 * k
        bar(stage, k, 3)
    assert out.getvalue() == "report: written 3/3 in 0:30\n"
