"""Response quantities engineers design for, as linear outputs of the RK4 state.

The state is z = (x, x') (floors 1..n, then the damper when there is one; relative to the ground), the
input u the ground acceleration (m/s^2), z' = A z + B u (:func:`structure.state_space`). Every quantity is
a set of output rows::

    y[n] = S z[n] + P (A z[n] + B u[n]) + d u[n]  =  C z[n] + D u[n],   C = S + P A,  D = P B + d

S picks state entries, P picks entries of the state derivative (the accelerations), d is a direct ground
term. Only P A depends on the damper's parameters, so dC/dθ = P dA/dθ (the exact gradient uses this).

========================  ===========================================================  ======================
quantity                  rows                                                          unit
========================  ===========================================================  ======================
``top_displacement``      x_n (the paper's objective)                                   m
``displacement``          x_j, every floor j = 1..n                                     m
``drift``                 x_j - x_(j-1), every story (x_0 = 0, the ground); divided     m (ratio: -)
                          by the story height h_j where heights are given (the drift
                          ratio)
``acceleration``          absolute floor acceleration x_j'' + a_g, every floor: P       m/s^2
                          picks x_j'' = (A z + B u)_j' and d = 1 adds the ground; the
                          relative acceleration's feed-through (B_j' = -1) and the
                          ground (+1) cancel, so D = 0 -- the floor's absolute
                          acceleration is its spring and damper forces over its mass
``base_shear``            k_1 x_1 + c_1 x_1': the first story's force on the ground     N
                          (= -sum_i m_i (x_i'' + a_g) over every mass, the damper
                          included)
``stroke``                x_d - x_f: the damper's travel relative to the floor it       m
                          hangs from (needs a damper)
========================  ===========================================================  ======================

:func:`output_matrices` gives (C, D) for the compiled paths (dense map, modal rows); :func:`plain_quantity`
computes the same quantity the plain way, from the displacement and velocity histories with the equation
of motion (M x'' = -C x' - K x - M r a_g) — the reference every other path is tested against.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmd_bayes.errors import UserError
from tmd_bayes.physics.structure import TMD, Building, assemble

__all__ = ["QUANTITIES", "UNITS", "QuantityError", "OutputRows", "output_rows", "output_matrices",
           "plain_quantity", "QuantitySummary", "summarize", "row_labels"]

#: the response quantities, in the order tables show them
QUANTITIES = ("top_displacement", "displacement", "drift", "acceleration", "base_shear", "stroke")

#: SI unit of each quantity (drift: m, or a ratio where story heights are given)
UNITS = {"top_displacement": "m", "displacement": "m", "drift": "m", "acceleration": "m/s^2",
         "base_shear": "N", "stroke": "m"}


class QuantityError(UserError):
    """An unknown quantity, or one that does not exist for this structure (a stroke without a damper)."""


def _check(name: str, tmd_present: bool) -> None:
    if name not in QUANTITIES:
        raise QuantityError(f"unknown response quantity {name!r} (known: {', '.join(QUANTITIES)})")
    if name == "stroke" and not tmd_present:
        raise QuantityError("stroke: there is no damper (the damper's stroke needs a TMD)")


def _heights(story_heights, n):
    if story_heights is None:
        return None
    h = np.broadcast_to(np.asarray(story_heights, dtype=float), (n,)).copy()
    if not np.all(np.isfinite(h) & (h > 0)):
        raise QuantityError(f"story heights must be > 0, got {h.tolist()}")
    return h


def row_labels(name: str, n_floors: int, damper_labels=None) -> list[str]:
    """What each output row is: ``floor j`` or ``story j`` (1-based), or one label for a single row;
    ``damper_labels`` (one per damper) name the stroke rows of several dampers."""
    if name == "top_displacement":
        return [f"floor {n_floors}"]
    if name in ("displacement", "acceleration"):
        return [f"floor {j + 1}" for j in range(n_floors)]
    if name == "drift":
        return [f"story {j + 1}" for j in range(n_floors)]
    if name == "base_shear":
        return ["story 1"]
    return list(damper_labels) if damper_labels else ["damper"]


@dataclass(frozen=True, eq=False)
class OutputRows:
    """The θ-independent description ``y = S z + P (A z + B u) + d u`` of one quantity (see the module doc).

    Attributes
    ----------
    name : str
    S, P : ndarray, shape (r, 2 ndof)
    d : ndarray, shape (r,)
    labels : list of str
        ``floor j`` / ``story j`` per row.
    unit : str
        SI unit of the rows (``"-"`` for a drift ratio).
    """

    name: str
    S: np.ndarray
    P: np.ndarray
    d: np.ndarray
    labels: list
    unit: str

    @property
    def n_rows(self) -> int:
        return self.S.shape[0]

    def matrices(self, A, B) -> tuple[np.ndarray, np.ndarray]:
        """(C (r, 2 ndof), D (r,)) for the state matrix A and input column B of one damper."""
        # einsum, not @: these products are tiny, and a BLAS call on busy cores costs more than the work
        return self.S + np.einsum("rk,kl->rl", self.P, A), np.einsum("rk,k->r", self.P, B) + self.d

    def derivative(self, dA) -> np.ndarray:
        """dC/dθ (p, r, 2 ndof) from dA/dθ (p, 2 ndof, 2 ndof); D does not depend on θ (B is constant)."""
        return np.einsum("rk,pkl->prl", self.P, dA)


def output_rows(name: str, building: Building, tmd_floor: int | None = None, *, tmd_present: bool = True,
                story_heights=None) -> OutputRows:
    """Output rows of quantity ``name`` for the building with a damper on ``tmd_floor`` (1-based; None =
    top) when ``tmd_present``; ``story_heights`` (m, a number or one per story) turns drift into drift ratio."""
    _check(name, tmd_present)
    n = building.n_floors
    ndof = n + bool(tmd_present)
    dim = 2 * ndof
    labels = row_labels(name, n)
    unit = UNITS[name]
    if name == "top_displacement":
        S = np.zeros((1, dim))
        S[0, n - 1] = 1.0
    elif name == "displacement":
        S = np.zeros((n, dim))
        S[np.arange(n), np.arange(n)] = 1.0
    elif name == "drift":
        S = np.zeros((n, dim))
        S[np.arange(n), np.arange(n)] = 1.0
        S[np.arange(1, n), np.arange(n - 1)] = -1.0
        h = _heights(story_heights, n)
        if h is not None:
            S /= h[:, None]
            unit = "-"
    elif name == "base_shear":
        S = np.zeros((1, dim))
        S[0, 0] = building.stiffnesses[0]
        S[0, ndof] = building.dampings[0]
    elif name == "stroke":
        f = TMD(1.0, 1.0, 0.0, tmd_floor).floor_index(building)
        S = np.zeros((1, dim))
        S[0, n] = 1.0
        S[0, f] = -1.0
    else:  # acceleration
        S = np.zeros((n, dim))
    P = np.zeros_like(S)
    d = np.zeros(S.shape[0])
    if name == "acceleration":
        P[np.arange(n), ndof + np.arange(n)] = 1.0
        d[:] = 1.0
    for a in (S, P, d):
        a.setflags(write=False)
    return OutputRows(name, S, P, d, labels, unit)


def output_matrices(name: str, building: Building, tmd: TMD | None, A, B, *, story_heights=None):
    """(C, D) of quantity ``name`` for this damper's state matrix A and input B (see :class:`OutputRows`)."""
    rows = output_rows(name, building, None if tmd is None else tmd.floor, tmd_present=tmd is not None,
                       story_heights=story_heights)
    return rows.matrices(A, B)


def plain_quantity(name: str, building: Building, tmd: TMD | None, disp, vel, acc_g, *,
                   story_heights=None) -> np.ndarray:
    """Quantity ``name`` the plain way, from the histories of every DOF.

    Parameters
    ----------
    disp, vel : ndarray, shape (N, ndof)
        Displacements (m) and velocities (m/s) relative to the ground, floors then the damper.
    acc_g : ndarray, shape (N,)
        Ground acceleration, m/s^2.

    Returns
    -------
    ndarray, shape (N, r)
        One column per row of :func:`row_labels`: displacement differences for drift and stroke, the
        first story's spring and dashpot force for base shear, and for acceleration the equation of motion
        solved for x'' (M x'' = -C x' - K x - M r a_g) plus the ground: -(C x' + K x)_j / m_j.
    """
    _check(name, tmd is not None)
    n = building.n_floors
    disp = np.asarray(disp, dtype=float)
    vel = np.asarray(vel, dtype=float)
    if name == "top_displacement":
        return disp[:, n - 1:n].copy()
    if name == "displacement":
        return disp[:, :n].copy()
    if name == "drift":
        x = disp[:, :n]
        dr = np.diff(x, axis=1, prepend=0.0)
        h = _heights(story_heights, n)
        return dr / h if h is not None else dr
    if name == "base_shear":
        return (building.stiffnesses[0] * disp[:, 0] + building.dampings[0] * vel[:, 0])[:, None]
    if name == "stroke":
        if isinstance(tmd, (tuple, list)):  # several dampers: one row each
            from tmd_bayes.physics.multi import stroke_histories

            return stroke_histories(building, tmd, disp)
        f = tmd.floor_index(building)
        return (disp[:, n] - disp[:, f])[:, None]
    M, C, K = assemble(building, tmd)
    rel = -(vel @ C.T + disp @ K.T) / np.diag(M) - np.asarray(acc_g, dtype=float)[:, None]
    return rel[:, :n] + np.asarray(acc_g, dtype=float)[:, None]


@dataclass(frozen=True)
class QuantitySummary:
    """Peak and RMS of one quantity's history.

    peak_rows, rms_rows : (r,) per row (max |y| over time; sqrt of the mean of y^2); peak, rms: the largest
    over rows, at ``peak_at`` / ``rms_at`` (labels); unit: SI.
    """

    name: str
    peak_rows: np.ndarray
    rms_rows: np.ndarray
    labels: tuple
    unit: str

    @property
    def peak(self) -> float:
        return float(np.max(self.peak_rows))

    @property
    def rms(self) -> float:
        return float(np.max(self.rms_rows))

    @property
    def peak_at(self) -> str:
        return self.labels[int(np.argmax(self.peak_rows))]

    @property
    def rms_at(self) -> str:
        return self.labels[int(np.argmax(self.rms_rows))]


def summarize(name: str, y, labels, unit) -> QuantitySummary:
    """Peak and RMS per row of a history ``y`` (N, r)."""
    y = np.asarray(y, dtype=float)
    return QuantitySummary(name, np.max(np.abs(y), axis=0), np.sqrt(np.mean(y * y, axis=0)), tuple(labels), unit)
