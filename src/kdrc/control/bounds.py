"""The certified other side of a robust DP's values (a record of :class:`DPResult`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ValueBounds"]


@dataclass(frozen=True, eq=False)
class ValueBounds:
    """The other side of a robust DP's values, from sets that certify both sides.

    The DP keeps the conservative side of every worst case (``DPResult.values``);
    a set with ``keeps_other_side`` (mmd-support with ``report_bounds``) also
    certifies the other side, and these bound the exact robust value (every inner
    problem solved exactly) from that side.

    Attributes
    ----------
    side : {"upper", "lower"}
        ``"upper"`` for safety and reach-avoid (the values are lower bounds),
        ``"lower"`` for cost problems.
    step : (R, N + 1, G) array
        The other side of each stage's Bellman backup of the stored next-stage
        values at the output points; ``step - values`` is that step's certified gap.
    value : (R, N + 1, G) array
        The other side of the exact robust value at the output points:
        ``values`` and ``value`` bracket it.  It carries the largest gap on the
        support from stage to stage (the backup is monotone and nonexpansive).
    sup_gap : (R, N + 1) array
        That largest gap on the support each stage's values are integrated over.
    """

    side: str
    step: np.ndarray
    value: np.ndarray
    sup_gap: np.ndarray

    def __eq__(self, other: object) -> bool:
        return (
            isinstance(other, ValueBounds)
            and self.side == other.side
            and all(
                np.array_equal(getattr(self, f), getattr(other, f))
                for f in ("step", "value", "sup_gap")
            )
        )

    __hash__ = None  # type: ignore[assignment]
