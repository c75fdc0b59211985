"""The whole problem file (:class:`Config`): its tables, the checks across them, the builds."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field, ValidationInfo, model_validator
from pydantic.json_schema import SkipJsonSchema

from kdrc.config.models import (
    ADDITIVE_AMBIGUITY,
    SHIFT_INVARIANT,
    AmbiguityConfig,
    BoxConfig,
    DataConfig,
    EmbeddingConfig,
    KernelConfig,
    KernelTable,
    OutputConfig,
    ProblemConfig,
    default_grid,
)
from kdrc.config.specs import Section, fail, section, wrap_build
from kdrc.core.errors import ConfigError, KdrcError
from kdrc.core.transitions import Transitions
from kdrc.embedding.additive import DEFAULT_GRID_CELLS
from kdrc.embedding.cme import ConditionalMeanEmbedding
from kdrc.kernels.base import StateActionKernel

__all__ = ["Config"]


def _square(v: Any, n: int, key: str) -> tuple[tuple[float, ...], ...]:
    """An n×n matrix from a number (× I), a list (the diagonal) or a list of rows."""
    if isinstance(v, float | int):
        M = float(v) * np.eye(n)
    elif v and not isinstance(v[0], tuple):
        if len(v) != n:
            raise fail(f"expected {n} number(s) (the diagonal), got {len(v)}", key=key)
        M = np.diag(v)
    else:
        if len(v) != n or any(len(r) != n for r in v):
            shape = f"{len(v)} row(s) of length {sorted({len(r) for r in v})}"
            raise fail(f"expected an {n}×{n} matrix, got {shape}", key=key)
        M = np.array(v, dtype=float)
    return tuple(map(tuple, M.tolist()))


def _dim(v: tuple, n: int, key: str, names: str = "data.state") -> None:
    if len(v) != n:
        what = "state" if names == "data.state" else "action"
        raise fail(
            f"has dimension {len(v)}, but {names} names {n} column(s) ({what} dimension)", key=key
        )


def _box(b: BoxConfig | None, n: int, key: str) -> None:
    if b is not None:
        _dim(b.lower, n, f"{key}.lower")
        _dim(b.upper, n, f"{key}.upper")


def _kernel_dims(k: KernelTable | None, n: int, key: str) -> None:
    for name, v in k.params if k is not None else ():
        if isinstance(v, tuple) and len(v) != n:
            raise fail(
                f"has {len(v)} entries; give one number or {n} (one per dimension)",
                key=f"{key}.{name}",
            )


@section
class Config(Section):
    """A whole problem file, checked.  Build the core objects with the methods.

    ``source`` (the file's name, for messages) is not a key of the file.
    """

    data: DataConfig
    kernel: KernelConfig | None = None
    embedding: EmbeddingConfig = dataclasses.field(default_factory=EmbeddingConfig)
    problem: ProblemConfig
    ambiguity: AmbiguityConfig = dataclasses.field(default_factory=AmbiguityConfig)
    output: OutputConfig = dataclasses.field(default_factory=OutputConfig)
    source: SkipJsonSchema[Path | None] = Field(default=None, exclude=True)

    internal: ClassVar[tuple[str, ...]] = ("source",)

    @classmethod
    def prepare(cls, data: dict, context: Mapping) -> dict:
        for s in ("data", "problem"):
            if s not in data:
                raise fail("missing section (required)", key=f"[{s}]")
        kernel = data.get("kernel")
        emb = data.get("embedding", {})
        additive = isinstance(emb, dict) and emb.get("noise") == "additive"
        keep = isinstance(kernel, dict) and "state" in kernel and isinstance(emb, dict)
        if keep and not additive:
            data["embedding"] = {"bandwidth": "fixed", **emb}  # keep the kernel's bandwidth
        if context.get("source") is not None:
            data["source"] = Path(context["source"])
        return data

    @model_validator(mode="after")
    def _cross_check(self, info: ValidationInfo) -> Config:
        """Dimensions against ``data``, the approximation against the kernel, defaults
        that depend on other tables, and the problem's own checks."""
        n, p = self.state_dim, self.action_dim
        if self.kernel is not None:
            _kernel_dims(self.kernel.state, n, "kernel.state")
            _kernel_dims(self.kernel.action, p, "kernel.action")
            _kernel_dims(self.kernel.output, n, "kernel.output")
        approx = self.embedding.approximation
        st = self.kernel.state if self.kernel is not None else None
        if approx is not None and approx.type == "random-fourier" and st is not None:
            if st.type not in SHIFT_INVARIANT:
                raise fail(
                    f"random-fourier features need a shift-invariant state kernel "
                    f"({', '.join(SHIFT_INVARIANT)}); kernel.state.type is {st.type!r} "
                    '(use type = "nystrom")',
                    key="embedding.approximation",
                )
        self._check_problem(n, p)
        if self.embedding.additive:
            self._check_additive(n)
        self._check_output(n, reading=bool(info.context and "base_dir" in info.context))
        try:
            self.problem.build()  # any remaining check of the core objects
        except KdrcError as exc:
            raise fail(str(exc), key="problem") from None
        return self

    def _check_problem(self, n: int, p: int) -> None:
        pc = self.problem
        for i, a in enumerate(pc.actions):
            if len(a) != p:
                raise fail(
                    f"has length {len(a)}, but data.action names {p} column(s) (action dimension)",
                    key=f"problem.actions[{i}]",
                )
        _box(pc.safe_set, n, "problem.safe_set")
        _box(pc.target, n, "problem.target")
        s, t = pc.safe_set, pc.target
        if t is not None and not all(
            s.lower[i] <= t.lower[i] and t.upper[i] <= s.upper[i] for i in range(n)
        ):
            raise fail(
                f"must lie inside problem.safe_set {(s.lower, s.upper)}, got {(t.lower, t.upper)}",
                key="problem.target",
            )
        for key in ("x_ref", "terminal_x_ref"):
            if getattr(pc, key) is not None:
                _dim(getattr(pc, key), n, f"problem.{key}")
        for key, m in (("Q", n), ("R", p), ("terminal_Q", n)):
            if getattr(pc, key) is not None:
                sq = _square(getattr(pc, key), m, f"problem.{key}")
                object.__setattr__(pc, key, sq)

    def _check_additive(self, n: int) -> None:
        """``noise = "additive"``: no kernel, a set its grid DP takes, the grid's cells."""
        if self.kernel is not None:
            raise fail(
                "noise = 'additive' (embedding.noise) fits its own kernel-ridge mean; a "
                "[kernel] table configures the conditional mean embedding: drop one of them",
                key="kernel",
            )
        t = self.ambiguity.type
        if t not in ADDITIVE_AMBIGUITY:
            raise fail(
                f"noise = 'additive' (embedding.noise) takes ambiguity.type "
                f"{' or '.join(map(repr, ADDITIVE_AMBIGUITY))}, got {t!r} (the MMD and moment "
                "sets need the conditional mean embedding: noise = 'kernel')",
                key="ambiguity.type",
            )
        if t == "calibrated" and (n != 1 or self.problem.type == "cost"):
            raise fail(
                "calibrated with noise = 'additive' (construction (c)) certifies 1-D safety "
                f"and reach-avoid problems; this one is {n}-D {self.problem.type}: use "
                "noise = 'kernel' for it",
                key="ambiguity.type",
            )
        cells = self.embedding.cells
        if cells is None:
            if n not in DEFAULT_GRID_CELLS:
                raise fail(
                    f"missing: the additive model's grid needs cells per axis for a {n}-D "
                    f"state (defaults cover d <= {max(DEFAULT_GRID_CELLS)})",
                    key="embedding.cells",
                )
            return
        if isinstance(cells, int):
            cells = (cells,) * n
        elif len(cells) == 1:
            cells = tuple(cells) * n
        elif len(cells) != n:
            raise fail(
                f"has {len(cells)} entries; give one count or {n} (one per axis)",
                key="embedding.cells",
            )
        if any(c < 2 for c in cells):
            raise fail(f"needs at least 2 cells per axis, got {list(cells)}", key="embedding.cells")
        object.__setattr__(self.embedding, "cells", tuple(int(c) for c in cells))

    def _check_output(self, n: int, reading: bool) -> None:
        g = self.output.grid
        if g is not None:
            if isinstance(g.points, int):
                object.__setattr__(g, "points", (g.points,) * n)
            for k in ("lower", "upper", "points"):
                _dim(getattr(g, k), n, f"output.grid.{k}")
        elif reading and self.output.points is None and self.problem.safe_set is not None:
            lo, hi = (
                np.asarray(b) for b in (self.problem.safe_set.lower, self.problem.safe_set.upper)
            )
            margin = (hi - lo) / 3.0  # the safe set widened by a third of its width
            object.__setattr__(self, "output", default_grid(lo - margin, hi + margin))
        # cost without a grid: from the data's range, once the data are read

    # ------------------------------------------------------------------ builds

    @property
    def state_dim(self) -> int:
        return len(self.data.state)

    @property
    def action_dim(self) -> int:
        return len(self.data.action)

    def _where(self) -> str:
        return str(self.source or "config")

    def load_data(self) -> Transitions:
        """Read the transitions and check them against the problem's dimensions."""
        tr = self.data.load()
        self.check_data(tr)
        return tr

    def check_data(self, tr: Transitions) -> None:
        """Raise :class:`ConfigError` if the data's dimensions differ from the problem's."""
        where = self.data.path or "data"
        n, p = self.state_dim, self.action_dim
        if tr.state_dim != n:
            raise ConfigError(
                f"{where}: the data's states have dimension {tr.state_dim}, the problem file "
                f"({self._where()}) has dimension {n} (safe set, grid, data.state)"
            )
        if tr.action_dim != p:
            raise ConfigError(
                f"{where}: the data's actions have dimension {tr.action_dim}, the problem file "
                f"({self._where()}) has actions of length {p}"
            )

    def build_kernel(self, transitions: Transitions | None = None) -> StateActionKernel | None:
        """The state-action kernel, or None for the embedding's default."""
        if self.kernel is None:
            return None
        return wrap_build(lambda: self.kernel.build(transitions), "kernel", self._where())

    def _output_kernel(self):
        k = None if self.kernel is None else self.kernel.output
        return None if k is None else k.build()

    def build_embedding(self, transitions: Transitions | None = None) -> ConditionalMeanEmbedding:
        """An unfitted :class:`~kdrc.embedding.cme.ConditionalMeanEmbedding`."""
        e = self.embedding
        return ConditionalMeanEmbedding(
            kernel=self.build_kernel(transitions),
            regularization=e.regularization,
            convention=e.convention,
            bandwidth=e.bandwidth,
            normalize=e.normalize,
            selection_subsample=e.selection_subsample,
            seed=e.seed,
            approximation=wrap_build(
                e.build_approximation, "embedding.approximation", self._where()
            ),
            factorization=e.factorization,
            output_kernel=wrap_build(self._output_kernel, "kernel.output", self._where()),
        )

    def build_problem(self):
        """The problem object."""
        return wrap_build(self.problem.build, "problem", self._where())

    def build_ambiguity(self):
        """The ambiguity-set object."""
        return wrap_build(self.ambiguity.build, "ambiguity", self._where())

    def grid(self) -> np.ndarray:
        """The output points (G, n): the grid, or the rows of the points file.

        A grid too large to solve on is refused before it is built
        (:meth:`check_resources`).
        """
        self.check_resources()
        return self.output.array(self.data.state, self._where())

    def check_resources(self) -> None:
        """Refuse a grid or horizon that cannot fit in memory, from the file alone.

        Counts the grid array and the DP's value arrays over the grid points (no data:
        a lower bound; :func:`kdrc.pipeline.solve_config` checks again with the data).

        Raises
        ------
        ResourceError
            ``"output.grid: 10⁸ points need ≈ 35 GB (…); this machine has 23 GB available"``
            (the key of the largest of the horizon and the grid).
        """
        from kdrc.core import resources

        g = self.output.grid
        G = 0 if g is None else resources.grid_size(g.points)
        radii = getattr(self.build_ambiguity(), "radii", (0.0,))
        dp = resources.dp_need(
            0,
            G,
            self.problem.horizon,
            len(self.problem.actions),
            1 if isinstance(radii, str) else len(radii),
            robust=self.ambiguity.type != "nominal",
            keys=("output.grid", "problem.horizon", "data"),
        )
        N, R = self.problem.horizon + 1, 1 if isinstance(radii, str) else len(radii)
        dp = dataclasses.replace(
            dp,
            detail=f"{resources.format_count(N)} stages × {resources.format_count(G)} points × "
            f"{R} {'radius' if R == 1 else 'radii'}, before the data's rows",
        )
        grid = resources.Need(
            "output.grid",
            f"{resources.format_count(G)} points",
            resources.grid_bytes(G, self.state_dim),
            detail="the grid array",
        )
        resources.check([grid, dp], warn=False)
