"""The result of a robust DP: a record that evaluates, saves, loads and plots itself."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kdrc.ambiguity.base import AmbiguitySet, BoundAmbiguity
from kdrc.ambiguity.calibration import RadiusCalibration
from kdrc.control.backup import bellman_step
from kdrc.control.bounds import ValueBounds
from kdrc.control.store import read_manifest, read_result, results_equal, save_result
from kdrc.core.errors import InputError
from kdrc.core.problems import Problem
from kdrc.core.validation import as_matrix
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.io.plots import plot_policy, plot_values

__all__ = ["DPResult", "ValueBounds", "load_result"]


@dataclass(frozen=True, eq=False)
class DPResult:
    """Values and policy of a robust DP, at the data's next states and output points.

    Attributes
    ----------
    problem, ambiguity, cme
        What was solved (specifications and the fitted embedding).
    radii : tuple of float
    sample_values : (N + 1, m, R) array
        Values at the data's next states for each stage and radius.
    points : (G, d) array
        Output points (may be empty).
    values : (R, N + 1, G) array
        Values at the output points.
    policy_index : (R, N, G) int array
        Index into ``problem.actions`` of the policy at the output points.
    support_values : (N + 1, k, R) array or None
        Values at an ambiguity set's own support points (an mmd-support grid).
    tiebreak_values : (N + 1, m) array or None
        Nominal values at the data's next states; robust decisions that tie are
        broken by the nominal Q-value (robust sets only).
    """

    problem: Problem
    ambiguity: AmbiguitySet
    cme: ConditionalMeanEmbedding
    radii: tuple[float, ...]
    sample_values: np.ndarray
    points: np.ndarray
    values: np.ndarray
    policy_index: np.ndarray
    bound: BoundAmbiguity
    metadata: dict = field(default_factory=dict)
    bounds: ValueBounds | None = None
    diagnostics: dict | None = None
    calibration: RadiusCalibration | None = None
    support_values: np.ndarray | None = None
    tiebreak_values: np.ndarray | None = None

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    @property
    def transitions(self):
        """The transitions the embedding was fitted to (as
        :attr:`AdditiveResult.transitions <kdrc.control.additive.AdditiveResult.transitions>`
        are its model's)."""
        return self.cme.transitions_

    def _radius_index(self, radius: float | None, index: int | None) -> int:
        if index is not None:
            if not 0 <= index < len(self.radii):
                raise InputError(f"radius index {index} out of range 0..{len(self.radii) - 1}")
            return index
        if radius is None:
            return 0
        hits = [i for i, r in enumerate(self.radii) if np.isclose(r, radius)]
        if not hits:
            raise InputError(f"radius {radius} was not solved; solved radii: {list(self.radii)}")
        return hits[0]

    def evaluate(
        self, states, stage: int = 0, *, max_bytes: int = 256 * 2**20
    ) -> tuple[np.ndarray, np.ndarray]:
        """Values and policy indices at ``states`` and ``stage``, all radii at once.

        The query Gram is built in row blocks of at most ``max_bytes``, so any
        number of states can be evaluated in bounded memory.

        Returns
        -------
        values : (n, R) array
        policy_index : (n, R) int array (zeros at the terminal stage)
        """
        vals, idx = self.evaluate_stages(states, (stage,), max_bytes=max_bytes)
        return vals[0], idx[0]

    def evaluate_stages(
        self, states, stages=None, *, max_bytes: int = 256 * 2**20
    ) -> tuple[np.ndarray, np.ndarray]:
        """Values and policy indices at ``states`` for several stages, all radii at once.

        What :meth:`evaluate` gives at each stage (the same numbers), but each row
        block's query Gram, and what the ambiguity set derives from it (e.g. the
        calibrated set's explicit weights and effective sizes), is built once and
        reused for every stage: evaluating a policy at the same states for every
        stage (an exact grid DP of the policy, an exported policy table) costs one
        Gram and one set of weights, not one per stage.

        Parameters
        ----------
        states : (n, d) array
        stages : sequence of int, optional
            Stages in 0..N (default: every decision stage 0..N-1).
        max_bytes : int
            Bytes of one row block's query Gram.

        Returns
        -------
        values : (len(stages), n, R) array
        policy_index : (len(stages), n, R) int array (zeros at the terminal stage)
        """
        N = self.horizon
        stages = tuple(range(N)) if stages is None else tuple(stages)
        for stage in stages:
            if isinstance(stage, bool) or int(stage) != stage or not 0 <= stage <= N:
                raise InputError(f"stage must be an integer in 0..{N}, got {stage!r}")
        X = as_matrix(states, "states", self.cme.transitions_.state_dim)
        terms = self.problem.terms(X)
        R, S = len(self.radii), len(stages)
        vals = np.empty((S, X.shape[0], R))
        idx = np.zeros((S, X.shape[0], R), dtype=np.int64)
        for s, stage in enumerate(stages):
            if stage == N:
                vals[s] = terms.terminal[:, None]
        decide = [(s, int(k)) for s, k in enumerate(stages) if k != N]
        if not decide:
            return vals, idx
        per_row = max(1, self.cme.query_bytes(1))
        block = max(1, int(max_bytes // per_row))
        try:
            for start in range(0, X.shape[0], block):
                sl = slice(start, min(start + block, X.shape[0]))
                sub_terms = terms.rows(sl)
                gram = self.cme.query_gram(X[sl])
                for s, stage in decide:
                    step = bellman_step(
                        self.problem,
                        self.bound,
                        self.sample_values[stage + 1],
                        gram,
                        self.problem.action_array,
                        sub_terms,
                        support_values=None
                        if self.support_values is None
                        else self.support_values[stage + 1],
                        nominal_next=None
                        if self.tiebreak_values is None
                        else self.tiebreak_values[stage + 1],
                        cme=self.cme,
                    )
                    vals[s, sl], idx[s, sl] = step.values, step.policy
                del gram
        finally:
            self.bound.release()
        return vals, idx

    def value(self, states, stage: int = 0, *, radius: float | None = None) -> np.ndarray:
        """Value at ``states`` and ``stage``: (n, R), or (n,) for one ``radius``."""
        vals, _ = self.evaluate(states, stage)
        return vals if radius is None else vals[:, self._radius_index(radius, None)]

    def policy(
        self, stage: int, states, *, radius: float | None = None, radius_index: int | None = None
    ) -> np.ndarray:
        """Actions of the Markov deterministic policy at ``stage`` (0..N-1): (n, p)."""
        if not 0 <= int(stage) < self.horizon:
            raise InputError(f"policy stage must be in 0..{self.horizon - 1}, got {stage!r}")
        _, idx = self.evaluate(states, stage)
        return self.problem.action_array[idx[:, self._radius_index(radius, radius_index)]]

    # -- persistence and figures (implemented in kdrc.control.store and kdrc.io.plots)
    def save(self, directory, *, force: bool = False, **kwargs):
        """Write this result to ``directory`` atomically (see :mod:`kdrc.control.store`)."""
        return save_result(self, directory, force=force, **kwargs)

    def plot(self, ax=None, **kwargs):
        """Value function at the output points, one curve per radius (see :mod:`kdrc.io.plots`)."""
        return plot_values(self, ax=ax, **kwargs)

    def plot_policy(self, ax=None, **kwargs):
        """Policy at the output points over stages (see :mod:`kdrc.io.plots`)."""
        return plot_policy(self, ax=ax, **kwargs)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, DPResult) and results_equal(self, other)

    __hash__ = None  # type: ignore[assignment]

    # -- leaving kdrc (implemented in kdrc.control.export)
    def export_policy(
        self,
        path,
        grid=None,
        rule: str | None = None,
        *,
        radius: float | None = None,
        force: bool = False,
    ):
        """Write the policy of one radius as a standalone policy file.

        The file holds the per-stage action table on the output grid (or on ``grid``),
        the grid, the lookup rule, the action values, the format and kdrc versions and
        a checksum; :func:`kdrc.load_policy` (numpy only) reads it back.  The format is
        documented in ``docs/policy-format.md``.

        Parameters
        ----------
        path : path-like
            The file to write (atomically; an existing file only with ``force``).
        grid : sequence of 1-D arrays, optional
            One strictly increasing coordinate array per state dimension.  Default: the
            output points, which must form a tensor grid.
        rule : {"nearest", "multilinear"}, optional
            How states between grid points get an action.  Default: nearest for a delta
            (discrete) action kernel, multilinear for a smooth one.
        radius : float, optional
            Which solved radius (default the first).
        force : bool

        Returns
        -------
        Path

        Raises
        ------
        InputError
            Output points that are not a tensor grid (and no ``grid``), a bad grid or rule.
        ResultError
            The file exists (without ``force``) or cannot be written.
        """
        from kdrc.control.export import export_policy

        return export_policy(self, path, grid, rule, radius=radius, force=force)

    def to_dataframe(self):
        """Values and policy at the output points as a tidy pandas DataFrame.

        One row per (radius, stage, point), the columns of ``values.csv``; needs the
        ``kdrc[pandas]`` extra (an :class:`InputError` says so otherwise).
        """
        from kdrc.control.export import result_dataframe

        return result_dataframe(self)

    def to_xarray(self):
        """Values and policy as an xarray Dataset (dimensions radius, stage and the state
        columns on a tensor grid, else ``point``); needs the ``kdrc[xarray]`` extra."""
        from kdrc.control.export import result_xarray

        return result_xarray(self)

    def __repr__(self) -> str:
        from kdrc.control.export import result_repr

        return result_repr(self)

    def _repr_html_(self) -> str:
        from kdrc.control.export import result_repr_html

        return result_repr_html(self)

    def policy_fn(
        self, radius: float | None = None, *, states=None
    ) -> Callable[[int, np.ndarray], np.ndarray]:
        """The policy as a callable ``(stage, states) -> actions`` (for rollouts).

        ``states`` (n, d), optional: states the callable will be asked about at every
        stage (e.g. the cell centres of an exact grid DP of the policy).  The policy
        there is computed up front for every stage by :meth:`evaluate_stages` (one
        query Gram and one set of weights for all stages, instead of one per call),
        and calls at exactly those states are answered from that table; the actions
        are the same.  Calls at other states evaluate as without it.
        """
        r = self._radius_index(radius, None)
        if states is None:
            return lambda stage, states: self.policy(stage, states, radius_index=r)
        X = np.ascontiguousarray(as_matrix(states, "states", self.cme.transitions_.state_dim))
        table = self.evaluate_stages(X)[1][:, :, r]  # (N, n)
        acts = self.problem.action_array

        def policy(stage: int, states) -> np.ndarray:
            Z = np.asarray(states, dtype=float)
            if Z.shape == X.shape and 0 <= int(stage) < self.horizon and np.array_equal(Z, X):
                return acts[table[int(stage)]]
            return self.policy(stage, Z, radius_index=r)

        return policy


def load_result(directory):
    """Load a result saved by :meth:`DPResult.save` (or :meth:`AdditiveResult.save
    <kdrc.control.additive.AdditiveResult.save>`); it compares equal to the saved one.

    See :func:`kdrc.control.store.read_result` for what is checked and rebuilt; a folder
    of an additive-noise result (``noise = "additive"``) is read by
    :func:`kdrc.control.additive.load_additive_result` and gives an
    :class:`~kdrc.control.additive.AdditiveResult`.

    Raises
    ------
    ResultError
        The folder is missing, incomplete, damaged or of another format.
    """
    from kdrc.control.additive import load_additive_result
    from kdrc.control.additive_store import KIND

    if read_manifest(directory, check_hashes=False).get("kind") == KIND:
        return load_additive_result(directory)
    return DPResult(**read_result(directory))
