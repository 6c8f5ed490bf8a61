"""Run reports: ``compute`` (numbers from InferenceData), ``figures`` (Figures), ``html`` (the page),
``sections`` (the run report shared by ``tmd-bayes report`` and ``tmd-bayes reproduce``).

:func:`write_report` is the whole of ``tmd-bayes report RUN.nc``.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["write_report", "default_out_dir"]


def default_out_dir(run_path: str | Path) -> Path:
    """``RUN.nc`` -> ``RUN_report/`` beside it."""
    p = Path(run_path)
    return p.with_name(p.stem + "_report")


def write_report(idata, out_dir: str | Path, *, run_name: str = "run", model=None, bins=None, dpi=90,
                 grid_marginals=None):
    """Write ``index.html``, ``summary.csv``, ``designs.csv`` and the PNG figures of one run into ``out_dir``.

    ``grid_marginals`` (name -> (x, pdf)), if given, are drawn dashed over the marginal posteriors.

    The folder is written in a temporary place and moved onto ``out_dir`` at the end (an existing folder
    is replaced; a failure leaves it untouched).

    Returns
    -------
    (Path, RunReport)
        The ``index.html`` path and what was computed.
    """
    from tmd_bayes.fileio import atomic_dir
    from tmd_bayes.report.html import Page
    from tmd_bayes.report.sections import run_sections

    out_dir = Path(out_dir)
    page = Page(f"tmd-bayes run report: {run_name}")
    with atomic_dir(out_dir) as tmp:
        rep = run_sections(page, idata, tmp, model=model, bins=bins, dpi=dpi, grid_marginals=grid_marginals)
        (tmp / "index.html").write_text(page.render(), encoding="utf-8")
    rep.files.append("index.html")
    return out_dir / "index.html", rep
