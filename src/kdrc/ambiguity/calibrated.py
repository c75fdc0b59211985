"""A calibrated, tail-adaptive ambiguity set: a Clopper–Pearson band on the law of V(X⁺).

``calibrated`` (:class:`Calibrated`) is the set a user who wants a value to act on
should take: no radius to choose, only a confidence.  At each query (x, a) and
stage, the embedding's weights β(x, a) over the data's next states give an estimated
law of the next-stage value ``V(X⁺)``; the set is every law whose CDF lies below an
upper Clopper–Pearson band around it (:mod:`kdrc.solvers.band`), with

- the band's sample size the Kish effective size of the weights,
  ``n_eff = (Σβ)² / Σβ²`` (computed once per query and action);
- an extra atom at the values' lower bound (0 for safety and reach-avoid) that may
  carry the zero-success mass ``≈ ln(1/α)/n_eff``: the mass that may leave the safe
  set where no sample did.  A uniform ball (MMD, TV) spends its slack everywhere;
  this band spends it in the tails, where safety is lost;
- for cost (``sense = "sup"``) the mirrored band, whose extra atom takes the largest
  next-stage value seen (the cost-to-go at unseen next states is assumed to be at
  most that);
- per-backup level α (the band's miss probability at one query) chosen from the
  confidence of the *final* value, not equal to it (see :func:`backup_level`).

The estimated CDF at the thresholds is ``Σ_i β_i 1[v_i < t_j]`` with the signed,
normalised weights (one embedding solve for all thresholds), clipped to [0, 1]
and made nondecreasing; unnormalised weights that sum to less than one
(``normalize=False``) put the missing mass at the lower bound.  Values are rounded
down to at most ``levels`` thresholds (every distinct value when there are fewer;
else quantiles of the values), which only lowers the bound.

What is guaranteed, and what is not: see ``docs/certificates.md``.  In short, the
coverage of the true value of the returned policy is *measured* (on systems with a
known law, ``benchmarks/coverage.py``), not proved: the band treats the weighted
sample as ``n_eff`` independent draws from the conditional law, which the kernel
smoother only approximates, and it does not see the smoother's bias.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from kdrc.ambiguity.base import Bound, Sense, WorstCase, check_values, per_gram, register
from kdrc.ambiguity.calibration import check_confidence
from kdrc.core.errors import InputError
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import Delta
from kdrc.solvers.band import band_lower, cp_table, monotone_cdf

__all__ = ["Calibrated", "backup_level", "min_transitions"]

#: Construction recorded in a result's diagnostics.
CONSTRUCTION = "clopper-pearson band on the law of V(X+) under the CME weights (Kish n_eff)"


def backup_level(confidence: float) -> float:
    """The per-backup miss probability α for a final confidence (the ``level = None`` rule).

    ``α = min(0.5, 4 (1 − confidence))``: 0.2 at 0.95, 0.04 at 0.99, 0.4 at 0.9, 0.5 at
    0.8.  The rule is calibrated, not derived: per-backup misses at different states
    point different ways and mostly cancel over the horizon, so a per-backup level
    equal to the final one is far too strict (a study of the TCL found per-backup
    misses of 4.5 % at α = 0.2 with a final coverage of 1.000).  Its coverage is
    measured by ``benchmarks/coverage.py`` (docs/certificates.md), where it meets
    the stated confidence on the systems measured; it is not a theorem.
    """
    c = check_confidence(confidence)
    return float(min(0.5, 4.0 * (1.0 - c)))


def min_transitions(alpha: float) -> int:
    """Fewest transitions of an action for a backup to certify at least 1/2.

    With ``n`` transitions, all of whose next states keep the value 1, the band still
    puts ``1 − α^(1/n)`` on the lower bound: the certified value is ``α^(1/n)``, at
    least 1/2 from ``n >= ln(1/α) / ln 2`` on.
    """
    return max(1, math.ceil(math.log(1.0 / alpha) / math.log(2.0) - 1e-12))


@register
@dataclass(frozen=True)
class Calibrated:
    """Calibrated, tail-adaptive ambiguity set (the recommended one; see the module).

    Parameters
    ----------
    confidence : float
        The stated confidence in (0, 1) that the robust value lies below (cost: above)
        the true value of the returned policy.
    level : float, optional
        Per-backup miss probability α in (0, 1) of the band; None (default): from the
        confidence by :func:`backup_level`.
    levels : int
        Most value thresholds per backup (>= 2); values between them are rounded to
        the conservative side.
    calibration : str, optional
        How ``level`` was chosen, in words (written by
        :func:`kdrc.control.calibrate.calibrate_level`; recorded in the result).
    """

    confidence: float = 0.95
    level: float | None = None
    levels: int = 64
    calibration: str | None = None
    name: str = field(default="calibrated", init=False)

    #: Problem-file message for ``radii`` given with this set (see AmbiguityConfig).
    radii_refused: ClassVar[str] = (
        "type = 'calibrated' chooses its own band from the data and takes no radii; "
        "remove 'radii' and set 'confidence' (e.g. 0.95), or pick a set with radii "
        "such as 'mmd-ball'"
    )

    def __post_init__(self) -> None:
        check_confidence(self.confidence)
        if self.level is not None:
            lv = float(self.level)
            if not np.isfinite(lv) or not 0.0 < lv < 1.0:
                raise InputError(
                    f"level (the per-backup miss probability α) must lie strictly between "
                    f"0 and 1, got {self.level!r}"
                )
        if isinstance(self.levels, bool) or int(self.levels) != self.levels or self.levels < 2:
            raise InputError(f"levels must be an integer >= 2, got {self.levels!r}")

    @property
    def radii(self) -> tuple[float, ...]:
        return (0.0,)

    @property
    def alpha(self) -> float:
        """The per-backup level α used."""
        return float(self.level) if self.level is not None else backup_level(self.confidence)

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundCalibrated:
        alpha = self.alpha
        if actions is not None:
            _check_counts(cme, np.asarray(actions, dtype=float), alpha)
        return _BoundCalibrated(cme, alpha, int(self.levels), self)


def _check_counts(cme: ConditionalMeanEmbedding, actions: np.ndarray, alpha: float) -> None:
    """Refuse an action with too few transitions to certify anything (delta action kernel)."""
    kernel = cme.kernel_
    if not (kernel.combine == "product" and isinstance(kernel.action, Delta)):
        return
    need = min_transitions(alpha)
    data = cme.transitions_.actions
    for a in actions.reshape(actions.shape[0], -1):
        count = int(np.all(data == a[None, :], axis=1).sum())
        if count < need:
            raise InputError(
                f"calibrated: action {a.tolist()} has {count} transition(s) in the data; "
                f"the band at per-backup level α = {alpha:.3g} needs at least {need} for a "
                "backup to certify any value above 1/2 (record more transitions that take "
                "it, or remove it from the problem's actions)"
            )


def _thresholds(u: np.ndarray, levels: int) -> np.ndarray:
    """Positive thresholds: every distinct positive value, or ``levels`` quantiles of them.

    Quantiles put the thresholds where the values crowd, so that rounding down (by at
    most the gap to the next threshold) moves little mass far; the largest value is
    always one.  (Spacing them as the quantiles of a density ∝ sqrt(p), which minimises
    gap × mass, measured no better on the TCL.)
    """
    pos = np.unique(u[u > 0])
    if pos.size <= levels:
        return pos
    q = np.quantile(pos, np.linspace(0.0, 1.0, levels), method="inverted_cdf")
    return np.unique(q)


@dataclass(eq=False)
class _BoundCalibrated(Bound):
    cme: ConditionalMeanEmbedding
    alpha: float
    levels: int
    spec: Calibrated
    radii: tuple[float, ...] = (0.0,)

    def __post_init__(self) -> None:
        self._warm: dict = {}
        self._neff_stats: list[np.ndarray] = []

    def n_eff(self, gram, actions: np.ndarray) -> np.ndarray:
        """Kish effective sample size (n, M) of the signed, normalised weights at ``gram``."""
        store = per_gram(self, gram)
        key = ("n_eff", np.asarray(actions).tobytes())
        if key not in store:
            out = self.cme.effective_sizes(actions, gram=gram)
            store[key] = out
            self._neff_stats.append(out.ravel())
        return store[key]

    def worst_case(
        self, values, gram, actions, sense: Sense, *, support_values=None, needed=None
    ) -> WorstCase:
        V = check_values(values, gram, 1)
        v = V[:, 0]
        actions = np.asarray(actions, dtype=float)
        if sense == "inf":
            anchor = min(0.0, float(v.min()))
            u = v - anchor
        else:
            anchor = float(v.max())
            u = anchor - v
        t = _thresholds(u, self.levels)
        n, M = gram.shape[0], actions.shape[0]
        if t.size == 0:  # every value at the anchor
            return WorstCase(np.full((n, M, 1), anchor))
        cols = np.empty((u.shape[0], t.size + 1))
        cols[:, :-1] = u[:, None] < t[None, :]
        cols[:, -1] = 1.0
        E = self.cme.expect(cols, gram=gram, actions=actions)  # (n, M, L + 1)
        # Weights that sum to less than one (normalize=False: ridge shrinkage) leave mass
        # unaccounted for; it is put at the lower bound (the conservative side), so the
        # robust value stays below the nominal one.  A sum above one is normalised.
        total = E[..., -1:]
        with np.errstate(divide="ignore", invalid="ignore"):
            F = np.where(
                total >= 1.0,
                E[..., :-1] / np.where(total >= 1.0, total, 1.0),
                E[..., :-1] + (1.0 - total),
            )
        F = monotone_cdf(F)
        U = cp_table(self.alpha).lookup(self.n_eff(gram, actions), F)
        lower = band_lower(t, U)
        out = anchor + lower if sense == "inf" else anchor - lower
        return WorstCase(out[..., None])

    def diagnostics(self) -> dict[str, Any] | None:
        d: dict[str, Any] = {
            "construction": CONSTRUCTION,
            "confidence": float(self.spec.confidence),
            "backup_level": self.alpha,
            "level_rule": (
                "min(0.5, 4(1-confidence))"
                if self.spec.level is None
                else (self.spec.calibration or "given")
            ),
            "levels": self.levels,
            "guarantee": "measured coverage (benchmarks/coverage.py), not a theorem; "
            "see docs/certificates.md",
        }
        if self._neff_stats:
            ne = np.concatenate(self._neff_stats)
            d["n_eff"] = {
                "min": float(ne.min()),
                "median": float(np.median(ne)),
                "max": float(ne.max()),
            }
        return d
