"""The background lanes of ``tmd-bayes reproduce`` (results, order, errors, clean-up) and the page parts it joins."""

import os

import numpy as np
import pytest

from tmd_bayes.report.html import Page
from tmd_bayes.workflows import reproduce as rp

pytestmark = pytest.mark.skipif(not rp.background_possible(rp.ReproduceSettings(10, 2, 0.1, 1)),
                                reason="no fork start method here")


def _seeded(seed):
    return np.random.default_rng(seed).normal(size=5)


def test_lanes_return_what_the_jobs_compute_in_any_order_and_clean_up():
    bg = rp._Background([[("a", lambda: _seeded(1)), ("b", lambda: os.getpid())], [("c", lambda: _seeded(2))]])
    folder = bg.dir
    try:
        c, (wall, cpu) = bg.result("c")  # asked for before the others
        np.testing.assert_array_equal(c, _seeded(2))
        assert wall >= 0 and cpu >= 0
        bg.wait_any(["a", "b"])
        assert bg.arrived("a")
        a, _ = bg.result("a")
        np.testing.assert_array_equal(a, _seeded(1))
        pid, _ = bg.result("b")
        assert pid != os.getpid()  # computed in another process
    finally:
        bg.close()
    assert not folder.exists()
    assert all(not p.is_alive() for p in bg.procs)


def test_a_lanes_error_is_raised_in_the_main_process():
    def boom():
        raise ValueError("bad stage")

    bg = rp._Background([[("x", boom), ("y", lambda: 1)]])
    try:
        with pytest.raises(ValueError, match="bad stage"):
            bg.result("x")
        with pytest.raises(RuntimeError, match="ended without a result"):
            bg.result("y")  # the lane stops at its first error
    finally:
        bg.close()


def test_processes_1_means_no_background():
    assert not rp.background_possible(rp.ReproduceSettings(10, 2, 0.1, 1, processes=1))


def test_page_parts_keep_their_order_and_anchors_apart():
    page, a, b = Page("t"), Page("t", anchor_prefix="a-"), Page("t", anchor_prefix="b-")
    b.heading("second", 2, anchor="two")
    b.heading("sub", 3)
    a.heading("first", 2, anchor="one")
    a.heading("sub", 3)
    a.figure("a.png", "fig a")
    for part in (a, b):
        page.extend(part)
    html = page.render()
    assert html.index('id="one"') < html.index('id="two"')
    assert 'id="a-s1"' in html and 'id="b-s1"' in html
    assert page.images == ["a.png"] and [t for _, t in page.toc] == ["first", "second"]


def _noisy(tag):
    """A job that prints the way PyMC does: Python's stderr and stdout, a logging handler, the raw file
    descriptor and a child process."""
    import logging
    import subprocess
    import sys

    print(f"{tag} on stdout")
    print(f"{tag} on stderr", file=sys.stderr)
    log = logging.getLogger(f"tmd-bayes-test-{tag}")
    log.addHandler(logging.StreamHandler())
    log.warning(f"{tag} via logging")
    os.write(2, f"{tag} on fd 2\n".encode())
    subprocess.run([sys.executable, "-c", f"import sys; print('{tag} from a child', file=sys.stderr)"], check=True)
    return tag


def test_a_jobs_console_output_is_kept_for_its_own_stage(capfd):
    bg = rp._Background([[("p", lambda: _noisy("PPP")), ("q", lambda: _noisy("QQQ"))]])
    try:
        assert bg.result("p")[0] == "PPP" and bg.result("q")[0] == "QQQ"
        out_p, out_q = bg.output("p"), bg.output("q")
        assert bg.output("p") == ""  # handed out once
    finally:
        bg.close()
    seen = capfd.readouterr()
    assert "PPP" not in seen.out + seen.err and "QQQ" not in seen.out + seen.err  # nothing on the terminal
    for tag, out in (("PPP", out_p), ("QQQ", out_q)):
        for where in ("on stdout", "on stderr", "via logging", "on fd 2", "from a child"):
            assert f"{tag} {where}" in out
    assert "QQQ" not in out_p and "PPP" not in out_q
    import io

    buf = io.StringIO()
    rp._print_output("Sampling 2 chains\nbar 10%\rbar 100%\n\n", "PyMC (nuts)", buf)
    assert buf.getvalue() == "  [PyMC (nuts)] Sampling 2 chains\n  [PyMC (nuts)] bar 100%\n"
