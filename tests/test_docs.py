"""Numbers the README and the documentation quote: each is a command's output rerun here, or a value of a
committed report checked here, or labelled on the page as an example from a named run.

- A ``console`` block (``$ command`` then its output) is the command's real output: the test reruns it and
  compares line by line. Only cheap commands may be shown that way (``tmd-bayes simulate`` without outputs).
- Every other block of output with a decimal number (a ``text`` or unlabelled block) and every Markdown table
  with one must say, in the lines just above it, that it is an example (of which run), or that a test checks it
  ("checked by `tests/test_docs.py`", and then it is one of the tables checked below).
- The answer table (README and the guide's "The answer, in short") and the sentences around it are checked
  against the committed report ``reports/paper/`` (its CSV files and page).
"""

import csv
import html
import math
import re
import shlex

import pytest

from tests.test_readme import PAGES, REPO, _code_blocks, prompt_blocks
from tmd_bayes.cli import main

DECIMAL = re.compile(r"\d\.\d")
#: the last line of a console block whose command is refused: its exit status
EXIT_LINE = re.compile(r"^\[exit status (\d+)\]$")
#: how far above a block or table its label may be (lines)
LABEL_LINES = 8
LABEL = re.compile(r"\bexamples?\b|checked by `tests/", re.IGNORECASE)
CHECKED_HERE = "checked by `tests/test_docs.py`"
#: the tables this file checks, by their header row
ANSWER_HEADER = "| | m_d [fraction] | k_d [MN/m] | c_d [MN·s/m] | top-floor peak / RMS reduction vs no TMD |"
CHECKED_TABLES = {ANSWER_HEADER}
PAPER = REPO / "reports" / "paper"


# --- $-prompt blocks: rerun and compared ---------------------------------------------------------------------

def _prompted():
    seen = {}
    for page, text in PAGES.items():
        for cmd, shown in prompt_blocks(text):
            seen.setdefault((cmd, tuple(shown)), []).append(page)
    return [pytest.param(cmd, list(shown), pages, id=f"{pages[0]}: {cmd}") for (cmd, shown), pages in seen.items()]


PROMPTED = _prompted()


def test_pages_show_commands_with_their_output():
    assert len(PROMPTED) >= 3
    assert any("README.md" in p.values[2] for p in PROMPTED)


@pytest.mark.parametrize("cmd, shown, pages", PROMPTED)
def test_prompted_output_is_the_commands_output(cmd, shown, pages, capsys):
    words = shlex.split(cmd)
    assert words[:2] == [".venv/bin/tmd-bayes", "simulate"] and "--out" not in words and "--plot" not in words, (
        f"{pages}: `$ {cmd}` is shown with its output, but only cheap commands without outputs are rerun here; "
        f"show another command's output in a ```text block labelled as an example from a named run")
    capsys.readouterr()
    expected = 0
    if shown and EXIT_LINE.match(shown[-1]):  # a refusal shown with its status: `[exit status 2]` last
        expected = int(EXIT_LINE.match(shown[-1]).group(1))
        shown = shown[:-1]
    assert main(words[1:]) == expected
    out = capsys.readouterr()
    got = [line.rstrip() for line in (out.out + out.err).rstrip("\n").split("\n")]
    want = [line.rstrip() for line in shown]
    while want and not want[-1]:
        want.pop()
    assert got == want, f"{pages}: the output shown for `{cmd}` is not what it prints now"


# --- every other number: labelled or checked -------------------------------------------------------------------

def _numeric_blocks(text):
    """(kind, first line, the label context above it) of each output block or table holding a decimal."""
    lines = text.splitlines()
    out, i, n = [], 0, len(lines)
    while i < n:
        line = lines[i]
        if line.startswith("```"):
            lang = line[3:].strip()
            j = i + 1
            while j < n and not lines[j].startswith("```"):
                j += 1
            body = lines[i + 1:j]
            if lang in ("", "text") and any(DECIMAL.search(b) for b in body):
                out.append(("block", line, "\n".join(lines[max(0, i - LABEL_LINES):i])))
            i = j + 1
            continue
        if line.startswith("|"):
            j = i
            while j < n and lines[j].startswith("|"):
                j += 1
            if any(DECIMAL.search(b) for b in lines[i + 2:j]):
                out.append(("table", line, "\n".join(lines[max(0, i - LABEL_LINES):i])))
            i = j
            continue
        i += 1
    return out


NUMERIC = [pytest.param(page, kind, first, ctx, id=f"{page}: {kind} {first[:50]}")
           for page, text in PAGES.items() for kind, first, ctx in _numeric_blocks(text)]


def test_the_pages_quote_numbers():
    assert len(NUMERIC) > 10


@pytest.mark.parametrize("page, kind, first, ctx", NUMERIC)
def test_every_block_of_numbers_is_labelled_or_checked(page, kind, first, ctx):
    assert LABEL.search(ctx), (
        f"{page}: the {kind} starting {first!r} quotes numbers without saying where they come from: say in the "
        f"lines above it that it is an example of a named run (\"Example output of `.venv/bin/tmd-bayes ...` "
        f"(the run of ...)\"), or show a cheap command's output after a `$` prompt in a ```console block, which the "
        f"tests rerun")
    paragraph = ctx.rstrip("\n").split("\n\n")[-1]  # the paragraph right above
    if CHECKED_HERE in paragraph and kind == "table":
        assert first in CHECKED_TABLES, f"{page}: says {CHECKED_HERE} but this table is not one it checks"


# --- the answer table against the committed report -----------------------------------------------------------

def _csv_rows(name, key):
    with open(PAPER / name, newline="", encoding="utf-8") as f:
        return {row[key]: row for row in csv.DictReader(f)}


def _page_text():
    text = html.unescape(re.sub(r"<[^>]+>", " ", (PAPER / "index.html").read_text(encoding="utf-8")))
    return " ".join(text.split())


def _close(shown: str, value: float, source_digits: int | None = None, mc: float = 0.0) -> bool:
    """``shown`` is ``value`` rounded as printed (half a unit of its last digit), plus the rounding of the source
    when that was printed with ``source_digits`` decimals, plus ``mc`` (a Monte Carlo tolerance)."""
    s = shown.strip().rstrip("%").strip()
    decimals = len(s.split(".")[1]) if "." in s else 0
    tol = 0.5 * 10 ** -decimals + (0.5 * 10 ** -source_digits if source_digits is not None else 0) + mc + 1e-12
    return math.isfinite(value) and abs(float(s) - value) <= tol


def _answer_rows():
    adapt = _csv_rows("adapt_designs.csv", "design")
    means = {k: {r["parameter"]: float(r["mean"]) for r in _csv_rows(f"{k}_summary.csv", "parameter").values()}
             for k in ("adapt", "pymc")}
    mcse = {r["parameter"]: float(r["mcse_mean"]) for r in _csv_rows("pymc_summary.csv", "parameter").values()}
    # NUTS's trajectories amplify last-bit differences of the likelihood, which depend on the CPU's vector width:
    # a rerun on another machine (the quick start rewrites reports/paper) moves its means within their Monte
    # Carlo error; two runs differ by sqrt(2) MCSE in sd, so the shown value may be 4 of those off
    nuts = {n: (means["pymc"][n], 4 * math.sqrt(2) * mcse[n]) for n in ("m_d", "k_d", "c_d")}
    grid = re.search(r"grid mean ([\d.]+) ([\d.]+) ([\d.]+)", _page_text())
    assert grid, "reports/paper/index.html: no 'grid mean' row"
    g = [float(x) for x in grid.groups()]

    def design(row):
        r = adapt[row]
        return [[float(r["m_d"])], [float(r["k_d_MN_per_m"])], [float(r["c_d_MNs_per_m"])],
                [100 * float(r["peak_reduction"]), 100 * float(r["rms_reduction"])]]

    return {
        "paper's MCMC optimum": design("paper"),
        "literature TMD (Hadi & Arfiadi)": design("literature TMD"),
        "posterior mean, grid (ground truth)": [[g[0]], [g[1]], [g[2]], []],
        "posterior mean, adapted MH / NUTS": [[means["adapt"][n], nuts[n]] for n in ("m_d", "k_d", "c_d")] + [[]],
        "most-visited bin, adapted MH (Fig. 10 rule)": design("mode bin"),
    }


@pytest.mark.parametrize("page", ["README.md", "docs/guide/the-answer.md"])
def test_the_answer_table_is_the_committed_reports(page):
    text = PAGES[page]
    lines = text.splitlines()
    assert ANSWER_HEADER in lines, f"{page}: no answer table"
    start = lines.index(ANSWER_HEADER)
    assert CHECKED_HERE in "\n".join(lines[max(0, start - LABEL_LINES):start])
    rows = {}
    for line in lines[start + 2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip("|").split("|")]
        rows[cells[0]] = cells[1:]
    expected = _answer_rows()
    grid_digits = 4  # the report page prints the grid means to 4 significant digits
    for label, values in expected.items():
        assert label in rows, f"{page}: the answer table has no row {label!r}"
        for col, (cell, want) in enumerate(zip(rows[label], values)):
            shown = [s for s in re.split(r"\s*/\s*", cell) if s]
            assert len(shown) == len(want), f"{page}: {label!r} column {col + 1}: {cell!r}, expected {len(want)} values"
            for s, v in zip(shown, want):
                src, mc = None, 0.0
                if isinstance(v, tuple):  # (value, Monte Carlo tolerance)
                    v, mc = v
                if label.startswith("posterior mean, grid"):
                    src = grid_digits - 1 - int(math.floor(math.log10(abs(v))))
                assert _close(s, v, src, mc), f"{page}: {label!r} shows {s}, the committed report has {v:.6g}"


def test_the_answer_pages_sentences_are_the_committed_reports():
    text = " ".join(PAGES["docs/guide/the-answer.md"].split())
    listing = {r["parameter"]: r for r in _csv_rows("listing_summary.csv", "parameter").values()}
    table1 = {r["parameter"]: r for r in _csv_rows("mh_summary.csv", "parameter").values()}
    adapt = {r["parameter"]: r for r in _csv_rows("adapt_summary.csv", "parameter").values()}
    prior = re.search(r"prior mean ([\d.]+) ([\d.]+) ([\d.]+)", _page_text())
    m = re.search(r"means ([\d.]+), ([\d.]+) vs prior means ([\d.]+), ([\d.]+)\) and k_d does not converge "
                  r"\(R-hat ([\d.]+)\)", text)
    assert m and prior, "the-answer.md: the listing sentence changed; update this test"
    assert _close(m[1], float(listing["m_d"]["mean"])) and _close(m[2], float(listing["c_d"]["mean"]))
    assert _close(m[3], float(prior[1]), 5) and _close(m[4], float(prior[3]), 4)
    assert _close(m[5], float(listing["k_d"]["r_hat"]))
    m = re.search(r"in 1e5 iterations \(R-hat ([\d.]+), bulk ESS (\d+)\)", text)
    assert m and _close(m[1], float(table1["k_d"]["r_hat"])) and _close(m[2], float(table1["k_d"]["ess_bulk"]))
    m = re.search(r"converges in the same number of iterations \(R-hat ([\d.]+), ESS > ([\d,]+)\)", text)
    assert m and _close(m[1], max(float(r["r_hat"]) for r in adapt.values()))
    assert min(float(r["ess_bulk"]) for r in adapt.values()) > float(m[2].replace(",", ""))
    mh = " ".join(PAGES["docs/guide/sampling-mh.md"].split())
    m = re.search(r"the means are ([\d.]+) / ([\d.]+) / ([\d.]+) and k_d's R-hat ([\d.]+)", mh)
    assert m, "sampling-mh.md: the listing sentence changed; update this test"
    for s, p in zip(m.groups()[:3], ("m_d", "k_d", "c_d")):
        assert _close(s, float(listing[p]["mean"])), (p, s)
    assert _close(m[4], float(listing["k_d"]["r_hat"]))


def test_code_blocks_parse():
    """Every page's fences are closed (an unclosed fence swallows the rest of the page)."""
    for page, text in PAGES.items():
        fences = [line for line in text.splitlines() if line.startswith("```")]
        assert len(fences) % 2 == 0, f"{page}: an unclosed ``` fence"
        assert _code_blocks(text) is not None


def test_commands_page_lists_every_subcommand():
    """docs/guide/commands.md has a table row for every subcommand of ``tmd-bayes --help``."""
    import argparse

    from tmd_bayes.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    names = list(sub.choices)
    assert len(names) >= 16
    page = (REPO / "docs" / "guide" / "commands.md").read_text(encoding="utf-8")
    listed = set(re.findall(r"^\| `\.venv/bin/tmd-bayes ([a-z][a-z-]*)", page, re.MULTILINE))
    assert not set(names) - listed, f"docs/guide/commands.md lacks {sorted(set(names) - listed)}"
