"""Recorded transitions (state, action, next state)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from kdrc.core.errors import InputError, ShapeError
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

    # -- from the containers users hold their data in (see kdrc.core.sources)
    @classmethod
    def from_dataframe(
        cls,
        df,
        state: Sequence[str] | str,
        action: Sequence[str] | str,
        next_state: Sequence[str] | str,
    ) -> Transitions:
        """Transitions from the columns of a pandas DataFrame, one transition per row.

        Parameters
        ----------
        df : pandas.DataFrame
        state, action, next_state : str or sequence of str
            Column names of the state, the action and the next state, in order (as many
            next-state as state columns).

        Returns
        -------
        Transitions
            With ``state_names`` and ``action_names`` the column names (as ``str``).

        Raises
        ------
        InputError
            pandas is not installed (install ``kdrc[pandas]``); a named column is
            missing (the message lists the DataFrame's columns) or not numeric (its
            dtype is named); a value is missing or not finite (the index label is
            named); a state or next-state column is constant.  The same checks as a
            data file (:func:`kdrc.io.tables.read_transitions`).

        Examples
        --------
        >>> import pandas as pd
        >>> df = pd.DataFrame({"temp": [20.0, 20.5], "on": [0, 1], "temp_next": [20.5, 20.1]})
        >>> Transitions.from_dataframe(df, "temp", "on", "temp_next").state_names
        ('temp',)
        """
        from kdrc.core.sources import frame_arrays

        X, A, Xn, sn, an = frame_arrays(df, state, action, next_state)
        return cls(X, A, Xn, sn, an)

    @classmethod
    def from_episodes(
        cls,
        observations,
        actions,
        terminations=None,
        *,
        state_names: Sequence[str] = (),
        action_names: Sequence[str] = (),
    ) -> Transitions:
        """Transitions from whole episodes; no transition crosses an episode boundary.

        Parameters
        ----------
        observations : list of (T_e + 1, n) arrays
            One array per episode: the observed states ``o_0, ..., o_T`` (a 1-D array is
            one state coordinate).  A single 2-D array is one episode, a 3-D array
            (E, T + 1, n) is E episodes of equal length.
        actions : list of (T_e, p) arrays
            One array per episode, ``a_t`` taken in ``o_t`` (one row fewer than the
            observations).
        terminations : list of (T_e,) bool arrays, optional
            ``terminations[e][t]`` is True when the step ``t`` of episode ``e`` ended in a
            terminal state (gymnasium's and Minari's ``terminated``).  The transition
            into the terminal state, ``(o_t, a_t, o_{t+1})``, is kept; every later step of
            that episode is dropped.  Truncation needs no flag: the episode's last
            transition is a true one.
        state_names, action_names : sequence of str, optional

        Returns
        -------
        Transitions
            The episodes' transitions ``(o_t, a_t, o_{t+1})`` in order, episode after
            episode.

        Raises
        ------
        ShapeError
            An episode whose observation rows are not its action rows plus one (the
            message names the episode and both counts), different numbers of episodes,
            dimensions that differ between episodes, or no transition at all.
        """
        from kdrc.core.sources import episodes_arrays

        X, A, Xn, _ = episodes_arrays(observations, actions, terminations)
        return cls(X, A, Xn, tuple(state_names), tuple(action_names))

    @classmethod
    def from_minari(
        cls,
        dataset,
        *,
        state_names: Sequence[str] = (),
        action_names: Sequence[str] = (),
    ) -> Transitions:
        """Transitions from a Minari dataset (``minari.load_dataset(...)``).

        Every episode of ``dataset.iterate_episodes()`` is read as in
        :meth:`from_episodes`, with its ``terminations``: a transition into a terminal
        state is kept, nothing after it.  The observation space must be a ``Box`` and
        the action space a ``Box`` or a ``Discrete`` (actions ``0..n-1``, one column);
        Box observations and actions of several axes are flattened (C order).

        Raises
        ------
        InputError
            An unsupported space (named), or an object that is not a Minari dataset.
        """
        from kdrc.core.sources import episodes_arrays, space_kind

        if not hasattr(dataset, "iterate_episodes"):
            raise InputError(
                f"expected a Minari dataset (minari.load_dataset), got {type(dataset).__name__}"
            )
        space_kind(dataset.observation_space, "observation")
        space_kind(dataset.action_space, "action")
        obs, act, term = [], [], []
        for ep in dataset.iterate_episodes():
            obs.append(np.asarray(ep.observations))
            act.append(np.asarray(ep.actions))
            term.append(np.asarray(ep.terminations, dtype=bool))
        if not obs:
            raise InputError("the Minari dataset has no episodes")
        X, A, Xn, _ = episodes_arrays(obs, act, term)
        return cls(X, A, Xn, tuple(state_names), tuple(action_names))
