"""The pipeline: the one place that joins a problem file, the DP and the result store.

:func:`solve_config` reads the data a :class:`~kdrc.config.Config` names, fits
the embedding, solves the problem and returns the result with the resolved
configuration in its metadata.
"""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from kdrc.ambiguity.base import stage_bytes, stage_flops
from kdrc.config import (
    Config,
    config_to_dict,
    default_grid,
    load_config,
    resolve_config,
)
from kdrc.control.additive import check_independence, solve_additive
from kdrc.control.dp import solve
from kdrc.core import resources
from kdrc.core.errors import (
    ConfigError,
    InputError,
    KdrcError,
    KdrcResourceWarning,
    NotFittedError,
    ResourceError,
)
from kdrc.core.problems import CostProblem
from kdrc.core.transitions import Transitions
from kdrc.core.validation import check_is_fitted
from kdrc.embedding.actions import is_delta_choice
from kdrc.embedding.additive import AdditiveNoiseModel, ResidualCheckError
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import AutoAction, Delta

__all__ = ["fit_additive", "solve_config"]


def solve_config(
    config: Config | str | os.PathLike,
    *,
    transitions: Transitions | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    cme: ConditionalMeanEmbedding | None = None,
    writes: bool = False,
    model: AdditiveNoiseModel | None = None,
):
    """Read the data, fit the embedding and solve the problem a config describes.

    Parameters
    ----------
    config : Config or path of a TOML problem file
    transitions : Transitions, optional
        Use these instead of reading ``config.data.path``.
    progress : callable, optional
        ``progress(phase, done, total)`` with phase ``"fit"`` or ``"solve"``
        (no ``"fit"`` calls when ``cme`` is given).
    cme : ConditionalMeanEmbedding, optional
        An embedding already fitted to these transitions with this config's
        kernel and embedding settings (e.g. shared by problem files that differ
        only in the ambiguity set); used as is instead of fitting a new one.
    model : AdditiveNoiseModel, optional
        ``noise = "additive"``: a model already fitted to these transitions
        (:func:`fit_additive`, e.g. before a progress display), used as is.
    writes : bool
        The caller will save the result (``kdrc solve`` does): the time estimate
        that warns about a long run includes writing it
        (:func:`kdrc.core.resources.write_need`).

    Returns
    -------
    DPResult or AdditiveResult
        With ``metadata["config"]`` holding the resolved config as a dict.  With
        ``[embedding] noise = "additive"``: the :class:`~kdrc.embedding.additive.AdditiveNoiseModel`
        fitted to the data and :func:`~kdrc.control.additive.solve_additive` on the
        safe box (a cost problem: on the box of the data's states), an
        :class:`~kdrc.control.additive.AdditiveResult`.

    Raises
    ------
    ResidualCheckError
        ``noise = "additive"`` on data that contradict it; the message starts with the
        problem file's name and names the check (``'spread'``, ``'independence'``).
    ResourceError
        The solve would need more memory than is available
        (:mod:`kdrc.core.resources`): checked from the config alone before the data
        are read (the output grid, the horizon), then with the data before the fit.
        A long solve gets a :class:`~kdrc.core.errors.KdrcResourceWarning` before the fit.
    """
    if not isinstance(config, Config):
        config = load_config(config)
    config.check_resources()  # the grid and horizon, before the data are read
    tr = transitions if transitions is not None else config.load_data()
    config.check_data(tr)
    problem = config.build_problem()
    ambiguity = config.build_ambiguity()
    points = config.grid()
    if points.size == 0:
        config = replace(config, output=default_grid(tr.states.min(axis=0), tr.states.max(axis=0)))
        points = config.grid()
    if config.embedding.additive:
        if cme is not None:
            raise InputError(
                "solve_config: noise = 'additive' (embedding.noise) fits its own model; "
                "an embedding cannot be given (pass model=)"
            )
        return _solve_additive(config, tr, problem, ambiguity, points, progress, model)
    if model is not None:
        raise InputError("solve_config: model= is the additive-noise model's (noise = 'additive')")
    checked = cme is None
    if cme is not None:
        _check_given(cme, tr, "embedding")
    else:
        cme = config.build_embedding(tr)
        _check_resources(
            config, tr, cme, points.shape[0], ambiguity, problem.action_array, writes=writes
        )
        if progress is not None:
            progress("fit", 0, 1)
        try:
            cme.fit(tr, actions=problem.action_array)
        except ConfigError:
            raise
        except KdrcError as exc:
            raise type(exc)(f"{config.source or 'config'}: fitting the embedding: {exc}") from None
        if progress is not None:
            progress("fit", 1, 1)
    cb = None if progress is None else (lambda done, total: progress("solve", done, total))
    # checked above with the fit (the DP only refuses); a given embedding: the DP checks
    with resources.warned() if checked else contextlib.nullcontext():
        result = solve(problem, cme, ambiguity, points=points, progress=cb)
    result.metadata["config"] = config_to_dict(resolve_config(config, result))
    return result


def _check_given(estimator, tr: Transitions, what: str, attributes=None) -> None:
    """An estimator passed to :func:`solve_config` is fitted, and to these transitions."""
    try:
        check_is_fitted(estimator, attributes)
    except NotFittedError as exc:
        raise NotFittedError(f"solve_config: the given {what}: {exc}") from None
    fitted = estimator.transitions_
    if fitted.m != tr.m or not np.array_equal(fitted.next_states, tr.next_states):
        raise InputError(f"solve_config: the given {what} was fitted to other transitions")


def _prefixed(exc: KdrcError, where: str) -> KdrcError:
    """``exc`` with its message prefixed by ``where`` (a ResidualCheckError keeps its check)."""
    if isinstance(exc, ResidualCheckError):
        return ResidualCheckError(exc.check, f"{where}: {exc}")
    return type(exc)(f"{where}: {exc}")


def fit_additive(config: Config, transitions: Transitions) -> AdditiveNoiseModel:
    """The additive-noise model of a ``noise = "additive"`` config fitted to ``transitions``
    (the problem's actions), with the residual checks its grid DP needs.

    Raises
    ------
    ResidualCheckError
        The residuals contradict additive noise (``"spread"``) or, in d >= 2, are
        correlated across coordinates (``"independence"``); the message starts with the
        problem file's name.
    InputError
        Too few transitions for an action (named), and the model's other refusals.
    """
    if not config.embedding.additive:
        raise ConfigError(f"{config.source or 'config'}: embedding.noise is not 'additive'")
    source = str(config.source or "config")
    model = config.embedding.build_additive()
    try:
        model.fit(transitions, actions=config.build_problem().action_array)
        check_independence(model)
    except ConfigError:
        raise
    except KdrcError as exc:
        raise _prefixed(exc, f"{source}: fitting the additive-noise model") from None
    return model


def _solve_additive(config: Config, tr: Transitions, problem, ambiguity, points, progress, model):
    """``noise = "additive"``: fit the additive-noise model and solve it on its grid."""
    source = str(config.source or "config")
    if model is None:
        if progress is not None:
            progress("fit", 0, 1)
        model = fit_additive(config, tr)
        if progress is not None:
            progress("fit", 1, 1)
    else:
        _check_given(model, tr, "model", "fits_")
    if progress is not None:
        progress("solve", 0, 1)
    lower = upper = None
    if isinstance(problem, CostProblem):  # no safe box: the box of the data's states
        lower, upper = tr.states.min(axis=0), tr.states.max(axis=0)
    try:
        result = solve_additive(
            problem,
            model,
            ambiguity,
            points=points,
            cells=config.embedding.cells,
            lower=lower,
            upper=upper,
        )
    except ConfigError:
        raise
    except KdrcError as exc:
        raise _prefixed(exc, f"{source}: solving the additive-noise model") from None
    if progress is not None:
        progress("solve", 1, 1)
    result.metadata["config"] = config_to_dict(resolve_config(config, result))
    return result


def _check_resources(
    config: Config,
    tr: Transitions,
    cme,
    points: int,
    ambiguity,
    actions=None,
    *,
    writes: bool = False,
) -> list[resources.Need]:
    """Refuse (or warn about) the fit and the DP before fitting (:mod:`kdrc.core.resources`);
    return the needs checked (the fit, the DP and, with ``writes``, the writing).

    The Gram blocks are the data's distinct actions when the kernel is a product with a
    delta action kernel (the default), else one block of m.  On the exact ``"auto"`` path
    the numerical rank is found by the fit: the refusal counts the low-rank work array,
    and a warning says when the dense fallback (a high rank) would not fit.
    """
    m = tr.m
    kernel = cme.kernel
    action = AutoAction() if kernel is None else kernel.action
    if isinstance(action, AutoAction):  # what the fit will choose
        delta = is_delta_choice(action, tr.actions, actions)[0]
    else:
        delta = isinstance(action, Delta)
    delta = delta and (kernel is None or kernel.combine == "product")
    blocks = [m]
    if delta:
        blocks = [int(c) for c in np.unique(tr.actions, axis=0, return_counts=True)[1]]
    approx = cme.approximation
    rank = None if approx is None else int(getattr(approx, "rank", getattr(approx, "features", 0)))
    factorization = "auto" if approx is not None else cme.factorization
    fit_rank = rank if approx is not None else (None if factorization == "dense" else 0)
    largest = max(blocks)
    what = f"the Gram factor of {len(blocks)} block(s) of up to {resources.format_count(largest)}"
    fit = resources.Need(
        "data",
        f"{resources.format_count(m)} transitions",
        resources.factor_bytes(blocks, factorization=factorization, rank=fit_rank),
        resources.factor_flops(
            blocks,
            dim=tr.state_dim,
            factorization=factorization,
            rank=fit_rank,
            subsample=cme.selection_subsample,
        ),
        what,
    )
    # the solve with the factor per stage and radius: known but for the exact auto path,
    # whose rank the fit finds (not counted: at most the expectations' 2 n m, as n >= m)
    solve_flops = {"dense": 2.0 * sum(b * b for b in blocks), "auto": 0.0}[factorization]
    if rank is not None:
        solve_flops = 4.0 * m * rank
    radii = getattr(ambiguity, "radii", (0.0,))
    R = 1 if isinstance(radii, str) else len(radii)
    M = len(config.problem.actions)
    extra = len(getattr(ambiguity, "support", None) or ())
    queries = m + points + extra
    dp = resources.dp_need(
        m,
        points,
        config.problem.horizon,
        M,
        R,
        extra=extra,
        worst_case_flops=stage_flops(ambiguity, m=m, queries=queries, actions=M, radii=R),
        worst_case_bytes=stage_bytes(
            ambiguity, m=m, queries=queries, actions=M, blocked=delta and rank is None
        ),
        width=rank,
        robust=config.ambiguity.type != "nominal",
        blocked=delta,
        solve_flops=solve_flops,
        cache_bytes=resources.cache_budget(),
        keys=(
            "output.grid" if config.output.grid is not None else "output.points",
            "problem.horizon",
            "data",
        ),
    )
    needs = [fit, dp]
    if writes:
        N = config.problem.horizon
        grid_key = "output.grid" if config.output.grid is not None else "output.points"
        needs.append(
            resources.write_need(
                points, N, R, queries, m, tr.state_dim, keys=(grid_key, "problem.horizon")
            )
        )
    resources.check(needs, stacklevel=3)
    if fit_rank == 0:  # the exact auto path: what a dense fallback would need
        dense = resources.factor_bytes(blocks, factorization="auto")
        try:
            resources.check([resources.Need("data", "", dense), dp], warn=False)
        except ResourceError:
            available, _ = resources.memory_available()
            warnings.warn(
                f"data: {resources.format_count(m)} transitions: if the state-action Gram's "
                f"numerical rank exceeds a quarter of a block ({int(largest / 4)}), the dense "
                f"fallback needs ≈ {resources.format_bytes(dense + dp.bytes)}, more than the "
                f"{resources.format_bytes(available)} available (set embedding.approximation "
                "to bound it)",
                KdrcResourceWarning,
                stacklevel=3,
            )
    return needs
