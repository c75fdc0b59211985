"""The pipeline: the one place that joins a problem file, the DP and the result store.

:func:`solve_config` reads the data a :class:`~kdrc.config.Config` names, fits
the embedding, solves the problem and returns the result with the resolved
configuration in its metadata.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from kdrc.config import (
    Config,
    config_to_dict,
    default_grid,
    load_config,
    resolve_config,
)
from kdrc.control.dp import solve
from kdrc.core.errors import ConfigError, InputError, KdrcError, NotFittedError
from kdrc.core.transitions import Transitions
from kdrc.core.validation import check_is_fitted
from kdrc.embedding.cme import ConditionalMeanEmbedding

__all__ = ["solve_config"]


def solve_config(
    config: Config | str | os.PathLike,
    *,
    transitions: Transitions | None = None,
    progress: Callable[[str, int, int], None] | None = None,
    cme: ConditionalMeanEmbedding | None = None,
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

    Returns
    -------
    DPResult
        With ``metadata["config"]`` holding the resolved config as a dict.
    """
    if not isinstance(config, Config):
        config = load_config(config)
    tr = transitions if transitions is not None else config.load_data()
    config.check_data(tr)
    problem = config.build_problem()
    ambiguity = config.build_ambiguity()
    points = config.grid()
    if points.size == 0:
        config = replace(config, output=default_grid(tr.states.min(axis=0), tr.states.max(axis=0)))
        points = config.grid()
    if cme is not None:
        try:
            check_is_fitted(cme)
        except NotFittedError as exc:
            raise NotFittedError(f"solve_config: the given embedding: {exc}") from None
        if cme.transitions_.m != tr.m or not np.array_equal(
            cme.transitions_.next_states, tr.next_states
        ):
            raise InputError("solve_config: the given embedding was fitted to other transitions")
    else:
        cme = config.build_embedding(tr)
        if progress is not None:
            progress("fit", 0, 1)
        try:
            cme.fit(tr)
        except ConfigError:
            raise
        except KdrcError as exc:
            raise type(exc)(f"{config.source or 'config'}: fitting the embedding: {exc}") from None
        if progress is not None:
            progress("fit", 1, 1)
    cb = None if progress is None else (lambda done, total: progress("solve", done, total))
    result = solve(problem, cme, ambiguity, points=points, progress=cb)
    result.metadata["config"] = config_to_dict(resolve_config(config, result))
    return result
