"""The posterior on a 3-D grid: ground truth for the samplers.

The log posterior ``log L(θ) + log p(θ)`` (the model's likelihood and priors) is evaluated at the
centres of an ``n_m x n_k x n_c`` cell grid over a box (by default the prior's bulk: prior mean
± 4 prior sd, cut at the support's lower bound) with the batched likelihood. Every cell is given
the mass ``exp(log posterior at its centre) x cell volume`` (the midpoint rule), normalised to 1.
From the cell masses: 1-D marginal densities (normalised: they sum to 1 times the spacing),
2-D marginals, posterior means and standard deviations, and the grid mode (the cell centre of
highest posterior density).

Checks that make the grid trustworthy:

* convergence: :func:`convergence_check` repeats the grid with half the spacing and reports the
  change of each mean and sd in units of the posterior sd (the midpoint rule converges as h^2);
* truncation: :attr:`GridPosterior.edge_mass` is the mass in the outermost cell layer on each
  side of the box that is *not* the support's own boundary (must be tiny, e.g. < 1e-6).

θ is in paper units throughout (m_d fraction of the building mass, k_d MN/m, c_d MN·s/m).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from tmd_bayes.inference.params import PARAM_NAMES, PARAM_UNITS
from tmd_bayes.inference.likelihood import STATUS_NAMES, STATUS_OK, Likelihood
from tmd_bayes.inference.suite import likelihood_for

__all__ = ["CONVERGENCE_TOL", "GridPosterior", "grid_from_log_density", "grid_posterior", "default_bounds",
           "extend_bounds", "posterior_bounds", "fit_bounds", "log_posterior_batch", "convergence_check",
           "ConvergenceCheck", "save_grid", "load_grid"]


@dataclass(frozen=True, eq=False)
class GridPosterior:
    """A posterior tabulated on a cell-centred grid.

    Attributes
    ----------
    names : tuple of str, length d
    edges : tuple of d ndarrays, shapes (n_i + 1,)
        Cell edges per axis (paper units).
    centers : tuple of d ndarrays, shapes (n_i,)
    log_density : ndarray, shape (n_1, ..., n_d)
        Unnormalised log posterior at the cell centres (-inf where the likelihood failed).
    status : ndarray of int8, same shape
        Likelihood status code per cell (0 = ok).
    lower_is_support : ndarray of bool, shape (d,)
        True where the box's lower edge is the support's boundary (no mass is cut there).
    log_likelihood, log_prior : ndarray, same shape as ``log_density``, or None
    attrs : dict
        Provenance (model path, record, sigma, ...).
    """

    names: tuple[str, ...]
    edges: tuple[np.ndarray, ...]
    centers: tuple[np.ndarray, ...]
    log_density: np.ndarray
    status: np.ndarray
    lower_is_support: np.ndarray
    log_likelihood: np.ndarray | None = None
    log_prior: np.ndarray | None = None
    attrs: dict = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, ...]:
        return self.log_density.shape

    @property
    def spacing(self) -> np.ndarray:
        """Cell widths per axis, shape (d,)."""
        return np.array([e[1] - e[0] for e in self.edges])

    @cached_property
    def mass(self) -> np.ndarray:
        """Normalised cell masses (sum 1), shape of the grid."""
        ld = self.log_density
        top = np.max(ld)
        if not np.isfinite(top):
            raise ValueError("the log density is -inf on every grid cell")
        w = np.exp(ld - top)
        return w / w.sum()

    def marginal(self, i: int) -> np.ndarray:
        """1-D marginal density of parameter i at its cell centres (integrates to 1), shape (n_i,)."""
        axes = tuple(j for j in range(self.mass.ndim) if j != i)
        return self.mass.sum(axis=axes) / self.spacing[i]

    def marginal2(self, i: int, j: int) -> np.ndarray:
        """2-D marginal density of parameters (i, j), shape (n_i, n_j) (integrates to 1)."""
        if i == j:
            raise ValueError("need two different parameters")
        axes = tuple(k for k in range(self.mass.ndim) if k not in (i, j))
        p = self.mass.sum(axis=axes) / (self.spacing[i] * self.spacing[j])
        return p if i < j else p.T

    @property
    def means(self) -> np.ndarray:
        """Posterior means, shape (d,)."""
        return np.array([np.sum(self.marginal(i) * c) * self.spacing[i] for i, c in enumerate(self.centers)])

    @property
    def sds(self) -> np.ndarray:
        """Posterior standard deviations, shape (d,)."""
        mu = self.means
        return np.array([np.sqrt(np.sum(self.marginal(i) * (c - mu[i]) ** 2) * self.spacing[i])
                         for i, c in enumerate(self.centers)])

    @property
    def mode(self) -> np.ndarray:
        """Cell centre of the highest posterior density, shape (d,) (lowest flat index on ties)."""
        idx = np.unravel_index(int(np.argmax(self.log_density)), self.shape)
        return np.array([c[k] for c, k in zip(self.centers, idx)])

    @property
    def edge_mass(self) -> np.ndarray:
        """Mass in the outermost cell layer, shape (d, 2) = (lower, upper) per axis.

        The lower entry is 0 where the lower edge is the support's boundary (nothing is cut).
        """
        m = self.mass
        out = np.zeros((m.ndim, 2))
        for i in range(m.ndim):
            mi = np.moveaxis(m, i, 0)
            out[i, 0] = 0.0 if self.lower_is_support[i] else float(mi[0].sum())
            out[i, 1] = float(mi[-1].sum())
        return out

    def status_counts(self) -> dict[str, int]:
        """Cells per likelihood status name."""
        vals, counts = np.unique(self.status, return_counts=True)
        return {STATUS_NAMES.get(int(v), str(int(v))): int(c) for v, c in zip(vals, counts)}


def grid_from_log_density(log_density_batch, bounds, n, *, names=PARAM_NAMES, lower_is_support=None,
                          chunk: int = 4096) -> GridPosterior:
    """Tabulate a log density on a cell-centred grid.

    Parameters
    ----------
    log_density_batch : callable
        ``f(thetas (B, d)) -> (log_density (B,), status (B,) int)``, or ``-> (ld, status, ll, lp)``
        to keep the likelihood and prior parts too.
    bounds : array_like, shape (d, 2)
        (lower, upper) of the box per parameter.
    n : int or sequence of d ints
        Cells per axis.
    lower_is_support : sequence of bool, optional
        Which lower bounds are the support's boundary (see :attr:`GridPosterior.edge_mass`).
    chunk : int
        Points per call of ``log_density_batch``.

    Returns
    -------
    GridPosterior
    """
    bounds = np.asarray(bounds, dtype=float)
    d = bounds.shape[0]
    if bounds.shape != (d, 2) or not np.all(bounds[:, 1] > bounds[:, 0]):
        raise ValueError(f"bounds must be (d, 2) with upper > lower, got {bounds.tolist()}")
    ns = (int(n),) * d if np.isscalar(n) else tuple(int(v) for v in n)
    if len(ns) != d or min(ns) < 2:
        raise ValueError(f"need at least 2 cells on each of {d} axes, got {ns}")
    edges = tuple(np.linspace(lo, hi, k + 1) for (lo, hi), k in zip(bounds, ns))
    centers = tuple(0.5 * (e[1:] + e[:-1]) for e in edges)
    mesh = np.meshgrid(*centers, indexing="ij")
    pts = np.column_stack([m.ravel() for m in mesh])
    total = pts.shape[0]
    ld = np.empty(total)
    st = np.empty(total, dtype=np.int8)
    ll = lp = None
    for s in range(0, total, chunk):
        out = log_density_batch(pts[s:s + chunk])
        ld[s:s + chunk], st[s:s + chunk] = out[0], out[1]
        if len(out) == 4:
            if ll is None:
                ll, lp = np.empty(total), np.empty(total)
            ll[s:s + chunk], lp[s:s + chunk] = out[2], out[3]
    ld = np.where(np.isfinite(ld), ld, -np.inf)
    lis = np.zeros(d, bool) if lower_is_support is None else np.asarray(lower_is_support, bool)
    return GridPosterior(tuple(names), edges, centers, ld.reshape(ns), st.reshape(ns), lis,
                         None if ll is None else ll.reshape(ns), None if lp is None else lp.reshape(ns))


def default_bounds(prior, k: float = 4.0) -> tuple[np.ndarray, np.ndarray]:
    """The prior's bulk: mean ± k sd per parameter, cut at the support.

    Returns
    -------
    bounds : ndarray, shape (d, 2)
    lower_is_support : ndarray of bool, shape (d,)
    """
    out, lis = [], []
    for p in prior.priors.values():
        dist = p.to_scipy()
        mu, sd = float(dist.mean()), float(dist.std())
        lo_s, hi_s = p.support
        lo, hi = mu - k * sd, mu + k * sd
        lis.append(lo <= lo_s)
        out.append((max(lo, lo_s), min(hi, hi_s)))
    return np.array(out), np.array(lis)


def extend_bounds(log_density_batch, bounds, lower_is_support, *, n_pilot: int = 16, edge_tol: float = 1e-6,
                  grow: float = 0.5, max_rounds: int = 10, support=None) -> tuple[np.ndarray, list[np.ndarray]]:
    """Widen a box until a coarse pilot grid has less than ``edge_tol`` mass in every outer layer.

    Each round tabulates the density on an ``n_pilot`` grid; every side (other than a support
    boundary) whose outermost layer holds ``edge_tol`` or more of the mass moves out by ``grow``
    times the box's width on that axis (a lower side stops at ``support[:, 0]``). The pilot's outer
    layer is ``n / n_pilot`` times wider than a fine grid's, so the test is conservative.

    Returns
    -------
    bounds : ndarray, shape (d, 2)
        The widened box.
    history : list of ndarray (d, 2)
        The box of every round, the first being the input.
    """
    b = np.array(bounds, dtype=float)
    lis = np.asarray(lower_is_support, bool)
    sup = None if support is None else np.asarray(support, float)
    history = [b.copy()]
    for _ in range(max_rounds):
        g = grid_from_log_density(log_density_batch, b, n_pilot, lower_is_support=lis)
        em = g.edge_mass
        if np.all(em < edge_tol):
            return b, history
        w = b[:, 1] - b[:, 0]
        for i in range(b.shape[0]):
            if em[i, 0] >= edge_tol:
                b[i, 0] -= grow * w[i]
                if sup is not None and b[i, 0] <= sup[i, 0]:
                    b[i, 0], lis[i] = sup[i, 0], True
            if em[i, 1] >= edge_tol:
                b[i, 1] += grow * w[i]
        history.append(b.copy())
    raise RuntimeError(f"the posterior mass still reaches the box's edges after {max_rounds} widenings: "
                       f"{b.tolist()}")


def log_posterior_batch(likelihood: Likelihood, prior):
    """``f(thetas (B, 3)) -> (log posterior, status, log L, log prior)``, each (B,); -inf where L fails."""
    def f(thetas):
        lp = prior.logpdf_batch(thetas)
        ll, st = likelihood.loglike_batch(thetas)
        ll = np.where(st == STATUS_OK, ll, -np.inf)
        return ll + lp, st, ll, lp

    return f


def _parts(model, likelihood, prior):
    from tmd_bayes.inference.priors import JointPrior

    L = likelihood if likelihood is not None else likelihood_for(model)
    prior = prior if prior is not None else JointPrior.from_config(model.priors)
    return L, prior


def fit_bounds(log_density_batch, bounds, support, *, n_pilot: int = 16, edge_tol: float = 1e-6,
               rounds: int = 2, pad: float = 0.1) -> np.ndarray:
    """A box that holds the posterior mass and little else.

    Widen ``bounds`` by :func:`extend_bounds`; then, ``rounds`` times, shrink each axis to the
    pilot marginal's ``edge_tol / 10`` and ``1 - edge_tol / 10`` quantiles padded by ``pad`` times
    the width (a lower side never below the support), and widen again where the shrunk box's pilot
    puts ``edge_tol`` or more mass in an outer layer. The last step is always a passed edge test.

    Parameters
    ----------
    log_density_batch : callable
        As in :func:`grid_from_log_density`.
    bounds : array_like, shape (d, 2)
        The starting box (e.g. the prior's bulk).
    support : array_like, shape (d, 2)
        The prior's support; a side on its lower boundary is never tested for cut mass.

    Returns
    -------
    ndarray, shape (d, 2)
    """
    sup = np.asarray(support, dtype=float)
    b = np.asarray(bounds, dtype=float)
    b, _ = extend_bounds(log_density_batch, b, b[:, 0] <= sup[:, 0], n_pilot=n_pilot, edge_tol=edge_tol,
                         support=sup)
    q = edge_tol / 10
    for _ in range(rounds):
        g = grid_from_log_density(log_density_batch, b, n_pilot, lower_is_support=b[:, 0] <= sup[:, 0])
        new = b.copy()
        for i, e in enumerate(g.edges):
            cdf = np.concatenate([[0.0], np.cumsum(g.marginal(i) * g.spacing[i])])
            lo, hi = np.interp(q, cdf, e), np.interp(1 - q, cdf, e)
            w = hi - lo
            new[i, 0] = max(lo - pad * w, sup[i, 0])
            new[i, 1] = min(hi + pad * w, b[i, 1]) if np.isfinite(b[i, 1]) else hi + pad * w
        b, _ = extend_bounds(log_density_batch, new, new[:, 0] <= sup[:, 0], n_pilot=n_pilot, edge_tol=edge_tol,
                             support=sup)
    return b


def posterior_bounds(model, *, likelihood: Likelihood | None = None, prior=None, edge_tol: float = 1e-6,
                     n_pilot: int = 16) -> np.ndarray:
    """The default grid box: the prior's bulk (:func:`default_bounds`) fitted to the posterior by
    :func:`fit_bounds` (widened where mass reaches an edge, shrunk where there is none).

    Returns
    -------
    ndarray, shape (3, 2)
        (lower, upper) per parameter, paper units.
    """
    L, prior = _parts(model, likelihood, prior)
    b0, _ = default_bounds(prior)
    return fit_bounds(log_posterior_batch(L, prior), b0, prior.support, n_pilot=n_pilot, edge_tol=edge_tol)


def grid_bytes(n: int) -> float:
    """Peak memory of a grid posterior with ``n`` cells per axis and its half-spacing check, bytes (the log
    density, status, log-likelihood and log-prior per cell, and their copies: about 64 B per cell)."""
    return 64.0 * 1.125 * float(n) ** 3


def check_grid_n(n, name: str = "n", *, halved: bool = False) -> tuple[int, ...] | int:
    """The cells per axis of a grid posterior, as ``tmd-bayes grid --n`` takes them: an integer (or one per
    axis) that is even and >= 4, so the convergence check's half-spacing grid compares like with like, and
    whose grid fits in memory. ``halved``: the coarse grid of that check (``n // 2`` of a good n: any n >= 2).

    Raises
    ------
    TypeError
        Not an integer (``n=5.5``, ``n="64"``).
    ArgumentError
        Odd, too small, not one per axis, or too large for memory (a ValueError).
    """
    from tmd_bayes.argcheck import need_int
    from tmd_bayes.errors import ArgumentError
    from tmd_bayes.fileio import require_memory

    ns = (n,) if np.isscalar(n) or isinstance(n, (str, bytes)) else tuple(n)
    if len(ns) not in (1, len(PARAM_NAMES)):
        raise ArgumentError(f"{name} = {n!r}: give one number of cells per axis or {len(PARAM_NAMES)}")
    ns = tuple(need_int(name, v, minimum=2) for v in ns)
    for v in ns:
        if not halved and (v < 4 or v % 2):
            raise ArgumentError(f"{name} = {v}: must be an even number >= 4 (as tmd-bayes grid --n: the convergence "
                                f"check halves the spacing)")
    cells = float(ns[0]) ** 3 if len(ns) == 1 else float(np.prod([float(v) for v in ns]))
    require_memory(grid_bytes(1) * cells, f"{name} = {n!r}", error=ArgumentError)
    return ns[0] if len(ns) == 1 else ns


def grid_posterior(model, n=64, bounds=None, *, likelihood: Likelihood | None = None, prior=None,
                   edge_tol: float = 1e-6, chunk: int = 4096, halved: bool = False) -> GridPosterior:
    """The model's posterior (its priors x its misfit likelihood) on a grid.

    Parameters
    ----------
    model : ModelConfig
    n : int or (n_m, n_k, n_c)
        Cells per axis.
    bounds : array_like (3, 2), optional
        Box in paper units; default :func:`posterior_bounds` (from the prior's mean ± 4 sd, cut at
        0, fitted so that every outer cell layer of a pilot grid holds < ``edge_tol`` of the mass).
    likelihood : Likelihood, optional
        Default ``Likelihood.from_model(model)`` (e.g. pass one on a record segment).
    prior : JointPrior, optional
        Default ``JointPrior.from_config(model.priors)``.
    halved : bool
        The coarse grid of a convergence check (:func:`convergence_check`): ``n`` may then be odd or 2.

    Returns
    -------
    GridPosterior
        With ``log_likelihood`` and ``log_prior`` kept; ``attrs`` records the provenance.

    Raises
    ------
    TypeError
        ``model`` is not a ModelConfig, ``n`` not an integer, ``prior`` not a JointPrior.
    ValueError
        (:class:`~tmd_bayes.errors.ArgumentError`) ``n`` odd or below 4 (:func:`check_grid_n`), a prior that
        misses a parameter, ``bounds`` not (3, 2).
    """
    from tmd_bayes.argcheck import need_model, need_prior
    from tmd_bayes.errors import ArgumentError

    need_model("model", model)
    n = check_grid_n(n, halved=halved)
    if prior is not None:
        need_prior("prior", prior, PARAM_NAMES)
    if bounds is not None:
        b = np.asarray(bounds, dtype=float)
        if b.shape != (len(PARAM_NAMES), 2) or not np.all(np.isfinite(b)) or not np.all(b[:, 1] > b[:, 0]):
            raise ArgumentError(f"bounds = {np.asarray(bounds).tolist()}: must be {len(PARAM_NAMES)} finite "
                                f"(lower, upper) pairs with upper > lower")
    L, prior = _parts(model, likelihood, prior)
    if bounds is None:
        bounds = posterior_bounds(model, likelihood=L, prior=prior, edge_tol=edge_tol)
    bounds = np.asarray(bounds, dtype=float)
    lis = bounds[:, 0] <= prior.support[:, 0]
    g = grid_from_log_density(log_posterior_batch(L, prior), bounds, n, names=PARAM_NAMES, lower_is_support=lis,
                              chunk=chunk)
    g.attrs.update(model_path=str(model.path), record_name=L.record.name, record_sha256=L.record.sha256,
                   record_samples=int(L.record.n), sigma=float(L.sigma), prior=repr(prior))
    return g


@dataclass(frozen=True)
class ConvergenceCheck:
    """Change of the grid's means and sds when the spacing is halved.

    Attributes
    ----------
    coarse, fine : GridPosterior
    dmean, dsd : ndarray, shape (d,)
        |fine - coarse| of the means and sds, in units of the fine grid's posterior sd.
    tol : float
        The stated tolerance (in posterior sds).
    passed : bool
        ``max(dmean) < tol`` and ``max(dsd) < tol``.
    """

    coarse: GridPosterior
    fine: GridPosterior
    dmean: np.ndarray
    dsd: np.ndarray
    tol: float

    @property
    def passed(self) -> bool:
        return bool(np.max(self.dmean) < self.tol and np.max(self.dsd) < self.tol)


#: the convergence check's default tolerance, in posterior sds (``tmd-bayes grid --tol``)
CONVERGENCE_TOL = 0.01


def convergence_check(make_grid, n, *, tol: float = CONVERGENCE_TOL) -> ConvergenceCheck:
    """Compare ``make_grid(n // 2)`` with ``make_grid(n)`` (the spacing halved).

    Parameters
    ----------
    make_grid : callable
        ``k -> GridPosterior`` over a fixed box, called with ``n // 2`` and ``n`` (e.g.
        ``lambda k: grid_posterior(model, k, box, halved=k != n)``).
    n : int or sequence of ints
        Cells per axis of the fine grid (even, so the coarse grid has exactly twice the spacing).
    tol : float
        Tolerance on the changes, in units of the posterior sd.
    """
    ns = np.atleast_1d(np.asarray(n, dtype=int))
    if np.any(ns % 2) or np.any(ns < 4):
        raise ValueError(f"need an even number of cells >= 4 per axis, got {ns.tolist()}")
    half = (ns // 2).tolist() if ns.size > 1 else int(ns[0] // 2)
    coarse = make_grid(half)
    fine = make_grid(ns.tolist() if ns.size > 1 else int(ns[0]))
    sd = fine.sds
    return ConvergenceCheck(coarse, fine, np.abs(fine.means - coarse.means) / sd, np.abs(fine.sds - coarse.sds) / sd,
                            float(tol))


def _arrays(g: GridPosterior) -> dict[str, np.ndarray]:
    d = {"log_density": g.log_density, "status": g.status, "lower_is_support": g.lower_is_support,
         "means": g.means, "sds": g.sds, "mode": g.mode, "edge_mass": g.edge_mass}
    for i, nm in enumerate(g.names):
        d[f"edges_{nm}"] = g.edges[i]
        d[f"centers_{nm}"] = g.centers[i]
        d[f"marginal_{nm}"] = g.marginal(i)
    if g.log_likelihood is not None:
        d["log_likelihood"] = g.log_likelihood
        d["log_prior"] = g.log_prior
    return d


def save_grid(g: GridPosterior, path, attrs: dict | None = None) -> None:
    """Write a grid to ``.nc`` (xarray Dataset, h5netcdf) or ``.npz``, atomically.

    The file holds the log density and status on the grid, the cell edges and centres, the 1-D
    marginal densities, means, sds, mode and edge masses, and ``attrs`` (plus the grid's own).
    """
    from pathlib import Path

    from tmd_bayes.fileio import atomic_path

    path = Path(path)
    meta = {**g.attrs, **(attrs or {}), "tmd_bayes_kind": "grid"}
    meta = {k: (v if isinstance(v, (int, float, str)) else str(v)) for k, v in meta.items()}
    if path.suffix == ".npz":
        arrs = _arrays(g)
        arrs["names"] = np.array(g.names)
        arrs["attrs_keys"] = np.array(list(meta), dtype=str)
        arrs["attrs_values"] = np.array([str(v) for v in meta.values()], dtype=str)
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrs)
        return
    if path.suffix != ".nc":
        from tmd_bayes.errors import UsageError

        raise UsageError(f"--out {path}: give a .nc or .npz file name")
    import xarray as xr

    coords = {nm: (nm, g.centers[i], {"units": PARAM_UNITS[nm]} if nm in PARAM_UNITS else {})
              for i, nm in enumerate(g.names)}
    dims = list(g.names)
    data = {"log_density": (dims, g.log_density), "status": (dims, g.status)}
    if g.log_likelihood is not None:
        data["log_likelihood"] = (dims, g.log_likelihood)
        data["log_prior"] = (dims, g.log_prior)
    for i, nm in enumerate(g.names):
        data[f"marginal_{nm}"] = ([nm], g.marginal(i))
        data[f"edges_{nm}"] = ([f"{nm}_edge"], g.edges[i])
    data["means"] = (["param"], g.means)
    data["sds"] = (["param"], g.sds)
    data["mode"] = (["param"], g.mode)
    data["edge_mass"] = (["param", "side"], g.edge_mass)
    data["lower_is_support"] = (["param"], g.lower_is_support.astype(np.int8))
    ds = xr.Dataset(data, coords={**coords, "param": list(g.names), "side": ["lower", "upper"]}, attrs=meta)
    from tmd_bayes.fileio import write_bytes_atomic
    from tmd_bayes.inference.runfile import netcdf_bytes
    from tmd_bayes.procs import signals_deferred

    with signals_deferred():  # built in memory: HDF5 never writes to a disk that may be full
        write_bytes_atomic(path, netcdf_bytes([("/", ds)]))


def load_grid(path) -> GridPosterior:
    """Read a grid written by :func:`save_grid` (``.nc`` or ``.npz``)."""
    from pathlib import Path

    path = Path(path)
    if path.suffix == ".npz":
        with np.load(path) as z:
            names = tuple(str(s) for s in z["names"])
            attrs = dict(zip((str(k) for k in z["attrs_keys"]), (str(v) for v in z["attrs_values"])))
            return GridPosterior(names, tuple(z[f"edges_{n}"] for n in names), tuple(z[f"centers_{n}"] for n in names),
                                 z["log_density"], z["status"], z["lower_is_support"].astype(bool),
                                 z["log_likelihood"] if "log_likelihood" in z else None,
                                 z["log_prior"] if "log_prior" in z else None, attrs)
    import xarray as xr

    with xr.open_dataset(path, engine="h5netcdf") as ds:
        ds = ds.load()
    names = tuple(str(s) for s in ds["param"].values)
    return GridPosterior(names, tuple(ds[f"edges_{n}"].values for n in names), tuple(ds[n].values for n in names),
                         ds["log_density"].values, ds["status"].values.astype(np.int8),
                         ds["lower_is_support"].values.astype(bool),
                         ds["log_likelihood"].values if "log_likelihood" in ds else None,
                         ds["log_prior"].values if "log_prior" in ds else None, dict(ds.attrs))
