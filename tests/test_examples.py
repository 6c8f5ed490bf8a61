"""The gallery: every script in examples/ runs as printed in the docs, from a folder laid out like the repository
root (models/ and examples/ beside it), and prints what its docstring promises.

The quick ones run in this process (they share the suite's imports: about a second of sampling each); PyMC's
NUTS, the Dask study and the prior swap (two sampling runs) run as real subprocesses and are marked slow. A script's own scale can be lowered here
(``SCALE``: its constant line replaced before it runs), never its code.
"""

import os
import re
import runpy
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "examples"
GALLERY = (REPO / "docs" / "examples" / "index.md").read_text(encoding="utf-8")

#: script -> the lines of output it must print (regular expressions, searched in order)
EXPECT = {
    "simulate_paper_building.py": [r"no TMD: top-floor peak 0\.1762 m, RMS 0\.0401 m",
                                   r"reference: top-floor peak 0\.1012 m \(42\.6% less\), RMS 0\.0276 m \(31\.2% less\)",
                                   r"peak stroke 0\.285 m", r"saved runs/simulate_paper_building\.png"],
    "mh_sampling.py": [r"r_hat", r"converged: posterior-mean design m_d 0\.04\d\d, k_d 5\.\d\d MN/m",
                       r"acceptance rate 0\.\d\d"],
    "grid_posterior.py": [r"m_d: mean 0\.042\d", r"k_d: mean 5\.3\d",
                          r"largest change from halving the spacing: .* tolerance 0\.01 sd: converged"],
    "swap_prior.py": [r"k_d prior Table I truncnormal: posterior mean 5\.\d\d MN/m",
                      r"k_d prior lognormal\(1\.5, 0\.4\): posterior mean 6\.\d\d MN/m"],
    "pymc_nuts.py": [r"r_hat", r"divergences: \d+, mean step size", r"(converged|not converged)"],
    "small_study.py": [r"k_d prior truncnormal\(mu=3\.7, sd=1\.5\): posterior mean 5\.\d\d MN/m .*; ok\)",
                       r"k_d prior lognormal\(mu=1\.5, sigma=0\.4\): posterior mean 6\.\d\d MN/m .*; ok\)"],
}
#: scripts run in a subprocess, marked slow
SLOW = {"pymc_nuts.py": 1200, "small_study.py": 900, "swap_prior.py": 900}  # timeouts, s (generous: a shared machine)
#: constant lines lowered for the test run (the docs show the script's own values)
SCALE = {"pymc_nuts.py": ("DRAWS, TUNE = 1_000, 1_000", "DRAWS, TUNE = 150, 150")}


def _layout(tmp_path, name):
    (tmp_path / "models").symlink_to(REPO / "models")
    (tmp_path / "examples").mkdir()
    for f in EXAMPLES.iterdir():
        if f.suffix == ".toml":
            (tmp_path / "examples" / f.name).symlink_to(f)
    text = (EXAMPLES / name).read_text(encoding="utf-8")
    if name in SCALE:
        old, new = SCALE[name]
        assert old in text, f"{name}: the line {old!r} the test lowers is gone"
        text = text.replace(old, new)
    script = tmp_path / "examples" / name
    script.write_text(text, encoding="utf-8")
    return script


def _check(name, out):
    pos = 0
    for pattern in EXPECT[name]:
        m = re.compile(pattern).search(out, pos)
        assert m, f"{name}: no output matching {pattern!r} after position {pos}:\n{out}"
        pos = m.end()


def test_every_script_is_in_the_gallery_and_tested():
    scripts = sorted(p.name for p in EXAMPLES.glob("*.py"))
    assert len(scripts) >= 6
    assert sorted(EXPECT) == scripts, "a script in examples/ without expected output here (or the reverse)"
    for name in scripts:
        assert f"examples/{name}" in GALLERY, f"docs/examples/index.md does not show examples/{name}"
        doc = (EXAMPLES / name).read_text(encoding="utf-8")
        assert f".venv/bin/python examples/{name}" in doc, f"{name}: its docstring does not say how to run it"


@pytest.mark.parametrize("name", sorted(n for n in EXPECT if n not in SLOW))
def test_quick_script_runs(name, tmp_path, monkeypatch, capsys):
    script = _layout(tmp_path, name)
    monkeypatch.chdir(tmp_path)
    runpy.run_path(str(script), run_name="__main__")
    _check(name, capsys.readouterr().out)


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(SLOW))
def test_slow_script_runs_as_a_program(name, tmp_path):
    script = _layout(tmp_path, name)
    env = {k: v for k, v in os.environ.items() if k != "PYTENSOR_FLAGS"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    r = subprocess.run([sys.executable, str(script.relative_to(tmp_path))], cwd=tmp_path, capture_output=True,
                       text=True, timeout=SLOW[name], env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    _check(name, r.stdout)


def test_scripts_test_convergence_on_unrounded_values():
    """ArviZ's summary rounds R-hat to two decimals by default (1.0149 shows as 1.01 and passes R-hat <= 1.01):
    every script that reads a summary asks for the unrounded one."""
    calls = 0
    for path in sorted(EXAMPLES.glob("*.py")):
        text = path.read_text(encoding="utf-8")
        for m in re.finditer(r"az\.summary\(([^()]|\([^()]*\))*\)", text):
            calls += 1
            assert 'round_to="none"' in m.group(0), f"{path.name}: {m.group(0)} rounds R-hat; add round_to=\"none\""
    assert calls >= 3


def test_grid_script_uses_the_commands_tolerance():
    """examples/grid_posterior.py's verdict uses `tmd-bayes grid`'s default --tol (the same constant)."""
    from tmd_bayes.cli import build_parser
    from tmd_bayes.inference.grid import CONVERGENCE_TOL

    assert build_parser().parse_args(["grid"]).tol == CONVERGENCE_TOL == 0.01
    assert "tol=CONVERGENCE_TOL" in (EXAMPLES / "grid_posterior.py").read_text(encoding="utf-8")
