"""The same building, damper and record in OpenSees (OpenSeesPy), optional: a check against an independent code.

The shear building is a 1-D chain of nodes (ndm = ndf = 1): the ground node fixed, one node per floor with its
floor mass, the damper an extra node with its mass; each story (and the damper) is a ``zeroLength`` element
whose material is an ``Elastic`` spring (k) in ``Parallel`` with a linear ``Viscous`` dashpot (c, exponent 1),
so the assembled M, C, K are exactly :func:`tmd_bayes.physics.structure.assemble`'s (explicit dampers, not
Rayleigh). The record enters as ``UniformExcitation`` of a ``Path`` time series (linear between samples, as
every integrator here reads it); displacements are relative to the ground. Integrator ``Newmark`` with the given
γ, β (default average acceleration), ``Linear`` algorithm, ``FullGeneral`` system, ``h = dt / substeps``.

OpenSeesPy is not a dependency: :func:`available` says whether it imports (on Linux its wheel ships BLAS/LAPACK
and gfortran in a ``lib`` folder that is not on the loader path; they are preloaded from there, which is what
putting the folder on ``LD_LIBRARY_PATH`` would do).
"""

from __future__ import annotations

import ctypes
import importlib
import importlib.util
from pathlib import Path

import numpy as np

from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structure import TMD, Building

__all__ = ["available", "simulate_opensees"]

_BUNDLED = ("libquadmath.so.0", "libgfortran.so.4", "libgomp.so.1", "libblas.so.3", "liblapack.so.3")
_state: dict = {}


def _import():
    """The ``openseespy.opensees`` module, or raise ImportError with the reason."""
    if "ops" in _state:
        return _state["ops"]
    if "error" in _state:
        raise ImportError(_state["error"])
    try:
        if importlib.util.find_spec("openseespy") is None:
            raise ImportError("openseespy is not installed (pip install openseespy)")
        spec = importlib.util.find_spec("openseespylinux")
        if spec is not None and spec.origin:  # Linux wheel: preload its bundled libraries
            lib = Path(spec.origin).parent / "lib"
            for name in _BUNDLED:
                if (lib / name).exists():
                    ctypes.CDLL(str(lib / name), mode=ctypes.RTLD_GLOBAL)
        try:
            ops = importlib.import_module("openseespy.opensees")
        except RuntimeError as e:  # openseespy wraps the loader's error in a RuntimeError
            raise ImportError(f"openseespy is installed but does not load: {e}") from None
    except ImportError as e:
        _state["error"] = str(e)
        raise
    _state["ops"] = ops
    return ops


def available() -> tuple[bool, str]:
    """(True, version) if OpenSeesPy loads here, else (False, the reason)."""
    try:
        ops = _import()
    except ImportError as e:
        return False, str(e)
    return True, f"OpenSeesPy {ops.version()}" if hasattr(ops, "version") else "OpenSeesPy"


def simulate_opensees(building: Building, tmd: TMD | None, record: GroundMotion, *, substeps: int = 1,
                      gamma: float = 0.5, beta: float = 0.25) -> np.ndarray:
    """Displacements (N, ndof) in m, relative to the ground, at the record's sample times (floors, then damper).

    ``tmd`` is None, one :class:`TMD`, or a sequence of them (several dampers, their nodes in order).

    Raises ImportError when OpenSeesPy is not available, RuntimeError when an analysis step fails.
    """
    ops = _import()
    if int(substeps) != substeps or substeps < 1:
        raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
    from tmd_bayes.physics.multi import as_dampers

    dampers = as_dampers(tmd)  # None, one TMD, or several (their nodes after the floors, in order)
    n = building.n_floors
    ndof = n + len(dampers)
    ops.wipe()
    try:
        ops.model("basic", "-ndm", 1, "-ndf", 1)
        ops.node(0, 0.0)
        ops.fix(0, 1)
        for i in range(1, ndof + 1):
            ops.node(i, 0.0)
        for i in range(n):
            ops.mass(i + 1, float(building.masses[i]))
        links = [(j, j + 1, building.stiffnesses[j], building.dampings[j]) for j in range(n)]
        for i, d in enumerate(dampers):
            ops.mass(n + 1 + i, float(d.mass))
            links.append((d.floor_index(building) + 1, n + 1 + i, d.stiffness, d.damping))
        for e, (i, j, k, c) in enumerate(links):
            tag = 3 * e + 1
            ops.uniaxialMaterial("Elastic", tag, float(k))
            ops.uniaxialMaterial("Viscous", tag + 1, float(c), 1.0)
            ops.uniaxialMaterial("Parallel", tag + 2, tag, tag + 1)
            ops.element("zeroLength", e + 1, i, j, "-mat", tag + 2, "-dir", 1)
        # the last sample once more: OpenSees' clock reaches the record's end a rounding error late, and a Path
        # series is zero past its last value
        values = [float(a) for a in record.acc] + [float(record.acc[-1])]
        ops.timeSeries("Path", 1, "-dt", float(record.dt), "-values", *values)
        ops.pattern("UniformExcitation", 1, 1, "-accel", 1)
        ops.constraints("Plain")
        ops.numberer("Plain")
        ops.system("FullGeneral")
        ops.integrator("Newmark", float(gamma), float(beta))
        ops.algorithm("Linear")
        ops.analysis("Transient")
        h = record.dt / int(substeps)
        X = np.zeros((record.n, ndof))
        nodes = range(1, ndof + 1)
        for k in range(1, record.n):
            if ops.analyze(int(substeps), h) != 0:
                raise RuntimeError(f"OpenSees analysis failed at t = {k * record.dt:g} s")
            X[k] = [ops.nodeDisp(i, 1) for i in nodes]
    finally:
        ops.wipe()
    return X
