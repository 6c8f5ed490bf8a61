"""Bayesian model updating of the building from its measured response to a known ground motion.

Data (:func:`read_calibration_csv`): a CSV with columns ``time_s``, ``ground_m_s2`` and one
``floor_<k>_m_s2`` per instrumented floor k (1-based), absolute accelerations in m/s², a uniform time step
starting at 0.

Model: the bare building of the flat multiplier vector x (:class:`~tmd_bayes.inference.structure_prior.
StructurePrior`) is discretised exactly as the rest of the package does (``rk4``: the RK4 map of
:func:`~tmd_bayes.physics.integrators.rk4_map` at the data's step, ``substeps`` per sample; ``exact``: the
first-order-hold map :func:`~tmd_bayes.physics.integrators.foh_map`), z[n+1] = Φ z[n] + G0 u[n] + G1 u[n+1],
z[0] = 0, and the floors' absolute accelerations are the output rows a[n] = C z[n]
(:func:`~tmd_bayes.physics.quantities.output_rows` ``"acceleration"``: spring and damper forces over mass, no
feed-through). Channel c has Gaussian noise of unknown σ_c::

    log L(x, σ) = sum_c [ -N/2 log(2π) - N log σ_c - SSE_c(x) / (2 σ_c²) ],  SSE_c = sum_n (d_c[n] - a_c[n])²

Gradient: exact for this discrete recurrence, by the adjoint (one forward pass, one backward pass through the
same Φ, :mod:`tmd_bayes.inference._grad_kernels`), with dΦ, dG0, dG1 along each dA/dx_p from
:func:`~tmd_bayes.inference.gradient.rk4_map_derivatives` (RK4) or from the block-triangular identity
f([[A, E], [0, A]]) = [[f(A), Df(A)[E]], [0, f(A)]] (exact map); the σ part is analytic. Linear algebra runs on
one thread.
"""

from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tmd_bayes.errors import UserError
from tmd_bayes.fileio import read_input_text
from tmd_bayes.inference import _grad_kernels
from tmd_bayes.inference.gradient import block_map_derivatives, rk4_map_derivatives
from tmd_bayes.inference.likelihood import STATUS_NONFINITE, STATUS_OK, STATUS_OUT_OF_SUPPORT, STATUS_UNSTABLE
from tmd_bayes.inference.structure_prior import StructurePrior
from tmd_bayes.physics.integrators import foh_map, rk4_map, rk4_spectral_radius
from tmd_bayes.physics.quantities import output_rows
from tmd_bayes.physics.records import GroundMotion, RecordError, _check_uniform
from tmd_bayes.physics.structure import Building, StructureError, assemble, state_space
from tmd_bayes.procs import single_threaded_linalg

__all__ = ["DataError", "CalibrationData", "CalibrationLikelihood", "read_calibration_csv", "write_calibration_csv",
           "METHODS", "MIN_SAMPLES", "state_matrix_derivatives", "simulate_measurement"]

#: discretisations a calibration can use (the model's [simulation] method)
METHODS = ("rk4", "exact")
#: fewest samples a calibration record may have
MIN_SAMPLES = 10
#: a ground acceleration above this (m/s²) is not in m/s² (about 5 g: cm/s² or mm/s² data)
MAX_PLAUSIBLE_M_S2 = 50.0
_FLOOR_COL = re.compile(r"^floor_(\d+)_(.+)$")
_LOG_2PI = math.log(2.0 * math.pi)


class DataError(UserError):
    """The calibration data file is invalid; the message names the file, the column or row and the problem."""


@dataclass(frozen=True, eq=False)
class CalibrationData:
    """Measured absolute floor accelerations under a known ground acceleration.

    Attributes
    ----------
    ground : ndarray (N,)
        Ground acceleration, m/s².
    dt : float
        Time step, s.
    floors : tuple of int
        Instrumented floors, 1-based, in the file's column order.
    acc : ndarray (N, C)
        Absolute accelerations of those floors, m/s².
    source : str
        The file it was read from.
    """

    ground: np.ndarray
    dt: float
    floors: tuple
    acc: np.ndarray
    source: str = ""

    @property
    def n(self) -> int:
        return int(self.ground.size)

    @property
    def channels(self) -> list[str]:
        """Channel names, ``floor_<k>``."""
        return [f"floor_{k}" for k in self.floors]

    @property
    def record(self) -> GroundMotion:
        return GroundMotion(self.ground, self.dt, "calibration data", self.source)


def read_calibration_csv(path: str | Path, building: Building) -> CalibrationData:
    """Read and check a calibration CSV against the model's building.

    Raises
    ------
    DataError
        Missing ``time_s`` / ``ground_m_s2`` / floor columns, a column in other units (``floor_3_g``), an
        unknown column, a floor outside the building or named twice, non-numeric or non-finite values, fewer
        than :data:`MIN_SAMPLES` rows, a non-uniform time column, or accelerations too large to be m/s².
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    text = read_input_text(path, "calibration data file", max_bytes=512 * 1024 ** 2, error=DataError)
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{path}: empty (need a header time_s,ground_m_s2,floor_<k>_m_s2,...)")
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    header = [h.strip() for h in rows[0]]
    for need in ("time_s", "ground_m_s2"):
        if need not in header:
            raise DataError(f"{path}: missing column {need!r} (header: {','.join(header)})")
    nfl = building.n_floors
    floor_cols = []
    for j, h in enumerate(header):
        if h in ("time_s", "ground_m_s2"):
            continue
        m = _FLOOR_COL.match(h)
        if m is None:
            raise DataError(f"{path}: column {h!r}: unknown (expected time_s, ground_m_s2, floor_<k>_m_s2)")
        k, unit = int(m.group(1)), m.group(2)
        if unit != "m_s2":
            raise DataError(f"{path}: column {h!r}: unit {unit!r}; give absolute acceleration in m/s² as "
                            f"floor_{k}_m_s2")
        if not 1 <= k <= nfl:
            raise DataError(f"{path}: column {h!r}: floor {k} is outside the building (floors 1..{nfl})")
        if any(k == kk for kk, _ in floor_cols):
            raise DataError(f"{path}: column {h!r}: floor {k} appears twice")
        floor_cols.append((k, j))
    if len(set(header)) != len(header):
        dup = next(h for h in header if header.count(h) > 1)
        raise DataError(f"{path}: column {dup!r} appears twice")
    if not floor_cols:
        raise DataError(f"{path}: no floor column (need at least one floor_<k>_m_s2)")
    body = rows[1:]
    if len(body) < MIN_SAMPLES:
        raise DataError(f"{path}: {len(body)} samples; a calibration record needs at least {MIN_SAMPLES}")
    vals = np.empty((len(body), len(header)))
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise DataError(f"{path}: data row {i + 1}: {len(r)} values, the header has {len(header)}")
        for j, v in enumerate(r):
            try:
                x = float(v)
            except ValueError:
                raise DataError(f"{path}: data row {i + 1}, column {header[j]!r}: {v.strip()!r} is not a number") \
                    from None
            if not math.isfinite(x):
                raise DataError(f"{path}: data row {i + 1}, column {header[j]!r}: {v.strip()!r} (NaN or infinite)")
            vals[i, j] = x
    t = vals[:, header.index("time_s")]
    try:
        dt = _check_uniform(t, path)
    except RecordError as e:
        raise DataError(str(e)) from None
    ground = np.ascontiguousarray(vals[:, header.index("ground_m_s2")])
    acc = np.ascontiguousarray(vals[:, [j for _, j in floor_cols]])
    for name, a in [("ground_m_s2", ground)] + [(header[j], vals[:, j]) for _, j in floor_cols]:
        peak = float(np.max(np.abs(a)))
        if peak > MAX_PLAUSIBLE_M_S2:
            raise DataError(f"{path}: column {name!r}: peak {peak:g} is not an acceleration in m/s² (above "
                            f"{MAX_PLAUSIBLE_M_S2:g} m/s², about 5 g: cm/s² or mm/s² data?)")
    if not np.any(ground):
        raise DataError(f"{path}: column 'ground_m_s2' is all zero: no excitation to calibrate from")
    return CalibrationData(ground, dt, tuple(k for k, _ in floor_cols), acc, str(path))


def write_calibration_csv(path: str | Path, data: CalibrationData) -> None:
    """Write ``data`` in the format :func:`read_calibration_csv` reads (values with 17 significant digits)."""
    cols = ["time_s", "ground_m_s2"] + [f"floor_{k}_m_s2" for k in data.floors]
    t = np.arange(data.n) * data.dt
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(cols) + "\n")
        for i in range(data.n):
            fh.write(",".join(repr(float(v)) for v in (t[i], data.ground[i], *data.acc[i])) + "\n")


def state_matrix_derivatives(structure: StructurePrior, x, derivatives: bool = True
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, Building]:
    """The bare building's state matrix A (d, d), input B (d,) and dA/dx (P, d, d) at the multipliers x
    (None unless ``derivatives``).

    K and C are linear in the story values and M⁻¹ scales as 1/m; ``derivative_factors`` gives each story
    value's relative derivative, so dK/dx_p = sum_j D[p, j] k_j L_j (L_j story j's pattern) and likewise C;
    d(M⁻¹)/dx_p = -diag(D_m[p] / m).
    """
    b = structure.building(x)
    n = b.n_floors
    M, C, K = assemble(b)
    A, B = state_space(M, C, K)
    if not derivatives:
        return A, B, None, b
    F = structure.derivative_factors(x)
    P = structure.ndim
    minv = 1.0 / b.masses
    dA = np.zeros((P, 2 * n, 2 * n))
    for key, block in (("stiffnesses", 0), ("dampings", n)):
        vals = getattr(b, key)
        D = F[key] * vals[None, :]  # (P, n): d value_j / d x_p
        if not np.any(D):
            continue
        # d(matrix)/dx_p: story j adds v_j to [j, j] and [j-1, j-1], -v_j to [j-1, j] and [j, j-1]
        dmat = np.zeros((P, n, n))
        idx = np.arange(n)
        dmat[:, idx, idx] += D
        dmat[:, idx[:-1], idx[:-1]] += D[:, 1:]
        dmat[:, idx[1:], idx[:-1]] -= D[:, 1:]
        dmat[:, idx[:-1], idx[1:]] -= D[:, 1:]
        dA[:, n:, block:block + n] -= minv[None, :, None] * dmat
    Dm = F["masses"]
    if np.any(Dm):
        # A_low = -M^-1 [K C]; d/dx_p = -(dm/m) A_low per row (relative mass derivative D_m[p, i])
        dA[:, n:, :] -= Dm[:, :, None] * A[None, n:, :]
    return A, B, dA, b


def _foh_map_derivatives(A, B, dA, dt):
    """foh_map and its derivatives along each dA[p] (exact: :func:`~tmd_bayes.inference.gradient.block_map_derivatives`)."""
    return block_map_derivatives(lambda a, b: foh_map(a, b, dt), A, B, dA)


@dataclass(frozen=True, eq=False)
class CalibrationLikelihood:
    """The likelihood of the measured channels given the building's multipliers and the noise σ per channel.

    Parameters
    ----------
    structure : StructurePrior
        Nominal building and the multipliers' priors.
    data : CalibrationData
    method : {"rk4", "exact"}
    substeps : int
        RK4 steps per data sample.

    The full parameter vector θ is the flat multipliers x (``structure.names``) followed by σ (m/s²), one per
    channel (``sigma[floor_k]``).
    """

    structure: StructurePrior
    data: CalibrationData
    method: str = "rk4"
    substeps: int = 1
    _memo: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        if self.method not in METHODS:
            raise UserError(f"calibration: [simulation] method = {self.method!r}: calibrate supports "
                            f"{', '.join(METHODS)}")
        n = self.structure.nominal.n_floors
        for k in self.data.floors:
            if not 1 <= k <= n:
                raise DataError(f"{self.data.source}: floor {k} is outside the building (floors 1..{n})")
        rows = output_rows("acceleration", self.structure.nominal, tmd_present=False)
        sel = [k - 1 for k in self.data.floors]
        object.__setattr__(self, "_P", np.ascontiguousarray(rows.P[sel]))
        object.__setattr__(self, "_u", np.ascontiguousarray(self.data.ground, dtype=float))
        object.__setattr__(self, "_d", np.ascontiguousarray(self.data.acc, dtype=float))

    # ---- names and sizes ------------------------------------------------------------------------
    @property
    def n_struct(self) -> int:
        return self.structure.ndim

    @property
    def n_channels(self) -> int:
        return len(self.data.floors)

    @property
    def names(self) -> tuple[str, ...]:
        """Flat names of θ: the multipliers, then ``sigma[floor_k]``."""
        return self.structure.names + tuple(f"sigma[{c}]" for c in self.data.channels)

    # ---- the response ---------------------------------------------------------------------------
    def _maps(self, x, derivatives: bool):
        A, B, dA, b = state_matrix_derivatives(self.structure, x, derivatives)
        dt = self.data.dt
        if self.method == "rk4":
            rho = rk4_spectral_radius(A, dt, self.substeps)
            if not rho <= 1.0:
                return None
            if derivatives:
                return (A, B, dA) + tuple(rk4_map_derivatives(A, B, dA, dt, self.substeps))
            return (A, B, dA) + tuple(rk4_map(A, B, dt, self.substeps))
        if derivatives:
            return (A, B, dA) + tuple(_foh_map_derivatives(A, B, dA, dt))
        return (A, B, dA) + tuple(foh_map(A, B, dt))

    def _forward(self, x, derivatives=False):
        """(status, Z (N, d), Y (N, C), maps)."""
        x = np.asarray(x, dtype=float)
        if not self.structure.in_support(x):
            return STATUS_OUT_OF_SUPPORT, None, None, None
        single_threaded_linalg()
        try:
            maps = self._maps(x, derivatives)
        except StructureError:
            return STATUS_OUT_OF_SUPPORT, None, None, None
        if maps is None:
            return STATUS_UNSTABLE, None, None, None
        A, B, dA, Phi, G0, G1 = maps[:6]
        Z = np.empty((self._u.size, A.shape[0]))
        with np.errstate(all="ignore"):
            _grad_kernels.forward_states(np.ascontiguousarray(Phi.T), G0, G1, self._u, Z)
            C = self._P @ A
            Y = Z @ C.T
        if not np.all(np.isfinite(Y)):
            return STATUS_NONFINITE, None, None, None
        return STATUS_OK, Z, Y, maps

    def predict(self, x):
        """The model's absolute accelerations of the instrumented floors, (N, C) m/s², and the status."""
        st, _, Y, _ = self._forward(x)
        return Y, st

    def sse(self, x):
        """Sum of squared residuals per channel (C,) and the status (-inf... NaN-free: +inf when not OK)."""
        st, _, Y, _ = self._forward(x)
        if st != STATUS_OK:
            return np.full(self.n_channels, np.inf), st
        r = self._d - Y
        return np.einsum("nc,nc->c", r, r), st

    def sse_vjp(self, x, w):
        """SSE per channel (C,), the gradient of sum_c w_c SSE_c with respect to x (P,), and the status.

        Exact for the discrete recurrence (adjoint); zero gradient where the status is not OK.
        """
        w = np.asarray(w, dtype=float)
        P = self.n_struct
        st, Z, Y, maps = self._forward(x, derivatives=True)
        if st != STATUS_OK:
            return np.full(self.n_channels, np.inf), np.zeros(P), st
        A, B, dA, Phi, G0, G1, dPhi, dG0, dG1 = maps
        u = self._u
        single_threaded_linalg()
        with np.errstate(all="ignore"):
            r = self._d - Y
            sse = np.einsum("nc,nc->c", r, r)
            C = self._P @ A
            # J = sum_c w_c SSE_c; dJ/dY = -2 w_c r_c; dJ/dz[n] = G[n] = (dJ/dY[n]) C
            GY = -2.0 * r * w[None, :]
            G = np.ascontiguousarray(GY @ C)
            Lam = np.empty_like(Z)
            _grad_kernels.adjoint_general(np.ascontiguousarray(Phi), G, Lam)
            L1 = Lam[1:]
            S = L1.T @ Z[:-1]
            grad = np.einsum("jab,ab->j", dPhi, S) + dG0 @ (L1.T @ u[:-1]) + dG1 @ (L1.T @ u[1:])
            dC = np.einsum("rk,pkl->prl", self._P, dA)
            grad += np.einsum("prl,rl->p", dC, GY.T @ Z)
        if not np.all(np.isfinite(grad)):
            return np.full(self.n_channels, np.inf), np.zeros(P), STATUS_NONFINITE
        return sse, grad, STATUS_OK

    # ---- log-likelihood of θ = (x, σ) -----------------------------------------------------------
    def _split(self, theta):
        theta = np.asarray(theta, dtype=float)
        return theta[: self.n_struct], theta[self.n_struct:]

    def channel_loglike_from_sse(self, sse, sigma) -> np.ndarray:
        """Per-channel normalised Gaussian log-likelihood (C,) from SSE (C,) and σ (C,)."""
        N = self.data.n
        sigma = np.asarray(sigma, dtype=float)
        return -0.5 * N * _LOG_2PI - N * np.log(sigma) - np.asarray(sse) / (2.0 * sigma ** 2)

    def channel_loglike(self, theta) -> tuple[np.ndarray, int]:
        """(log-likelihood of each channel (C,), status); -inf unless OK."""
        x, sigma = self._split(theta)
        if not np.all(sigma > 0) or not np.all(np.isfinite(sigma)):
            return np.full(self.n_channels, -np.inf), STATUS_OUT_OF_SUPPORT
        sse, st = self.sse(x)
        if st != STATUS_OK:
            return np.full(self.n_channels, -np.inf), st
        return self.channel_loglike_from_sse(sse, sigma), STATUS_OK

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status) at θ = (x, σ): the sampler's interface (:func:`mh.run_chain`)."""
        ll, st = self.channel_loglike(theta)
        if st != STATUS_OK:
            return -math.inf, st
        v = float(np.sum(ll))
        return (v, STATUS_OK) if math.isfinite(v) else (-math.inf, STATUS_NONFINITE)

    def __call__(self, theta) -> float:
        return self.evaluate(theta)[0]

    def loglike_and_grad(self, theta) -> tuple[float, np.ndarray, int]:
        """(log-likelihood, its gradient with respect to θ = (x, σ) (P + C,), status); zero gradient unless OK."""
        x, sigma = self._split(theta)
        g = np.zeros(self.n_struct + self.n_channels)
        if not np.all(sigma > 0) or not np.all(np.isfinite(sigma)):
            return -math.inf, g, STATUS_OUT_OF_SUPPORT
        w = -1.0 / (2.0 * sigma ** 2)  # d ll / d SSE_c
        sse, gx, st = self.sse_vjp(x, w)
        if st != STATUS_OK:
            return -math.inf, g, st
        N = self.data.n
        g[: self.n_struct] = gx
        g[self.n_struct:] = -N / sigma + sse / sigma ** 3
        ll = float(np.sum(self.channel_loglike_from_sse(sse, sigma)))
        return ll, g, STATUS_OK


def simulate_measurement(structure: StructurePrior, x, record: GroundMotion, floors, noise, rng: np.random.Generator,
                         *, method: str = "rk4", substeps: int = 1, relative: bool = True) -> CalibrationData:
    """Synthetic "measured" data: the response of the building at multipliers ``x`` to ``record`` at ``floors``
    (1-based), plus Gaussian noise of sd ``noise`` per channel (``relative``: a fraction of each channel's RMS,
    else m/s²), drawn from ``rng``.

    Returns
    -------
    CalibrationData
        ``source`` says it is synthetic.
    """
    floors = tuple(int(k) for k in floors)
    clean = CalibrationData(np.asarray(record.acc, dtype=float), float(record.dt), floors,
                            np.zeros((record.n, len(floors))), "synthetic")
    lik = CalibrationLikelihood(structure, clean, method, substeps)
    Y, st = lik.predict(x)
    if st != STATUS_OK:
        raise UserError(f"synthetic data: the building at {np.round(np.asarray(x), 4).tolist()} has no stable "
                        f"response (status {st})")
    noise = np.broadcast_to(np.asarray(noise, dtype=float), (len(floors),))
    sd = noise * np.sqrt(np.mean(Y ** 2, axis=0)) if relative else noise
    acc = Y + sd[None, :] * rng.standard_normal(Y.shape)
    return CalibrationData(clean.ground, clean.dt, floors, acc, "synthetic")
