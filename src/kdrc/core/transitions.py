"""Recorded transitions (state, action, next state)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from kdrc.core.errors import ShapeError
from kdrc.core.validation import as_matrix, check_magnitude, check_rows


@dataclass(frozen=True, eq=False)
class Transitions:
    """m observed transitions ``(x_i, a_i, x_i^+)``.

    Parameters
    ----------
    states : (m, n) array
    actions : (m, p) array
    next_states : (m, n) array
    state_names, action_names : tuple of str, optional
        Column names (used for output tables); default ``x0, x1, ...`` and
        ``a0, a1, ...``.

    Raises
    ------
    InputError
        A value is not finite, or beyond ±1e150
        (:data:`~kdrc.core.validation.MAX_MAGNITUDE`: squared distances would
        overflow); the message names the array, the column, the row and the value.
    ShapeError
        The arrays' shapes or the names do not match.

    Notes
    -----
    Exact duplicate transitions are kept: in sampled data with discrete states
    they are legitimate and weigh as repeated samples (the embedding's
    regularisation keeps the repeated rows of the Gram matrix solvable).
    Constant columns are not refused here, since a subset of good data may
    have one; :func:`kdrc.io.tables.read_transitions` refuses them in a data
    file.
    """

    states: np.ndarray
    actions: np.ndarray
    next_states: np.ndarray
    state_names: tuple[str, ...] = field(default=())
    action_names: tuple[str, ...] = field(default=())

    def __post_init__(self) -> None:
        X = as_matrix(self.states, "states")
        A = as_matrix(self.actions, "actions")
        Xn = as_matrix(self.next_states, "next_states")
        check_rows(states=X, actions=A, next_states=Xn)
        if Xn.shape[1] != X.shape[1]:
            raise ShapeError(f"next_states have dimension {Xn.shape[1]}, states have {X.shape[1]}")
        if X.shape[0] == 0:
            raise ShapeError("no transitions: the data set is empty")
        for arr in (X, A, Xn):
            arr.setflags(write=False)
        object.__setattr__(self, "states", X)
        object.__setattr__(self, "actions", A)
        object.__setattr__(self, "next_states", Xn)
        sn = tuple(self.state_names) or tuple(f"x{i}" for i in range(X.shape[1]))
        an = tuple(self.action_names) or tuple(f"a{i}" for i in range(A.shape[1]))
        if len(sn) != X.shape[1] or len(an) != A.shape[1]:
            raise ShapeError("state_names/action_names do not match the array dimensions")
        check_magnitude(X, "states", sn)
        check_magnitude(A, "actions", an)
        check_magnitude(Xn, "next_states", sn)
        object.__setattr__(self, "state_names", sn)
        object.__setattr__(self, "action_names", an)

    @property
    def m(self) -> int:
        """Number of transitions."""
        return self.states.shape[0]

    @property
    def state_dim(self) -> int:
        return self.states.shape[1]

    @property
    def action_dim(self) -> int:
        return self.actions.shape[1]

    def subset(self, index) -> Transitions:
        """The transitions at ``index`` (an integer array or slice)."""
        return Transitions(
            self.states[index],
            self.actions[index],
            self.next_states[index],
            self.state_names,
            self.action_names,
        )
