"""No ambiguity: the embedding's own estimate of the expectation (``nominal``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from kdrc.ambiguity.base import Bound, Sense, WorstCase, check_values, register
from kdrc.embedding.cme import ConditionalMeanEmbedding

__all__ = ["Nominal"]


@register
@dataclass(frozen=True)
class Nominal:
    """No ambiguity (ε = 0): the CME's estimate of the expectation."""

    name: str = field(default="nominal", init=False)

    @property
    def radii(self) -> tuple[float, ...]:
        return (0.0,)

    def bind(self, cme: ConditionalMeanEmbedding, actions=None) -> _BoundNominal:
        return _BoundNominal(cme)


@dataclass(eq=False)
class _BoundNominal(Bound):
    cme: ConditionalMeanEmbedding
    radii: tuple[float, ...] = (0.0,)

    def worst_case(
        self, values, gram, actions, sense: Sense, *, support_values=None, needed=None
    ) -> WorstCase:
        V = check_values(values, gram, 1)
        return WorstCase(self.cme.expect(V, gram=gram, actions=actions))
