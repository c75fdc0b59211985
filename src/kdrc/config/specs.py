"""The building blocks of the problem-file schema: TOML value types, registry tables, errors.

A problem file is declared as pydantic models (:mod:`kdrc.config.models`).  This
module holds what those declarations are made of:

* strict TOML value types (:data:`Int`, :data:`Float`, ...: ``"18"`` is not an
  integer, ``true`` is not a number);
* :class:`Section`, the base of every table: it rejects unknown keys and says
  which keys are allowed;
* :class:`SpecTable`, a table ``{ type = "name", ... }`` read against a registry
  (kernels, approximations, ambiguity sets): the allowed keys and their types come
  from the fields of the registered frozen dataclass (:func:`spec_model`), so a
  newly registered class is accepted without an edit here;
* :func:`config_error`, which turns a pydantic ``ValidationError`` into one
  :class:`~kdrc.core.errors.ConfigError` line naming the file, the key path
  (``problem.safe_set.lower``), what was given and what is allowed.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import types
import typing
from collections.abc import Callable, Iterator, Mapping
from typing import Annotated, Any, ClassVar, Literal, Union

from pydantic import (
    BeforeValidator,
    ConfigDict,
    Field,
    Strict,
    ValidationError,
    ValidationInfo,
    create_model,
    model_serializer,
    model_validator,
)
from pydantic import dataclasses as pdc
from pydantic_core import ArgsKwargs, PydanticCustomError

from kdrc.core.errors import ConfigError, KdrcError

__all__ = [
    "Bool",
    "Float",
    "Int",
    "NonNegative",
    "Positive",
    "Section",
    "SpecTable",
    "Str",
    "config_error",
    "fail",
    "got",
    "list_of",
    "section",
    "spec_model",
    "unknown_key",
]

# ------------------------------------------------------------------ value types

Int = Annotated[int, Strict()]
Float = Annotated[float, Strict(), Field(allow_inf_nan=False)]
Positive = Annotated[float, Strict(), Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Strict(), Field(ge=0.0, allow_inf_nan=False)]
Bool = Annotated[bool, Strict()]
Str = Annotated[str, Strict()]


def list_of(what: str) -> BeforeValidator:
    """A check that the value is a non-empty list; the message says of what (``numbers``)."""

    def check(v: Any) -> Any:
        if not isinstance(v, list | tuple) or not v:
            raise PydanticCustomError(
                "list_of", "expected a non-empty list of {what}", {"what": what}
            )
        return v

    return BeforeValidator(check)


def _plain(v: Any) -> Any:
    """A TOML value of a parameter typed ``object``: lists become tuples, no tables."""
    if isinstance(v, list | tuple):
        return tuple(_plain(x) for x in v)
    if isinstance(v, dict):
        raise fail("expected a number, a string or a list, got a table")
    return v


#: A parameter whose annotation has no TOML form (e.g. ``object``): any TOML value
#: but a table, checked by the class itself.
TomlValue = Annotated[Any, BeforeValidator(_plain)]


def _kind(v: Any) -> str:
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int):
        return "an integer"
    if isinstance(v, float):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list | tuple):
        return "a list"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def got(v: Any) -> str:
    """``got a string ('x')``: what a value was, for an error message."""
    if isinstance(v, dict | list | tuple) and not v:
        return f"got {v!r}"
    return f"got {_kind(v)}" if isinstance(v, dict | list | tuple) else f"got {_kind(v)} ({v!r})"


def fail(message: str, key: str | None = None) -> PydanticCustomError:
    """An error at the current table (or at its sub-key ``key``, a dotted path)."""
    return PydanticCustomError("kdrc", "{message}", {"message": message, "key": key})


# ------------------------------------------------------------------- sections

#: Every section is frozen and forbids unknown keys (see :meth:`Section._keys`).
_CONFIG = ConfigDict(extra="forbid", arbitrary_types_allowed=True)


def section(cls: type) -> type:
    """Declare ``cls`` as a frozen, keyword-only pydantic dataclass (a problem-file table)."""
    return pdc.dataclass(frozen=True, kw_only=True, config=_CONFIG)(cls)


def unknown_key(key: str, allowed, note: str = "") -> PydanticCustomError:
    """An unknown key of the current table (``note``: why, appended to the key)."""
    return PydanticCustomError(
        "unknown_key",
        "unknown key {name}",
        {"name": key, "allowed": ", ".join(sorted(allowed)), "note": note},
    )


class Section:
    """Base of the tables: a TOML table (dict) is checked for unknown keys first."""

    #: Fields that are not keys of the TOML table.
    internal: ClassVar[tuple[str, ...]] = ()

    @classmethod
    def allowed_keys(cls, data: Mapping) -> tuple[str, ...]:
        """The keys a TOML table of this kind may hold (``data``: the table)."""
        return tuple(
            f.name for f in dataclasses.fields(cls) if f.init and f.name not in cls.internal
        )

    @classmethod
    def prepare(cls, data: dict, context: Mapping) -> dict:
        """Hook: rewrite a checked TOML table before its fields are validated."""
        return data

    @model_validator(mode="before")
    @classmethod
    def _keys(cls, data: Any, info: ValidationInfo) -> Any:
        if isinstance(data, ArgsKwargs | cls):  # built in Python, not read from a file
            return data
        if not isinstance(data, dict):
            raise fail(f"expected a table, {got(data)}")
        allowed = cls.allowed_keys(data)
        for k in data:
            if k not in allowed:
                raise unknown_key(str(k), allowed)
        return cls.prepare(dict(data), info.context or {})


# ------------------------------------------------------------ registry tables


def _hints(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except (NameError, TypeError, AttributeError):  # unresolvable: the fields are untyped
        return {}


def _toml_type(hint: Any, name: str, overrides: Mapping[Any, Any]) -> Any:
    """The TOML type of a dataclass field annotated ``hint``."""
    if name in overrides:
        return overrides[name]
    if isinstance(hint, type) and hint in overrides:
        return overrides[hint]
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint in (float, int, bool, str):
        return {float: Float, int: Int, bool: Bool, str: Str}[hint]
    if hint is type(None):
        return hint
    if origin is Literal:
        return hint
    if origin in (Union, types.UnionType):
        return Union[tuple(_toml_type(a, "", overrides) for a in args)]  # noqa: UP007
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        item = _toml_type(args[0], "", overrides)
        what = {Float: "numbers", Int: "integers", Bool: "booleans", Str: "strings"}
        return Annotated[tuple[item, ...], Field(min_length=1), list_of(what.get(item, "values"))]
    if origin is tuple and args:
        return tuple[tuple(_toml_type(a, "", overrides) for a in args)]
    return TomlValue


@functools.cache
def _spec_model(table: type, name: str, spec: type) -> type:
    hints = _hints(spec)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(spec):
        if not f.init or f.name == "type":
            continue
        tp = _toml_type(hints.get(f.name, Any), f.name, table.overrides)
        if f.default is not dataclasses.MISSING:
            fields[f.name] = (tp, f.default)
        elif f.default_factory is not dataclasses.MISSING:
            fields[f.name] = (tp, Field(default_factory=f.default_factory))
        else:
            fields[f.name] = (tp, ...)
    for k, tp in table.extra_keys.get(name, {}).items():
        fields[k] = (tp, None)
    model_name = "".join(p.capitalize() for p in re.split(r"[^A-Za-z0-9]+", name)) or "Spec"
    return create_model(
        f"{model_name}{table.__name__}",
        __config__=ConfigDict(extra="forbid", frozen=True, title=f"{table.what} {name!r}"),
        type=(Literal[name], name if table.default_type == name else ...),
        **fields,
    )


def spec_model(table: type[SpecTable], name: str, spec: type | None = None) -> type:
    """The pydantic model of the TOML table ``{ type = name, ... }`` of ``table``'s registry.

    Its keys are ``type`` and the ``init`` fields of the registered frozen
    dataclass, typed from the field annotations (``float`` is a TOML number,
    ``tuple[float, ...]`` a non-empty list of numbers, ``Literal`` one of the
    values, ...) with the dataclass defaults; ``table.overrides`` names the few
    fields that need a special TOML form (by field name or annotated class).
    """
    return _spec_model(table, name, spec if spec is not None else table.registry[name])


@section
class SpecTable(Section):
    """A table ``{ type = "name", key = value, ... }`` of a registered specification class.

    ``params`` holds the keys given (``(key, value)`` pairs in field order, lists
    as tuples, sub-tables as their models); with ``explicit`` every parameter,
    defaults included.  ``build()`` makes the specification object.
    """

    type: str
    params: tuple[tuple[str, Any], ...] = ()

    #: Type name -> specification class; read at each validation, so a class
    #: registered later (``registry[name] = cls``) is accepted.
    registry: ClassVar[Mapping[str, type]] = {}
    #: What the table describes (for messages), e.g. "kernel".
    what: ClassVar[str] = "specification"
    #: The type when the table gives none (None: ``type`` is required).
    default_type: ClassVar[str | None] = None
    #: Keep every parameter, defaults included (True) or only those given.
    explicit: ClassVar[bool] = False
    #: Field name or annotated class -> TOML type, for fields with a special TOML form.
    overrides: ClassVar[Mapping[Any, Any]] = {}
    #: Type name -> {key: TOML type}: keys a type accepts beyond its class's fields.
    extra_keys: ClassVar[Mapping[str, Mapping[str, Any]]] = {}

    @classmethod
    def allowed_keys(cls, data: Mapping) -> tuple[str, ...]:
        reg = cls.registry
        t = data.get("type", cls.default_type)
        if not isinstance(t, str) or t not in reg:
            return tuple(data)  # the type is reported by prepare
        return tuple(spec_model(cls, t).model_fields)

    @classmethod
    def drop_keys(cls, name: str, data: dict) -> dict:
        """Hook: keys a type accepts but ignores (e.g. a fixed radius)."""
        return data

    @classmethod
    def prepare(cls, data: dict, context: Mapping) -> dict:
        reg = cls.registry
        t = data.get("type", cls.default_type)
        names = ", ".join(map(repr, sorted(reg)))
        if t is None:
            raise fail(f"missing 'type'; allowed types: {names}")
        if not isinstance(t, str) or t not in reg:
            raise fail(f"unknown {cls.what}; expected one of {names}, {got(t)}", key="type")
        model = spec_model(cls, t)
        m = model.model_validate(cls.drop_keys(t, {**data, "type": t}))
        keys = [k for k in model.model_fields if k != "type"]
        if not cls.explicit:
            keys = [k for k in keys if k in m.model_fields_set]
        params = tuple((k, getattr(m, k)) for k in keys if getattr(m, k) is not None)
        try:
            cls.check(t, params)
        except PydanticCustomError:
            raise
        except (KdrcError, TypeError, ValueError) as exc:  # the class's own checks
            raise fail(str(exc)) from None
        return {"type": t, "params": params}

    @classmethod
    def check(cls, name: str, params: tuple[tuple[str, Any], ...]) -> None:
        """Run the specification class's own checks on the parameters."""
        cls(type=name, params=params).build()

    def kwargs(self) -> dict[str, Any]:
        """The parameters as keyword arguments of the class (sub-tables built)."""
        return {k: (v.build() if hasattr(v, "build") else v) for k, v in self.params}

    def build(self) -> Any:
        """The specification object."""
        return self.registry[self.type](**self.kwargs())

    def __iter__(self) -> Iterator[tuple[str, Any]]:
        """``("type", name)`` and the parameters: ``dict(table)`` is the table."""
        yield ("type", self.type)
        yield from self.params

    @model_serializer(mode="plain")
    def to_dict(self) -> dict:
        """The TOML table (lists for tuples, sub-tables as dicts)."""
        return {k: _to_toml(v) for k, v in self}

    @classmethod
    def __get_pydantic_json_schema__(cls, core_schema, handler) -> dict:
        """One alternative per registered type, each from its :func:`spec_model`."""
        options = [
            handler(spec_model(cls, t).__pydantic_core_schema__) for t in sorted(cls.registry)
        ]
        return {
            "title": cls.__name__,
            "description": cls.__doc__.split("\n\n")[0],
            "anyOf": options,
        }


def _to_toml(v: Any) -> Any:
    if isinstance(v, tuple | list):
        return [_to_toml(x) for x in v]
    if hasattr(v, "to_dict"):
        return v.to_dict()
    return v


# --------------------------------------------------------------------- errors

#: pydantic error type -> what was expected.
_EXPECTED: dict[str, str] = {
    **dict.fromkeys(("int_type", "int_parsing", "int_from_float"), "an integer"),
    **dict.fromkeys(("float_type", "float_parsing"), "a number"),
    "finite_number": "a finite number",
    **dict.fromkeys(("bool_type", "bool_parsing"), "true or false"),
    "string_type": "a string",
    **dict.fromkeys(("tuple_type", "list_type"), "a list"),
    **dict.fromkeys(
        ("dict_type", "model_type", "dataclass_type", "model_attributes_type"), "a table"
    ),
    "none_required": "nothing",
}
#: Errors about a value of the right type (preferred over the other members of a union).
_SPECIFIC = {
    "kdrc",
    "unknown_key",
    "greater_than",
    "greater_than_equal",
    "less_than",
    "less_than_equal",
    "too_short",
    "too_long",
    "finite_number",
    "missing",
}
_PLAIN_TAGS = {"float", "int", "str", "bool", "none"}


def _is_tag(part: Any) -> bool:
    """A union member's label in a pydantic location (not a TOML key)."""
    return isinstance(part, str) and (not part.isidentifier() or part in _PLAIN_TAGS)


def _path(loc) -> str:
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif not _is_tag(part):
            out += f".{part}" if out else str(part)
    return out


def _num(x: Any) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _expected(e: Mapping) -> str:
    t, ctx = e["type"], e.get("ctx") or {}
    if t == "literal_error":
        return f"one of {ctx['expected']}"
    if t in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<"}.get(t, "<=")
        bound = next(iter(ctx.values()))  # an int bound for an integer, a float for a number
        what = "an integer" if isinstance(bound, int) else "a number"
        return f"{what} {op} {_num(bound)}"
    if t == "too_short":
        return "a non-empty list"
    if t == "list_of":
        return f"a non-empty list of {ctx['what']}"
    return _EXPECTED.get(t, e.get("msg", t).lower())


def _message(e: Mapping, alternatives: list[Mapping] | None = None) -> tuple[str, str]:
    """(key path, message) of one pydantic error (``alternatives``: its union's others)."""
    t, ctx = e["type"], e.get("ctx") or {}
    path = _path(e["loc"])
    key = ctx.get("key")
    if key:
        path = f"{path}.{key}" if path else key
    if t == "unknown_key":
        full = f"{path}.{ctx['name']}" if path else ctx["name"]
        where = f" in [{path}]" if path else ""
        return full, f"unknown key {full!r}{ctx.get('note', '')}; allowed{where}: {ctx['allowed']}"
    if t == "kdrc":
        return path, ctx["message"]
    if t == "missing":
        return path, "missing (required)"
    if alternatives:
        options = []
        for a in alternatives:
            x = _expected(a).removeprefix("one of ")
            if x not in options:
                options.append(x)
        return path, f"expected {' or '.join(options)}, {got(e.get('input'))}"
    return path, f"expected {_expected(e)}, {got(e.get('input'))}"


def _first(errors: list[Mapping]) -> tuple[str, str]:
    """The message of the first error; a union's errors are read together."""
    e = errors[0]
    loc = tuple(e["loc"])
    tag = next((i for i, p in enumerate(loc) if _is_tag(p)), None)
    if tag is None:
        return _message(e)
    head = loc[:tag]
    group = [x for x in errors if tuple(x["loc"])[:tag] == head and len(x["loc"]) > tag]
    specific = [x for x in group if x["type"] in _SPECIFIC]
    deep = [x for x in group if len(x["loc"]) > tag + 1 and not _is_tag(x["loc"][tag + 1])]
    if deep:  # the member that got furthest
        return _message(max(deep, key=lambda x: len(x["loc"])))
    if specific:
        return _message(specific[0])
    return _message(e, group)


def config_error(exc: ValidationError, source: str) -> ConfigError:
    """One :class:`ConfigError` line for the first error of a validation."""
    errors = exc.errors(include_url=False)
    path, msg = _first(errors)
    if errors[0]["type"] == "unknown_key":
        return ConfigError(f"{source}: {msg}")
    if not path:
        return ConfigError(f"{source}: {msg}")
    return ConfigError(f"{source}: {path}: {msg}")


def wrap_build(fn: Callable[[], Any], where: str, source: str) -> Any:
    """Call ``fn``; a library error becomes a :class:`ConfigError` naming ``where``."""
    try:
        return fn()
    except ConfigError:
        raise
    except KdrcError as exc:
        raise ConfigError(f"{source}: {where}: {exc}") from None
