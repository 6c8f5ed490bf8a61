"""Calibration from identified modal data (the form of Vanik, Beck & Au 2000).

Data (:func:`read_modal_csv`): one row per identified mode, columns ``mode`` (1-based index in frequency
order), ``frequency_Hz``, ``frequency_sd_Hz``, and optionally, for instrumented floors k, ``shape_floor_<k>``
with ``shape_floor_<k>_sd`` (mode-shape components; any scaling and sign: the model's shape is fitted to them,
see below). A component left empty is not used.

Likelihood of the multipliers x (independent Gaussian errors, sds as given)::

    log L(x) = sum_r log N(f̂_r | f_r(x), s_r²) + sum_r sum_k log N(ψ̂_rk | a_r φ_r(x)_k, t_rk²)

f_r(x) the r-th undamped natural frequency of the building at x (eigh of K, M), φ_r its mode shape at the
instrumented floors and a_r = <ψ̂_r, φ_r> / <φ_r, φ_r> the least-squares scale (sign and normalisation of the
identified shape). Damping does not enter: a ``damping_scale`` keeps its prior. Sampled by the adapted MH
(a modal evaluation is one small symmetric eigenproblem); the run file has the same posterior layout as the
time-history calibration, with ``log_likelihood`` per mode.
"""

from __future__ import annotations

import csv
import io
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg

from tmd_bayes.fileio import read_input_text
from tmd_bayes.inference.calibration import DataError
from tmd_bayes.inference.likelihood import STATUS_OK, STATUS_OUT_OF_SUPPORT
from tmd_bayes.inference.structure_prior import StructurePrior
from tmd_bayes.physics.structure import Building, StructureError, assemble

__all__ = ["ModalData", "ModalLikelihood", "read_modal_csv", "write_modal_csv", "modal_data_of", "calibrate_modal"]

_SHAPE = re.compile(r"^shape_floor_(\d+)(_sd)?$")
_LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True, eq=False)
class ModalData:
    """Identified modes: ``modes`` (R,) 1-based, ``freq`` / ``freq_sd`` (R,) Hz, ``floors`` (K,) 1-based,
    ``shape`` / ``shape_sd`` (R, K) with NaN where a component is not given."""

    modes: np.ndarray
    freq: np.ndarray
    freq_sd: np.ndarray
    floors: tuple
    shape: np.ndarray
    shape_sd: np.ndarray
    source: str = ""

    @property
    def n_modes(self) -> int:
        return int(self.modes.size)

    @property
    def n_shape(self) -> int:
        return int(np.sum(np.isfinite(self.shape)))


def _num(path, i, col, v, allow_empty=False):
    v = v.strip()
    if v == "" and allow_empty:
        return math.nan
    try:
        x = float(v)
    except ValueError:
        raise DataError(f"{path}: data row {i + 1}, column {col!r}: {v!r} is not a number") from None
    if not math.isfinite(x):
        raise DataError(f"{path}: data row {i + 1}, column {col!r}: {v!r} (NaN or infinite)")
    return x


def read_modal_csv(path: str | Path, building: Building) -> ModalData:
    """Read and check a modal-data CSV against the model's building.

    Raises
    ------
    DataError
        Missing columns, a floor outside the building, a shape column without its sd, a mode number outside
        1..n or repeated, a non-positive frequency or sd, non-numeric values.
    """
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file")
    text = read_input_text(path, "modal data file", max_bytes=16 * 1024 ** 2, error=DataError)
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise DataError(f"{path}: empty (need a header mode,frequency_Hz,frequency_sd_Hz[,shape_floor_<k>,...])")
    rows = list(csv.reader(io.StringIO("\n".join(lines))))
    header = [h.strip() for h in rows[0]]
    for need in ("mode", "frequency_Hz", "frequency_sd_Hz"):
        if need not in header:
            raise DataError(f"{path}: missing column {need!r} (header: {','.join(header)})")
    n = building.n_floors
    floors = []
    for h in header:
        if h in ("mode", "frequency_Hz", "frequency_sd_Hz"):
            continue
        m = _SHAPE.match(h)
        if m is None:
            raise DataError(f"{path}: column {h!r}: unknown (expected mode, frequency_Hz, frequency_sd_Hz, "
                            f"shape_floor_<k>, shape_floor_<k>_sd)")
        k = int(m.group(1))
        if not 1 <= k <= n:
            raise DataError(f"{path}: column {h!r}: floor {k} is outside the building (floors 1..{n})")
        if m.group(2) is None:
            if f"shape_floor_{k}_sd" not in header:
                raise DataError(f"{path}: column {h!r} has no standard deviation column shape_floor_{k}_sd")
            floors.append(k)
        elif f"shape_floor_{k}" not in header:
            raise DataError(f"{path}: column {h!r} without shape_floor_{k}")
    body = rows[1:]
    if not body:
        raise DataError(f"{path}: no modes")
    R = len(body)
    modes, f, fs = np.empty(R, dtype=int), np.empty(R), np.empty(R)
    S, Ssd = np.full((R, len(floors)), np.nan), np.full((R, len(floors)), np.nan)
    ix = {h: j for j, h in enumerate(header)}
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise DataError(f"{path}: data row {i + 1}: {len(r)} values, the header has {len(header)}")
        mv = _num(path, i, "mode", r[ix["mode"]])
        if mv != int(mv) or not 1 <= mv <= n:
            raise DataError(f"{path}: data row {i + 1}: mode {r[ix['mode']].strip()} must be an integer in 1..{n}")
        modes[i] = int(mv)
        f[i] = _num(path, i, "frequency_Hz", r[ix["frequency_Hz"]])
        fs[i] = _num(path, i, "frequency_sd_Hz", r[ix["frequency_sd_Hz"]])
        if not f[i] > 0 or not fs[i] > 0:
            raise DataError(f"{path}: data row {i + 1}: frequency_Hz and frequency_sd_Hz must be > 0")
        for j, k in enumerate(floors):
            S[i, j] = _num(path, i, f"shape_floor_{k}", r[ix[f"shape_floor_{k}"]], allow_empty=True)
            Ssd[i, j] = _num(path, i, f"shape_floor_{k}_sd", r[ix[f"shape_floor_{k}_sd"]], allow_empty=True)
            if np.isfinite(S[i, j]) != np.isfinite(Ssd[i, j]):
                raise DataError(f"{path}: data row {i + 1}: shape_floor_{k} and its sd must both be given or both "
                                f"empty")
            if np.isfinite(Ssd[i, j]) and not Ssd[i, j] > 0:
                raise DataError(f"{path}: data row {i + 1}: shape_floor_{k}_sd must be > 0")
    if len(set(modes.tolist())) != R:
        raise DataError(f"{path}: a mode number appears twice")
    return ModalData(modes, f, fs, tuple(floors), S, Ssd, str(path))


def write_modal_csv(path: str | Path, data: ModalData) -> None:
    """Write ``data`` in the format :func:`read_modal_csv` reads."""
    cols = ["mode", "frequency_Hz", "frequency_sd_Hz"]
    for k in data.floors:
        cols += [f"shape_floor_{k}", f"shape_floor_{k}_sd"]
    with open(path, "w", encoding="utf-8", newline="") as fh:
        fh.write(",".join(cols) + "\n")
        for i in range(data.n_modes):
            cells = [str(int(data.modes[i])), repr(float(data.freq[i])), repr(float(data.freq_sd[i]))]
            for j in range(len(data.floors)):
                s, sd = data.shape[i, j], data.shape_sd[i, j]
                cells += ["", ""] if not np.isfinite(s) else [repr(float(s)), repr(float(sd))]
            fh.write(",".join(cells) + "\n")


def _modes(building: Building):
    M, _, K = assemble(building)
    w2, phi = scipy.linalg.eigh(K, M)
    return np.sqrt(np.clip(w2, 0.0, None)) / (2 * np.pi), phi


def modal_data_of(structure: StructurePrior, x, modes, floors, freq_sd_rel: float, shape_sd: float,
                  rng: np.random.Generator) -> ModalData:
    """Synthetic identified modes of the building at ``x``: frequencies with relative sd ``freq_sd_rel`` and
    shapes (unit maximum at the instrumented floors) with sd ``shape_sd``, noise from ``rng``."""
    f, phi = _modes(structure.building(x))
    modes = np.asarray(modes, dtype=int)
    floors = tuple(int(k) for k in floors)
    fr = f[modes - 1]
    fsd = freq_sd_rel * fr
    sh = phi[np.array(floors) - 1][:, modes - 1].T
    sh = sh / sh[np.arange(len(modes)), np.argmax(np.abs(sh), axis=1)][:, None]
    ssd = np.full(sh.shape, float(shape_sd))
    return ModalData(modes, fr + fsd * rng.standard_normal(fr.shape), fsd, floors,
                     sh + ssd * rng.standard_normal(sh.shape), ssd, "synthetic")


@dataclass(frozen=True, eq=False)
class ModalLikelihood:
    """log L(x) of identified modal data (module docstring); θ = the flat multipliers only."""

    structure: StructurePrior
    data: ModalData

    @property
    def n_struct(self) -> int:
        return self.structure.ndim

    @property
    def names(self) -> tuple[str, ...]:
        return self.structure.names

    def mode_loglike(self, x) -> tuple[np.ndarray, int]:
        """Each identified mode's log-likelihood (R,) (frequency and shape terms), and the status."""
        x = np.asarray(x, dtype=float)
        d = self.data
        if not self.structure.in_support(x):
            return np.full(d.n_modes, -np.inf), STATUS_OUT_OF_SUPPORT
        try:
            f, phi = _modes(self.structure.building(x))
        except StructureError:
            return np.full(d.n_modes, -np.inf), STATUS_OUT_OF_SUPPORT
        r = (d.freq - f[d.modes - 1]) / d.freq_sd
        out = -0.5 * r * r - np.log(d.freq_sd) - 0.5 * _LOG_2PI
        if d.floors:
            sel = np.array(d.floors) - 1
            for i, mode in enumerate(d.modes):
                ok = np.isfinite(d.shape[i])
                if not ok.any():
                    continue
                ph = phi[sel[ok], mode - 1]
                psi = d.shape[i, ok]
                a = float(psi @ ph) / float(ph @ ph)
                e = (psi - a * ph) / d.shape_sd[i, ok]
                out[i] += float(-0.5 * e @ e - np.sum(np.log(d.shape_sd[i, ok])) - 0.5 * _LOG_2PI * ok.sum())
        return out, STATUS_OK

    def evaluate(self, x) -> tuple[float, int]:
        """(log-likelihood, status): the sampler's interface."""
        ll, st = self.mode_loglike(x)
        return (float(np.sum(ll)), st) if st == STATUS_OK else (-math.inf, st)


def calibrate_modal(lik: ModalLikelihood, *, sampler: str = "mh", chains: int = 4, iterations: int = 20000,
                    burn: float = 0.5, thin: int = 5, seed: int = 0, progress: bool = False,
                    processes: int | None = None, attrs: dict | None = None, **_ignored):
    """Sample the multipliers' posterior given modal data with the adapted MH; InferenceData as
    :func:`~tmd_bayes.inference.calibrate_run.calibrate` (``log_likelihood`` ``modal`` per ``mode_data``).

    Raises
    ------
    UsageError
        ``sampler`` is not ``mh`` (the modal likelihood has no gradient here).
    """
    import arviz as az
    import scipy.optimize
    import xarray as xr

    from tmd_bayes.errors import UsageError
    from tmd_bayes.inference.calibrate_run import N_MODES, convergence, derived
    from tmd_bayes.inference.mh import MHSettings, run_chains
    from tmd_bayes.inference.runfile import clean_attrs
    from tmd_bayes.physics.structure import modal_analysis

    if sampler != "mh":
        raise UsageError(f"--sampler {sampler}: calibration from modal data (--modal) runs the MH sampler only")
    sp = lik.structure
    prior = sp.joint()
    t0, c0 = time.perf_counter(), time.process_time()

    def nlp(v):
        th = np.exp(v)
        ll, st = lik.evaluate(th)
        lp = prior.logpdf(th)
        return 1e300 if st != STATUS_OK or not math.isfinite(lp) else -(ll + lp + float(np.sum(v)))

    x0 = np.array([float(g.prior.to_scipy().median()) for g in sp.groups for _ in range(g.size)])
    res = scipy.optimize.minimize(nlp, np.log(x0), method="Nelder-Mead" if x0.size == 1 else "BFGS")
    v = res.x
    d = v.size
    H = np.empty((d, d))
    h = 1e-4
    for i in range(d):
        for j in range(i, d):
            e_i, e_j = np.eye(d)[i] * h, np.eye(d)[j] * h
            H[i, j] = H[j, i] = (nlp(v + e_i + e_j) - nlp(v + e_i - e_j) - nlp(v - e_i + e_j) + nlp(v - e_i - e_j)) \
                / (4 * h * h)
    w, V = np.linalg.eigh(H)
    w = np.clip(w, 1e-8 * max(float(w.max()), 1e-300), None)
    th_map = np.exp(v)
    cov = ((V / w) @ V.T) * np.outer(th_map, th_map)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1]))
    L = np.linalg.cholesky(cov)
    starts = []
    for _ in range(chains):
        for _try in range(100):
            s = th_map + L @ rng.standard_normal(d)
            if math.isfinite(prior.logpdf(s)):
                break
        else:
            s = th_map
        starts.append(s)
    settings = MHSettings(iterations=iterations, burn=burn, thin=thin, cov=cov * 2.38 ** 2 / d, adapt=True,
                          step=tuple(np.sqrt(np.diag(cov))))
    out = run_chains(lik.evaluate, prior, np.array(starts), settings, seed, chains, processes=processes,
                     progress=progress)
    n = min(r.draws.shape[0] for r in out)
    draws = np.stack([r.draws[:n] for r in out])
    nc, nd, _ = draws.shape
    post, dims = {}, {}
    for g in sp.groups:
        post[g.name] = draws[:, :, g.slice] if g.per_story else draws[:, :, g.start]
        if g.per_story:
            dims[g.name] = ["story"]
    flat = draws.reshape(nc * nd, -1)
    uniq, inv = np.unique(flat, axis=0, return_inverse=True)
    inv = np.asarray(inv).ravel()
    T, Z = derived(lik, uniq)
    post["period"], post["damping_ratio"] = T[inv].reshape(nc, nd, -1), Z[inv].reshape(nc, nd, -1)
    dims["period"] = dims["damping_ratio"] = ["mode"]
    ll = np.array([lik.mode_loglike(x)[0] for x in uniq])[inv].reshape(nc, nd, -1)
    dims["modal"] = ["mode_data"]
    ll_chain = np.stack([r.log_likelihood[:n] for r in out])
    lp = np.stack([r.log_prior[:n] for r in out])
    stats = {"lp": ll_chain + lp, "log_prior": lp, "accepted": np.stack([r.accepted[:n] for r in out]),
             "status": np.stack([r.status[:n] for r in out]).astype(np.int8)}
    coords = {"story": np.arange(1, sp.nominal.n_floors + 1), "mode": np.arange(1, N_MODES + 1),
              "mode_data": lik.data.modes}
    idata = az.from_dict(posterior=post, sample_stats=stats, log_likelihood={"modal": ll}, coords=coords, dims=dims)
    idata.add_groups(observed_data=xr.Dataset({"frequency_Hz": (("mode_data",), lik.data.freq),
                                               "frequency_sd_Hz": (("mode_data",), lik.data.freq_sd)},
                                              coords={"mode_data": lik.data.modes}))
    nominal = modal_analysis(sp.nominal)
    a = dict(attrs or {})
    a.update(kind="calibration", data_kind="modal", sampler="mh", parameters=list(lik.names), seed=int(seed),
             chains=int(chains), iterations=iterations, burn=burn, thin=thin, map_theta=th_map.tolist(),
             acceptance_rate=float(np.mean([r.acceptance_rate_kept for r in out])),
             nominal_periods_s=[float(t) for t in nominal.periods[:N_MODES]],
             wall_time_s=time.perf_counter() - t0, cpu_time_s=time.process_time() - c0)
    conv = convergence(idata, [g.name for g in sp.groups])
    a.update({k: (int(v) if isinstance(v, bool) else v) for k, v in conv.items()})
    a = clean_attrs(a)
    for g in ("posterior", "sample_stats"):
        idata[g].attrs.update(a)
    return idata
