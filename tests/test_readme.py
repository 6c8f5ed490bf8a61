"""The README and the documentation pages as a newcomer uses them: every command they show runs as shown after the
quick start, and the Python API page's script runs exactly as printed.

The pages are README.md and every docs/**/*.md (the site's sources; pages added later are covered without a change
here). Commands are read from fenced code blocks (each line of a ``bash``/``sh`` block, split at ``&&``; the
``$ `` lines of a ``console``/``text`` block) and from inline code spans. A command
with arguments must be written as it runs from the repository root after the quick start
(``.venv/bin/tmd-bayes ...``, ``.venv/bin/python ...``): nothing the quick start installs is on PATH. A span
that only names a command (``tmd-bayes report`` in a sentence) must name one that exists. Every command's
subcommand and options must exist in :func:`tmd_bayes.cli.build_parser`; a concrete command (no ``[...]``,
``|``, ``...`` or placeholder like ``RUN.nc``) must parse, and the cheap ones (``simulate``) are run.
"""

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from tmd_bayes.cli import build_parser, main

REPO = Path(__file__).resolve().parent.parent
README = (REPO / "README.md").read_text(encoding="utf-8")
#: generated or built files under docs/ are not pages
_NOT_PAGES = ("_build", "generated")


def doc_pages():
    """README.md and every Markdown page of the documentation, as paths relative to the repository."""
    pages = [Path("README.md")]
    pages += sorted(p.relative_to(REPO) for p in (REPO / "docs").rglob("*.md")
                    if not any(part in _NOT_PAGES for part in p.relative_to(REPO / "docs").parts))
    return pages


PAGES = {str(p): (REPO / p).read_text(encoding="utf-8") for p in doc_pages()}
VENV_BIN = ".venv/bin/"
#: what may run before the quick start made .venv (the quick start itself)
BEFORE_VENV = ("python3 -m venv",)
PLACEHOLDER = re.compile(r"\[|\||\.\.\.|\.\.,|\b(?:MODEL\.toml|RUN\.nc|FILE\.\w+|DIR|PATH|LIST|CASE|NAME|N|S|F|R|T|Q)\b")


def _code_blocks(text):
    """(language, [lines]) of each fenced block."""
    out, lang, lines = [], None, None
    for line in text.splitlines():
        if line.startswith("```"):
            if lines is None:
                lang, lines = line[3:].strip(), []
            else:
                out.append((lang, lines))
                lines = None
        elif lines is not None:
            lines.append(line)
    return out


def _spans(text):
    """Inline code spans outside fenced blocks, with the line they are on."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
            continue
        if fenced:
            continue
        for m in re.finditer(r"`([^`]+)`", line):
            out.append((m.group(1).replace("\\|", "|"), line))
    return out


def _is_command(s):
    s = s.strip()
    if re.match(r"^\S+ [\w-]+: ", s):  # a program's output ("tmd-bayes simulate: error: ..."), not a command
        return False
    return re.match(r"^(\.venv/bin/)?(tmd-bayes|python3?|pip|pytest)(\s|$)", s) is not None


def commands(text, page="README.md"):
    """(command text, where) for every command a page shows."""
    found = []
    for lang, lines in _code_blocks(text):
        if lang not in ("", "bash", "sh", "console", "text"):
            continue
        prompt_only = lang in ("console", "text")
        for line in lines:
            if line.startswith("$ "):
                line = line[2:]
            elif prompt_only:  # the lines of a console block that are not after a prompt are its output
                continue
            for part in line.split("&&"):
                if _is_command(part):
                    found.append((part.strip(), f"{page}: code block"))
    for span, line in _spans(text):
        if _is_command(span):
            found.append((span.strip(), f"{page}: " + ("heading" if line.startswith("#") else "text")))
    return found


COMMANDS = [c for page, text in PAGES.items() for c in commands(text, page)]
SUBPARSERS = build_parser()._subparsers._group_actions[0].choices


def test_the_readme_shows_commands():
    readme = [c for c, _ in commands(README) if "tmd-bayes" in c]
    assert any(c.startswith(VENV_BIN + "tmd-bayes reproduce") for c in readme)
    assert any(c.startswith(VENV_BIN + "tmd-bayes simulate") for c in readme)
    tb = [c for c, _ in COMMANDS if "tmd-bayes" in c]
    assert len(tb) > 20


def test_every_docs_page_is_read():
    """The pages the checks read are the site's sources: the guide, the gallery, the API index."""
    names = set(PAGES)
    for page in ("docs/index.md", "docs/guide/getting-started.md", "docs/guide/python-api.md",
                 "docs/examples/index.md", "docs/api/index.md"):
        assert page in names, page
    assert not any("_build" in n or "generated" in n for n in names)


@pytest.mark.parametrize("cmd, where", COMMANDS)
def test_command_runs_from_the_repository_root_after_the_quick_start(cmd, where):
    words = cmd.split()
    if cmd.startswith(BEFORE_VENV):
        return
    bare_name = len(words) <= 2 and words[0] == "tmd-bayes" and not where.endswith("code block")
    if not bare_name:
        assert cmd.startswith(VENV_BIN), (f"{where} shows `{cmd}`: nothing the quick start installs is "
                                          f"on PATH; write `{VENV_BIN}{cmd}`")
    prog = words[0].removeprefix(VENV_BIN)
    if prog != "tmd-bayes":
        assert prog in ("python", "pip"), cmd
        return
    if len(words) == 1 or words[1] == "...":  # the program alone, or "tmd-bayes ..." meaning any command
        return
    name = words[1]
    assert name in SUBPARSERS or name in ("--help", "--version"), f"`{cmd}`: no subcommand {name!r}"
    if name not in SUBPARSERS:
        return
    known = set(SUBPARSERS[name]._option_string_actions)
    for opt in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", cmd):
        assert opt in known, f"`{cmd}`: tmd-bayes {name} has no option {opt}"
    if not bare_name and not PLACEHOLDER.search(cmd) and "--help" not in words:  # a concrete command: it parses
        args = build_parser().parse_args(shlex.split(cmd)[1:])
        assert args.command == name


def prompt_blocks(text):
    """(command, shown output lines) of every ``console`` block: a ``$ `` line, then what the command prints."""
    out = []
    for lang, lines in _code_blocks(text):
        if lang == "console" and lines and lines[0].startswith("$ "):
            out.append((lines[0][2:].strip(), lines[1:]))
    return out


#: the commands whose output a page shows after a prompt: tests/test_docs.py reruns them and compares
PROMPTED = {cmd for text in PAGES.values() for cmd, _ in prompt_blocks(text)}


def test_cheap_readme_commands_run_as_shown(tmp_path, capsys):
    """The simulate commands run (the first one as a real subprocess, exactly as printed, from the repository
    root; .venv/bin/tmd-bayes is this interpreter's console script when the suite runs from another venv). Those
    shown with their output are rerun and compared by tests/test_docs.py instead."""
    cheap = sorted({c for c, _ in COMMANDS if c.startswith(VENV_BIN + "tmd-bayes simulate")
                    and not PLACEHOLDER.search(c) and "--out" not in c and "--plot" not in c} - PROMPTED)
    assert cheap, "the pages show no concrete simulate command"
    exe = REPO / ".venv" / "bin" / "tmd-bayes"
    prefix = [str(exe)] if exe.is_file() else [sys.executable, "-m", "tmd_bayes"]
    first = shlex.split(cheap[0])[1:]
    r = subprocess.run(prefix + first, cwd=REPO, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "COLUMNS": "120"})
    assert r.returncode == 0, r.stderr
    assert "peak [m]" in r.stdout
    for c in cheap[1:]:
        assert main(shlex.split(c)[1:]) == 0, c
    capsys.readouterr()


def test_the_python_api_script_runs_exactly_as_printed(tmp_path):
    """The Python API page's block, written to a file unchanged and run from a folder laid out like the
    repository root (models/ beside it); it must print no warning."""
    text = PAGES["docs/guide/python-api.md"]
    blocks = [lines for lang, lines in _code_blocks(text) if lang == "python"]
    assert blocks, "no ```python block on the Python API page"
    script = "\n".join(blocks[0]) + "\n"
    for name in ("load_model", "simulate", "Likelihood", "sample_mh", "save_run", "load_run", "az.summary",
                 "make_prior", "JointPrior"):
        assert name in script, name
    (tmp_path / "models").symlink_to(REPO / "models")
    (tmp_path / "api.py").write_text(script, encoding="utf-8")
    r = subprocess.run([sys.executable, "-W", "always", "api.py"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=600, env={k: v for k, v in os.environ.items() if k != "PYTENSOR_FLAGS"})
    assert r.returncode == 0, r.stderr
    assert "reference: top-floor peak 0.1012 m, RMS 0.0276 m" in r.stdout
    assert "log-likelihood of the literature TMD: -14.841 (status 0: 0 = ok)" in r.stdout
    assert r.stdout.count("r_hat") == 2 and (tmp_path / "runs" / "api.nc").is_file()
    assert "Warning" not in r.stderr, r.stderr
