"""The action kernel: the automatic choice, its length-scale candidates, and the support check.

The automatic action kernel (:class:`~kdrc.kernels.base.AutoAction`, the default) is
resolved by :func:`choose_action_kernel` when an embedding is fitted:

* the data's actions take at most ``max_levels`` distinct values, the data repeat
  them (``m >= 2 ×`` the number of values) and they contain the actions the
  embedding will be queried at (when those are known): a :class:`Delta`, the exact
  finite-action estimator (each action's transitions on their own);
* otherwise a smooth stationary kernel (Gaussian by default), whose length scales
  are :data:`DEFAULT_ACTION_LENGTH_FACTORS` × the per-dimension std of the data's
  actions, one of which the embedding's leave-one-out selection picks
  (:func:`kdrc.embedding.selection.select_regularization`).

**The support check** (:func:`action_support`, run by :func:`kdrc.solve` before any
backup) refuses a problem action about which the data say nothing.  Two numbers:

* its *effective count* under the chosen action kernel, ``n_eff(a) = Σ_i k_A(a, a_i)``
  (``k_A(a, a) = 1``): for a delta kernel the number of transitions that took exactly
  ``a``; for a smooth kernel the data mass the kernel gives it.  It must reach
  ``MIN_EFFECTIVE_COUNT`` (5).
* smooth (stationary) kernels only, the *local density* of the data's actions at
  ``a``: the same kernel sum with the length scales capped at ``SUPPORT_SCALE^(1/p)``
  × the std of the data's actions (0.1 × std in one dimension, 0.32 × std in two;
  :func:`support_kernel`), divided by its median over the data's own actions (a
  seeded subsample of at most 500).  It must reach ``MIN_SUPPORT_FRACTION × 2^(1-p)``
  (0.1 in one dimension; a corner of a p-dimensional box of data has about 2^-p).

The density is what refuses an action outside the data: the leave-one-out may choose
a wide kernel for smoothness (1.28 std on the TCL, whose response is linear in the
action), whose tails give actions far outside the data, or half-way between two
distant levels, a large effective count; the capped count stays local.  In one
dimension, with data spread evenly, an action at the edge of the data has about half
the typical density and passes; one more than about 0.13 std beyond the edge, or in
a gap wider than about 0.3 std, is refused; data at the levels {0, 2} say nothing
about the action 1.  Delta counts are exact (no extrapolation): only the count's
floor applies.  Kernels that are not stationary (the paper's cubic spline), and sums
``k_X + k_A`` (the state kernel weighs every transition), are not checked.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from kdrc.core.errors import InputError
from kdrc.kernels.base import (
    AutoAction,
    Delta,
    Gaussian,
    Kernel,
    Laplacian,
    Matern32,
    Matern52,
    StateActionKernel,
)

__all__ = [
    "DEFAULT_ACTION_LENGTH_FACTORS",
    "MIN_EFFECTIVE_COUNT",
    "MIN_SUPPORT_FRACTION",
    "SUPPORT_SCALE",
    "ActionChoice",
    "ActionSupport",
    "action_candidates",
    "action_support",
    "check_action_support",
    "choose_action_kernel",
    "is_delta_choice",
    "kernel_name",
    "length_scale_of",
    "support_kernel",
]

#: Length scales tried for a smooth action kernel, × the per-dimension std of the actions.
DEFAULT_ACTION_LENGTH_FACTORS = (0.04, 0.08, 0.16, 0.32, 0.64, 1.28)
#: Smallest effective count of a problem action (any action kernel).
MIN_EFFECTIVE_COUNT = 5.0
#: Smallest local density of the data's actions at a problem action (one dimension; in p
#: dimensions this × 2^(1-p)), relative to the median at the data's actions (smooth kernels).
MIN_SUPPORT_FRACTION = 0.1
#: The local density's length scales are at most this^(1/p) × the std of the data's actions.
SUPPORT_SCALE = 0.1
#: Data actions the typical local count is the median over (a seeded subsample).
_TYPICAL_SUBSAMPLE = 500

_SMOOTH = {"gaussian": Gaussian, "matern52": Matern52, "matern32": Matern32, "laplacian": Laplacian}


@dataclass(frozen=True)
class ActionChoice:
    """What the automatic action kernel resolved to (before any length-scale selection).

    Attributes
    ----------
    kernel : Kernel
        A :class:`Delta`, or the smooth kernel at the first candidate length scale.
    candidates : tuple of Kernel
        The smooth kernel at each candidate length scale (empty for a delta).
    rule : str
        Why, in words (recorded in the fitted embedding and the result's metadata).
    """

    kernel: Kernel
    candidates: tuple
    rule: str


def _levels(actions: np.ndarray) -> np.ndarray:
    return np.unique(np.asarray(actions, dtype=float), axis=0)


def is_delta_choice(
    auto: AutoAction, data_actions: np.ndarray, query_actions: np.ndarray | None = None
) -> tuple[bool, str]:
    """Whether ``auto`` resolves to a delta kernel on these data, and why (in words)."""
    A = np.asarray(data_actions, dtype=float)
    levels = _levels(A)
    L, m = levels.shape[0], A.shape[0]
    if L > auto.max_levels:
        return False, f"the data's actions take {L} distinct values (more than {auto.max_levels})"
    if m < 2 * L:
        return False, f"the data's {L} distinct actions are not repeated ({m} transitions)"
    if query_actions is not None:
        Q = np.asarray(query_actions, dtype=float).reshape(-1, A.shape[1])
        occurs = (Q[:, None, :] == levels[None, :, :]).all(axis=2).any(axis=1)
        if not occurs.all():
            return False, (
                f"the data's actions take {L} distinct values, and the problem's action "
                f"{Q[~occurs][0].tolist()} is not one of them"
            )
    return True, f"the data's actions take {L} distinct values, repeated"


def action_candidates(smooth: str, actions: np.ndarray) -> tuple[Kernel, ...]:
    """The smooth kernel at length scales ``DEFAULT_ACTION_LENGTH_FACTORS`` × std of actions.

    A constant action dimension gets std 1.
    """
    A = np.asarray(actions, dtype=float)
    sd = np.std(A, axis=0)
    sd = np.where(sd > 0, sd, 1.0)
    out = []
    for f in DEFAULT_ACTION_LENGTH_FACTORS:
        ls = f * sd
        value = float(ls[0]) if ls.size == 1 else tuple(ls.tolist())
        if smooth == "gaussian":
            out.append(Gaussian.from_length_scale(value))
        else:
            out.append(_SMOOTH[smooth](length_scale=value))
    return tuple(out)


def choose_action_kernel(
    auto: AutoAction, data_actions: np.ndarray, query_actions: np.ndarray | None = None
) -> ActionChoice:
    """Resolve the automatic action kernel on these data (see the module's docstring).

    Parameters
    ----------
    auto : AutoAction
    data_actions : (m, p) array
    query_actions : (M, p) array, optional
        The actions the embedding will be queried at (a problem's); a delta is chosen
        only when they are among the data's values.
    """
    delta, why = is_delta_choice(auto, data_actions, query_actions)
    if delta:
        return ActionChoice(Delta(), (), f"delta: {why}")
    cands = action_candidates(auto.smooth, data_actions)
    return ActionChoice(cands[0], cands, f"{auto.smooth}: {why}")


def length_scale_of(kernel: Kernel) -> float | tuple[float, ...] | None:
    """The length scale(s) of a stationary kernel (of a Gaussian: ``1 / sqrt(2 γ)``), or None."""
    if isinstance(kernel, Gaussian):
        g = np.sqrt(1.0 / (2.0 * np.asarray(kernel.gamma, dtype=float)))
        return float(g) if g.ndim == 0 else tuple(g.tolist())
    ls = getattr(kernel, "length_scale", None)
    return ls if isinstance(ls, float | tuple) else None


def kernel_name(kernel: Kernel) -> str:
    """The registry name of a kernel (``"gaussian"``, ``"delta"``, ...)."""
    from kdrc.kernels.base import KERNELS

    for name, cls in KERNELS.items():
        if type(kernel) is cls:
            return name
    return type(kernel).__name__


@dataclass(frozen=True)
class ActionSupport:
    """The support check's numbers for a problem's actions.

    Attributes
    ----------
    checked : bool
        False for kernels the check does not apply to (then the other fields are empty).
    kernel : str
        The action kernel's name.
    effective_count : tuple of float
        ``n_eff(a) = Σ_i k_A(a, a_i)`` of each problem action under the action kernel, in
        the problem's order (a delta: the transitions that took exactly ``a``).
    min_count : float
        The smallest accepted effective count.
    density : tuple of float
        Smooth kernels: the local density of the data's actions at each problem action,
        relative to the median at the data's own actions (see the module's docstring);
        empty for a delta.
    min_density : float
        The smallest accepted relative density (smooth kernels).
    typical : float or None
        The median local count at the data's actions (smooth kernels).
    length_scale : float, tuple of float or None
        The length scale(s) of the local count (smooth kernels).
    """

    checked: bool
    kernel: str
    effective_count: tuple[float, ...] = ()
    min_count: float = 0.0
    density: tuple[float, ...] = ()
    min_density: float = 0.0
    typical: float | None = None
    length_scale: float | tuple[float, ...] | None = None

    def failing(self) -> list[int]:
        """Indices of the problem actions below either threshold."""
        out = []
        for j, c in enumerate(self.effective_count):
            low_density = bool(self.density) and self.density[j] < self.min_density
            if c < self.min_count or low_density:
                out.append(j)
        return out

    def to_dict(self) -> dict:
        """A JSON form (for a result's metadata)."""
        ls = self.length_scale
        return {
            "checked": self.checked,
            "kernel": self.kernel,
            "effective_count": [round(float(c), 6) for c in self.effective_count],
            "min_count": float(self.min_count),
            "density": [round(float(c), 6) for c in self.density],
            "min_density": float(self.min_density),
            "typical": None if self.typical is None else float(self.typical),
            "length_scale": list(ls) if isinstance(ls, tuple) else ls,
        }


def _stationary(kernel: Kernel) -> bool:
    return isinstance(kernel, Gaussian | Laplacian | Matern32 | Matern52)


def action_support(
    kernel: StateActionKernel,
    data_actions: np.ndarray,
    actions: np.ndarray,
    *,
    min_count: float = MIN_EFFECTIVE_COUNT,
    min_fraction: float = MIN_SUPPORT_FRACTION,
    seed: int = 0,
) -> ActionSupport:
    """Effective counts and local densities of ``actions`` under ``kernel``'s action kernel.

    See the module's docstring for the definitions and thresholds.
    """
    ka = kernel.action
    name = kernel_name(ka)
    if kernel.combine != "product" or not (isinstance(ka, Delta) or _stationary(ka)):
        return ActionSupport(False, name)
    A = np.asarray(data_actions, dtype=float)
    Q = np.asarray(actions, dtype=float).reshape(-1, A.shape[1])
    counts = tuple(ka.matrix(Q, A).sum(axis=1).tolist())
    if isinstance(ka, Delta):
        return ActionSupport(True, name, counts, float(min_count))
    kl = support_kernel(ka, A)
    m, p = A.shape
    n = min(m, _TYPICAL_SUBSAMPLE)
    idx = np.random.default_rng(seed).choice(m, size=n, replace=False) if n < m else np.arange(m)
    typical = float(np.median(kl.matrix(A[idx], A).sum(axis=1)))
    density = kl.matrix(Q, A).sum(axis=1) / typical
    return ActionSupport(
        True,
        name,
        counts,
        float(min_count),
        tuple(density.tolist()),
        float(min_fraction) * 2.0 ** (1 - p),
        typical,
        length_scale_of(kl),
    )


def support_kernel(kernel: Kernel, data_actions: np.ndarray) -> Kernel:
    """The stationary ``kernel`` with its length scales capped at ``SUPPORT_SCALE^(1/p)`` × std.

    The local density is counted with it (see the module's docstring).
    """
    A = np.asarray(data_actions, dtype=float)
    sd = np.std(A, axis=0)
    cap = SUPPORT_SCALE ** (1.0 / A.shape[1]) * np.where(sd > 0, sd, 1.0)
    ls = np.broadcast_to(np.asarray(length_scale_of(kernel), dtype=float), cap.shape)
    new = np.minimum(ls, cap)
    value = float(new[0]) if new.size == 1 else tuple(new.tolist())
    if isinstance(kernel, Gaussian):
        return Gaussian.from_length_scale(value)
    return replace(kernel, length_scale=value)


def check_action_support(
    kernel: StateActionKernel, data_actions: np.ndarray, actions: np.ndarray, *, seed: int = 0
) -> ActionSupport:
    """:func:`action_support`, raising :class:`InputError` for an action below a threshold.

    The message names the first such action, its effective count (and relative
    density), the thresholds and the fix, and how many other actions fall short.
    """
    sup = action_support(kernel, data_actions, actions, seed=seed)
    if not sup.checked:
        return sup
    low = sup.failing()
    if not low:
        return sup
    j = low[0]
    Q = np.asarray(actions, dtype=float).reshape(len(sup.effective_count), -1)
    A = np.asarray(data_actions, dtype=float)
    lo, hi = _fmt(tuple(A.min(axis=0).tolist())), _fmt(tuple(A.max(axis=0).tolist()))
    more = f" (and {len(low) - 1} more problem action(s))" if len(low) > 1 else ""
    count = f"effective count {sup.effective_count[j]:.3g}"
    if not sup.density:
        levels = _levels(A)
        shown = levels[:10].tolist()
        held = str(shown) if len(levels) <= 10 else f"{str(shown)[:-1]}, ...] ({len(levels)})"
        what = f"{count} < {sup.min_count:g}"
        how = (
            "the delta action kernel counts the transitions that took exactly this action; "
            f"the data's actions are {held}"
        )
        fix = (
            "record transitions that take it, remove it from the problem's actions, or, where "
            "the data's actions lie close to it, a smooth action kernel to interpolate "
            '(kernel.action = { type = "gaussian", length_scale = ... }, or the automatic '
            "kernel fitted with the problem's actions: fit(transitions, actions=...))"
        )
    else:
        dens = sup.density[j]
        if sup.effective_count[j] < sup.min_count:
            what = f"{count} < {sup.min_count:g} under the {sup.kernel} action kernel"
        else:
            what = (
                f"{count}, but the data's actions there are {dens:.3g} × as dense as at a "
                f"typical data action, < {sup.min_density:.3g}"
            )
        how = (
            f"{sup.kernel} action kernel, length scale {_fmt(length_scale_of(kernel.action))}; "
            f"density: Σ_i k(a, a_i) at length scale {_fmt(sup.length_scale)} over its median "
            f"{sup.typical:.4g} at the data's actions; the data's actions span {lo} to {hi}"
        )
        fix = (
            "choose problem actions among the data's actions (e.g. problem.actions = "
            "{ lower = [...], upper = [...], points = [...] } within their range), or record "
            "transitions near it"
        )
    raise InputError(
        f"problem action {Q[j].tolist()} is outside the data's support: {what} ({how}){more}; "
        f"no value is computed from no data: {fix}"
    )


def _fmt(ls) -> str:
    if ls is None:
        return "?"
    if isinstance(ls, tuple):
        return "[" + ", ".join(f"{v:.4g}" for v in ls) + "]"
    return f"{ls:.4g}"
