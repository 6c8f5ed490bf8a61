"""The README as a newcomer uses it: every command it shows runs as shown after the quick start, and its Python
API script runs exactly as printed.

Commands are read from fenced code blocks (each line, split at ``&&``) and from inline code spans. A command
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


def commands():
    """(command text, where) for every command the README shows."""
    found = []
    for lang, lines in _code_blocks(README):
        if lang not in ("", "bash", "sh", "console"):
            continue
        for line in lines:
            for part in line.split("&&"):
                if _is_command(part):
                    found.append((part.strip(), "code block"))
    for span, line in _spans(README):
        if _is_command(span):
            found.append((span.strip(), "heading" if line.startswith("#") else "text"))
    return found


COMMANDS = commands()
SUBPARSERS = build_parser()._subparsers._group_actions[0].choices


def test_the_readme_shows_commands():
    tb = [c for c, _ in COMMANDS if "tmd-bayes" in c]
    assert len(tb) > 20 and any(c.startswith(VENV_BIN + "tmd-bayes reproduce") for c in tb)


@pytest.mark.parametrize("cmd, where", COMMANDS)
def test_command_runs_from_the_repository_root_after_the_quick_start(cmd, where):
    words = cmd.split()
    if cmd.startswith(BEFORE_VENV):
        return
    bare_name = len(words) <= 2 and words[0] == "tmd-bayes" and where != "code block"
    if not bare_name:
        assert cmd.startswith(VENV_BIN), (f"README shows `{cmd}` ({where}): nothing the quick start installs is "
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
    if not bare_name and not PLACEHOLDER.search(cmd):  # a concrete command: it must parse
        args = build_parser().parse_args(shlex.split(cmd)[1:])
        assert args.command == name


def test_cheap_readme_commands_run_as_shown(tmp_path, capsys):
    """The simulate commands run (the first one as a real subprocess, exactly as printed, from the repository
    root; .venv/bin/tmd-bayes is this interpreter's console script when the suite runs from another venv)."""
    cheap = sorted({c for c, _ in COMMANDS if c.startswith(VENV_BIN + "tmd-bayes simulate")
                    and not PLACEHOLDER.search(c) and "--out" not in c and "--plot" not in c})
    assert cheap, "the README shows no concrete simulate command"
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
    """The README's Python API block, written to a file unchanged and run from a folder laid out like the
    repository root (models/ beside it); it must print no warning."""
    text = README.split("## Python API", 1)[1]
    blocks = [lines for lang, lines in _code_blocks(text) if lang == "python"]
    assert blocks, "no ```python block in the Python API section"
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
