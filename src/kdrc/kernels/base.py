"""Positive-definite kernels on states and actions, and their Gram matrices.

Every kernel is a frozen dataclass with a ``matrix(X, Y)`` method that returns
the (n, m) Gram matrix between the rows of ``X`` (n, d) and ``Y`` (m, d), in
float64.  Large Gram products are evaluated in row blocks by
:func:`gram_matvec` so that memory stays bounded.

State-action kernels combine a state kernel and an action kernel as a product
(the library's default; it couples state and action strongly) or a sum (the
paper's choice).
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, runtime_checkable

import numpy as np

from kdrc.core.errors import InputError, ShapeError
from kdrc.core.validation import as_matrix

#: Default upper bound on the bytes of one Gram block.
DEFAULT_BLOCK_BYTES = 64 * 2**20


@runtime_checkable
class Kernel(Protocol):
    """A positive-definite kernel on R^d."""

    def matrix(self, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
        """Gram matrix between the rows of ``X`` and ``Y``."""
        ...

    @property
    def dim(self) -> int | None:
        """The input dimension fixed by per-dimension parameters, or None."""
        ...


#: Length scales of the stationary kernels (Laplacian, Matérn): 1 / length_scale² is
#: finite and nonzero in float64 throughout this range.
LENGTH_SCALE_RANGE = (1e-150, 1e150)


def _params(value: float | Sequence[float], name: str) -> float | tuple[float, ...]:
    if np.ndim(value) == 0:
        v = float(value)
        if not np.isfinite(v) or v <= 0:
            raise InputError(f"kernel parameter {name} must be > 0, got {value!r}")
        return v
    vals = tuple(float(v) for v in np.asarray(value, dtype=float).ravel())
    if not vals or any((not np.isfinite(v)) or v <= 0 for v in vals):
        raise InputError(f"kernel parameter {name} must be > 0 in every dimension, got {value!r}")
    return vals


def _length_scales(value: float | Sequence[float]) -> float | tuple[float, ...]:
    """Validated length scales: > 0 and within :data:`LENGTH_SCALE_RANGE`."""
    ls = _params(value, "length_scale")
    lo, hi = LENGTH_SCALE_RANGE
    if any(not lo <= v <= hi for v in np.atleast_1d(ls)):
        raise InputError(
            f"kernel parameter length_scale must lie in [{lo:.0e}, {hi:.0e}], got {value!r}: "
            "beyond it 1 / length_scale² over- or underflows float64 (rescale the data instead)"
        )
    return ls


def _param_dim(value: float | tuple[float, ...]) -> int | None:
    return len(value) if isinstance(value, tuple) else None


def _check_inputs(kernel: Kernel, X, Y) -> tuple[np.ndarray, np.ndarray]:
    X = as_matrix(X, "X", kernel.dim)
    Y = as_matrix(Y, "Y", X.shape[1])
    return X, Y


def sq_dist(X: np.ndarray, Y: np.ndarray, scale: float | tuple[float, ...] = 1.0) -> np.ndarray:
    """Weighted squared distances ``sum_d scale_d (x_d - y_d)^2`` between rows.

    Computed dimension by dimension (exact, no cancellation) for d <= 8, and by
    the norm expansion with clipping at zero for larger d.
    """
    s = np.broadcast_to(np.asarray(scale, dtype=float), (X.shape[1],))
    # a weighted distance too large for float64 is inf, and its kernel value the right
    # limit, 0: no overflow warning for it (scales are finite and > 0, so no 0 · inf)
    with np.errstate(over="ignore"):
        if X.shape[1] <= 8:
            out = np.zeros((X.shape[0], Y.shape[0]))
            for d in range(X.shape[1]):
                diff = X[:, d, None] - Y[None, :, d]
                diff *= diff
                if s[d] != 1.0:
                    diff *= s[d]
                out += diff
            return out
        r = np.sqrt(s)
        Xs, Ys = X * r, Y * r
        out = (Xs**2).sum(1)[:, None] + (Ys**2).sum(1)[None, :] - 2.0 * Xs @ Ys.T
    return np.maximum(out, 0.0, out=out)


@dataclass(frozen=True)
class Gaussian:
    """Gaussian kernel ``exp(-sum_d gamma_d (x_d - x'_d)^2)``.

    Parameters
    ----------
    gamma : float or sequence of float
        Inverse squared length scale (one value, or one per dimension).
        ``gamma = 1 / (2 ell^2)`` for a length scale ``ell``.
    """

    gamma: float | tuple[float, ...] = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "gamma", _params(self.gamma, "gamma"))

    @classmethod
    def from_length_scale(cls, length_scale: float | Sequence[float]) -> Gaussian:
        """Gaussian kernel with ``gamma = 1 / (2 length_scale^2)``."""
        ls = np.asarray(_length_scales(length_scale), dtype=float)
        g = 1.0 / (2.0 * ls**2)
        return cls(float(g) if g.ndim == 0 else tuple(g.tolist()))

    @property
    def dim(self) -> int | None:
        return _param_dim(self.gamma)

    def matrix(self, X, Y) -> np.ndarray:
        X, Y = _check_inputs(self, X, Y)
        return np.exp(-sq_dist(X, Y, self.gamma))

    def diag(self, X) -> np.ndarray:
        return np.ones(np.asarray(X).shape[0])


@dataclass(frozen=True)
class _Stationary:
    length_scale: float | tuple[float, ...] = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "length_scale", _length_scales(self.length_scale))

    @property
    def dim(self) -> int | None:
        return _param_dim(self.length_scale)

    def _r(self, X, Y) -> np.ndarray:
        X, Y = _check_inputs(self, X, Y)
        inv = 1.0 / np.asarray(self.length_scale, dtype=float) ** 2
        return np.sqrt(sq_dist(X, Y, tuple(np.broadcast_to(inv, (X.shape[1],)))))

    def diag(self, X) -> np.ndarray:
        return np.ones(np.asarray(X).shape[0])


@dataclass(frozen=True)
class Laplacian(_Stationary):
    """Laplacian (exponential) kernel ``exp(-r)``, ``r = ||(x - x') / length_scale||``."""

    def matrix(self, X, Y) -> np.ndarray:
        return np.exp(-self._r(X, Y))


@dataclass(frozen=True)
class Matern32(_Stationary):
    """Matérn 3/2 kernel ``(1 + sqrt(3) r) exp(-sqrt(3) r)``."""

    def matrix(self, X, Y) -> np.ndarray:
        r = np.sqrt(3.0) * self._r(X, Y)
        return (1.0 + r) * np.exp(-r)


@dataclass(frozen=True)
class Matern52(_Stationary):
    """Matérn 5/2 kernel ``(1 + sqrt(5) r + 5 r^2 / 3) exp(-sqrt(5) r)``."""

    def matrix(self, X, Y) -> np.ndarray:
        r = np.sqrt(5.0) * self._r(X, Y)
        return (1.0 + r + r * r / 3.0) * np.exp(-r)


@dataclass(frozen=True)
class CubicSpline:
    """The paper's action kernel ``k1`` (a cubic spline kernel on [0, inf)).

    ``k1(a, a') = 1 + a a' + a a' min(a, a') - (a + a') / 2 min(a, a')^2 + min(a, a')^3 / 3``;
    for vector actions the product over dimensions.  It takes the values 1, 1
    and 7/3 on {0, 1}^2.
    """

    @property
    def dim(self) -> int | None:
        return None

    def matrix(self, X, Y) -> np.ndarray:
        X, Y = _check_inputs(self, X, Y)
        out = np.ones((X.shape[0], Y.shape[0]))
        for d in range(X.shape[1]):
            a, b = X[:, d, None], Y[None, :, d]
            mn = np.minimum(a, b)
            out *= 1.0 + a * b + a * b * mn - 0.5 * (a + b) * mn**2 + mn**3 / 3.0
        return out

    def diag(self, X) -> np.ndarray:
        X = as_matrix(X, "X")
        return np.prod(1.0 + X**2 + X**3 / 3.0, axis=1)


@dataclass(frozen=True)
class Delta:
    """Kronecker delta kernel ``1{a == a'}`` for finite action sets."""

    @property
    def dim(self) -> int | None:
        return None

    def matrix(self, X, Y) -> np.ndarray:
        X, Y = _check_inputs(self, X, Y)
        out = np.ones((X.shape[0], Y.shape[0]), dtype=bool)
        for d in range(X.shape[1]):
            out &= X[:, d, None] == Y[None, :, d]
        return out.astype(np.float64)

    def diag(self, X) -> np.ndarray:
        return np.ones(np.asarray(X).shape[0])


#: The smooth action kernels :class:`AutoAction` may choose.
SMOOTH_ACTION_KERNELS = ("gaussian", "matern52", "matern32", "laplacian")


@dataclass(frozen=True)
class AutoAction:
    """The automatic action kernel: a placeholder that the embedding's ``fit`` resolves.

    :class:`~kdrc.embedding.cme.ConditionalMeanEmbedding` replaces it by a real kernel
    (see :func:`kdrc.embedding.actions.choose_action_kernel`): a :class:`Delta` when the
    data's actions take at most ``max_levels`` distinct values, each repeated (on
    average at least twice) and containing the actions the embedding will be queried at
    (when they are given to ``fit``); otherwise the ``smooth`` kernel, with its length
    scale (one per action dimension, a factor times the std of the data's actions)
    chosen by the same leave-one-out as the state kernel's bandwidth.  It has no Gram
    matrix of its own.

    Parameters
    ----------
    smooth : {"gaussian", "matern52", "matern32", "laplacian"}
        The kernel used for actions that are not a few repeated values.
    max_levels : int
        Most distinct action values still treated as a finite action set (>= 1).
    """

    smooth: Literal["gaussian", "matern52", "matern32", "laplacian"] = "gaussian"
    max_levels: int = 20

    def __post_init__(self) -> None:
        if self.smooth not in SMOOTH_ACTION_KERNELS:
            raise InputError(
                f"AutoAction.smooth must be one of {list(SMOOTH_ACTION_KERNELS)}, got "
                f"{self.smooth!r}"
            )
        v = self.max_levels
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise InputError(f"AutoAction.max_levels must be an integer >= 1, got {v!r}")

    @property
    def dim(self) -> int | None:
        return None

    def matrix(self, X, Y) -> np.ndarray:
        raise InputError(
            "the automatic action kernel has no Gram matrix: ConditionalMeanEmbedding.fit "
            "chooses a real kernel for it (read it from kernel_.action), or give one"
        )


KERNELS: dict[str, type] = {
    "gaussian": Gaussian,
    "laplacian": Laplacian,
    "matern32": Matern32,
    "matern52": Matern52,
    "cubic-spline": CubicSpline,
    "delta": Delta,
    "auto": AutoAction,
}


def kernel_from_dict(spec: dict, where: str = "kernel") -> Kernel:
    """Build a kernel from ``{"type": name, **parameters}``."""
    spec = dict(spec)
    name = spec.pop("type", None)
    if name not in KERNELS:
        raise InputError(f"{where}.type must be one of {sorted(KERNELS)}, got {name!r}")
    cls = KERNELS[name]
    if name == "gaussian" and "length_scale" in spec:
        if "gamma" in spec:
            raise InputError(f"{where}: give gamma or length_scale, not both")
        return Gaussian.from_length_scale(spec.pop("length_scale"))
    try:
        return cls(**spec)
    except TypeError as exc:
        allowed = list(cls.__dataclass_fields__)
        raise InputError(
            f"{where}: unknown parameter(s) {sorted(spec)} for {name!r}; allowed: {allowed}"
        ) from exc


def kernel_to_dict(kernel: Kernel) -> dict:
    """Inverse of :func:`kernel_from_dict`."""
    for name, cls in KERNELS.items():
        if type(kernel) is cls:
            out: dict = {"type": name}
            for f in getattr(cls, "__dataclass_fields__", {}):
                v = getattr(kernel, f)
                out[f] = list(v) if isinstance(v, tuple) else v
            return out
    raise InputError(f"cannot serialise kernel of type {type(kernel).__name__}")


Combine = Literal["product", "sum"]


@dataclass(frozen=True)
class StateActionKernel:
    """Kernel on state-action pairs built from a state and an action kernel.

    ``combine="product"``: ``k((x,a),(x',a')) = k_X(x,x') k_A(a,a')`` (default).
    ``combine="sum"``: ``k_X(x,x') + k_A(a,a')`` (the paper's choice).
    """

    state: Kernel = Gaussian(100.0)
    action: Kernel = Delta()
    combine: Combine = "product"

    def __post_init__(self) -> None:
        if self.combine not in ("product", "sum"):
            raise InputError(f"combine must be 'product' or 'sum', got {self.combine!r}")

    def combine_blocks(self, kx: np.ndarray, ka: np.ndarray) -> np.ndarray:
        """Combine a state Gram block and a (broadcastable) action Gram block."""
        return kx * ka if self.combine == "product" else kx + ka

    def matrix(self, X, A, X2, A2) -> np.ndarray:
        """Gram matrix between pairs (X, A) and (X2, A2)."""
        X = as_matrix(X, "states", self.state.dim)
        X2 = as_matrix(X2, "states", X.shape[1])
        A = as_matrix(A, "actions")
        A2 = as_matrix(A2, "actions", A.shape[1])
        if X.shape[0] != A.shape[0] or X2.shape[0] != A2.shape[0]:
            raise ShapeError("states and actions must have the same number of rows")
        return self.combine_blocks(self.state.matrix(X, X2), self.action.matrix(A, A2))


def row_blocks(n_rows: int, n_cols: int, max_bytes: int = DEFAULT_BLOCK_BYTES) -> Iterator[slice]:
    """Slices of rows such that a (rows, n_cols) float64 block fits ``max_bytes``."""
    step = max(1, int(max_bytes // (8 * max(n_cols, 1))))
    for start in range(0, n_rows, step):
        yield slice(start, min(start + step, n_rows))


def gram_matvec(
    kernel: Kernel, X, Y, V: np.ndarray, max_bytes: int = DEFAULT_BLOCK_BYTES
) -> np.ndarray:
    """``K(X, Y) @ V`` evaluated in row blocks of bounded memory.

    Parameters
    ----------
    kernel : Kernel
    X : (n, d) array
    Y : (m, d) array
    V : (m,) or (m, k) array
    max_bytes : int
        Upper bound on the bytes of one Gram block.

    Returns
    -------
    (n,) or (n, k) array
    """
    X = as_matrix(X, "X", kernel.dim)
    Y = as_matrix(Y, "Y", X.shape[1])
    V = np.asarray(V, dtype=float)
    if V.shape[0] != Y.shape[0]:
        raise ShapeError(f"V has {V.shape[0]} rows, Y has {Y.shape[0]}")
    out = np.empty((X.shape[0], *V.shape[1:]))
    for sl in row_blocks(X.shape[0], Y.shape[0], max_bytes):
        out[sl] = kernel.matrix(X[sl], Y) @ V
    return out
