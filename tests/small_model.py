"""The small model the CLI-level tests run on: 3 stories of the paper's floors, the first 3 s of El Centro.

``small_model_text(sampler=..., priors=..., extra=...)`` builds the TOML; ``write_small_model(tmp_path, text)``
writes it beside ``short.csv`` (the record segment it points to) and returns its path.
"""

from pathlib import Path

from tmd_bayes.physics.records import data_dir

BUILDING = """
[building]
floors = 3
floor_mass_t = 360.0
story_stiffness_MN_per_m = 650.0
story_damping_MNs_per_m = 6.2

[record]
path = "short.csv"
units = "g"
"""

#: Table I priors
TABLE_I_PRIORS = """
[priors.m_d]
family = "truncnormal"
mu = 0.05
sd = 0.03

[priors.k_d]
family = "truncnormal"
mu = 3.7
sd = 1.5

[priors.c_d]
family = "truncnormal"
mu = 0.197
sd = 0.10
"""

#: the Table I start with steps that mix on the 3-story problem
START_AND_STEPS = """initial = { m_d = 0.03, k_d = 3.0, c_d = 0.12 }
step = { m_d = 0.005, k_d = 0.05, c_d = 0.01 }
"""


def small_model_text(sampler: str, *, priors: str = TABLE_I_PRIORS, extra: str = "") -> str:
    """TOML of the small model; ``sampler`` is the body of its [sampler] table, ``extra`` more tables
    placed before the priors (e.g. ``[tmd.paper]``)."""
    return BUILDING + extra + priors + "\n[sampler]\n" + sampler


def write_small_model(tmp_path: Path, text: str, name: str = "small.toml") -> Path:
    """Write ``short.csv`` (El Centro to 3 s) and the model ``name`` into ``tmp_path``."""
    lines = (data_dir() / "elcentro_1940_ns_chopra.csv").read_text().splitlines()
    (tmp_path / "short.csv").write_text("\n".join(lines[:151]) + "\n")
    p = tmp_path / name
    p.write_text(text)
    return p
