"""The one progress bar of the long commands."""

import io

from services.progress import ProgressBar


def test_bar_with_a_total_and_a_plain_counter():
    out = io.StringIO()
    bar = ProgressBar(4, "writing", stream=out, width=8)
    for _ in range(4):
        bar.advance()
    bar.close()
    last = out.getvalue().split("\r")[-1]
    assert last == "writing [########] 100.0% 4/4\n"
    out = io.StringIO()
    c = ProgressBar(None, "reading", unit=" frames", stream=out)
    c.update(2.5, force=True)
    c.close()
    assert out.getvalue().split("\r")[-1] == "reading 2.5 frames\n"


def test_redraws_are_rate_limited_but_close_shows_the_truth():
    out = io.StringIO()
    bar = ProgressBar(1000, "x", stream=out)
    for _ in range(500):
        bar.advance()
    bar.close()
    draws = out.getvalue().count("\r")
    assert draws < 20  # at most one redraw per 0.1 s, plus the final one
    assert out.getvalue().endswith(" 50.0% 500/1000\n")  # never claims 100 % when half was done
