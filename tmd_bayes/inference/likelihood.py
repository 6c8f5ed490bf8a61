"""The paper's objective as a log-likelihood over θ = (m_d fraction, k_d MN/m, c_d MN·s/m).

Desired top-floor displacement 0 with σ_data (m); over the record samples n = 0..N-1::

    log L(θ) = - Σ_n x_top[n; θ]^2 / (2 σ^2)

(the Gaussian normalising constant -N log(σ sqrt(2π)) is dropped: it does not depend on θ).
θ is converted to SI once, here. A θ outside the support (any component <= 0, or a
non-finite value) or a θ for which RK4 is unstable gets -inf with a status code, never NaN.

Other objectives (:mod:`tmd_bayes.inference.objective`): any response quantity of
:mod:`tmd_bayes.physics.quantities` (drift, floor acceleration, base shear, stroke, ...), several at once each
with its σ, and a stroke limit: θ whose peak damper stroke exceeds it gets -inf with STATUS_STROKE.

This is the one likelihood of the project: the hand-written sampler, the PyMC Op, the grid
posterior and the baselines all call it.

Engines (all give the same RK4 answer, to rounding):

* ``"fast"`` (default): the modal RK4 recurrence of :mod:`tmd_bayes.physics.fast` (compiled), with its
  O(n)-per-step tridiagonal fallback where the modal basis is not trustworthy; other objectives: the modal
  output rows of :mod:`tmd_bayes.physics.fast_outputs` (one coefficient per row and mode, Σ y² and the peak
  stroke accumulated in the recurrence), with the same fallback rules;
* ``"dense"``: the dense one-step RK4 map Phi, G0, G1 of :func:`integrators.rk4_map`, compiled;
* ``"reference"``: the plain per-step numpy RK4 loop :func:`integrators.rk4_reference` (slow; tests and
  the benchmark).

RK4 is the default and the paper's method. ``method`` (the model file's ``[simulation] method``) may name another
integrator of :data:`tmd_bayes.physics.simulate.METHODS` (``exact``, ``newmark``, ``newmark-linear``,
``central-difference``, ``generalized-alpha``): the fast path and the exact gradient are RK4-only, so such a
likelihood runs that method's plain per-step loop whatever the engine (tens of ms per evaluation; :attr:`note`
says so), and an unstable step (central difference beyond h < 2/ω_max) is STATUS_UNSTABLE.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from tmd_bayes.inference.objective import Objective
from tmd_bayes.physics import _kernels, _output_kernels
from tmd_bayes.physics.fast import FastModel, FastStats
from tmd_bayes.physics.fast_outputs import FastOutputs
from tmd_bayes.physics.integrators import foh_map, rk4_map, rk4_reference, rk4_spectral_radius, run_map
from tmd_bayes.physics.quantities import output_rows, plain_quantity
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.simulate import METHODS
from tmd_bayes.physics.structural_integrators import DEFAULT_RHO_INF, STRUCTURAL_METHODS, integrate
from tmd_bayes.physics.structure import MEGA, TMD, Building, assemble, state_space, top_index
from tmd_bayes.procs import single_threaded_linalg

__all__ = ["Likelihood", "STATUS_OK", "STATUS_OUT_OF_SUPPORT", "STATUS_UNSTABLE", "STATUS_NONFINITE",
           "STATUS_STROKE", "STATUS_NAMES", "theta_to_si", "ENGINES", "Objective"]

STATUS_OK = 0
SMALL_BATCH = 16  # loglike_batch runs up to this many sets one compiled call each
STATUS_OUT_OF_SUPPORT = 1
STATUS_UNSTABLE = 2
STATUS_NONFINITE = 3
STATUS_STROKE = 4
ENGINES = ("fast", "dense", "reference")
STATUS_NAMES = {STATUS_OK: "ok", STATUS_OUT_OF_SUPPORT: "out of support", STATUS_UNSTABLE: "RK4 unstable",
                STATUS_NONFINITE: "non-finite response", STATUS_STROKE: "stroke limit exceeded"}


def theta_to_si(theta, total_mass: float) -> np.ndarray:
    """θ in paper units, shape (..., 3) -> (m_d kg, k_d N/m, c_d N s/m), same shape."""
    t = np.asarray(theta, dtype=float)
    return t * np.array([total_mass, MEGA, MEGA])


@dataclass(frozen=True, eq=False)
class Likelihood:
    """Misfit likelihood of the top-floor displacement for a building under a record.

    Parameters
    ----------
    building : Building
    record : GroundMotion
    sigma : float
        σ_data in m (paper: 0.2).
    tmd_floor : int or None
        Floor the damper hangs from (1-based; None = top).
    substeps : int
        RK4 steps per record sample.
    engine : {"fast", "dense", "reference"}
        How the RK4 recurrence is run (see the module docstring); same answer to rounding.
    method : str
        The time integrator (default ``"rk4"``, the paper's). Any other runs its plain per-step loop.
    rho_inf : float
        Generalized-α's ρ∞ (used only by ``method="generalized-alpha"``).
    objective : Objective, optional
        The quantities of the misfit, their σ and the stroke limit; default the paper's (top-floor
        displacement with ``sigma``). The objective's σ is the one that counts: for the paper's objective
        ``sigma`` is set to it; for another it is only informative.

    Notes
    -----
    Picklable: the compiled-path data (:class:`~tmd_bayes.physics.fast.FastModel`) is built lazily on first use
    and is not pickled, so a worker process rebuilds its own.
    """

    building: Building
    record: GroundMotion
    sigma: float = 0.2
    tmd_floor: int | None = None
    substeps: int = 1
    engine: str = "fast"
    method: str = "rk4"
    rho_inf: float = DEFAULT_RHO_INF
    objective: Objective | None = None

    def __post_init__(self):
        from tmd_bayes.argcheck import describe, need_int, need_number

        if not isinstance(self.building, Building):
            raise TypeError(f"building must be a tmd_bayes.Building, got {describe(self.building)}")
        if not isinstance(self.record, GroundMotion):
            raise TypeError(f"record must be a tmd_bayes.GroundMotion, got {describe(self.record)}")
        need_number("sigma", self.sigma, 0.0, lo_open=True)
        need_int("substeps", self.substeps, minimum=1)
        if self.engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if int(self.substeps) != self.substeps or self.substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {self.substeps!r}")
        TMD(1.0, 1.0, 0.0, self.tmd_floor).floor_index(self.building)  # a bad floor fails here, once
        object.__setattr__(self, "_scale", np.array([self.building.total_mass, MEGA, MEGA]))
        object.__setattr__(self, "_u", np.ascontiguousarray(self.record.acc, dtype=float))
        object.__setattr__(self, "_ll_factor", -1.0 / (2.0 * float(self.sigma) ** 2))
        if self.objective is None:
            object.__setattr__(self, "objective", Objective.paper(self.sigma))
        obj = self.objective
        if obj.is_paper and obj.terms[0].sigma != float(self.sigma):  # the objective's σ is the one that counts
            object.__setattr__(self, "sigma", obj.terms[0].sigma)
            object.__setattr__(self, "_ll_factor", -1.0 / (2.0 * float(self.sigma) ** 2))
        object.__setattr__(self, "_fast_paper", self.engine == "fast" and self.method == "rk4" and obj.is_paper)
        if not obj.is_paper:
            rows = obj.weighted_rows(self.building, self.tmd_floor)
            object.__setattr__(self, "_rows", rows)
            stroke = output_rows("stroke", self.building, self.tmd_floor) if obj.stroke_limit is not None else None
            object.__setattr__(self, "_stroke_rows", stroke)

    def __getstate__(self):
        state = dict(self.__dict__)
        state.pop("_fast", None)
        state.pop("_fast_out", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    @classmethod
    def from_model(cls, model, engine: str = "fast") -> "Likelihood":
        """From a :class:`~tmd_bayes.config.ModelConfig` (TypeError naming ``model`` for anything else)."""
        from tmd_bayes.argcheck import need_model

        need_model("model", model)
        return cls(model.building, model.record(), model.sigma, model.tmd_floor, model.substeps, engine,
                   model.method, getattr(model, "rho_inf", DEFAULT_RHO_INF), getattr(model, "objective", None))

    @property
    def is_paper(self) -> bool:
        """The paper's objective (top displacement alone, no stroke limit)."""
        return self.objective.is_paper

    def with_record(self, record) -> "Likelihood":
        """The same likelihood on another record (e.g. a segment for quick runs)."""
        return Likelihood(self.building, record, self.sigma, self.tmd_floor, self.substeps, self.engine,
                          self.method, self.rho_inf, self.objective)

    @property
    def note(self) -> str:
        """'' for RK4; otherwise one line saying which slower path this likelihood takes."""
        if self.method == "rk4":
            return ""
        what = "exact discretization (matrix exponential per θ)" if self.method == "exact" else \
            f"{self.method} plain per-step loop"
        return (f"likelihood: {what}, because [simulation] method = {self.method}; the fast path and the exact "
                f"gradient are RK4-only, so each evaluation takes tens of ms instead of ~40 µs")

    @property
    def path(self) -> str:
        """Which compiled path evaluates a θ (engine "fast", RK4): for the paper's objective
        :attr:`FastModel.path <tmd_bayes.physics.fast.FastModel.path>` ("modal", "hybrid", "modal/hybrid" or
        "loop"); for another objective :attr:`FastOutputs.path <tmd_bayes.physics.fast_outputs.FastOutputs.path>`
        ("modal" or "loop": the hybrid path serves the top-floor displacement only). "" for another engine or
        method."""
        if self.engine != "fast" or self.method != "rk4":
            return ""
        return self.fast_model.path if self.objective.is_paper else self.fast_outputs.path

    @property
    def path_note(self) -> str:
        """'' on the modal path (and for another engine or method); otherwise one line saying which path the
        evaluations take and why (``tmd-bayes sample`` prints it before sampling)."""
        path = self.path
        if path in ("", "modal"):
            return ""
        fm = self.fast_model
        n = self.building.n_floors
        why = fm.bare.reason.split(" (")[0]
        if not self.objective.is_paper:
            return (f"likelihood ({self.objective.describe()}): every evaluation runs the compiled tridiagonal RK4 "
                    f"loop with the output rows ({n} floors: {why or 'no usable bare modes'}; the hybrid path serves "
                    f"the top-floor displacement only)")
        hm = fm.hybrid_modes
        if path == "loop":
            hr = fm.hybrid_reason or ("the model was built with hybrid=False" if not fm.hybrid else "")
            return (f"likelihood: every evaluation runs the compiled tridiagonal RK4 loop ({n} floors: {why}"
                    + (f"; no hybrid path: {hr}" if hr and why not in hr else "") + ")")
        what = (f"the {hm.lam.size} low modes of {n} modal, the high ones a {hm.J}-sample kernel from a "
                f"{hm.J}-step run of the tridiagonal RK4 loop, checked per θ")
        if path == "hybrid":
            return f"likelihood: the hybrid fast path ({n} floors, {why}: {what}; docs/guide/tall-buildings.md)"
        return (f"likelihood: the modal path, and the hybrid path for the θ whose nearly defective modes "
                f"(condition number {fm.bare.condition:.0e}) fail the modal identities ({what})")

    @property
    def fast_model(self) -> FastModel:
        """The θ-independent data of the compiled paths (built on first use, per process). For an objective
        other than the paper's it serves only the stability test and :meth:`top_response`, so it is built
        without the hybrid path (whose setup, 0.5 s at 300 floors, would serve nothing)."""
        fm = self.__dict__.get("_fast")
        if fm is None:
            fm = FastModel(self.building, self.record, self.tmd_floor, int(self.substeps),
                           hybrid=self.objective.is_paper)
            object.__setattr__(self, "_fast", fm)
        return fm

    @property
    def fast_outputs(self) -> FastOutputs:
        """The θ-independent data of the modal output path of a non-paper objective (built on first use)."""
        fo = self.__dict__.get("_fast_out")
        if fo is None:
            fo = FastOutputs(self.building, self.record, self._rows, self.tmd_floor, int(self.substeps),
                             stroke=self.objective.stroke_limit is not None, fast_model=self.fast_model)
            object.__setattr__(self, "_fast_out", fo)
        return fo

    @property
    def fast_stats(self) -> FastStats:
        """Counts of modal evaluations and fallbacks (tridiagonal RK4 loop) of the fast engine (this process)."""
        return self.fast_model.stats

    def tmd(self, theta) -> TMD:
        md, kd, cd = theta_to_si(theta, self.building.total_mass)
        return TMD(md, kd, cd, self.tmd_floor)

    def _in_support(self, theta) -> bool:
        t = np.asarray(theta, dtype=float)
        return t.shape == (3,) and bool(np.all(np.isfinite(t))) and bool(np.all(t > 0))

    def _si(self, theta):
        """θ -> SI array (3,), or None outside the support. Every evaluation passes here: the process's
        linear algebra is made single-threaded first (:func:`tmd_bayes.procs.single_threaded_linalg`)."""
        single_threaded_linalg()
        t = np.asarray(theta, dtype=float)
        if t.shape != (3,):
            return None
        a, b, c = float(t[0]), float(t[1]), float(t[2])
        if not (a > 0.0 and b > 0.0 and c > 0.0 and math.isfinite(a + b + c)):
            return None
        return t * self._scale

    def _other_method(self, th_si):
        """A method other than RK4, by its plain loop (or the exact map): (y or None, status)."""
        M, C, K = assemble(self.building, TMD(*(float(x) for x in th_si), self.tmd_floor))
        top = top_index(self.building)
        with np.errstate(all="ignore"):
            if self.method in STRUCTURAL_METHODS:
                r = integrate(self.method, M, C, K, self.record.acc, self.record.dt, int(self.substeps),
                              rho_inf=self.rho_inf)
                if not r.stable:
                    return None, STATUS_UNSTABLE if r.spectral_radius > 1 else STATUS_NONFINITE
                y = r.x[:, top]
            else:  # exact
                A, B = state_space(M, C, K)
                y = run_map(*foh_map(A, B, self.record.dt), self.record.acc)[:, top]
        if not np.all(np.isfinite(y)):
            return None, STATUS_NONFINITE
        return y, STATUS_OK

    def _reference(self, th_si):
        """The plain per-step loop: (y or None, status)."""
        if self.method != "rk4":
            return self._other_method(th_si)
        M, C, K = assemble(self.building, TMD(*(float(x) for x in th_si), self.tmd_floor))
        A, B = state_space(M, C, K)
        if rk4_spectral_radius(A, self.record.dt, self.substeps) > 1.0:
            return None, STATUS_UNSTABLE
        with np.errstate(all="ignore"):
            y = rk4_reference(A, B, self.record.acc, self.record.dt, self.substeps)[:, top_index(self.building)]
        if not np.all(np.isfinite(y)):
            return None, STATUS_NONFINITE
        return y, STATUS_OK

    def top_response(self, theta) -> tuple[np.ndarray | None, int]:
        """Top-floor displacement in m, shape (N,), and a status code (None unless status is OK)."""
        th = self._si(theta)
        if th is None:
            return None, STATUS_OUT_OF_SUPPORT
        if self.engine == "reference" or self.method != "rk4":
            return self._reference(th)
        y, st, _, _ = self.fast_model.run(th, want_y=True, force_dense=self.engine == "dense")
        return (y, STATUS_OK) if st == STATUS_OK else (None, int(st))

    # ---- any objective: quantities, several σ, the stroke limit ---------------------------------------
    def _state_space(self, th_si):
        M, C, K = assemble(self.building, TMD(*(float(x) for x in th_si), self.tmd_floor))
        return state_space(M, C, K)

    def states(self, theta):
        """The RK4 state history z = (x, x') at the record samples, shape (N, 2 (n + 1)), and a status.

        ``engine="reference"`` runs the plain per-step loop, the others the compiled dense map (the same
        RK4 to rounding). None unless the status is OK."""
        th = self._si(theta)
        if th is None:
            return None, STATUS_OUT_OF_SUPPORT
        return self._states(th)

    def _states(self, th_si):
        A, B = self._state_space(th_si)
        dt, sub = self.record.dt, self.substeps
        if self.method != "rk4":
            M, C, K = assemble(self.building, TMD(*(float(x) for x in th_si), self.tmd_floor))
            with np.errstate(all="ignore"):
                if self.method in STRUCTURAL_METHODS:
                    r = integrate(self.method, M, C, K, self.record.acc, dt, int(sub), rho_inf=self.rho_inf)
                    if not r.stable:
                        return None, STATUS_UNSTABLE if r.spectral_radius > 1 else STATUS_NONFINITE
                    Z = np.hstack([r.x, r.v])
                else:  # exact
                    Z = run_map(*foh_map(A, B, dt), self.record.acc)
            return (Z, STATUS_OK) if np.all(np.isfinite(Z)) else (None, STATUS_NONFINITE)
        if rk4_spectral_radius(A, dt, sub) > 1.0:
            return None, STATUS_UNSTABLE
        u = self.record.acc
        with np.errstate(all="ignore"):
            if self.engine == "reference":
                Z = rk4_reference(A, B, u, dt, sub)
            else:
                Phi, G0, G1 = rk4_map(A, B, dt, sub)
                Z = np.empty((u.size, A.shape[0]))
                _kernels.dense_states(np.ascontiguousarray(Phi.T), G0, G1, np.ascontiguousarray(u, dtype=float), Z)
        if not np.all(np.isfinite(Z)):
            return None, STATUS_NONFINITE
        return Z, STATUS_OK

    def quantity(self, theta, name: str, story_heights=None) -> tuple[np.ndarray | None, int]:
        """A response quantity (:mod:`~tmd_bayes.physics.quantities`) at θ: (N, rows) in SI and a status.

        ``engine="reference"``: the plain per-step loop and the plain formulas (:func:`plain_quantity`);
        otherwise the output rows C z + D u of the compiled RK4 state."""
        th = self._si(theta)
        if th is None:
            return None, STATUS_OUT_OF_SUPPORT
        Z, st = self._states(th)
        if st != STATUS_OK:
            return None, st
        u = np.asarray(self.record.acc, dtype=float)
        tmd = TMD(*(float(x) for x in th), self.tmd_floor)
        nd = Z.shape[1] // 2
        if self.engine == "reference":
            return plain_quantity(name, self.building, tmd, Z[:, :nd], Z[:, nd:], u, story_heights=story_heights), st
        A, B = self._state_space(th)
        C, D = output_rows(name, self.building, self.tmd_floor, story_heights=story_heights).matrices(A, B)
        return Z @ C.T + u[:, None] * D, st

    def _compiled(self, th_si):
        """(weighted sum of squares, peak stroke) by the compiled dense RK4 map, no history stored;
        (0, None) where RK4 is unstable."""
        A, B = self._state_space(th_si)
        dt, sub = self.record.dt, self.substeps
        if rk4_spectral_radius(A, dt, sub) > 1.0:
            return 0.0, None
        Phi, G0, G1 = rk4_map(A, B, dt, sub)
        C, D = self._rows.matrices(A, B)
        nd = A.shape[0] // 2
        sd, sf = (nd - 1, TMD(1.0, 1.0, 0.0, self.tmd_floor).floor_index(self.building)) \
            if self.objective.stroke_limit is not None else (-1, -1)
        with np.errstate(all="ignore"):
            ss, peak = _output_kernels.dense_misfit(np.ascontiguousarray(Phi.T), G0, G1, self._u, C, D, sd, sf)
        return float(ss), (float(peak) if sd >= 0 else np.nan)

    def _general(self, th_si):
        """(sum of weighted squares, peak stroke or nan, status) for a non-paper objective."""
        obj = self.objective
        if self.engine == "fast" and self.method == "rk4":
            st, ss, peak, _ = self.fast_outputs.run(th_si)
            if st != STATUS_OK:
                return (ss, peak, st) if st == STATUS_NONFINITE else (0.0, np.nan, st)
            if obj.stroke_limit is not None and peak > obj.stroke_limit:
                return ss, peak, STATUS_STROKE
            return ss, peak, STATUS_OK
        if self.engine == "dense" and self.method == "rk4":
            ss, peak = self._compiled(th_si)
            if peak is None:
                return 0.0, np.nan, STATUS_UNSTABLE
            if not math.isfinite(ss):
                return ss, peak, STATUS_NONFINITE
            if obj.stroke_limit is not None and peak > obj.stroke_limit:
                return ss, peak, STATUS_STROKE
            return ss, peak, STATUS_OK
        Z, st = self._states(th_si)
        if st != STATUS_OK:
            return 0.0, np.nan, st
        u = np.asarray(self.record.acc, dtype=float)
        if self.engine == "reference":
            tmd = TMD(*(float(x) for x in th_si), self.tmd_floor)
            nd = Z.shape[1] // 2
            x, v = Z[:, :nd], Z[:, nd:]
            ss = 0.0
            for t in obj.terms:
                y = plain_quantity(t.quantity, self.building, tmd, x, v, u,
                                   story_heights=obj.story_heights if t.ratio else None)
                ss += float(np.sum(y * y)) / t.sigma ** 2
            peak = float(np.max(np.abs(x[:, -1] - x[:, tmd.floor_index(self.building)]))) \
                if obj.stroke_limit is not None else np.nan
        else:  # another integrator's states (the RK4 case is compiled above)
            A, B = self._state_space(th_si)
            C, D = self._rows.matrices(A, B)
            Y = Z @ C.T + u[:, None] * D
            ss = float(np.sum(Y * Y))
            peak = float(np.max(np.abs(Z @ self._stroke_rows.S[0]))) if obj.stroke_limit is not None else np.nan
        if obj.stroke_limit is not None and peak > obj.stroke_limit:
            return ss, peak, STATUS_STROKE
        return ss, peak, STATUS_OK

    def peak_stroke(self, theta) -> float:
        """max_n |x_d - x_f| in m at θ (nan where the response is not OK)."""
        z, st = self.quantity(theta, "stroke")
        return float(np.max(np.abs(z))) if st == STATUS_OK else float("nan")

    def evaluate(self, theta) -> tuple[float, int]:
        """(log-likelihood, status); -inf unless status is STATUS_OK."""
        th = self._si(theta)
        if th is None:
            return -np.inf, STATUS_OUT_OF_SUPPORT
        if not self.objective.is_paper:
            ss, _, st = self._general(th)
            if st != STATUS_OK:
                return -np.inf, int(st)
            ll = -0.5 * ss
            return (ll, STATUS_OK) if math.isfinite(ll) else (-np.inf, STATUS_NONFINITE)
        if self.engine == "reference" or self.method != "rk4":
            y, st = self._reference(th)
            ss = float(np.dot(y, y)) if st == STATUS_OK else 0.0
        else:
            _, st, ss, _ = self.fast_model.run(th, want_y=False, force_dense=self.engine == "dense")
        if st != STATUS_OK:
            return -np.inf, int(st)
        ll = ss * self._ll_factor
        if not math.isfinite(ll):
            return -np.inf, STATUS_NONFINITE
        return ll, STATUS_OK

    def __call__(self, theta) -> float:
        """log-likelihood at θ (paper units); -inf outside the support or where RK4 is unstable."""
        return self.evaluate(theta)[0]

    def _batch(self, thetas, want_y):
        t = np.asarray(thetas, dtype=float)
        if t.ndim == 1:
            t = t[None, :]
        if t.ndim != 2 or t.shape[1] != 3:
            raise ValueError(f"thetas must have shape (B, 3), got {np.shape(thetas)}")
        B = t.shape[0]
        ok = np.all(np.isfinite(t), axis=1) & np.all(t > 0, axis=1)
        status = np.full(B, STATUS_OUT_OF_SUPPORT, dtype=np.int8)
        ss = np.zeros(B)
        Y = np.full((B, self.record.n), np.nan) if want_y else None
        idx = np.flatnonzero(ok)
        if not self.objective.is_paper:
            for i in idx:
                s, _, st = self._general(t[i] * self._scale)
                status[i] = st
                ss[i] = s
                if want_y and st == STATUS_OK:
                    y, _ = self.quantity(t[i], "top_displacement")
                    Y[i] = y[:, 0]
            # the callers multiply by _ll_factor = -1 / (2 sigma^2); the weighted sum already has its σ in it
            return Y, status, ss * float(self.sigma) ** 2
        if self.engine == "fast" and self.method == "rk4":
            y, st, s, _ = self.fast_model.run_batch(t[idx] * self._scale, want_y=want_y)
            status[idx] = st
            ss[idx] = s
            if want_y:
                Y[idx] = y
        else:
            for i in idx:
                if self.engine == "reference" or self.method != "rk4":
                    y, st = self._reference(t[i] * self._scale)
                    s = float(np.dot(y, y)) if st == STATUS_OK else 0.0
                else:
                    y, st, s, _ = self.fast_model.run(t[i] * self._scale, want_y=want_y, force_dense=True)
                status[i] = st
                ss[i] = s
                if want_y and st == STATUS_OK:
                    Y[i] = y
        return Y, status, ss

    def loglike_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Log-likelihood of B parameter sets: thetas shape (B, 3) -> (loglike (B,), status (B,) int8).

        The same numbers as :meth:`evaluate` row by row (to rounding, < 1e-12 relative)."""
        t = np.asarray(thetas, dtype=float)
        if t.ndim == 2 and t.shape[1] == 3 and t.shape[0] <= SMALL_BATCH and self._fast_paper:
            # a few sets: one compiled call for all (support check included), no batch machinery
            return self.fast_model.scaled_few(t, self._scale, self._ll_factor)
        _, status, ss = self._batch(thetas, False)
        with np.errstate(all="ignore"):
            ll = ss * self._ll_factor
        status[(status == STATUS_OK) & ~np.isfinite(ll)] = STATUS_NONFINITE
        ll[status != STATUS_OK] = -np.inf
        return ll, status

    def top_response_batch(self, thetas) -> tuple[np.ndarray, np.ndarray]:
        """Top-floor displacements of B parameter sets: thetas (B, 3) -> (Y (B, N) m, status (B,) int8).

        Rows whose status is not STATUS_OK are NaN."""
        Y, status, _ = self._batch(thetas, True)
        return Y, status
