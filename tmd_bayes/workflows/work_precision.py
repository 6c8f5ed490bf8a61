"""Work-precision of the time integrators on a model's building: error of the top-floor peak and RMS against the
exact solution vs CPU time, for each method at several substeps (``tmd-bayes integrators``).

The exact solution is the first-order-hold discretization (:func:`~tmd_bayes.physics.integrators.foh_map`):
exact for the record linearly interpolated between samples, which is the input every method here integrates.
Each method runs its plain per-step numpy loop (RK4: :func:`~tmd_bayes.physics.integrators.rk4_reference`;
the others: :mod:`tmd_bayes.physics.structural_integrators`), so the CPU times compare like with like (Python
loops whose cost is mostly per step, not per flop). OpenSeesPy's Newmark is a row when it is installed.

Compute here (rows of numbers), format in :func:`format_table`, draw in
:func:`tmd_bayes.report.figures.work_precision_figure`.
"""

from __future__ import annotations

import csv
import time
from dataclasses import asdict, dataclass, fields

import numpy as np

from tmd_bayes.physics import opensees
from tmd_bayes.physics.integrators import foh_map, rk4_reference, rk4_spectral_radius, run_map
from tmd_bayes.physics.records import GroundMotion
from tmd_bayes.physics.structural_integrators import (_RHO_TOL, DEFAULT_RHO_INF, STRUCTURAL_METHODS, critical_step,
                                                      integrate, omega_max, run_loop, spectral_radius)
from tmd_bayes.physics.structure import TMD, Building, assemble, state_space, top_index

__all__ = ["WP_METHODS", "DEFAULT_SUBSTEPS", "OPENSEES", "WPRow", "WorkPrecision", "work_precision",
           "format_table", "write_csv"]

#: the methods of the diagram, the paper's first
WP_METHODS = ("rk4",) + STRUCTURAL_METHODS
DEFAULT_SUBSTEPS = (1, 2, 4, 8, 16)
#: name of the optional OpenSeesPy row (its Newmark average acceleration)
OPENSEES = "opensees-newmark"


@dataclass(frozen=True)
class WPRow:
    """One method at one step. Errors are relative: |peak - peak_exact| / peak_exact, likewise RMS, and
    max_err = max_n |x_top[n] - x_exact[n]| / peak_exact. ``stable`` False: nothing integrated, errors NaN,
    ``note`` says why."""

    method: str
    substeps: int
    h_s: float
    steps: int
    cpu_s: float
    wall_s: float
    stable: bool
    peak_m: float
    rms_m: float
    peak_rel_err: float
    rms_rel_err: float
    max_rel_err: float
    note: str = ""


@dataclass(frozen=True)
class WorkPrecision:
    """All rows plus what they were measured on."""

    rows: list
    building: str
    record: str
    tmd: str
    exact_peak_m: float
    exact_rms_m: float
    exact_cpu_s: float
    rho_inf: float
    opensees: str  # "OpenSeesPy x.y" or why it is not there
    omega_max: float = float("nan")  # rad/s, largest undamped natural frequency
    cd_h_crit: float = float("nan")  # s, central difference's stability limit 2 / omega_max

    def row(self, method: str, substeps: int) -> WPRow | None:
        for r in self.rows:
            if r.method == method and r.substeps == substeps:
                return r
        return None

    @property
    def paper_row(self) -> WPRow:
        """The paper's RK4 at the record's step."""
        return self.row("rk4", 1)


def _timed(fn, min_cpu: float = 0.2, max_repeats: int = 7):
    """(result, CPU s, wall s) of ``fn()``: the fastest of as many calls as fit in ``min_cpu`` seconds of CPU
    (at least one, at most ``max_repeats``), so short runs are not lost in the timer's noise."""
    cpus, walls, total = [], [], 0.0
    while True:
        c0, w0 = time.process_time(), time.perf_counter()
        out = fn()
        cpus.append(time.process_time() - c0)
        walls.append(time.perf_counter() - w0)
        total += cpus[-1]
        if total >= min_cpu or len(cpus) >= max_repeats:
            return out, min(cpus), min(walls)


def work_precision(building: Building, tmd: TMD | None, record: GroundMotion, *, methods=WP_METHODS,
                   substeps=DEFAULT_SUBSTEPS, rho_inf: float = DEFAULT_RHO_INF, with_opensees: bool = True,
                   tmd_name: str = "", min_cpu: float = 0.2) -> WorkPrecision:
    """Run every method at every substep count on the building (+ damper) under the record.

    Each run is repeated until ``min_cpu`` seconds of CPU are spent (at most 7 times) and the fastest counts
    (0: one run each).

    Returns
    -------
    WorkPrecision
        One :class:`WPRow` per (method, substeps), the OpenSeesPy rows last if it is available.
    """
    M, C, K = assemble(building, tmd)
    A, B = state_space(M, C, K)
    top = top_index(building)
    u, dt = record.acc, record.dt
    ex, cpu_ex, _ = _timed(lambda: run_map(*foh_map(A, B, dt), u)[:, top], min_cpu=min_cpu)
    pk_ex, rms_ex = float(np.max(np.abs(ex))), float(np.sqrt(np.mean(ex * ex)))
    rows = []

    def add(method, s, result, cpu, wall, stable, note=""):
        if stable:
            y = result
            pk, rms = float(np.max(np.abs(y))), float(np.sqrt(np.mean(y * y)))
            errs = (abs(pk - pk_ex) / pk_ex, abs(rms - rms_ex) / rms_ex, float(np.max(np.abs(y - ex))) / pk_ex)
        else:
            pk = rms = float("nan")
            errs = (float("nan"),) * 3
        rows.append(WPRow(method, s, dt / s, s * (record.n - 1), cpu, wall, stable, pk, rms, *errs, note))

    ok, os_info = opensees.available() if with_opensees else (False, "not asked for")
    for method in methods:
        for s in substeps:
            if method == "rk4":
                if rk4_spectral_radius(A, dt, s) > 1.0:
                    add(method, s, None, 0.0, 0.0, False, "RK4 unstable (spectral radius > 1)")
                    continue
                z, cpu, wall = _timed(lambda: rk4_reference(A, B, u, dt, s), min_cpu=min_cpu)
                add(method, s, z[:, top], cpu, wall, True, "the paper's RK4 at the record step" if s == 1 else "")
            else:
                note = f"rho_inf {rho_inf:g}" if method == "generalized-alpha" else ""
                if spectral_radius(method, M, C, K, dt / s, rho_inf) > 1.0 + _RHO_TOL:
                    r = integrate(method, M, C, K, u, dt, s, rho_inf=rho_inf)  # unstable: the reason, no loop
                    add(method, s, None, 0.0, 0.0, False, r.reason)
                    continue
                # integrate()'s stability check passed: the timed loop alone (as for RK4) is the result
                (x, v, _), cpu, wall = _timed(lambda: run_loop(method, M, C, K, u, dt, s, rho_inf=rho_inf),
                                              min_cpu=min_cpu)
                ok_ = bool(np.all(np.isfinite(x)) and np.all(np.isfinite(v)))
                add(method, s, x[:, top] if ok_ else None, cpu if ok_ else 0.0, wall if ok_ else 0.0, ok_,
                    note if ok_ else f"{method}: non-finite response at h = {dt / s:g} s")
    if ok:
        for s in substeps:
            x, cpu, wall = _timed(lambda: opensees.simulate_opensees(building, tmd, record, substeps=s),
                                  min_cpu=min_cpu)
            add(OPENSEES, s, x[:, top], cpu, wall, True, "OpenSees Newmark(1/2, 1/4), zeroLength springs+dashpots")
    bname = f"{building.n_floors} floors, {building.total_mass / 1e3:g} t"
    return WorkPrecision(rows, bname, f"{record.name} ({record.n} samples at {dt:g} s)", tmd_name or
                         ("none" if tmd is None else "damper"), pk_ex, rms_ex, cpu_ex, float(rho_inf), os_info,
                         omega_max(M, K), critical_step("central-difference", M, K))


def _e(x):
    return "unstable" if not np.isfinite(x) else f"{x:.2e}"


def format_table(wp: WorkPrecision) -> str:
    """The rows as a fixed-width text table, one line per (method, substeps)."""
    hdr = (f"{'method':<20} {'sub':>3} {'h [s]':>9} {'CPU [s]':>8} {'wall [s]':>8} {'peak [m]':>10} "
           f"{'peak err':>9} {'RMS err':>9} {'max err':>9}")
    lines = [hdr, "-" * len(hdr)]
    for r in wp.rows:
        pk = f"{r.peak_m:10.6f}" if r.stable else f"{'-':>10}"
        line = (f"{r.method:<20} {r.substeps:>3} {r.h_s:9.5f} {r.cpu_s:8.3f} {r.wall_s:8.3f} {pk} "
                f"{_e(r.peak_rel_err):>9} {_e(r.rms_rel_err):>9} {_e(r.max_rel_err):>9}")
        if r.note and (not r.stable or r.method == "rk4"):
            line += f"  {r.note}"
        lines.append(line)
    return "\n".join(lines)


def write_csv(wp: WorkPrecision, path) -> None:
    """The rows as CSV (columns: the :class:`WPRow` fields; unstable rows have empty numbers)."""
    names = [f.name for f in fields(WPRow)]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for r in wp.rows:
            d = asdict(r)
            w.writerow(["" if isinstance(d[n], float) and not np.isfinite(d[n]) else
                        (f"{d[n]:.6e}" if isinstance(d[n], float) else d[n]) for n in names])
