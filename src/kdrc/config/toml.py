"""Reading and writing problem files: TOML text <-> :class:`~kdrc.config.Config`."""

from __future__ import annotations

import os
import tomllib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import tomli_w
from pydantic import TypeAdapter, ValidationError

from kdrc.config.problem_file import Config
from kdrc.config.specs import config_error
from kdrc.core.errors import ConfigError

__all__ = ["config_to_dict", "config_to_toml", "json_schema", "load_config", "parse_config"]

_ADAPTER: TypeAdapter[Config] = TypeAdapter(Config)


def parse_config(
    doc: Mapping, *, base_dir: str | os.PathLike | None = None, source: str | None = None
) -> Config:
    """Check a parsed problem file (a dict) and build its :class:`Config`.

    Parameters
    ----------
    doc : mapping
        The TOML document as a dict.
    base_dir : path-like, optional
        Folder that relative data paths are relative to (default: the
        current folder).
    source : str, optional
        Name of the file, for error messages.

    Raises
    ------
    ConfigError
        One line: the file, the key path (``problem.safe_set.lower``), what was
        given and what is allowed.
    """
    base = Path(base_dir) if base_dir is not None else Path.cwd()
    doc = dict(doc) if isinstance(doc, Mapping) else doc
    try:
        return _ADAPTER.validate_python(doc, context={"base_dir": base, "source": source})
    except ValidationError as exc:
        raise config_error(exc, source or "config") from None
    except RecursionError:
        raise ConfigError(f"{source or 'config'}: values nested too deeply") from None


def load_config(path: str | os.PathLike) -> Config:
    """Read and check a TOML problem file.

    Raises
    ------
    ConfigError
        The file does not exist, is not valid TOML, has an unknown key, a
        value of the wrong type, or inconsistent dimensions.
    """
    path = Path(path)
    try:
        text = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: problem file does not exist") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        doc = tomllib.loads(text.decode("utf-8-sig"))  # a leading BOM is fine, as in CSV
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: invalid TOML: {exc}") from None
    except RecursionError:  # tomllib recurses into nested arrays and inline tables
        raise ConfigError(f"{path}: invalid TOML: arrays or tables nested too deeply") from None
    return parse_config(doc, base_dir=path.resolve().parent, source=str(path))


def config_to_dict(config: Config, *, relative_to: str | os.PathLike | None = None) -> dict:
    """The config as a TOML-ready dict (every key explicit; TOML has no null, so keys
    whose value is None are left out).

    Parameters
    ----------
    relative_to : path-like, optional
        Folder the file paths (``data.path``, ``output.points``) are written
        relative to (the folder the TOML file will live in); absolute when None
        or when no relative path exists.
    """
    out: dict[str, Any] = _ADAPTER.dump_python(
        config, mode="json", exclude_none=True, context={"relative_to": relative_to}
    )
    if not out.get("output"):
        out.pop("output", None)
    return out


def config_to_toml(config: Config, *, relative_to: str | os.PathLike | None = None) -> str:
    """The config as TOML text (written with ``tomli_w``); :func:`parse_config` reads it back."""
    return tomli_w.dumps(config_to_dict(config, relative_to=relative_to))


def json_schema() -> dict:
    """The JSON Schema of a problem file (generated from the declared models; the
    ambiguity sets are those registered in :data:`kdrc.ambiguity.AMBIGUITY_SETS` now).

    ``docs/problem.schema.json`` is this schema, for editors that check TOML
    against a JSON Schema.
    """
    schema = _no_null(_ADAPTER.json_schema(mode="validation"))
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": "kdrc problem file",
        **{k: v for k, v in schema.items() if k != "title"},
    }


def _no_null(node: Any) -> Any:
    """The schema without ``null``: TOML has none (an optional key is left out)."""
    if isinstance(node, list):
        return [_no_null(x) for x in node]
    if not isinstance(node, dict):
        return node
    out = {k: _no_null(v) for k, v in node.items() if not (k == "default" and v is None)}
    if "anyOf" in out:
        options = [o for o in out["anyOf"] if o != {"type": "null"}]
        if len(options) == 1:
            del out["anyOf"]
            out = {**options[0], **out}
        else:
            out["anyOf"] = options
    return out
