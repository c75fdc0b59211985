"""The generated references of the documentation site cannot drift from the code.

``docs/_ext/kdrc_docs.py`` writes the TOML reference from the problem file's JSON
Schema and the CLI reference from the typer app at every ``make docs``. These tests
run its generators (no Sphinx needed) and check them against an independent walk of
the same sources: every key a problem file accepts, and every command and option of
``kdrc``, is on the pages. They also check the pages the site's index names exist.
"""

from __future__ import annotations

import copy
import re
import sys
from pathlib import Path

import pytest

import kdrc

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
sys.path.insert(0, str(DOCS / "_ext"))

import kdrc_docs  # noqa: E402  (docs/_ext is not a package)


def key_paths(schema: dict) -> set[str]:
    """Every dotted key path of a problem-file schema: properties, through $ref,
    anyOf (the tables chosen by ``type``) and array items, walked independently of
    the generator."""
    defs = schema.get("$defs", {})
    found: set[str] = set()

    def walk(node, prefix: str, depth: int = 0) -> None:
        assert depth < 20, f"schema nested too deeply at {prefix}"
        if not isinstance(node, dict):
            return
        if "$ref" in node:
            walk(defs[node["$ref"].rsplit("/", 1)[-1]], prefix, depth + 1)
        for option in node.get("anyOf", []):
            walk(option, prefix, depth + 1)
        if isinstance(node.get("items"), dict):
            walk(node["items"], prefix, depth + 1)
        for key, sub in node.get("properties", {}).items():
            path = f"{prefix}.{key}" if prefix else key
            found.add(path)
            walk(sub, path, depth + 1)

    walk(schema, "")
    return found


def test_toml_reference_lists_every_schema_key():
    schema = kdrc.json_schema()
    paths = key_paths(schema)
    # the walk sees nested tables and every registered ambiguity set's keys
    assert {
        "data.path",
        "embedding.approximation.rank",
        "kernel.state.length_scale",
        "ambiguity.norm.kernel",
        "ambiguity.b",
        "output.grid.points",
    } <= paths
    text = kdrc_docs.toml_reference()
    # a table's key as ``table.key`` in a row, a top-level table as its [heading]
    missing = sorted(p for p in paths if f"``{p}``" not in text and f"\n[{p}]\n" not in text)
    assert not missing, f"keys of the schema missing from the TOML reference: {missing}"
    # the annotated example of kdrc.config's docstring is included
    assert 'type = "mmd-ball"' in text


def test_toml_reference_follows_the_schema():
    """A key added to the schema appears on the page (the page is not a fixed list)."""
    schema = copy.deepcopy(kdrc.json_schema())
    schema["$defs"]["GridConfig"]["properties"]["spacing_zz"] = {"type": "number"}
    text = kdrc_docs.toml_reference(schema, example="")
    assert "``output.grid.spacing_zz``" in text


def test_cli_reference_lists_every_command_and_option():
    from kdrc.cli.app import app

    names = [c.name or c.callback.__name__.replace("_", "-") for c in app.registered_commands]
    assert {"simulate", "solve", "validate", "sweep", "reproduce"} <= set(names)
    text = kdrc_docs.cli_reference()
    headings = re.findall(r"^kdrc ([\w-]+)\n=+$", text, re.MULTILINE)
    assert headings == names, f"CLI reference commands {headings}, app commands {names}"
    for name, command in kdrc_docs.cli_commands().items():
        section = text.split(f"\nkdrc {name}\n", 1)[1].split("\n.. _cli-", 1)[0]
        for param in command.params:
            if getattr(param, "hidden", False):
                continue
            for opt in param.opts:
                if opt.startswith("-"):
                    assert opt in section, f"kdrc {name}: {opt} missing from the CLI reference"
                else:
                    assert f"``{opt}" in section, f"kdrc {name}: argument {opt} missing"


def test_api_groups_cover_every_export():
    """Every name of kdrc.__all__ (but the version) gets an API page."""
    documented = {q for _, names in kdrc_docs.api_groups() for q in names}
    missing = sorted(
        n for n in kdrc.__all__ if n != "__version__" and f"kdrc.{n}" not in documented
    )
    assert not missing, f"public names without an API page: {missing}"


@pytest.mark.parametrize(
    "page", ["getting-started", "concepts", "about", "accuracy", "coverage", "benchmarks"]
)
def test_index_names_existing_pages(page):
    index = (DOCS / "index.md").read_text(encoding="utf-8")
    assert re.search(rf"^{re.escape(page)}$", index, re.MULTILINE)
    assert (DOCS / f"{page}.md").is_file()


def test_unlisted_pages_are_picked_up(tmp_path):
    (tmp_path / "index.md").write_text("```{toctree}\nlisted\n```\n", encoding="utf-8")
    for name in ("listed", "new-page"):
        (tmp_path / f"{name}.md").write_text(f"# {name}\n", encoding="utf-8")
    assert kdrc_docs._unlisted_pages(tmp_path) == ["new-page"]
