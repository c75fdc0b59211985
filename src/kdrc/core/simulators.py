"""A user's own simulator, named ``package.module:name`` (``kdrc validate --system``).

The protocol is one method::

    class MySimulator:
        state_dim = 2          # optional: checked against the result when present
        action_dim = 1         # optional

        def step(self, states, actions, rng):
            # states (n, state_dim), actions (n, action_dim): float arrays
            # rng: a numpy.random.Generator; draw all randomness from it
            return next_states  # (n, state_dim)

``name`` in ``package.module:name`` is either such an object, or a class or a
function that takes no arguments and returns one (it is called once).  The module is
imported as Python imports it, from ``sys.path`` (``kdrc validate`` puts the current
folder first, as ``python -m`` does).  ``step`` is called with many states at once
(every live rollout of a Monte Carlo batch), so a vectorised ``step`` is fast; a
dynamics function written for one state can loop over the rows.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any

from kdrc.core.errors import InputError

__all__ = ["UserSystem", "load_simulator"]


@dataclass(frozen=True, eq=False)
class UserSystem:
    """A user's simulator with the dimensions kdrc needs (from it, or from the result).

    Attributes
    ----------
    simulator : object with ``step(states, actions, rng)``
    state_dim, action_dim : int
    name : str
        The ``package.module:name`` it was loaded from.
    """

    simulator: Any
    state_dim: int
    action_dim: int
    name: str

    def step(self, states, actions, rng):
        """``simulator.step(states, actions, rng)``."""
        return self.simulator.step(states, actions, rng)


def load_simulator(spec: str, state_dim: int | None = None, action_dim: int | None = None):
    """Import ``package.module:name`` and return the simulator it names.

    Parameters
    ----------
    spec : str
        ``package.module:name`` (see the module docstring for what ``name`` may be).
    state_dim, action_dim : int, optional
        The dimensions the caller expects (a result's); the simulator's own
        ``state_dim`` / ``action_dim``, where it has them, must agree.

    Returns
    -------
    UserSystem

    Raises
    ------
    InputError
        A spec without ``:``, a module that cannot be imported (with Python's reason),
        no attribute of that name, an object without a callable ``step``, a factory that
        fails, or dimensions that disagree.
    """
    module_name, sep, attr = str(spec).partition(":")
    if not sep or not module_name or not attr:
        raise InputError(
            f"simulator {spec!r}: expected package.module:name (a module and, after a "
            "colon, the object, class or function in it)"
        )
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # the user's module may raise anything while it loads
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise InputError(
            f"simulator {spec!r}: cannot import module {module_name!r}: "
            f"{type(exc).__name__}: {reason}"
        ) from None
    obj: Any = module
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise InputError(f"simulator {spec!r}: module {module_name!r} has no {attr!r}")
        obj = getattr(obj, part)
    if isinstance(obj, type) or (not hasattr(obj, "step") and callable(obj)):
        try:
            obj = obj()
        except Exception as exc:
            reason = " ".join(str(exc).split()) or type(exc).__name__
            raise InputError(
                f"simulator {spec!r}: calling {attr}() to make the simulator failed: "
                f"{type(exc).__name__}: {reason}"
            ) from None
    if not callable(getattr(obj, "step", None)):
        raise InputError(
            f"simulator {spec!r}: {type(obj).__name__} object has no method "
            "step(states, actions, rng)"
        )
    dims = {}
    for key, want in (("state_dim", state_dim), ("action_dim", action_dim)):
        have = getattr(obj, key, None)
        if have is not None and want is not None and int(have) != int(want):
            raise InputError(f"simulator {spec!r}: {key} is {have}, the result's is {want}")
        value = have if have is not None else want
        if value is None:
            raise InputError(f"simulator {spec!r}: no {key}, and none to take it from")
        dims[key] = int(value)
    return UserSystem(obj, dims["state_dim"], dims["action_dim"], str(spec))
