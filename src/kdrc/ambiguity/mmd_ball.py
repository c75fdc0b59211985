"""The paper's MMD ball, relaxed to an RKHS ball (``mmd-ball``)."""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from kdrc.ambiguity.base import (
    Bound,
    Sense,
    WorstCase,
    _check_calibration,
    _radii,
    check_values,
    register,
    resolve_radii,
)
from kdrc.ambiguity.calibration import RadiusCalibration
from kdrc.core.errors import InputError
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.embedding.rkhs import RKHSNorm

__all__ = ["MMDBall"]


@register
@dataclass(frozen=True)
class MMDBall:
    """The paper's MMD ball, relaxed to an RKHS ball (its support function).

    ``inf/sup_P E_P[f] ≈ ⟨f, ψ̂(x, a)⟩ ∓ ε ‖f‖_H``.  The RKHS ball contains
    elements that embed no probability distribution, so for safety this is a
    conservative (lower) bound on the exact MMD-ball value.  ``ε‖f‖`` does not
    depend on (x, a): at a stage the robust term shifts every action equally.

    Parameters
    ----------
    radii : sequence of float, or "auto"
        ε ≥ 0 values, all solved in one pass; ``"auto"``: one radius, the
        bootstrap (1 − δ) quantile of the CME's error (:mod:`kdrc.ambiguity.calibration`).
    confidence, replicates, seed
        1 − δ, bootstrap resamples and seed of the ``"auto"`` radius.
    norm : RKHSNorm, optional
        How ‖f‖_H is estimated (kernel, points, λ'); defaults to the
        embedding's output kernel at the data's next states with λ' = λ_eff.
    """

    radii: tuple[float, ...] | str = (0.0, 0.01, 0.05)
    norm: RKHSNorm | None = None
    confidence: float = 0.95
    replicates: int = 100
    seed: int = 0
    name: str = field(default="mmd-ball", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "radii", _radii(self.radii))
        _check_calibration(self)

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundMMDBall:
        spec = self.norm or RKHSNorm()
        if spec.points is not None:
            raise InputError(
                "mmd-ball: custom RKHS-norm points are not supported inside the DP "
                "(values are known at the data's next states)"
            )
        radii, cal = resolve_radii(self, cme, actions)
        return _BoundMMDBall(cme, radii, RKHSNorm(spec.kernel, None, spec.regularization), cal)


@dataclass(eq=False)
class _BoundMMDBall(Bound):
    cme: ConditionalMeanEmbedding
    radii: tuple[float, ...]
    norm_spec: RKHSNorm  # unfitted: fitted at the first worst case
    calibration: RadiusCalibration | None = None

    @functools.cached_property
    def norm(self) -> RKHSNorm:
        """The RKHS-norm estimate at the data's next states, fitted when first needed (so
        binding, e.g. when a saved result is loaded, factorises nothing)."""
        cme, spec = self.cme, self.norm_spec
        return RKHSNorm(spec.kernel, None, spec.regularization).fit(
            cme.transitions_.next_states,
            cme.output_kernel_,
            cme.lambda_eff_,
            approximation=cme.approximation,
            dense=cme.factorization == "dense",
        )

    def worst_case(
        self, values, gram, actions, sense: Sense, *, support_values=None, needed=None
    ) -> WorstCase:
        V = check_values(values, gram, len(self.radii))
        nominal = self.cme.expect(V, gram=gram, actions=actions)
        shift = np.asarray(self.radii) * self.norm.norm(V)
        return WorstCase(nominal - shift if sense == "inf" else nominal + shift)
