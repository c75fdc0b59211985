"""scikit-learn's estimator contract for kdrc's estimators: parameters, ``clone``.

An estimator stores its constructor arguments as attributes of the same
names and does nothing else in ``__init__``; ``fit`` does the work, returns
``self`` and sets the fitted attributes, whose names end in ``_``.  With
that, :meth:`BaseEstimator.get_params` reads the parameters from the
``__init__`` signature, :meth:`BaseEstimator.set_params` changes them, and
:func:`clone` makes a new unfitted estimator with the same parameters, as
``sklearn.base.clone`` does (which works on these estimators too).
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
from typing import Any

from kdrc.core.errors import InputError

__all__ = ["BaseEstimator", "clone"]


class BaseEstimator:
    """Mixin giving ``get_params`` and ``set_params`` from the ``__init__`` signature.

    Subclasses (dataclasses, or classes with an explicit ``__init__``) must store
    every ``__init__`` argument unchanged under its own name and must not take
    ``*args`` or ``**kwargs``.
    """

    @classmethod
    def _get_param_names(cls) -> list[str]:
        """The parameter names, in the order of the ``__init__`` signature."""
        init = cls.__init__
        if init is object.__init__:
            return []
        names = []
        for p in inspect.signature(init).parameters.values():
            if p.name == "self":
                continue
            if p.kind in (p.VAR_POSITIONAL, p.VAR_KEYWORD):
                raise TypeError(
                    f"{cls.__name__}.__init__ takes *args or **kwargs; an estimator must name "
                    "every parameter"
                )
            names.append(p.name)
        return names

    def _reset_fitted(self) -> None:
        """Forget everything fitted: every attribute that is not a parameter (what a
        failed or repeated ``fit`` starts from)."""
        params = set(self._get_param_names())
        for name in [k for k in vars(self) if k not in params]:
            delattr(self, name)

    def get_params(self, deep: bool = True) -> dict[str, Any]:
        """The estimator's parameters.

        Parameters
        ----------
        deep : bool
            Also return the parameters of parameters that are estimators
            themselves, as ``"<name>__<parameter>"``.

        Returns
        -------
        dict
            Parameter name -> value (the values themselves, not copies).
        """
        out: dict[str, Any] = {}
        for name in self._get_param_names():
            value = getattr(self, name)
            if deep and _is_estimator(value):
                out.update((f"{name}__{k}", v) for k, v in value.get_params(deep=True).items())
            out[name] = value
        return out

    def set_params(self, **params: Any) -> BaseEstimator:
        """Set parameters (``name=value``, or ``name__sub=value`` for an estimator parameter).

        A fitted estimator keeps its fitted attributes until it is fitted again.

        Returns
        -------
        self

        Raises
        ------
        InputError
            A name is not a parameter (the message lists the valid ones), or
            ``name__sub`` is used on a parameter that is not an estimator.
        """
        if not params:
            return self
        valid = self._get_param_names()
        nested: dict[str, dict[str, Any]] = {}
        for key, value in params.items():
            name, sep, sub = key.partition("__")
            if name not in valid:
                raise InputError(
                    f"{type(self).__name__} has no parameter {name!r}; valid parameters: "
                    f"{', '.join(valid)}"
                )
            if sep:
                if not _is_estimator(getattr(self, name)):
                    raise InputError(
                        f"{type(self).__name__}.set_params: {key!r}: parameter {name!r} is not "
                        f"an estimator ({type(getattr(self, name)).__name__}); set {name!r} itself"
                    )
                nested.setdefault(name, {})[sub] = value
            else:
                setattr(self, name, value)
        for name, sub_params in nested.items():
            getattr(self, name).set_params(**sub_params)
        return self


def _is_estimator(value: Any) -> bool:
    return hasattr(value, "get_params") and not isinstance(value, type)


def _is_frozen_dataclass(value: Any) -> bool:
    return (
        dataclasses.is_dataclass(value)
        and not isinstance(value, type)
        and bool(value.__dataclass_params__.frozen)
    )


def _clone_param(value: Any) -> Any:
    if _is_estimator(value):
        return clone(value)
    if isinstance(value, list | tuple | set | frozenset) and any(_is_estimator(v) for v in value):
        return type(value)(_clone_param(v) for v in value)
    if _is_frozen_dataclass(value):
        return value  # immutable specification (a kernel, an approximation): shared
    return copy.deepcopy(value)


def clone(estimator: Any) -> Any:
    """A new, unfitted estimator with the same parameters as ``estimator``.

    As ``sklearn.base.clone``: the class is called with the parameters of
    ``estimator.get_params(deep=False)``; parameters that are estimators are
    cloned, frozen dataclass specifications (kernels, approximations) are
    shared (they cannot change), anything else is deep-copied.  Nothing
    fitted is carried over.

    Parameters
    ----------
    estimator : BaseEstimator
        Fitted or not.

    Returns
    -------
    estimator
        Of the same class, not fitted.

    Raises
    ------
    InputError
        ``estimator`` is not an estimator instance (no ``get_params``, or a class).
    """
    if not _is_estimator(estimator):
        what = estimator.__name__ if isinstance(estimator, type) else type(estimator).__name__
        raise InputError(f"clone expects an estimator instance (with get_params), got {what}")
    params = {k: _clone_param(v) for k, v in estimator.get_params(deep=False).items()}
    new = type(estimator)(**params)
    stored = new.get_params(deep=False)
    for name, value in params.items():
        if stored[name] is not value:
            raise RuntimeError(
                f"cannot clone {type(estimator).__name__}: its __init__ does not store "
                f"parameter {name!r} unchanged"
            )
    return new
