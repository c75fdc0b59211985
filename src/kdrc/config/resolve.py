"""From a solved result back to a problem file: every default made explicit."""

from __future__ import annotations

import dataclasses
from dataclasses import replace
from typing import Any

import numpy as np

from kdrc.ambiguity import AMBIGUITY_SETS
from kdrc.config.models import (
    APPROXIMATIONS,
    AmbiguityConfig,
    ApproximationConfig,
    BoxConfig,
    DataConfig,
    EmbeddingConfig,
    GridConfig,
    KernelConfig,
    KernelTable,
    NormConfig,
    OutputConfig,
    ProblemConfig,
)
from kdrc.config.problem_file import Config
from kdrc.core.errors import ResultError
from kdrc.core.problems import Box, QuadraticCost
from kdrc.embedding.additive import AdditiveNoiseModel
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.embedding.rkhs import RKHSNorm
from kdrc.kernels.base import kernel_to_dict

__all__ = ["config_from_result", "resolve_config", "resolved_ambiguity"]


def _plain(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return tuple(_plain(x) for x in v)
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.floating):
        return float(v)
    return v


def _kernel_table(kernel) -> KernelTable:
    d = kernel_to_dict(kernel)
    t = d.pop("type")
    return KernelTable(type=t, params=tuple((k, _plain(v)) for k, v in d.items()))


def _norm_config(norm: RKHSNorm) -> NormConfig | None:
    if norm.points is not None:
        raise ResultError("an RKHS norm with custom points cannot be written to a problem file")
    if norm.kernel is None and norm.regularization is None:
        return None
    return NormConfig(
        kernel=None if norm.kernel is None else _kernel_table(norm.kernel),
        regularization=None if norm.regularization is None else float(norm.regularization),
    )


def _ambiguity_config(amb) -> AmbiguityConfig:
    name = getattr(amb, "name", None)
    if name not in AMBIGUITY_SETS or not isinstance(amb, AMBIGUITY_SETS[name]):
        raise ResultError(
            f"ambiguity set {type(amb).__name__} is not one of {list(AMBIGUITY_SETS)}"
        )
    params = []
    for f in dataclasses.fields(amb):
        if not f.init:
            continue
        v = getattr(amb, f.name)
        if isinstance(v, RKHSNorm):
            v = _norm_config(v)
        if v is None:
            continue
        v = _plain(v)
        if not isinstance(v, bool | int | float | str | tuple | NormConfig):
            raise ResultError(
                f"ambiguity parameter {f.name!r} ({type(v).__name__}) cannot be written"
            )
        params.append((f.name, v))
    return AmbiguityConfig(type=name, params=tuple(params))


def _approximation_config(spec: Any) -> ApproximationConfig | None:
    if spec is None:
        return None
    t = getattr(spec, "type", None)
    if t not in APPROXIMATIONS or not isinstance(spec, APPROXIMATIONS[t]):
        raise ResultError(f"approximation {spec!r} cannot be written to a problem file")
    params = tuple(
        (f.name, _plain(getattr(spec, f.name)))
        for f in dataclasses.fields(spec)
        if f.init and f.name != "type"
    )
    return ApproximationConfig(type=t, params=params)


def resolved_ambiguity(ambiguity, cme: ConditionalMeanEmbedding):
    """The ambiguity set with the embedding's output kernel made explicit where it
    differs from the state kernel inside ``k_Y`` (after a bandwidth selection)."""
    fields = {f.name for f in dataclasses.fields(ambiguity) if f.init}
    if "norm" not in fields:
        return ambiguity
    out_k = cme.output_kernel_
    if out_k == cme.kernel_.state:
        return ambiguity
    norm = ambiguity.norm or RKHSNorm()
    if norm.kernel is not None:
        return ambiguity
    return replace(ambiguity, norm=RKHSNorm(out_k, norm.points, norm.regularization))


def _box(s, name: str) -> BoxConfig:
    if not isinstance(s, Box):
        raise ResultError(f"the {name} is not a Box and cannot be written to a problem file")
    return BoxConfig(lower=_plain(tuple(s.lower)), upper=_plain(tuple(s.upper)))


def _problem_config(problem) -> ProblemConfig:
    """The ``[problem]`` table of a problem: its kind, horizon, actions, state sets (by the
    names the problem gives them) and, for a cost problem, its quadratic costs."""
    kind = getattr(problem, "kind", None)
    if kind not in ("safety", "reach-avoid", "cost"):
        raise ResultError(f"unknown problem type {type(problem).__name__}")
    table: dict = {"type": kind, "horizon": int(problem.horizon)}
    table["actions"] = _plain(tuple(problem.actions))
    for name, s in problem.state_sets.items():
        table[name] = _box(s, name.replace("_", " "))
    if kind == "cost":
        sc, tc = problem.stage_cost, problem.terminal_cost
        if not isinstance(sc, QuadraticCost) or not (tc is None or isinstance(tc, QuadraticCost)):
            raise ResultError(
                "a cost problem with custom Python costs cannot be written to a problem file "
                "(only QuadraticCost stage and terminal costs)"
            )
        table.update(
            x_ref=_plain(tuple(sc.x_ref)),
            Q=_plain(sc.Q),
            R=_plain(sc.R),
            terminal_Q=None if tc is None else _plain(tc.Q),
            terminal_x_ref=None if tc is None or tc.x_ref == sc.x_ref else _plain(tuple(tc.x_ref)),
        )
    return ProblemConfig(**table)


def _grid_config(points: np.ndarray) -> OutputConfig:
    """The grid that generates ``points``, or an empty output config if there is none."""
    P = np.asarray(points, dtype=float)
    if P.size == 0:
        return OutputConfig()
    axes = [np.unique(P[:, d]) for d in range(P.shape[1])]
    cand = GridConfig(
        lower=tuple(float(a[0]) for a in axes),
        upper=tuple(float(a[-1]) for a in axes),
        points=tuple(int(a.size) for a in axes),
    )
    g = cand.array()
    if g.shape == P.shape and np.allclose(g, P, rtol=0, atol=1e-12 * (1 + np.abs(P).max())):
        return OutputConfig(grid=cand)
    return OutputConfig()


def _embedding_config(cme: ConditionalMeanEmbedding) -> EmbeddingConfig:
    return EmbeddingConfig(
        regularization=float(cme.regularization_),
        convention=cme.convention,
        bandwidth="fixed",
        normalize=bool(cme.normalize),
        seed=int(cme.seed),
        selection_subsample=int(cme.selection_subsample),
        approximation=_approximation_config(cme.approximation),
        factorization=str(cme.factorization),
    )


#: Parameters of an :class:`AdditiveNoiseModel` that a problem file sets (``[embedding]``
#: ``seed`` and ``max_spread_ratio``); the others must keep their defaults to be written.
_ADDITIVE_KEYS = ("seed", "max_spread_ratio")


def _is_additive(result) -> bool:
    return isinstance(getattr(result, "model", None), AdditiveNoiseModel)


def _additive_embedding(result) -> EmbeddingConfig:
    """``[embedding]`` of an additive result: the model's seed and spread check, the grid's
    cells (its other parameters must be the defaults: a problem file cannot set them)."""
    model = result.model
    defaults = AdditiveNoiseModel().get_params()
    for k, v in model.get_params().items():
        if k not in _ADDITIVE_KEYS and not np.array_equal(np.asarray(v), np.asarray(defaults[k])):
            raise ResultError(
                f"an additive-noise model with {k} = {v!r} cannot be written to a problem file "
                f"(it sets only {', '.join(_ADDITIVE_KEYS)}; {k} must be {defaults[k]!r})"
            )
    return EmbeddingConfig(
        noise="additive",
        seed=int(model.seed),
        cells=tuple(int(c) for c in result.metadata["grid"]["cells"]),
        max_spread_ratio=float(model.max_spread_ratio),
    )


def resolve_config(config: Config, result) -> Config:
    """The config of a solved result with every default filled in.

    The kernel becomes the one the embedding used (with the γ a bandwidth
    selection chose), the regularization the λ it used (in the same
    convention), the bandwidth ``"fixed"``; where the selection changed the
    state kernel, the output kernel is written as ``[kernel] output`` (and, as
    before, into an mmd-ball's ``norm.kernel``).  Solving the resolved config
    again gives the same result.

    An :class:`~kdrc.control.additive.AdditiveResult` (``noise = "additive"``) gets no
    ``[kernel]``, the model's ``seed`` and ``max_spread_ratio`` and the grid's ``cells``.
    """
    if _is_additive(result):
        return replace(
            config,
            kernel=None,
            embedding=_additive_embedding(result),
            ambiguity=_ambiguity_config(result.ambiguity),
            output=(
                _grid_config(result.points)
                if result.points.size and config.output.points is None
                else config.output
            ),
        )
    cme = result.cme
    amb = resolved_ambiguity(result.ambiguity, cme)
    kernel = cme.kernel_
    return replace(
        config,
        kernel=KernelConfig(
            state=_kernel_table(kernel.state),
            action=_kernel_table(kernel.action),
            combine=kernel.combine,
            # the output kernel, where a bandwidth selection left it apart from the state
            # kernel inside k_Y (it defines the MMD: mmd-support, "auto" radii)
            output=None
            if cme.output_kernel_ == kernel.state
            else _kernel_table(cme.output_kernel_),
        ),
        embedding=_embedding_config(cme),
        ambiguity=_ambiguity_config(amb),
        output=(
            _grid_config(result.points)
            if result.points.size and config.output.points is None
            else config.output
        ),
    )


def config_from_result(result, data: DataConfig | None = None) -> Config:
    """A resolved config describing a result made through the API (a
    :class:`~kdrc.control.dp.DPResult` or an :class:`~kdrc.control.additive.AdditiveResult`).

    Raises
    ------
    ResultError
        The problem or ambiguity set cannot be written as a problem file
        (custom costs or sets).
    """
    tr = result.transitions
    if data is None:
        data = DataConfig(
            path=None,
            state=tr.state_names,
            action=tr.action_names,
            next_state=tuple(f"{s}_next" for s in tr.state_names),
        )
    base = Config(data=data, problem=_problem_config(result.problem))
    return resolve_config(base, result)
