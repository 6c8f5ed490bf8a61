"""Sphinx configuration of the tmd-bayes documentation.

Build from the repository root (warnings are errors, as in .ci/run)::

    .venv/bin/python -m sphinx -W --keep-going -b html docs docs/_build/html
"""

import logging
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tmd_bayes import __version__  # noqa: E402

project = "tmd-bayes"
author = "the tmd-bayes authors"
copyright = "the tmd-bayes authors, MIT licence"
release = __version__
version = __version__

extensions = [
    "myst_parser",
    "sphinx.ext.autodoc",
    "sphinx.ext.autosummary",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
]

source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "Thumbs.db", ".DS_Store"]
root_doc = "index"

myst_enable_extensions = ["colon_fence", "dollarmath"]
myst_heading_anchors = 3

napoleon_google_docstring = False
napoleon_numpy_docstring = True
napoleon_use_rtype = False

autosummary_generate = True
autosummary_ignore_module_all = True
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_default_options = {"members": True, "show-inheritance": False}
# heavy optional imports the API pages do not need to execute
autodoc_mock_imports = ["openseespy"]

html_theme = "furo"
html_title = f"tmd-bayes {release}"
html_static_path = []
# the sites are read offline: no fonts or scripts from the network
html_theme_options = {"navigation_with_keys": True}

napoleon_use_ivar = True  # "Attributes" as fields: a property documented twice is one object
autodoc_inherit_docstrings = False  # PyTensor's Op docstrings are not ours (and not numpy style)
# ambiguous short type names in "Parameters" (n, Likelihood, ...): each still links to one target
suppress_warnings = ["ref.python"]

_ABS = re.compile(r"(?<![`\\|])\|(?=[^\s|`])([^|`\n]*?[^\s|`\\])\|(?![`|_])")


def _plain_bars(app, what, name, obj, options, lines):
    """The docstrings write |x| for a norm or an absolute value (plain text, as read in a terminal); reST
    would take it for a substitution, so the bars are escaped (tables' bar lines left alone)."""
    for i, line in enumerate(lines):
        if line.lstrip().startswith(("|", "+")) or "``" in line and line.count("|") == 0:
            continue
        lines[i] = _ABS.sub(lambda m: "\\|" + m.group(1) + "\\|", line)


class _GuideGlobMayBeEmpty(logging.Filter):
    """The user guide's toctree lists its pages in reading order, then globs ``guide/*`` so that a page added later
    appears without an edit here; that glob matching nothing new (every page already listed) is no fault. Sphinx
    gives this warning no type to suppress it by, so it is filtered by its text: only for ``guide/*``."""

    def filter(self, record):
        return not ("toctree glob pattern" in str(record.msg) and record.args and record.args[0] == "guide/*")


def setup(app):
    app.connect("autodoc-process-docstring", _plain_bars)
    logging.getLogger("sphinx.sphinx.directives.other").addFilter(_GuideGlobMayBeEmpty())
