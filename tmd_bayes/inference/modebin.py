"""The paper's 3-D mode-bin pick (Fig. 10) and the point summaries reported beside it.

:func:`mode_bin` histograms the pooled draws over (m_d, k_d, c_d) with ``bins`` bins per
parameter spanning each parameter's sampled range (``numpy.histogramdd``), and returns the
centre and count of the most-visited bin. Ties are broken deterministically: the bin with the
lowest flat (C-order) index wins, i.e. the smallest m_d bin, then the smallest k_d bin, then the
smallest c_d bin.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ModeBin", "mode_bin", "PointSummaries", "point_summaries", "pooled_draws", "histogram_bytes"]


@dataclass(frozen=True, eq=False)
class ModeBin:
    """Result of :func:`mode_bin`.

    Attributes
    ----------
    center : ndarray (d,)
        Centre of the most-visited bin (paper units).
    count : int
        Draws in that bin.
    index : tuple of int
        The bin's index per parameter.
    edges : list of ndarray
        Bin edges per parameter, each (b + 1,).
    counts : ndarray (b, b, b)
        The histogram.
    """

    center: np.ndarray
    count: int
    index: tuple
    edges: list
    counts: np.ndarray

    @property
    def widths(self) -> np.ndarray:
        """Bin width per parameter, (d,)."""
        return np.array([e[1] - e[0] for e in self.edges])

    @property
    def fraction(self) -> float:
        """count / total draws."""
        return self.count / max(int(self.counts.sum()), 1)


def pooled_draws(idata, names=None) -> np.ndarray:
    """Posterior draws of all chains pooled, shape (chains·draws, d), in the order of ``names``."""
    from tmd_bayes.inference.params import PARAM_NAMES

    names = tuple(names or PARAM_NAMES)
    post = idata.posterior
    return np.column_stack([np.asarray(post[n].values, dtype=float).reshape(-1) for n in names])


def histogram_bytes(bins: int, d: int = 3) -> float:
    """Peak memory of :func:`mode_bin` with ``bins`` bins per parameter, bytes: ``numpy.histogramdd``
    counts ``(bins + 2)^d`` cells in int64, then converts them to float64 (about 24 B per cell)."""
    return 24.0 * float(bins + 2) ** d


def mode_bin(samples, bins=20, *, names=None) -> ModeBin:
    """Centre and count of the most-visited bin of a d-dimensional histogram of the draws.

    Parameters
    ----------
    samples : ndarray (n, d) or arviz.InferenceData
        Draws (pooled over chains for InferenceData).
    bins : int or sequence of int
        Bins per parameter; the range is each parameter's min..max.
    names : sequence of str, optional
        Parameters to take from InferenceData (default m_d, k_d, c_d).

    Returns
    -------
    ModeBin
    """
    x = pooled_draws(samples, names) if hasattr(samples, "posterior") else np.asarray(samples, dtype=float)
    if x.ndim != 2 or x.shape[0] == 0:
        raise ValueError(f"samples must be a non-empty (n, d) array, got shape {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("samples contain non-finite values")
    b = np.broadcast_to(np.asarray(bins, dtype=int), (x.shape[1],))
    if np.any(b < 1):
        raise ValueError(f"bins = {bins!r}: must be >= 1")
    counts, edges = np.histogramdd(x, bins=[int(v) for v in b])
    flat = int(np.argmax(counts))  # first maximum = lowest flat index
    idx = np.unravel_index(flat, counts.shape)
    center = np.array([0.5 * (e[i] + e[i + 1]) for e, i in zip(edges, idx)])
    return ModeBin(center, int(counts[idx]), tuple(int(i) for i in idx), list(edges), counts.astype(np.int64))


@dataclass(frozen=True, eq=False)
class PointSummaries:
    """Point estimates of a run, each (d,) in paper units; ``hdi`` is (d, 2) at ``hdi_prob``."""

    names: tuple
    mean: np.ndarray
    hdi: np.ndarray
    hdi_prob: float
    max_lp: np.ndarray
    max_lp_value: float
    mode: ModeBin

    def rows(self) -> list[tuple[str, np.ndarray]]:
        """(label, values (d,)) rows for a table."""
        return [("mean", self.mean), (f"hdi {100 * (1 - self.hdi_prob) / 2:g}%", self.hdi[:, 0]),
                (f"hdi {100 * (1 + self.hdi_prob) / 2:g}%", self.hdi[:, 1]), ("max lp draw", self.max_lp),
                ("mode bin", self.mode.center)]


def point_summaries(idata, bins=20, *, hdi_prob=0.94, names=None) -> PointSummaries:
    """Posterior mean, ``hdi_prob`` HDI (``arviz.hdi``), highest-posterior draw (max ``lp``,
    from sample_stats; the first one on ties) and the mode-bin centre."""
    import arviz as az

    from tmd_bayes.inference.params import PARAM_NAMES

    names = tuple(names or PARAM_NAMES)
    x = pooled_draws(idata, names)
    mean = x.mean(axis=0)
    h = az.hdi(idata, hdi_prob=hdi_prob, var_names=list(names))
    hdi = np.array([np.asarray(h[n].values, dtype=float) for n in names])
    if "sample_stats" in idata.groups() and "lp" in idata.sample_stats:
        lp = np.asarray(idata.sample_stats["lp"].values, dtype=float).reshape(-1)
        k = int(np.argmax(np.where(np.isfinite(lp), lp, -np.inf)))
        best, best_lp = x[k], float(lp[k])
    else:
        best, best_lp = np.full(len(names), np.nan), float("nan")
    return PointSummaries(names, mean, hdi, hdi_prob, best, best_lp, mode_bin(x, bins))
