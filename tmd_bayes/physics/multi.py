"""Several tuned mass dampers on any floors: dense assembly and the plain reference.

A damper set is a tuple of :class:`~tmd_bayes.physics.structure.TMD` (each with its own floor). The degrees of
freedom are the floors 1..n (bottom to top) and then the dampers in the set's order: damper i is DOF n + i. Each
damper is a "story" (spring k_i and dashpot c_i) between its floor and its mass, exactly as the single damper
of :func:`~tmd_bayes.physics.structure.assemble`; a set of one damper assembles to the same matrices as that
damper alone (bit for bit), and :func:`~tmd_bayes.physics.structure.assemble` hands a tuple of dampers here.

All values SI (kg, N/m, N s/m).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tmd_bayes.physics.structure import TMD, Building, StructureError, assemble

__all__ = ["as_dampers", "damper_floors", "assemble_dampers", "is_damper_set", "n_dampers", "damper_labels",
           "stroke_histories"]


def is_damper_set(tmd) -> bool:
    """True when ``tmd`` is a sequence of dampers (tuple or list of :class:`TMD`), not one damper or None."""
    return isinstance(tmd, (tuple, list))


def as_dampers(tmd) -> tuple:
    """The dampers of ``tmd`` (None, one :class:`TMD` or a sequence of them) as a tuple (possibly empty).

    Raises
    ------
    StructureError
        An entry that is not a :class:`TMD`.
    """
    if tmd is None:
        return ()
    if isinstance(tmd, TMD):
        return (tmd,)
    if not isinstance(tmd, Sequence):
        raise StructureError(f"dampers: need a TMD or a sequence of TMDs, got {type(tmd).__name__}")
    out = tuple(tmd)
    for i, d in enumerate(out):
        if not isinstance(d, TMD):
            raise StructureError(f"dampers[{i}]: need a TMD, got {type(d).__name__}")
    return out


def n_dampers(tmd) -> int:
    """Number of dampers in ``tmd`` (None: 0; one TMD: 1; a sequence: its length)."""
    return len(as_dampers(tmd))


def damper_floors(building: Building, tmd) -> np.ndarray:
    """0-based floor index of each damper (None means the top floor).

    Raises
    ------
    StructureError
        A damper on a floor the building does not have.
    """
    return np.array([d.floor_index(building) for d in as_dampers(tmd)], dtype=np.int64)


def damper_labels(building: Building, tmd) -> list[str]:
    """Row labels of the dampers' strokes: ``damper`` for one damper, ``d<i>@fl<f>`` (damper i, 1-based, on
    floor f) for several."""
    ds = as_dampers(tmd)
    if len(ds) <= 1:
        return ["damper"]
    return [f"d{i + 1}@fl{f + 1}" for i, f in enumerate(damper_floors(building, ds))]


def assemble_dampers(building: Building, tmd) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass, damping and stiffness matrices of the building with every damper of ``tmd``
    (:func:`tmd_bayes.physics.structure.assemble` on the damper tuple).

    Parameters
    ----------
    building : Building
    tmd : TMD, sequence of TMD, or None

    Returns
    -------
    M, C, K : ndarray, shape (n + K, n + K)
        kg, N s/m, N/m; the dampers last, in the given order.
    """
    ds = as_dampers(tmd)
    damper_floors(building, ds)  # a bad floor fails here
    return assemble(building, ds)


def stroke_histories(building: Building, tmd, disp) -> np.ndarray:
    """Each damper's stroke x_d,i - x_f(i) (m), shape (N, K), from the displacements (N, n + K)."""
    disp = np.asarray(disp, dtype=float)
    n = building.n_floors
    floors = damper_floors(building, tmd)
    return np.column_stack([disp[:, n + i] - disp[:, f] for i, f in enumerate(floors)])
