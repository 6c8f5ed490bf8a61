"""Random-walk proposals for Metropolis-Hastings: small objects returning ``(x_new, log_q_ratio)``.

A proposal never sees the sampler or the model. ``propose(x, rng)`` draws its own noise;
``propose_noise(x, z)`` takes standard-normal noise ``z`` (shape (d,)) drawn in advance, which
is how :mod:`tmd_bayes.inference.mh` uses it (noise drawn in blocks from the chain's generator, so that a
chain split into segments is bit-identical to an unsplit one). ``log_q_ratio`` is
``log q(x | x_new) - log q(x_new | x)``: 0 for the symmetric Gaussian random walk, non-zero for
moves on a log scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["GaussianProposal", "LogGaussianProposal", "haario_scale"]


def haario_scale(d: int) -> float:
    """The optimal random-walk scale for a d-dimensional Gaussian target, 2.38² / d (Haario et al. 2001)."""
    return 2.38 ** 2 / d


@dataclass(frozen=True, eq=False)
class GaussianProposal:
    """x_new = x + L z, z ~ N(0, I): per-parameter steps (diagonal) or a full covariance L Lᵀ.

    Parameters
    ----------
    chol : ndarray (d, d)
        Lower Cholesky factor of the proposal covariance, in the parameters' units.
    diagonal : bool
        True when ``chol`` is diagonal (then x + steps * z, no matrix product).
    """

    chol: np.ndarray
    diagonal: bool = False

    def __post_init__(self):
        L = np.array(self.chol, dtype=float)
        if L.ndim != 2 or L.shape[0] != L.shape[1] or not np.all(np.isfinite(L)):
            raise ValueError(f"proposal Cholesky factor must be a finite square matrix, got shape {L.shape}")
        L.setflags(write=False)
        object.__setattr__(self, "chol", L)
        object.__setattr__(self, "_steps", np.ascontiguousarray(np.diag(L)))

    @classmethod
    def from_steps(cls, steps) -> "GaussianProposal":
        """Independent Gaussian steps, standard deviation per parameter, shape (d,)."""
        s = np.asarray(steps, dtype=float).ravel()
        if s.size == 0 or not np.all(np.isfinite(s)) or not np.all(s > 0):
            raise ValueError(f"proposal steps must be finite and > 0, got {s.tolist()}")
        return cls(np.diag(s), diagonal=True)

    @classmethod
    def from_cov(cls, cov) -> "GaussianProposal":
        """Full proposal covariance, shape (d, d), symmetric positive definite."""
        c = np.asarray(cov, dtype=float)
        if c.ndim != 2 or c.shape[0] != c.shape[1]:
            raise ValueError(f"proposal covariance must be square, got shape {c.shape}")
        if not np.allclose(c, c.T, rtol=1e-10, atol=0.0):
            raise ValueError("proposal covariance must be symmetric")
        try:
            L = np.linalg.cholesky(c)
        except np.linalg.LinAlgError:
            raise ValueError("proposal covariance must be positive definite") from None
        return cls(L, diagonal=False)

    @property
    def ndim(self) -> int:
        return self.chol.shape[0]

    @property
    def cov(self) -> np.ndarray:
        """Proposal covariance L Lᵀ, (d, d)."""
        return self.chol @ self.chol.T

    def propose_noise(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, float]:
        """(x + L z, 0.0) for given standard-normal noise z, shape (d,)."""
        if self.diagonal:
            return x + self._steps * z, 0.0
        return x + self.chol @ z, 0.0

    def propose(self, x: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        """(x_new, log_q_ratio) with noise drawn from ``rng``."""
        return self.propose_noise(np.asarray(x, dtype=float), rng.standard_normal(self.ndim))


@dataclass(frozen=True, eq=False)
class LogGaussianProposal:
    """Multiplicative random walk for positive parameters: log x_new = log x + L z.

    ``log_q_ratio = Σ log x_new - Σ log x`` (the Jacobian of the log map), so the chain still
    targets the density in x.
    """

    base: GaussianProposal

    @classmethod
    def from_steps(cls, log_steps) -> "LogGaussianProposal":
        """Standard deviations of log x per parameter, shape (d,)."""
        return cls(GaussianProposal.from_steps(log_steps))

    @property
    def ndim(self) -> int:
        return self.base.ndim

    def propose_noise(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, float]:
        with np.errstate(divide="ignore", invalid="ignore"):
            lx = np.log(x)
        if not np.all(np.isfinite(lx)):
            return x.copy(), -np.inf
        ly, _ = self.base.propose_noise(lx, z)
        return np.exp(ly), float(np.sum(ly) - np.sum(lx))

    def propose(self, x: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, float]:
        return self.propose_noise(np.asarray(x, dtype=float), rng.standard_normal(self.ndim))
