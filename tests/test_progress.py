"""Progress lines with an ETA for runs whose stderr is not a terminal (issue 25)."""

import io
import re

from tmd_bayes.progress import LineProgress, make_bar, progress_mode


def test_line_progress_prints_rate_and_eta_every_few_seconds():
    t = [0.0]
    out = io.StringIO()
    bar = LineProgress(40_000, "chain 0", every=5.0, stream=out, clock=lambda: t[0])
    for _ in range(40):  # 1,000 iterations a second, one update per second
        t[0] += 1.0
        bar.update(1000)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) == 40 // 5 - 1 + 1  # every 5 s until the end, then the last line
    assert lines[0] == "chain 0: 5,000 / 40,000 iterations (12 %), 1,000/s, ETA 35 s"
    assert re.fullmatch(r"chain 0: 40,000 / 40,000 iterations \(100 %\), 1,000/s, ETA 0 s", lines[-1])


def test_a_short_run_prints_nothing_and_long_etas_read_in_minutes():
    t = [0.0]
    out = io.StringIO()
    bar = LineProgress(100, "chain 1", every=5.0, stream=out, clock=lambda: t[0])
    bar.update(100)
    bar.close()
    assert out.getvalue() == ""
    bar = LineProgress(10_000_000, "chain 0", initial=1000, every=1.0, stream=out, clock=lambda: t[0])
    t[0] += 2.0
    bar.update(2000)  # 1,000 a second from where it was resumed: 9,997,000 left
    assert "ETA 2 h 46 min" in out.getvalue() and "(0 %)" in out.getvalue()


def test_modes():
    assert progress_mode(False) is None
    assert progress_mode(True) == "line"  # pytest's stderr is not a terminal
    assert isinstance(make_bar("line", 10, "x"), LineProgress) and make_bar(None, 10, "x") is None
