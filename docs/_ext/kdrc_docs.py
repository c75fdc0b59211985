"""Sphinx extension: the parts of kdrc's documentation generated from the code.

* ``.. kdrc-toml-reference::`` — every table and key of a problem file, from the
  JSON Schema of :func:`kdrc.config.json_schema` (types, defaults, allowed values,
  the models' docstrings), followed by the annotated example of
  :mod:`kdrc.config`'s docstring.
* ``.. kdrc-cli-reference::`` — every ``kdrc`` command, from the click command
  that typer builds from :data:`kdrc.cli.app.app`: its help text, usage line and
  arguments and options (names, types, defaults, help).
* The API reference: at ``builder-inited`` one stub page per public name
  (``kdrc._EXPORTS``, and each subpackage's ``__all__`` names that ``kdrc`` does
  not re-export) is written to ``docs/reference/generated/`` (ignored by git), and
  ``.. kdrc-api-index::`` lists them in autosummary tables, grouped by the
  subpackage that defines them.
* Every ``docs/*.md`` page that no toctree of ``index.md`` names is appended to
  ``index.md``'s last toctree section ("More topics"), so a new page is in the
  site as soon as it exists; moving it into a section is a one-line edit of
  ``index.md``.

The text generators (:func:`toml_reference`, :func:`cli_reference`) are plain
functions of the package, so ``tests/test_docs.py`` checks that they cover every
schema key and every command without building the site.
"""

from __future__ import annotations

import importlib
import json
import re
from pathlib import Path
from typing import Any

#: the subpackages of kdrc, in the layer order of pyproject.toml's contract (low -> high)
SUBPACKAGES = (
    "core",
    "kernels",
    "solvers",
    "reference",
    "embedding",
    "ambiguity",
    "io",
    "config",
    "control",
    "pipeline",
    "distributed",
    "validation",
    "gym",
    "experiments",
    "cli",
)

_MAX_INT = 9223372036854775807  # pydantic's bound for int fields: not worth printing


# ----------------------------------------------------------------------------- RST helpers


def rst_escape(text: str) -> str:
    """Text that RST shows as it is (no markup, no references)."""
    return re.sub(r"([\\`*_|<>\[\]:])", r"\\\1", text)


def _literal(value: Any) -> str:
    """A TOML-ish literal of a JSON value, as RST inline code."""
    if isinstance(value, bool):
        text = "true" if value else "false"
    elif isinstance(value, str):
        text = json.dumps(value, ensure_ascii=False)
    else:
        text = json.dumps(value, ensure_ascii=False)
    return f"``{text}``"


def _list_table(header: list[str], rows: list[list[str]], widths: str = "auto") -> list[str]:
    out = [".. list-table::", "   :header-rows: 1", f"   :widths: {widths}", ""]
    for row in [header, *rows]:
        for j, cell in enumerate(row):
            lines = (cell or " ").splitlines() or [" "]
            out.append(("   * - " if j == 0 else "     - ") + lines[0])
            out.extend("       " + line for line in lines[1:])
    out.append("")
    return out


def _heading(text: str, level: int) -> list[str]:
    char = "=-~^"[level]
    return [text, char * len(text), ""]


def _dedent_doc(text: str) -> str:
    import inspect

    return inspect.cleandoc(text)


# ------------------------------------------------------------------------- TOML reference


class _Schema:
    """Walks kdrc's problem-file JSON Schema: references resolved, tables found."""

    def __init__(self, schema: dict):
        self.schema = schema
        self.defs = schema.get("$defs", {})

    def resolve(self, node: dict) -> dict:
        while "$ref" in node:
            name = node["$ref"].rsplit("/", 1)[-1]
            node = {**self.defs[name], **{k: v for k, v in node.items() if k != "$ref"}}
        return node

    def is_table(self, node: dict) -> bool:
        node = self.resolve(node)
        return node.get("type") == "object" and "properties" in node

    def variants(self, node: dict) -> list[dict] | None:
        """The alternatives of a table chosen by its ``type`` key, or None."""
        node = self.resolve(node)
        options = [self.resolve(o) for o in node.get("anyOf", [])]
        if options and all(
            self.is_table(o) and "const" in o["properties"].get("type", {}) for o in options
        ):
            return options
        return None

    def tables_in(self, node: dict) -> list[dict]:
        """Tables a value may be (directly, in an anyOf, or as array items)."""
        node = self.resolve(node)
        if self.is_table(node):
            return [node]
        found: list[dict] = []
        for option in node.get("anyOf", []):
            found.extend(self.tables_in(option))
        if node.get("type") == "array" and isinstance(node.get("items"), dict):
            found.extend(self.tables_in(node["items"]))
        return found

    def type_text(self, node: dict, anchor: str | None = None) -> str:
        node = self.resolve(node)
        if self.variants(node):
            kinds = ", ".join(
                _literal(v["properties"]["type"]["const"]) for v in self.variants(node)
            )
            return f"table, by ``type``: {kinds}" + (f" (see {anchor})" if anchor else "")
        if "anyOf" in node:
            return " or ".join(self.type_text(o, anchor) for o in node["anyOf"])
        if "const" in node:
            return _literal(node["const"])
        if "enum" in node:
            return "one of " + ", ".join(_literal(v) for v in node["enum"])
        kind = node.get("type")
        if kind == "object":
            return "table" + (f" (see {anchor})" if anchor else "")
        if kind == "array":
            items = node.get("items")
            inner = self.type_text(items, anchor) if isinstance(items, dict) else "values"
            size = node.get("minItems")
            return (
                f"array of {inner}"
                + (f" (at least {size})" if size and size > 1 else "")
                + (" (non-empty)" if size == 1 else "")
            )
        if kind in ("number", "integer"):
            name = "number" if kind == "number" else "integer"
            bounds = []
            if "minimum" in node:
                bounds.append(f"≥ {node['minimum']:g}")
            if "exclusiveMinimum" in node:
                bounds.append(f"> {node['exclusiveMinimum']:g}")
            if "maximum" in node and node["maximum"] != _MAX_INT:
                bounds.append(f"≤ {node['maximum']:g}")
            if "exclusiveMaximum" in node:
                bounds.append(f"< {node['exclusiveMaximum']:g}")
            return name + (f" ({', '.join(bounds)})" if bounds else "")
        if kind == "string":
            return "string" + (" (non-empty)" if node.get("minLength") else "")
        if kind == "boolean":
            return "boolean"
        return "value"


def _anchor(path: str) -> str:
    return "toml-" + re.sub(r"[^a-z0-9]+", "-", path.lower()).strip("-")


def schema_key_paths(schema: dict) -> list[str]:
    """Every key of a problem file as a dotted path (``embedding.approximation.rank``);
    the keys of a table chosen by ``type`` once per table (the union of its variants)."""
    walker = _Schema(schema)
    paths: list[str] = []

    def walk(node: dict, prefix: str) -> None:
        for table in walker.tables_in(node) or []:
            for key, sub in table["properties"].items():
                path = f"{prefix}.{key}" if prefix else key
                if path not in paths:
                    paths.append(path)
                walk(sub, path)
        variants = walker.variants(node)
        for table in variants or []:
            walk(table, prefix)

    walk(schema, "")
    return paths


def toml_reference(schema: dict | None = None, example: str | None = None) -> str:
    """RST of every table and key of a problem file (default: the package's schema and
    the annotated example in :mod:`kdrc.config`'s docstring)."""
    if schema is None:
        from kdrc.config import json_schema

        schema = json_schema()
    if example is None:
        import kdrc.config

        doc = _dedent_doc(kdrc.config.__doc__ or "")
        _, _, tail = doc.partition("Sections and keys (paths are relative to the TOML file)::")
        example = _dedent_doc(tail) if tail else ""
    walker = _Schema(schema)
    out: list[str] = []
    # tables to document, breadth first: (dotted path, node, heading level)
    queue: list[tuple[str, dict, int]] = [
        (key, node, 0) for key, node in schema["properties"].items()
    ]
    required_top = set(schema.get("required", []))
    seen: set[str] = set()
    while queue:
        path, node, level = queue.pop(0)
        if path in seen:
            continue
        seen.add(path)
        resolved = walker.resolve(node)
        top = "." not in path
        title = f"[{path}]" if top else path
        out.append(f".. _{_anchor(path)}:")
        out.append("")
        out.extend(_heading(title, min(level, 2)))
        if top:
            out.append("**Required.**" if path in required_top else "Optional.")
            out.append("")
        if resolved.get("description"):
            out.extend(_dedent_doc(resolved["description"]).splitlines())
            out.append("")
        variants = walker.variants(resolved)
        tables = variants if variants else walker.tables_in(resolved)
        for table in tables:
            if variants:
                kind = table["properties"]["type"]["const"]
                out.append(f".. rubric:: type = {json.dumps(kind)}")
                out.append("")
                if table.get("description"):
                    out.extend(_dedent_doc(table["description"]).splitlines())
                    out.append("")
            rows = []
            required = set(table.get("required", []))
            for key, sub in table["properties"].items():
                sub_path = f"{path}.{key}"
                has_tables = bool(walker.tables_in(sub))
                anchor = f":ref:`{sub_path} <{_anchor(sub_path)}>`" if has_tables else None
                default = walker.resolve(sub).get("default", sub.get("default"))
                if walker.variants(sub) or walker.is_table(sub):
                    type_text = f"table (see {anchor})"
                else:  # a value that may hold tables names them by a link to their section
                    type_text = walker.type_text(sub, anchor)
                rows.append(
                    [
                        f"``{sub_path}``",
                        type_text,
                        "required"
                        if key in required
                        else (_literal(default) if default is not None else "—"),
                        # a field's own description (docstring RST); a table's is in its section
                        _dedent_doc(sub["description"]) if sub.get("description") else "",
                    ]
                )
                if has_tables:
                    queue.append((sub_path, sub, level + 1))
            if any(row[3] for row in rows):
                out.extend(_list_table(["key", "type", "default", "notes"], rows, "25 35 15 25"))
            else:  # no field of this table has a description of its own
                rows = [row[:3] for row in rows]
                out.extend(_list_table(["key", "type", "default"], rows, "30 50 20"))
        if not tables:
            out.append(f"``{path}``: {walker.type_text(resolved)}")
            out.append("")
    if example:
        out.extend(_heading("Every section, annotated", 0))
        out.append("From the docstring of :mod:`kdrc.config`:")
        out.append("")
        out.append(".. code-block:: toml")
        out.append("")
        out.extend(("   " + line) if line.strip() else "" for line in example.splitlines())
        out.append("")
    return "\n".join(out) + "\n"


# -------------------------------------------------------------------------- CLI reference


def cli_commands() -> dict[str, Any]:
    """The click commands of ``kdrc``, by name, in the order the app registers them."""
    import typer.main

    from kdrc.cli.app import app

    group = typer.main.get_command(app)
    return dict(group.commands)


def _param_rows(command: Any, ctx: Any) -> tuple[list[list[str]], list[list[str]]]:
    """(arguments, options) as table rows: the names and metavar, and the help with
    its ``[default: ...]`` note, as ``--help`` shows them (click's help records)."""
    arguments, options = [], []
    for param in command.params:
        if getattr(param, "hidden", False):
            continue
        record = param.get_help_record(ctx)
        if record is None:
            continue
        names, help_text = record
        row = [f"``{names}``", rst_escape(" ".join(help_text.split()))]
        (arguments if param.param_type_name == "argument" else options).append(row)
    return arguments, options


def _help_paragraphs(text: str) -> list[str]:
    out: list[str] = []
    text = text.split("\f", 1)[0]
    for para in re.split(r"\n[ \t]*\n", text.strip()):
        para = para.strip("\n").replace("\b\n", "").replace("\b", "")
        if not para.strip():
            continue
        lines = para.splitlines()
        if all(re.match(r"^\s*(?:[-*•]|\d+[.)])\s", line) for line in lines):
            out.extend(
                "* " + rst_escape(re.sub(r"^\s*(?:[-*•]|\d+[.)])\s+", "", line)) for line in lines
            )
        elif lines[0][:1].isspace():
            out.append("::")
            out.append("")
            out.extend("   " + line for line in lines)
        else:
            out.append(rst_escape(" ".join(para.split())))
        out.append("")
    return out


def _context_class(group: Any) -> Any:
    """A context of the click that typer uses (typer >= 0.2x vendors its own click)."""
    return group.make_context("kdrc", [], resilient_parsing=True)


def cli_reference() -> str:
    """RST of every ``kdrc`` command: help, usage, arguments and options."""
    import typer.main

    from kdrc.cli.app import app

    group = typer.main.get_command(app)
    context = type(_context_class(group))
    root = context(group, info_name="kdrc")
    out: list[str] = []
    out.extend(_help_paragraphs(group.help or ""))
    out.append("Usage::")
    out.append("")
    out.append("   " + group.get_usage(root).removeprefix("Usage: "))
    out.append("")
    _, root_options = _param_rows(group, root)
    if root_options:
        out.extend(_list_table(["option", "help"], root_options, "30 70"))
    for name, command in cli_commands().items():
        ctx = context(command, info_name=name, parent=root)
        out.append(f".. _cli-{name}:")
        out.append("")
        out.extend(_heading(f"kdrc {name}", 0))
        out.append("::")
        out.append("")
        out.append("   " + command.get_usage(ctx).removeprefix("Usage: "))
        out.append("")
        out.extend(_help_paragraphs(command.help or ""))
        arguments, options = _param_rows(command, ctx)
        if arguments:
            out.extend(_heading("Arguments", 1))
            out.extend(_list_table(["argument", "help"], arguments, "30 70"))
        if options:
            out.extend(_heading("Options", 1))
            out.extend(_list_table(["option", "help"], options, "30 70"))
    return "\n".join(out) + "\n"


# -------------------------------------------------------------------------- API reference


def api_groups() -> list[tuple[str, list[str]]]:
    """(subpackage, public names) in layer order: ``kdrc.NAME`` for the names ``kdrc``
    exports (grouped by the subpackage that defines them), then ``kdrc.SUB.NAME`` for
    each subpackage's ``__all__`` names that ``kdrc`` does not re-export."""
    import kdrc

    groups: list[tuple[str, list[str]]] = []
    for sub in SUBPACKAGES:
        module = f"kdrc.{sub}"
        top = sorted(
            n for n, m in kdrc._EXPORTS.items() if m == module or m.startswith(module + ".")
        )
        extra = sorted(
            n
            for n in getattr(importlib.import_module(module), "__all__", [])
            if n not in kdrc._EXPORTS
        )
        names = [f"kdrc.{n}" for n in top] + [f"{module}.{n}" for n in extra]
        groups.append((module, names))
    return groups


def _stub(qualified: str) -> str:
    module, _, name = qualified.rpartition(".")
    obj = getattr(importlib.import_module(module), name)
    if isinstance(obj, type):
        directive = ".. autoclass:: " + name + "\n   :members:\n   :show-inheritance:\n"
        if issubclass(obj, BaseException):
            directive = ".. autoexception:: " + name + "\n   :show-inheritance:\n"
    elif callable(obj) and not hasattr(obj, "registered_commands"):
        directive = ".. autofunction:: " + name + "\n"
    else:
        directive = ".. autodata:: " + name + "\n   :no-value:\n"
    return f"{qualified}\n{'=' * len(qualified)}\n\n.. currentmodule:: {module}\n\n{directive}"


def write_api_stubs(outdir: Path) -> list[str]:
    """One page per public name in ``outdir`` (old pages removed); their names."""
    outdir.mkdir(parents=True, exist_ok=True)
    written = []
    for module, names in api_groups():
        page = outdir / f"{module}.rst"
        text = (
            f"{module}\n{'=' * len(module)}\n\n.. automodule:: {module}\n   :no-members:\n"
            f"   :no-index:\n"
        )
        _write_if_changed(page, text)
        written.append(page.name)
        for qualified in names:
            page = outdir / f"{qualified}.rst"
            _write_if_changed(page, _stub(qualified))
            written.append(page.name)
    for stale in outdir.glob("*.rst"):
        if stale.name not in written:
            stale.unlink()
    return written


def _write_if_changed(path: Path, text: str) -> None:
    # an unchanged file keeps its mtime, so Sphinx does not re-read it
    if not path.exists() or path.read_text(encoding="utf-8") != text:
        path.write_text(text, encoding="utf-8")


def api_index() -> str:
    out: list[str] = []
    for module, names in api_groups():
        out.extend(_heading(module, 0))
        summary = importlib.import_module(module).__doc__ or ""
        first = _dedent_doc(summary).split("\n\n", 1)[0]
        if first:
            out.extend(first.splitlines())
            out.append("")
        out.append(f"Module overview: :doc:`generated/{module}`.")
        out.append("")
        if names:
            out.append(".. autosummary::")
            out.append("")
            out.extend(f"   ~{q}" for q in names)
            out.append("")
    stubs = [module for module, _ in api_groups()] + [q for _, ns in api_groups() for q in ns]
    out.append(".. toctree::")
    out.append("   :hidden:")
    out.append("")
    out.extend(f"   generated/{s}" for s in stubs)
    out.append("")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- Sphinx hooks


def _directive(render):
    from docutils import nodes
    from docutils.statemachine import StringList
    from sphinx.util.docutils import SphinxDirective
    from sphinx.util.nodes import nested_parse_with_titles

    class Generated(SphinxDirective):
        has_content = False

        def run(self) -> list[nodes.Node]:
            text = render()
            container = nodes.container()
            source = f"<{self.name}>"
            nested_parse_with_titles(
                self.state, StringList(text.splitlines(), source=source), container
            )
            return container.children

    return Generated


def _unlisted_pages(srcdir: Path) -> list[str]:
    index = (srcdir / "index.md").read_text(encoding="utf-8")
    listed = set(re.findall(r"^\s*([\w./-]+?)(?:\.md)?\s*$", index, re.MULTILINE))
    return sorted(p.stem for p in srcdir.glob("*.md") if p.stem != "index" and p.stem not in listed)


def _source_read(app, docname: str, source: list[str]) -> None:
    if docname != "index":
        return
    pages = _unlisted_pages(Path(app.srcdir))
    if pages:
        entries = "\n".join(pages)
        source[0] += (
            "\n\n```{toctree}\n:caption: More topics\n:maxdepth: 1\n\n" + entries + "\n```\n"
        )


def _env_get_outdated(app, env, added, changed, removed) -> list[str]:
    # index.md's toctrees depend on which pages exist, and the generated references on
    # the code (which Sphinx does not track): read them again at every build
    return [
        d
        for d in ("index", "reference/toml", "reference/cli", "reference/api")
        if d in env.found_docs
    ]


def _builder_inited(app) -> None:
    write_api_stubs(Path(app.srcdir) / "reference" / "generated")


def setup(app) -> dict[str, Any]:
    app.add_directive("kdrc-toml-reference", _directive(toml_reference))
    app.add_directive("kdrc-cli-reference", _directive(cli_reference))
    app.add_directive("kdrc-api-index", _directive(api_index))
    app.connect("builder-inited", _builder_inited)
    app.connect("source-read", _source_read)
    app.connect("env-get-outdated", _env_get_outdated)
    return {"version": "1", "parallel_read_safe": True, "parallel_write_safe": True}
