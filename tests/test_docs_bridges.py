"""docs/data-bridges.md and docs/policy-format.md stay true: their Python blocks run.

Every fenced ``python`` block of data-bridges.md runs, in order, in one namespace, in
a temporary folder, with ``MINARI_DATASETS_PATH`` pointing into it (nothing is
downloaded, nothing is written outside it).  The numpy-only loader of
policy-format.md is extracted from the page and checked against
:func:`kdrc.load_policy` on exported policies of both lookup rules, in 1-D and 2-D.
"""

from __future__ import annotations

import re
import warnings
from pathlib import Path

import numpy as np
import pytest

from conftest import optional

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def python_blocks(page: Path) -> list[str]:
    """The fenced ``python`` blocks of a Markdown page, in order."""
    return re.findall(r"^```python\n(.*?)^```", page.read_text(), flags=re.S | re.M)


def test_data_bridges_page_runs(tmp_path, monkeypatch):
    for name in ("pandas", "pyarrow", "gymnasium", "minari", "xarray"):
        optional(name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    blocks = python_blocks(DOCS / "data-bridges.md")
    assert len(blocks) >= 7
    ns: dict = {"__name__": "docs_data_bridges"}
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", module="minari")  # its notes on eval_env etc.
        for i, code in enumerate(blocks):
            try:
                exec(compile(code, f"data-bridges.md block {i}", "exec"), ns)
            except Exception as exc:  # pragma: no cover - the failing block is named
                raise AssertionError(f"block {i} of data-bridges.md failed: {exc!r}") from exc
    # the blocks' own asserts ran; the simulator class of the page works as documented
    from kdrc.reference.montecarlo import monte_carlo

    sim = ns["Heater"]()
    mc = monte_carlo(sim, ns["tcl"], ns["tcl_policy"], [[20.5]], rollouts=50, seed=0)
    assert 0.0 <= mc.estimate[0] <= 1.0
    assert (tmp_path / "pendulum-policy.npz").is_file()


def loader_from_docs():
    """The ``load_policy`` function of policy-format.md's numpy-only loader."""
    blocks = [b for b in python_blocks(DOCS / "policy-format.md") if "def load_policy" in b]
    assert len(blocks) == 1
    code = blocks[0]
    assert "kdrc" not in code.replace("kdrc-policy", "").replace("kdrc policy", "")
    ns: dict = {}
    exec(compile(code, "policy-format.md loader", "exec"), ns)
    return ns["load_policy"], len(code.strip().splitlines())


@pytest.fixture(scope="module")
def policies(tmp_path_factory):
    """Exported policies: 1-D TCL (nearest), 2-D double integrator with a smooth action
    kernel (multilinear), and the same 2-D result exported nearest."""
    from kdrc import (
        Box,
        ConditionalMeanEmbedding,
        DoubleIntegrator,
        Gaussian,
        SafetyProblem,
        StateActionKernel,
        sample_transitions,
        solve,
    )
    from kdrc.reference.systems import TCL

    d = tmp_path_factory.mktemp("policies")
    tr = sample_transitions(TCL(), 150, lower=[19.0], upper=[22.0], seed=0)
    tcl = SafetyProblem(horizon=3, actions=[[0.0], [1.0]], safe_set=Box((19.0,), (22.0,)))
    r1 = solve(tcl, ConditionalMeanEmbedding().fit(tr), points=np.linspace(18, 23, 21)[:, None])
    di = DoubleIntegrator()
    tr2 = sample_transitions(di, 200, lower=[-1.0, -1.0], upper=[1.0, 1.0], seed=1)
    kernel = StateActionKernel(state=Gaussian.from_length_scale(0.3), action=Gaussian(1.0))
    acts = [[-1.0], [0.0], [1.0]]
    p2 = SafetyProblem(horizon=3, actions=acts, safe_set=Box((-1.0, -1.0), (1.0, 1.0)))
    cme2 = ConditionalMeanEmbedding(kernel=kernel, bandwidth="fixed").fit(tr2)
    r2 = solve(p2, cme2)
    axes = [np.linspace(-1, 1, 7), np.linspace(-1, 1, 5)]
    out = {
        "tcl": r1.export_policy(d / "tcl.npz"),
        "di-multilinear": r2.export_policy(d / "di.npz", grid=axes),
        "di-nearest": r2.export_policy(d / "di-n.npz", grid=axes, rule="nearest"),
    }
    return out, {"tcl": r1, "di": r2}, axes


def test_docs_loader_agrees_with_load_policy(policies):
    import kdrc

    load, lines = loader_from_docs()
    assert lines <= 40  # a loader a controller can carry
    files, _, _ = policies
    rng = np.random.default_rng(3)
    for name, path in files.items():
        ours, theirs = kdrc.load_policy(path), load(path)
        d = ours.state_dim
        lo, hi = (17.5, 23.5) if d == 1 else (-1.3, 1.3)  # beyond the grid too
        X = rng.uniform(lo, hi, size=(500, d))
        X[:40] = np.column_stack([rng.choice(a, 40) for a in ours.axes])  # grid points
        for k in range(ours.horizon):
            np.testing.assert_allclose(theirs(k, X), ours(k, X), rtol=0, atol=1e-12)
        assert ours.rule == ("nearest" if name != "di-multilinear" else "multilinear")


def test_docs_loader_refuses_an_edited_file(policies, tmp_path):
    load, _ = loader_from_docs()
    files, _, _ = policies
    f = dict(np.load(files["tcl"]))
    f["table"] = 1 - f["table"]
    np.savez(tmp_path / "edited.npz", **f)
    with pytest.raises(ValueError, match="checksum"):
        load(tmp_path / "edited.npz")
    f = dict(np.load(files["tcl"]))
    f["format_version"] = np.array(2)
    np.savez(tmp_path / "v2.npz", **f)
    with pytest.raises(ValueError, match="version 1"):
        load(tmp_path / "v2.npz")
