"""Shared fixtures: the paper's model, record and reference TMD; a fixed seed."""

import matplotlib
import pytest

matplotlib.use("Agg")

from tmd_bayes.config import load_model  # noqa: E402
from tmd_bayes.physics.records import named_record  # noqa: E402
from tmd_bayes.physics.structure import TMD, Building  # noqa: E402

SEED = 20231205


@pytest.fixture(scope="session")
def paper_model():
    return load_model()


@pytest.fixture(scope="session")
def elcentro():
    return named_record("elcentro")


@pytest.fixture(scope="session")
def paper_building():
    return Building.paper()


@pytest.fixture(scope="session")
def reference_tmd():
    """Hadi & Arfiadi (1998): 108 t, 3.7129 MN/m, 0.197 MN s/m."""
    return TMD(108e3, 3.7129e6, 0.197e6)
