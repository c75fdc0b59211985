"""The moment-based ambiguity set of Yang (2018) on a finite support (``moment``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from kdrc.ambiguity.base import Bound, Sense, WorstCase, check_values, per_gram, register
from kdrc.core.errors import InputError
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.solvers.moment import MomentWarmStart, moment_worst_case

__all__ = ["LP_FLOPS", "Moment"]

#: Flop equivalents of one moment LP per support point, for the resource estimate.
LP_FLOPS = 5.0


@register
@dataclass(frozen=True, eq=False)
class Moment:
    """The moment-based ambiguity set of Yang (2018) on a finite support.

    ``D_{b,c} = {μ on Z : |E_μ[z] − m̂| ≤ b, E_μ[(z − m̂)(z − m̂)ᵀ] ⪯ c Σ̂}``, with Z the
    data's next states, and the nominal next-state mean ``m̂(x, a)`` and covariance
    ``Σ̂(x, a)`` either estimated from data with the CME weights (``source="data"``)
    or taken from a known additive-noise system (``source="system"``: ``m̂ = f(x, a) +
    mean of Monte Carlo noise draws``, ``Σ̂`` their covariance — the paper's
    comparison).  Scalar states: an exact LP (HiGHS); vector states: the covariance
    LMI imposed along directions, an outer (conservative for safety) relaxation
    (:mod:`kdrc.solvers.moment`).

    Parameters
    ----------
    b : float
        Mean tolerance, >= 0.
    c : float
        Covariance inflation, >= 1.
    source : {"data", "system"}
    system : additive-noise system or the name of a built-in one (``kdrc.SYSTEMS``),
        required for ``source="system"``
    samples : int
        Monte Carlo noise draws for ``source="system"``.
    seed : int
    """

    b: float = 0.1
    c: float = 1.5
    source: Literal["data", "system"] = "data"
    system: object = None
    samples: int = 10000
    seed: int = 0
    name: str = field(default="moment", init=False)

    def __post_init__(self) -> None:
        b, c = float(self.b), float(self.c)
        if not np.isfinite(b) or b < 0:
            raise InputError(f"moment: b must be >= 0, got {self.b!r}")
        if not np.isfinite(c) or c < 1:
            raise InputError(f"moment: c must be >= 1, got {self.c!r}")
        if self.source not in ("data", "system"):
            raise InputError(f"moment: source must be 'data' or 'system', got {self.source!r}")
        if self.source == "system":
            if isinstance(self.system, str):
                from kdrc.reference.systems import SYSTEMS

                if self.system not in SYSTEMS:
                    raise InputError(
                        f"moment: unknown system {self.system!r}; built-in: {sorted(SYSTEMS)}"
                    )
            ok = self.system is not None and (
                isinstance(self.system, str) or hasattr(self.system, "mean_next")
            )
            ok = ok and (isinstance(self.system, str) or hasattr(self.system, "sample_noise"))
            if not ok:
                raise InputError(
                    "moment: source='system' needs a system with a known additive noise law "
                    "(mean_next and sample_noise), e.g. kdrc.TCL(); got "
                    f"{type(self.system).__name__}"
                )

    @property
    def radii(self) -> tuple[float, ...]:
        return (0.0,)

    def stage_flops(self, *, m: int, queries: int, actions: int, radii: int) -> float:
        """Flops of one stage's LPs (:func:`kdrc.ambiguity.base.stage_flops`): one per
        query and action over the m next states, :data:`LP_FLOPS` a point — the
        paper-size DP's 33 µs an LP over 7000 points (benchmarks/bench_moment.py,
        scalar states, warm-started) at 10⁹ flop/s."""
        return float(queries) * actions * LP_FLOPS * m

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundMoment:
        noise, system = None, None
        if self.source == "system":
            system = self.system
            if isinstance(system, str):
                from kdrc.reference.systems import SYSTEMS

                system = SYSTEMS[system]()
            w = system.sample_noise(int(self.samples), np.random.default_rng(self.seed))
            noise = (w.mean(axis=0), np.atleast_2d(np.cov(w, rowvar=False)))
        return _BoundMoment(cme, self, noise, system)


@dataclass(eq=False)
class _BoundMoment(Bound):
    cme: ConditionalMeanEmbedding
    spec: Moment
    noise: tuple | None
    system: object = None
    radii: tuple[float, ...] = (0.0,)
    # optimal bases per (action, sense), reused by the next stage: see _per_gram
    _warm: dict = field(default_factory=dict)

    def worst_case(
        self, values, gram, actions, sense: Sense, *, support_values=None, needed=None
    ) -> WorstCase:
        V = check_values(values, gram, 1)
        Z = self.cme.transitions_.next_states
        d = Z.shape[1]
        acts = np.asarray(actions, dtype=float)
        n = gram.shape[0]
        out = np.empty((n, acts.shape[0], 1))
        if self.noise is None:
            # E[z], E[z zᵀ] under the CME weights (normalised when the embedding is)
            lin = np.hstack([Z, (Z[:, :, None] * Z[:, None, :]).reshape(len(Z), d * d)])
            mom = self.cme.expect(lin, gram=gram, actions=acts)  # (n, M, d + d²)
        for j in range(acts.shape[0]):
            if self.noise is None:
                mean = mom[:, j, :d]
                second = mom[:, j, d:].reshape(n, d, d)
                cov = second - mean[:, :, None] * mean[:, None, :]
                cov = _floor_psd(cov, Z)
            else:
                states = self._query_states(gram, n)
                mean = self.system.mean_next(states, acts[j]) + self.noise[0]
                cov = np.broadcast_to(self.noise[1], (n, d, d))
            warm = per_gram(self, gram).setdefault((j, sense), MomentWarmStart())
            out[:, j, 0] = moment_worst_case(
                V[:, 0], Z, mean, cov, self.spec.b, self.spec.c, sense=sense, warm=warm
            )
        return WorstCase(out)

    def _query_states(self, gram, n: int) -> np.ndarray:
        states = getattr(gram, "states", None)
        if states is None or len(states) != n:
            raise InputError("moment with source='system' needs the query states")
        return states


def _floor_psd(cov: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Symmetrise and floor the eigenvalues of estimated covariances at a small fraction
    of the support's spread (CME weights can give slightly indefinite estimates)."""
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    floor = 1e-6 * max(float(np.var(Z, axis=0).max()), 1e-12)
    s, U = np.linalg.eigh(cov)
    s = np.maximum(s, floor)
    return np.einsum("nij,nj,nkj->nik", U, s, U)
