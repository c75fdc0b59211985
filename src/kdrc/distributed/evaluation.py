"""Blockwise values and policy of a solved DP as dask tasks (:func:`evaluate`); see
:mod:`kdrc.distributed`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from kdrc.control.dp import DPResult
from kdrc.core.errors import InputError
from kdrc.core.validation import as_matrix
from kdrc.distributed.cluster import _STATS, Scheduler, _scatter_one, connect

__all__ = ["DEFAULT_BLOCK_BYTES", "Evaluation", "evaluate"]

#: Default bytes of one block's query Gram matrix in :func:`evaluate`.
DEFAULT_BLOCK_BYTES = 64 * 2**20


class _SharedResult:
    """A solved DP result as shipped to workers; counts its deserialisations."""

    def __init__(self, result: DPResult):
        self.result = result

    def __getstate__(self) -> dict:
        return {"result": self.result}

    def __setstate__(self, state: dict) -> None:
        self.result = state["result"]
        _STATS["unpickled"] += 1


@dataclass(frozen=True, eq=False)
class Evaluation:
    """Values and policy of a DP result at query states (from :func:`evaluate`).

    Attributes
    ----------
    states : (n, d) array
    stage : int
    values : (n, R) array
        One column per radius of the result.
    policy_index : (n, R) int array
        Index into ``actions`` (zeros at the terminal stage).
    actions : (M, p) array
    radii : tuple of float
    blocks : int
        Number of blocks (tasks) evaluated.
    """

    states: np.ndarray
    stage: int
    values: np.ndarray
    policy_index: np.ndarray
    actions: np.ndarray
    radii: tuple[float, ...]
    blocks: int

    def policy(self, radius_index: int = 0) -> np.ndarray:
        """The policy's actions (n, p) for one radius."""
        return self.actions[self.policy_index[:, radius_index]]


def _evaluate_block(
    shared: _SharedResult | DPResult, X: np.ndarray, stage: int, threads: int
) -> tuple[np.ndarray, np.ndarray]:
    """Values (n, R) and policy indices (n, R) of one block at ``stage``."""
    res = shared.result if isinstance(shared, _SharedResult) else shared
    _STATS["blocks"] += 1
    _STATS["factor_ids"].add(id(getattr(res.cme, "_factor", None)))
    with threadpool_limits(limits=threads):
        return res.evaluate(X, stage)


def evaluate(
    result: DPResult,
    states,
    *,
    stage: int = 0,
    block_size: int | None = None,
    scheduler: Scheduler = None,
    n_workers: int = 2,
    threads: int = 1,
) -> Evaluation:
    """Values and policy of a solved DP at many query states, block by block.

    Each block of ``block_size`` query states is one task: the query Gram
    matrix of the block against the data, then one robust Bellman step from
    the stored next-stage values (what :meth:`DPResult.value` and
    :meth:`DPResult.policy` compute).  Nothing is fitted: ``result`` carries
    the fitted embedding (its factorisation) and the bound ambiguity set; on
    dask it is scattered to every worker once, and the tasks refer to that one
    copy.

    Parameters
    ----------
    result : DPResult
        From :func:`kdrc.solve`.
    states : (n, d) array
    stage : int
        0..horizon (at the horizon the terminal value is returned).
    block_size : int, optional
        Query states per task; default: as many as keep a block's Gram matrix
        within 64 MiB (``2**23 // m``).
    scheduler, n_workers, threads
        As for :func:`sweep`.

    Returns
    -------
    Evaluation
    """
    if not isinstance(result, DPResult):
        raise InputError(f"evaluate needs a DPResult, got {type(result).__name__}")
    X = as_matrix(states, "states", result.cme.transitions_.state_dim)
    N = result.horizon
    if isinstance(stage, bool) or int(stage) != stage or not 0 <= int(stage) <= N:
        raise InputError(f"stage must be an integer in 0..{N}, got {stage!r}")
    stage = int(stage)
    m = result.cme.m
    bs = max(1, DEFAULT_BLOCK_BYTES // (8 * m)) if block_size is None else int(block_size)
    if bs < 1:
        raise InputError(f"block_size must be >= 1, got {block_size!r}")
    blocks = [X[s : s + bs] for s in range(0, X.shape[0], bs)]
    if isinstance(scheduler, str) and scheduler == "serial":
        parts = [_evaluate_block(result, b, stage, int(threads)) for b in blocks]
    else:
        with connect(scheduler, n_workers=n_workers) as client:
            shared = _scatter_one(client, _SharedResult(result), broadcast=True)
            futures = [
                client.submit(_evaluate_block, shared, b, stage, int(threads), pure=False)
                for b in blocks
            ]
            parts = client.gather(futures)
    R = len(result.radii)
    values = np.concatenate([p[0] for p in parts]) if parts else np.empty((0, R))
    policy = np.concatenate([p[1] for p in parts]) if parts else np.empty((0, R), dtype=np.int64)
    return Evaluation(
        states=X,
        stage=stage,
        values=values,
        policy_index=policy,
        actions=result.problem.action_array,
        radii=tuple(result.radii),
        blocks=len(blocks),
    )
