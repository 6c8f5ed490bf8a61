"""What the likelihood asks of the response: one or more quantities, each with its σ, and a stroke limit.

The paper's objective is the top-floor displacement with σ_data = 0.2 m. In general, with response
quantities q (:mod:`tmd_bayes.physics.quantities`), each with output rows y_q[n, r] and its own σ_q, the
desired response is 0 and::

    log L(θ) = - Σ_q Σ_n Σ_r y_q[n, r; θ]^2 / (2 σ_q^2)

(every row of a quantity counts: every story's drift, every floor's acceleration). With a stroke limit
s_max, θ whose peak damper stroke max_n |x_d - x_f| exceeds s_max gets zero likelihood (log L = -inf) and
the status STATUS_STROKE, like an RK4 instability.

σ are SI here (m, m/s^2, N, or a drift ratio); the model file gives them with the unit in the key name
(``sigma_m``, ``sigma_m_per_s2``, ``sigma_MN``, ``sigma_ratio``) and :mod:`tmd_bayes.config` converts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tmd_bayes.physics.quantities import QUANTITIES, OutputRows, output_rows

__all__ = ["Term", "Objective"]


@dataclass(frozen=True)
class Term:
    """One quantity of the misfit: ``quantity`` with σ in SI; ``ratio`` True for drift as a drift ratio."""

    quantity: str
    sigma: float
    ratio: bool = False

    def __post_init__(self):
        if self.quantity not in QUANTITIES:
            raise ValueError(f"unknown quantity {self.quantity!r} (known: {', '.join(QUANTITIES)})")
        if not (np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"{self.quantity}: sigma must be > 0, got {self.sigma!r}")
        if self.ratio and self.quantity != "drift":
            raise ValueError(f"{self.quantity}: only drift has a ratio form")

    def describe(self) -> str:
        unit = {"acceleration": "m/s^2", "base_shear": "N"}.get(self.quantity, "m")
        if self.ratio:
            return f"drift ratio (σ {self.sigma:g})"
        return f"{self.quantity} (σ {self.sigma:g} {unit})"


@dataclass(frozen=True)
class Objective:
    """The misfit's terms, the stroke limit (m, None = none) and the story heights (m) for drift ratios."""

    terms: tuple = (Term("top_displacement", 0.2),)
    stroke_limit: float | None = None
    story_heights: tuple | None = None

    def __post_init__(self):
        if not self.terms:
            raise ValueError("an objective needs at least one quantity")
        names = [t.quantity for t in self.terms]
        if len(set(names)) != len(names):
            raise ValueError(f"a quantity appears twice: {names}")
        if self.stroke_limit is not None and not (np.isfinite(self.stroke_limit) and self.stroke_limit > 0):
            raise ValueError(f"stroke limit must be > 0, got {self.stroke_limit!r}")
        if any(t.ratio for t in self.terms) and self.story_heights is None:
            raise ValueError("a drift ratio needs story heights")

    @classmethod
    def paper(cls, sigma: float = 0.2) -> "Objective":
        """The paper's: top-floor displacement, σ in m, no stroke limit."""
        return cls((Term("top_displacement", float(sigma)),))

    @property
    def is_paper(self) -> bool:
        """Top displacement alone and no stroke limit: the fast paths of the paper's likelihood apply."""
        return len(self.terms) == 1 and self.terms[0].quantity == "top_displacement" and self.stroke_limit is None

    @property
    def quantities(self) -> tuple:
        return tuple(t.quantity for t in self.terms)

    def describe(self) -> str:
        s = " + ".join(t.describe() for t in self.terms)
        if self.stroke_limit is not None:
            s += f"; peak stroke <= {self.stroke_limit:g} m"
        return s

    def term_rows(self, building, tmd_floor) -> list[OutputRows]:
        """The output rows of each term (drift as a ratio where the term says so)."""
        return [output_rows(t.quantity, building, tmd_floor,
                            story_heights=self.story_heights if t.ratio else None) for t in self.terms]

    def weighted_rows(self, building, tmd_floor) -> OutputRows:
        """All terms' rows stacked, each divided by its σ: log L = -Σ_n |C z[n] + D u[n]|^2 / 2."""
        rows = self.term_rows(building, tmd_floor)
        w = np.concatenate([np.full(r.n_rows, 1.0 / t.sigma) for r, t in zip(rows, self.terms)])
        S = np.concatenate([r.S for r in rows]) * w[:, None]
        P = np.concatenate([r.P for r in rows]) * w[:, None]
        d = np.concatenate([r.d for r in rows]) * w
        labels = [f"{t.quantity} {lab}" for r, t in zip(rows, self.terms) for lab in r.labels]
        return OutputRows("objective", S, P, d, labels, "-")
