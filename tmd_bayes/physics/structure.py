"""Shear building with an optional tuned mass damper (TMD): M, C, K and the state-space form.

Equation of motion (the paper's Eq. 3), relative to the ground::

    M x'' + C x' + K x = -M r a_g(t),   r = (1, ..., 1)

Degrees of freedom are the floors 1..n (bottom to top) and, when a TMD is attached, the damper
last. K and C are tridiagonal as in the paper's Fig. 4: story j (between floor j-1 and floor j,
floor 0 being the ground) contributes k_j to K[j,j], K[j-1,j-1] and -k_j to K[j-1,j], K[j,j-1].
The damper is a "story" between its floor and the damper mass.

All values are SI: kg, N/m, N s/m.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmd_bayes.errors import UserError
import scipy.linalg

__all__ = ["Building", "TMD", "assemble", "state_space", "modal_analysis", "ModalResult", "top_index",
           "TONNE", "MEGA"]

TONNE = 1.0e3  # kg
MEGA = 1.0e6   # MN/m -> N/m, MN s/m -> N s/m


class StructureError(UserError):
    """Invalid structural parameters."""


def _positive_array(name, values, allow_zero=False):
    a = np.atleast_1d(np.asarray(values, dtype=float)).copy()
    if a.ndim != 1 or a.size == 0:
        raise StructureError(f"{name}: need a non-empty 1-D list of values, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise StructureError(f"{name}: values must be finite")
    bad = a < 0 if allow_zero else a <= 0
    if bad.any():
        i = int(np.argmax(bad))
        rel = ">= 0" if allow_zero else "> 0"
        raise StructureError(f"{name}[{i}] = {a[i]:g}: must be {rel}")
    a.setflags(write=False)
    return a


#: bounds on one building's values, SI: outside them M, K and their eigenproblems lose every digit (a floor of
#: 1e-300 t beside floors of 360 t, a story of 1e300 MN/m) and LAPACK fails or the integrators return NaN
VALUE_RANGE = {"masses": (1e-6, 1e12), "stiffnesses": (1e-6, 1e15), "dampings": (0.0, 1e15)}
#: the largest ratio of two floors' masses, or of two stories' stiffnesses, in one building
MAX_SPREAD = 1e6
_WHAT = {"masses": ("floor", "mass", "kg"), "stiffnesses": ("story", "stiffness", "N/m"),
         "dampings": ("story", "damping", "N s/m")}


def _check_range(name: str, a: np.ndarray) -> None:
    """Refuse values outside :data:`VALUE_RANGE`, or (masses, stiffnesses) spread more than
    :data:`MAX_SPREAD`, naming the floor or story (1-based) that is furthest out."""
    lo, hi = VALUE_RANGE[name]
    unit_of, what, unit = _WHAT[name]
    out = (a > hi) | ((a < lo) if lo > 0 else np.zeros(a.shape, bool))
    if out.any():
        i = int(np.argmax(out))
        raise StructureError(f"{name}[{i}] = {a[i]:g} {unit} ({unit_of} {i + 1} {what}): outside [{lo:g}, {hi:g}] "
                             f"{unit}; not a physical building (the matrices would lose every digit)")
    if name == "dampings" or a.size < 2:
        return
    ratio = a.max() / a.min()
    if ratio > MAX_SPREAD:
        logs = np.log(a)
        i = int(np.argmax(np.abs(logs - np.median(logs))))
        raise StructureError(f"{name}[{i}] = {a[i]:g} {unit} ({unit_of} {i + 1} {what}): the building's "
                             f"{what}es span a factor {ratio:.3g}, more than {MAX_SPREAD:g}; the problem would be "
                             f"numerically singular (no integrator or eigen-solver keeps its digits)")


@dataclass(frozen=True, eq=False)
class Building:
    """A shear building.

    Attributes
    ----------
    masses : ndarray, shape (n,)
        Floor masses in kg, floor 1 (lowest) first.
    stiffnesses : ndarray, shape (n,)
        Story stiffnesses in N/m; entry j connects floor j to the floor below (or the ground).
    dampings : ndarray, shape (n,)
        Story dampings in N s/m, same layout.
    """

    masses: np.ndarray
    stiffnesses: np.ndarray
    dampings: np.ndarray

    def __post_init__(self):
        m = _positive_array("masses", self.masses)
        k = _positive_array("stiffnesses", self.stiffnesses)
        c = _positive_array("dampings", self.dampings, allow_zero=True)
        if not (m.size == k.size == c.size):
            raise StructureError(f"masses, stiffnesses and dampings need the same length, got "
                                 f"{m.size}, {k.size}, {c.size}")
        for name, a in (("masses", m), ("stiffnesses", k), ("dampings", c)):
            _check_range(name, a)
        object.__setattr__(self, "masses", m)
        object.__setattr__(self, "stiffnesses", k)
        object.__setattr__(self, "dampings", c)

    @classmethod
    def uniform(cls, n: int, mass: float, stiffness: float, damping: float) -> "Building":
        """n identical floors (the paper's Eq. 2): mass in kg, stiffness in N/m, damping in N s/m."""
        if int(n) != n or n < 1:
            raise StructureError(f"floors: need a positive integer, got {n}")
        n = int(n)
        return cls(np.full(n, float(mass)), np.full(n, float(stiffness)), np.full(n, float(damping)))

    @classmethod
    def with_period(cls, n: int, mass, period: float, damping) -> "Building":
        """n floors with the same story stiffness, chosen so that the fundamental period is ``period`` (s).

        ``mass`` (kg) and ``damping`` (N s/m) are numbers or per-floor lists. The height family of the
        model files uses ``period = 0.1 n`` (the approximate period T_a = 0.1 N of ASCE 7-16 Eq. 12.8-8):
        with the paper's floors (360 t) that is a story stiffness of about 580 MN/m at any height (the
        paper's 10 stories: 650 MN/m, T1 = 0.989 s). The stiffness is found by bisection on
        the first eigenvalue of K - w^2 M (the first period scales as k^-1/2, exactly, for uniform k).
        """
        if int(n) != n or n < 1:
            raise StructureError(f"floors: need a positive integer, got {n}")
        n = int(n)
        if not (np.isfinite(period) and period > 0):
            raise StructureError(f"fundamental period = {period!r}: must be > 0")
        m = np.broadcast_to(np.asarray(mass, dtype=float), (n,)).copy()
        c = np.broadcast_to(np.asarray(damping, dtype=float), (n,)).copy()
        probe = cls(m, np.ones(n), c)  # unit stiffness: periods scale as k^-1/2
        M, _, K = assemble(probe)
        w2 = float(scipy.linalg.eigh(K, M, eigvals_only=True, subset_by_index=[0, 0])[0])
        k = (2.0 * np.pi / period) ** 2 / w2
        return cls(m, np.full(n, k), c)

    @classmethod
    def paper(cls) -> "Building":
        """The paper's building: 10 floors of 360 t, 650 MN/m, 6.2 MN s/m."""
        return cls.uniform(10, 360 * TONNE, 650 * MEGA, 6.2 * MEGA)

    @property
    def n_floors(self) -> int:
        return self.masses.size

    @property
    def total_mass(self) -> float:
        """Sum of floor masses in kg (the damper excluded)."""
        return float(self.masses.sum())


@dataclass(frozen=True)
class TMD:
    """A tuned mass damper.

    Attributes
    ----------
    mass : float
        kg.
    stiffness : float
        N/m.
    damping : float
        N s/m.
    floor : int or None
        Floor it hangs from, 1-based (1 = lowest floor); None means the top floor.
    """

    mass: float
    stiffness: float
    damping: float
    floor: int | None = None

    def __post_init__(self):
        for name in ("mass", "stiffness"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise StructureError(f"TMD {name} = {v!r}: must be > 0")
        if not (np.isfinite(self.damping) and self.damping >= 0):
            raise StructureError(f"TMD damping = {self.damping!r}: must be >= 0")
        if self.floor is not None and (int(self.floor) != self.floor or self.floor < 1):
            raise StructureError(f"TMD floor = {self.floor!r}: must be a floor number >= 1")

    @classmethod
    def from_paper_units(cls, md_frac: float, kd_MN_m: float, cd_MNs_m: float, building: Building,
                         floor: int | None = None) -> "TMD":
        """From θ in the paper's units: mass as a fraction of the building's total mass,
        stiffness in MN/m, damping in MN s/m."""
        return cls(md_frac * building.total_mass, kd_MN_m * MEGA, cd_MNs_m * MEGA, floor)

    def floor_index(self, building: Building) -> int:
        """0-based index of the floor the damper hangs from."""
        f = building.n_floors if self.floor is None else int(self.floor)
        if f > building.n_floors:
            raise StructureError(f"TMD floor = {f}: the building has {building.n_floors} floors")
        return f - 1


def top_index(building: Building) -> int:
    """0-based DOF index of the top floor."""
    return building.n_floors - 1


def assemble(building: Building, tmd: TMD | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mass, damping and stiffness matrices (Fig. 4).

    ``tmd`` may also be a tuple or list of dampers (several dampers, :mod:`tmd_bayes.physics.multi`): their
    DOFs follow the floors, in order.

    Returns
    -------
    M, C, K : ndarray, shape (ndof, ndof)
        ndof = n floors (+1 per TMD, the dampers last). kg, N s/m, N/m.
    """
    dampers = tuple(tmd) if isinstance(tmd, (tuple, list)) else (() if tmd is None else (tmd,))
    n = building.n_floors
    ndof = n + len(dampers)
    M = np.zeros((ndof, ndof))
    C = np.zeros((ndof, ndof))
    K = np.zeros((ndof, ndof))
    M[np.arange(n), np.arange(n)] = building.masses

    def link(mat, i, j, v):  # element between DOF i (or ground when i < 0) and DOF j
        mat[j, j] += v
        if i >= 0:
            mat[i, i] += v
            mat[i, j] -= v
            mat[j, i] -= v

    for j in range(n):
        link(K, j - 1, j, building.stiffnesses[j])
        link(C, j - 1, j, building.dampings[j])
    for i, d in enumerate(dampers):  # each damper a "story" between its floor and its mass, DOF n + i
        f = d.floor_index(building)
        M[n + i, n + i] = d.mass
        link(K, f, n + i, d.stiffness)
        link(C, f, n + i, d.damping)
    return M, C, K


def state_space(M: np.ndarray, C: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-order form  z' = A z + B a_g  with z = (x, x').

    Returns
    -------
    A : ndarray, shape (2 ndof, 2 ndof)
    B : ndarray, shape (2 ndof,)
        The input column for ground acceleration in m/s^2: (0, ..., 0, -1, ..., -1).
    """
    ndof = M.shape[0]
    minv = 1.0 / np.diag(M)
    A = np.zeros((2 * ndof, 2 * ndof))
    A[:ndof, ndof:] = np.eye(ndof)
    A[ndof:, :ndof] = -minv[:, None] * K
    A[ndof:, ndof:] = -minv[:, None] * C
    B = np.zeros(2 * ndof)
    B[ndof:] = -1.0
    return A, B


@dataclass(frozen=True)
class ModalResult:
    """Undamped modes, sorted by frequency.

    omega : (ndof,) rad/s; periods : (ndof,) s; shapes : (ndof, ndof), column j is mode j,
    mass-normalised (phi^T M phi = I); participation : (ndof,) Gamma_j = phi_j^T M r;
    damping_ratios : (ndof,) of the damped system's complex eigenvalues, sorted by |lambda|.
    """

    omega: np.ndarray
    periods: np.ndarray
    shapes: np.ndarray
    participation: np.ndarray
    damped_omega: np.ndarray
    damping_ratios: np.ndarray


def modal_analysis(building: Building, tmd: TMD | None = None) -> ModalResult:
    """Natural frequencies, periods, mode shapes and the damped system's damping ratios."""
    M, C, K = assemble(building, tmd)
    w2, phi = scipy.linalg.eigh(K, M)
    omega = np.sqrt(np.clip(w2, 0, None))
    gamma = phi.T @ M @ np.ones(M.shape[0])
    A, _ = state_space(M, C, K)
    lam = np.linalg.eigvals(A)
    lam = lam[lam.imag >= 0] if np.count_nonzero(lam.imag > 0) == M.shape[0] else lam
    order = np.argsort(np.abs(lam))
    lam = lam[order]
    wabs = np.abs(lam)
    return ModalResult(omega, 2 * np.pi / omega, phi, gamma, wabs, -lam.real / wabs)
