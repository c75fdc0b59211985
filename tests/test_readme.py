"""The README stays true: its Python quick start and its ``kdrc`` command lines run.

What is run, from README.md, in the order it gives them and in one temporary
folder holding a copy of ``examples/`` (as a user in the repository would):

* every fenced ``python`` block, executed in one namespace;
* every line of every fenced ``sh`` block (``\\`` continuations joined, ``#``
  comments dropped): ``make`` lines are skipped (they set up the virtual
  environment), ``kdrc`` lines run with the ``kdrc`` command of this Python
  environment, and any other command fails the test, so that nothing in an
  ``sh`` block goes unchecked (use a ``text`` block for what cannot run here).

Sizes are reduced so the whole test takes seconds: in the Python code by the
substitutions of ``PYTHON_SIZES`` (each must apply, so that a README whose
sizes changed is noticed here instead of making the test slow), on the
command line by setting the size options of ``SHELL_SIZES`` (``--samples``,
``--rollouts``, ``--cells``; ``sweep`` runs with ``--scheduler serial``), and
in the copied problem files by shortening the horizon.  A command must exit with status 0 and
write what its ``--out`` names.  The relative links of the README and of
``docs/`` must point to files that exist.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import pytest

import kdrc

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

#: (pattern, replacement) applied to the README's Python code
PYTHON_SIZES = [
    (r"(sample_transitions\([^,]+,\s*)\d+", r"\g<1>150"),  # m
    (r"\bhorizon=\d+", "horizon=3"),
]
#: option -> reduced value, per subcommand: replaced where a README line gives the
#: option, added where it does not (so a default size cannot slip through)
SHELL_SIZES = {
    "simulate": {"--samples": "150"},
    "validate": {"--rollouts": "20", "--cells": "200"},
    "reproduce": {"--samples": "150", "--cells": "200"},
    "sweep": {"--samples": "150", "--cells": "200", "--scheduler": "serial"},  # no LocalCluster
}
#: the example problem files' horizon, in the temporary copy of examples/
TOML_HORIZON = (r"(?m)^horizon = \d+", "horizon = 3")
#: the subcommands the README's quick start must show
SUBCOMMANDS = {"simulate", "solve", "validate", "reproduce", "sweep"}

FENCE = re.compile(r"^```([\w-]*)[^\n]*\n(.*?)^```\s*$", re.MULTILINE | re.DOTALL)


def fenced_blocks(text: str) -> list[tuple[str, int, str]]:
    """(language, line number of the first code line, code) of each fenced block."""
    return [
        (m.group(1), text.count("\n", 0, m.start(2)) + 1, m.group(2)) for m in FENCE.finditer(text)
    ]


def shell_commands(code: str, first_line: int) -> list[tuple[int, str]]:
    """(README line, command) of each command of an ``sh`` block."""
    out: list[tuple[int, str]] = []
    pending, start = "", 0
    for i, line in enumerate(code.splitlines()):
        if not pending:
            start = first_line + i
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        words = shlex.split(pending + line, comments=True)
        pending = ""
        if words:
            out.append((start, shlex.join(words)))
    return out


def substitute(code: str, table: list[tuple[str, str]], used: set[str]) -> str:
    for pattern, repl in table:
        code, n = re.subn(pattern, repl, code)
        if n:
            used.add(pattern)
    return code


def kdrc_command() -> list[str]:
    exe = Path(sys.executable).with_name("kdrc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "kdrc"]


def run_env() -> dict[str, str]:
    """This process's environment, with the kdrc that this test imported first on the path."""
    pkg_parent = str(Path(kdrc.__file__).resolve().parents[1])
    path = os.environ.get("PYTHONPATH", "")
    return {
        **os.environ,
        "PYTHONPATH": pkg_parent + (os.pathsep + path if path else ""),
        "MPLBACKEND": "Agg",
        "COLUMNS": "120",
    }


def run_kdrc(line: int, command: str, cwd: Path) -> str:
    words = shlex.split(command)
    sub = words[1] if len(words) > 1 else ""
    for option, value in SHELL_SIZES.get(sub, {}).items():
        if option in words:
            words[words.index(option) + 1] = value
        else:
            words += [option, value]
    p = subprocess.run(
        kdrc_command() + words[1:],
        cwd=cwd,
        env=run_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    if p.returncode != 0:
        pytest.fail(
            f"README.md:{line}: `{command}` (run as `{shlex.join(words)}`) exited with "
            f"{p.returncode}:\n{p.stderr}{p.stdout[-2000:]}",
            pytrace=False,
        )
    if "--out" in words:
        out = cwd / words[words.index("--out") + 1]
        assert out.exists(), f"README.md:{line}: `{command}` did not write {out.name}"
    return sub


def test_readme_examples_run(tmp_path, monkeypatch):
    text = README.read_text(encoding="utf-8")
    blocks = fenced_blocks(text)
    work = tmp_path / "work"
    shutil.copytree(ROOT / "examples", work / "examples")
    for toml in (work / "examples").rglob("*.toml"):
        body, n = re.subn(*TOML_HORIZON, toml.read_text(encoding="utf-8"))
        assert n, f"{toml.relative_to(work)}: no `horizon = N` line to shorten"
        toml.write_text(body, encoding="utf-8")
    monkeypatch.chdir(work)
    namespace: dict = {"__name__": "__readme__"}
    used: set[str] = set()
    ran_python = 0
    ran: set[str] = set()
    for lang, line, code in blocks:
        if lang == "python":
            code = substitute(code, PYTHON_SIZES, used)
            # blank lines keep README line numbers in tracebacks
            try:
                exec(compile("\n" * (line - 1) + code, str(README), "exec"), namespace)
            finally:
                plt.close("all")  # the figures the quick start draws
            ran_python += 1
        elif lang == "sh":
            for cmd_line, command in shell_commands(code, line):
                program = shlex.split(command)[0]
                if program == "make":
                    continue
                assert program == "kdrc", (
                    f"README.md:{cmd_line}: `{command}` in an sh block is neither make nor kdrc; "
                    "this test cannot run it (use a text block, or teach the test)"
                )
                ran.add(run_kdrc(cmd_line, command, work))
    assert ran_python, "README.md has no python block"
    assert SUBCOMMANDS <= ran, f"README.md's sh blocks do not run {sorted(SUBCOMMANDS - ran)}"
    unused = [p for p, _ in PYTHON_SIZES if p not in used]
    assert not unused, f"size substitutions that no longer match the README: {unused}"


LINK = re.compile(r"\]\(([^)\s]+)\)")


@pytest.mark.parametrize(
    "page", [README, *sorted((ROOT / "docs").glob("*.md"))], ids=lambda p: p.name
)
def test_relative_links_exist(page):
    text = page.read_text(encoding="utf-8")
    missing = [
        target
        for target in LINK.findall(text)
        if not re.match(r"[a-z]+:", target)
        and target.split("#")[0]
        and not (page.parent / target.split("#")[0]).exists()
    ]
    assert not missing, f"{page.relative_to(ROOT)}: links to missing files {missing}"
