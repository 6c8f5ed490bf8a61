"""Designs evaluated over a record suite: peak and RMS top-floor displacement per record and design, and the
statistics an engineer reads off a suite (median and 84th percentile over the records, reductions vs no TMD).

The response is the paper's RK4 at each record's own step (the compiled fast path of each record's
:class:`~tmd_bayes.inference.likelihood.Likelihood`; no damper: the RK4 map of the bare building), or the
exact first-order-hold discretization with ``method="exact"``.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass

import numpy as np

from tmd_bayes.inference.likelihood import STATUS_OK
from tmd_bayes.inference.multi import MultiSuiteLikelihood
from tmd_bayes.inference.suite import SuiteLikelihood
from tmd_bayes.physics.multi import damper_labels
from tmd_bayes.physics.multi_outputs import multi_histories
from tmd_bayes.physics.quantities import plain_quantity
from tmd_bayes.physics.simulate import simulate
from tmd_bayes.physics.structure import MEGA, TMD
from tmd_bayes.physics.suites import META_COLUMNS

__all__ = ["SuiteEvaluation", "evaluate_designs", "suite_row_text", "CSV_COLUMNS", "PER_DAMPER_COLUMNS",
           "present_rows", "design_dampers"]

#: columns of the long-format table (one row per record and design)
CSV_COLUMNS = ("record", "component", "dt", "n", "design", "peak_m", "rms_m", "peak_reduction", "rms_reduction",
               "m_d_fraction", "k_d_MN_per_m", "c_d_MNs_per_m", "rsn", "earthquake", "year", "magnitude", "station",
               "peak_drift_m", "peak_acceleration_m_per_s2", "peak_stroke_m")
#: with several dampers, per damper (label L, e.g. ``d1@fl10``): ``m_d_fraction[L]`` ... after CSV_COLUMNS
PER_DAMPER_COLUMNS = ("m_d_fraction", "k_d_MN_per_m", "c_d_MNs_per_m")


def present_rows(th) -> list[int]:
    """The dampers a K-row design (m_d fraction, k_d MN/m, c_d MN·s/m per row) has: the indices of its rows that
    are not all zero. A row of zeros is no damper at that place (a comparison of K dampers against one damper of
    their total mass writes the single damper as K rows, the others zero)."""
    rows = np.asarray(th, dtype=float).reshape(-1, 3)
    return [j for j in range(rows.shape[0]) if np.any(rows[j] != 0.0)]


def design_dampers(building, floors, th) -> tuple:
    """The dampers (SI) of a K-row design on ``floors`` (1-based, one per row), rows of zeros left out
    (:func:`present_rows`)."""
    rows = np.asarray(th, dtype=float).reshape(len(floors), 3)
    return tuple(TMD(float(rows[j, 0]) * building.total_mass, float(rows[j, 1]) * MEGA, float(rows[j, 2]) * MEGA,
                     int(floors[j])) for j in present_rows(rows))


@dataclass(frozen=True, eq=False)
class SuiteEvaluation:
    """Peak and RMS top-floor displacement (m) of each design on each record.

    Attributes
    ----------
    designs : list of str
        Design names; ``"none"`` (no damper) is always first.
    thetas : list of tuple or None
        θ of each design (paper units), None for no damper.
    records : list of GroundMotion
    peak, rms : ndarray (D, R)
        NaN where RK4 is unstable for that design and record's step.
    drift_env, acc_env : ndarray (D, R, n)
        Peak inter-story drift of every story (m) and peak absolute acceleration of every floor (m/s^2).
    stroke : ndarray (D, R)
        The damper's peak stroke, m (NaN for no damper); with several dampers the largest over them.
    strokes : ndarray (D, R, K) or None
        Several dampers: each damper's peak stroke, m (None for one damper).
    damper_labels : list of str or None
        Several dampers: their labels (``d<i>@fl<f>``, :func:`tmd_bayes.physics.multi.damper_labels`), the
        per-damper columns of :meth:`long_rows`.

    With several dampers a design's θ is K rows (m_d fraction, k_d MN/m, c_d MN·s/m).
    """

    designs: list
    thetas: list
    records: list
    peak: np.ndarray
    rms: np.ndarray
    drift_env: np.ndarray | None = None
    acc_env: np.ndarray | None = None
    stroke: np.ndarray | None = None
    strokes: np.ndarray | None = None
    damper_labels: list | None = None

    @property
    def columns(self) -> tuple:
        """The columns of :meth:`long_rows`: :data:`CSV_COLUMNS`, and with several dampers per damper
        (label L) ``m_d_fraction[L]``, ``k_d_MN_per_m[L]``, ``c_d_MNs_per_m[L]``, ``peak_stroke_m[L]``."""
        if not self.damper_labels:
            return CSV_COLUMNS
        return CSV_COLUMNS + tuple(f"{c}[{lab}]" for lab in self.damper_labels
                                   for c in PER_DAMPER_COLUMNS + ("peak_stroke_m",))

    def quantity_summary(self) -> list[dict]:
        """Per design, the median over the records of the peak drift (over the stories), the peak floor
        acceleration (over the floors) and the peak stroke, and the largest stroke over the records."""
        rows = []
        for d, name in enumerate(self.designs):
            with np.errstate(all="ignore"):
                dr = np.nanmax(self.drift_env[d], axis=1) if self.drift_env is not None else np.full(1, np.nan)
                ac = np.nanmax(self.acc_env[d], axis=1) if self.acc_env is not None else np.full(1, np.nan)
                st = self.stroke[d] if self.stroke is not None else np.full(1, np.nan)
            finite = np.isfinite(st)
            rows.append({"design": name, "drift_median_m": float(np.nanmedian(dr)),
                         "acceleration_median_m_per_s2": float(np.nanmedian(ac)),
                         "stroke_median_m": float(np.nanmedian(st)) if finite.any() else np.nan,
                         "stroke_max_m": float(np.nanmax(st)) if finite.any() else np.nan})
        return rows

    def median_envelopes(self) -> dict[str, dict]:
        """``{design: {"drift": (n,), "acceleration": (n,)}}``: the median over the records of each story's peak
        drift and each floor's peak acceleration (for the envelope figure)."""
        if self.drift_env is None:
            return {}
        return {name: {"drift": np.nanmedian(self.drift_env[d], axis=0),
                       "acceleration": np.nanmedian(self.acc_env[d], axis=0)}
                for d, name in enumerate(self.designs) if np.isfinite(self.drift_env[d]).any()}

    @property
    def ids(self) -> list[str]:
        return [r.name for r in self.records]

    def index(self, design: str) -> int:
        return self.designs.index(design)

    @property
    def peak_reduction(self) -> np.ndarray:
        """1 - peak / peak without a damper, per design and record (D, R)."""
        return 1.0 - self.peak / self.peak[0]

    @property
    def rms_reduction(self) -> np.ndarray:
        return 1.0 - self.rms / self.rms[0]

    def summary(self) -> list[dict]:
        """Per design: median and 84th percentile over the records of peak and RMS, the reduction of each of
        those against no TMD, the median per-record reductions, and the count of records."""
        rows = []
        p0 = {q: np.nanpercentile(self.peak[0], q) for q in (50, 84)}
        r0 = {q: np.nanpercentile(self.rms[0], q) for q in (50, 84)}
        for d, name in enumerate(self.designs):
            ok = np.isfinite(self.peak[d])
            row = {"design": name, "theta": self.thetas[d], "records": int(ok.sum()),
                   "unstable": int((~ok).sum())}
            for q, lab in ((50, "median"), (84, "p84")):
                pk = float(np.nanpercentile(self.peak[d], q))
                rm = float(np.nanpercentile(self.rms[d], q))
                row[f"peak_{lab}_m"] = pk
                row[f"rms_{lab}_m"] = rm
                row[f"peak_{lab}_reduction"] = 1.0 - pk / p0[q]
                row[f"rms_{lab}_reduction"] = 1.0 - rm / r0[q]
            row["peak_reduction_median_of_records"] = float(np.nanmedian(self.peak_reduction[d]))
            row["rms_reduction_median_of_records"] = float(np.nanmedian(self.rms_reduction[d]))
            rows.append(row)
        return rows

    def long_rows(self) -> list[dict]:
        """One row per record and design (columns :attr:`columns`). With several dampers ``m_d_fraction`` is
        the dampers' total mass, ``k_d_MN_per_m`` and ``c_d_MNs_per_m`` are empty (each damper's are in its
        own columns) and ``peak_stroke_m`` is the largest over the dampers."""
        rows = []
        pr, rr = self.peak_reduction, self.rms_reduction
        multi = bool(self.damper_labels)
        for d, name in enumerate(self.designs):
            th = self.thetas[d]
            if th is None:
                params = {"m_d_fraction": "", "k_d_MN_per_m": "", "c_d_MNs_per_m": ""}
            elif multi:
                params = {"m_d_fraction": float(sum(t[0] for t in th)), "k_d_MN_per_m": "", "c_d_MNs_per_m": ""}
                here = present_rows(th)
                for j, (lab, t) in enumerate(zip(self.damper_labels, th)):  # "" where the design has no damper
                    params.update({f"{c}[{lab}]": v if j in here else "" for c, v in zip(PER_DAMPER_COLUMNS, t)})
            else:
                params = {"m_d_fraction": th[0], "k_d_MN_per_m": th[1], "c_d_MNs_per_m": th[2]}
            for i, rec in enumerate(self.records):
                row = {"record": rec.name, "component": rec.meta.get("component", ""), "dt": rec.dt, "n": rec.n,
                       "design": name, "peak_m": self.peak[d, i], "rms_m": self.rms[d, i],
                       "peak_reduction": pr[d, i] if d else 0.0, "rms_reduction": rr[d, i] if d else 0.0}
                row.update(params)
                row.update({k: rec.meta.get(k, "") for k in META_COLUMNS if k != "component"})
                if self.drift_env is not None:
                    row.update(peak_drift_m=float(np.max(self.drift_env[d, i])),
                               peak_acceleration_m_per_s2=float(np.max(self.acc_env[d, i])),
                               peak_stroke_m="" if th is None else self.stroke[d, i])
                    if multi:
                        here = () if th is None else present_rows(th)
                        row.update({f"peak_stroke_m[{lab}]": float(self.strokes[d, i, j]) if j in here else ""
                                    for j, lab in enumerate(self.damper_labels)})
                rows.append(row)
        return rows


def suite_row_text(row: dict) -> str:
    """A :meth:`SuiteEvaluation.summary` row as the suite tables of ``simulate`` print it after the design's
    columns: records, the median and 84th percentile of the peak and RMS [m], their reductions against no
    damper (for a design), and the records where RK4 was unstable."""
    line = (f"{row['records']:>8d} {row['peak_median_m']:9.4f} {row['peak_p84_m']:9.4f} {row['rms_median_m']:9.4f} "
            f"{row['rms_p84_m']:9.4f}")
    if row["theta"] is not None:
        line += (f" {100 * row['peak_median_reduction']:10.1f}% {100 * row['peak_p84_reduction']:6.1f}% "
                 f"{100 * row['rms_median_reduction']:6.1f}% {100 * row['rms_p84_reduction']:6.1f}%")
    if row["unstable"]:
        line += f"  ({row['unstable']} records RK4-unstable, left out)"
    return line


def evaluate_designs(likelihood: SuiteLikelihood, designs, *, method: str = "rk4", progress: bool = False
                     ) -> SuiteEvaluation:
    """Every design on every record of ``likelihood.suite``.

    Parameters
    ----------
    likelihood : SuiteLikelihood
        Its building, damper floor, substeps and records (the aggregate plays no part). A
        :class:`~tmd_bayes.inference.multi.MultiSuiteLikelihood` (several dampers): its floors; each design is
        then K rows (m_d fraction, k_d MN/m, c_d MN·s/m; a row of zeros: no damper there, :func:`present_rows`,
        its stroke NaN), its response the dense RK4 map of building + K dampers
        (:func:`tmd_bayes.physics.multi_outputs.multi_histories`, the rank-K path's fallback RK4; another
        ``method``: :func:`~tmd_bayes.physics.simulate.simulate` of building + K dampers), and the evaluation has
        every damper's peak stroke (``strokes``, ``damper_labels``).
    designs : dict name -> θ (m_d fraction, k_d MN/m, c_d MN·s/m) or None
        ``"none"`` (no damper) is added first when missing.
    method : {"rk4", "exact"}
    progress : bool
        A tqdm bar over the designs.
    """
    items = list(dict(designs).items())
    if not any(th is None for _, th in items):
        items.insert(0, ("none", None))
    items.sort(key=lambda kv: kv[1] is not None)  # no damper first
    names = [n for n, _ in items]
    if len(set(names)) != len(names):
        raise ValueError(f"design names must be unique, got {names}")
    recs = list(likelihood.suite)
    D, R = len(items), len(recs)
    peak = np.full((D, R), np.nan)
    rms = np.full((D, R), np.nan)
    it = range(D)
    if progress and sys.stderr.isatty():
        from tqdm.auto import tqdm

        it = tqdm(it, desc="designs x records", unit="design", leave=False)
    n = likelihood.building.n_floors
    drift = np.full((D, R, n), np.nan)
    acc = np.full((D, R, n), np.nan)
    stroke = np.full((D, R), np.nan)
    multi = isinstance(likelihood, MultiSuiteLikelihood)
    strokes = np.full((D, R, likelihood.k), np.nan) if multi else None
    for d in it:
        th = items[d][1]
        if multi:
            tmds = None if th is None else design_dampers(likelihood.building, likelihood.floors, th)
            here = [] if th is None else present_rows(th)

            def one_multi(i, tmds=tmds, here=here):
                qs = ["top_displacement", "drift", "acceleration"] + ([] if tmds is None else ["stroke"])
                if method == "rk4":
                    out, st = multi_histories(likelihood.building, tmds, recs[i], qs, substeps=likelihood.substeps)
                    if st != STATUS_OK:
                        return None
                else:  # another integrator of building + K dampers
                    r = simulate(likelihood.building, tmds, recs[i], method=method, substeps=likelihood.substeps,
                                 rho_inf=likelihood.rho_inf)
                    if not r.stable:
                        return None
                    out = {q: r.quantity(q) for q in qs}
                pk = {q: np.max(np.abs(out[q]), axis=0) for q in out}
                st_k = np.full(likelihood.k, np.nan)
                if tmds is not None:
                    st_k[here] = pk["stroke"]
                return out["top_displacement"][:, 0], pk["drift"], pk["acceleration"], st_k

            for i, res in enumerate(likelihood.map_records(one_multi)):
                if res is not None:
                    y = res[0]
                    peak[d, i] = float(np.max(np.abs(y)))
                    rms[d, i] = float(np.sqrt(np.mean(y * y)))
                    drift[d, i], acc[d, i], strokes[d, i] = res[1], res[2], res[3]
                    stroke[d, i] = float(np.nanmax(res[3])) if th is not None else np.nan
            continue
        tmd = None if th is None else likelihood.tmd(th)

        def one(i, tmd=tmd, th=th):
            b = likelihood.building
            if tmd is None or method != "rk4" or likelihood.method != "rk4":
                r = simulate(b, tmd, recs[i], method=method, substeps=likelihood.substeps,
                             rho_inf=likelihood.rho_inf)
                if not r.stable:
                    return None
                x, v = r.disp, r.vel
            else:  # the compiled RK4 map of the record's own likelihood (the same RK4 to rounding)
                z, st = likelihood.members[i].states(th)
                if z is None:
                    return None
                x, v = z[:, : z.shape[1] // 2], z[:, z.shape[1] // 2:]
            u = recs[i].acc
            q = {name: np.max(np.abs(plain_quantity(name, b, tmd, x, v, u)), axis=0)
                 for name in ("drift", "acceleration")}
            stroke = float(np.max(np.abs(plain_quantity("stroke", b, tmd, x, v, u)))) if tmd is not None else np.nan
            return x[:, b.n_floors - 1], q["drift"], q["acceleration"], stroke

        for i, res in enumerate(likelihood.map_records(one)):
            if res is not None:
                y = res[0]
                peak[d, i] = float(np.max(np.abs(y)))
                rms[d, i] = float(np.sqrt(np.mean(y * y)))
                drift[d, i], acc[d, i], stroke[d, i] = res[1], res[2], res[3]
    if multi:
        thetas = [None if th is None else tuple(tuple(float(x) for x in row)
                                                 for row in np.asarray(th, dtype=float).reshape(-1, 3))
                  for _, th in items]
        probe = tuple(TMD(1.0, 1.0, 0.0, f) for f in likelihood.floors)
        return SuiteEvaluation(names, thetas, recs, peak, rms, drift, acc, stroke, strokes,
                               list(damper_labels(likelihood.building, probe)))
    thetas = [None if th is None else tuple(float(x) for x in th) for _, th in items]
    return SuiteEvaluation(names, thetas, recs, peak, rms, drift, acc, stroke)

