"""Resource guards: the memory and time of the heavy steps, estimated from sizes alone.

Every function here is pure arithmetic over sizes (no array is allocated), so a
solve can be refused before any heavy work starts.  The estimates follow the
allocations of :mod:`kdrc.embedding.cme`, :mod:`kdrc.kernels.lowrank` and
:func:`kdrc.control.dp.solve`; each function's docstring gives its formula.
Sizes are in bytes (float64: 8 bytes per number).

Symbols: ``m`` transitions, ``G`` output points, ``d`` state dimension,
``N`` horizon (transitions), ``M`` actions, ``R`` radii, ``b`` the size of
one block of the state-action Gram (with a delta action kernel and a product
kernel, one block per distinct action of the data; otherwise one block of m),
``r`` the rank of a low-rank factor.

Memory available: the override :data:`MEMORY_ENV` (``KDRC_MEMORY_LIMIT``, e.g.
``8GB``, ``500MB``, ``1.5GiB``), else the kernel's ``MemAvailable``
(``/proc/meminfo``), else ``os.sysconf('SC_AVPHYS_PAGES') × SC_PAGE_SIZE``; a
cgroup (v2) memory limit lowers it.  When none is known nothing is refused.

Time: an order-of-magnitude flop count at :data:`FLOPS_PER_SECOND`; a step
estimated above :data:`LONG_SECONDS` gets a :class:`KdrcResourceWarning`.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
import os
import re
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from kdrc.core.errors import ConfigError, KdrcResourceWarning, ResourceError

__all__ = [
    "FLOPS_PER_SECOND",
    "LONG_SECONDS",
    "MEMORY_ENV",
    "Need",
    "check",
    "dp_need",
    "factor_bytes",
    "factor_flops",
    "format_bytes",
    "format_count",
    "grid_bytes",
    "grid_size",
    "memory_available",
    "parse_size",
    "query_gram_bytes",
    "write_need",
]

#: The environment variable that overrides the memory available (a size: "8GB", "500MB").
MEMORY_ENV = "KDRC_MEMORY_LIMIT"
#: Sustained floating-point rate assumed for the time estimates (flop/s): a conservative
#: figure for numpy's BLAS on one or two cores of a laptop.  The estimates are orders of
#: magnitude, not predictions.
FLOPS_PER_SECOND = 1e9
#: A solve estimated above this many seconds (10 minutes) is warned about.
LONG_SECONDS = 600.0
#: Bytes of one float64.
F8 = 8
#: Mirrors of the defaults of the layers above (core imports nothing of kdrc but errors;
#: tests/test_resources.py checks they agree): ``kdrc.kernels.base.DEFAULT_BLOCK_BYTES``,
#: ``kdrc.kernels.lowrank.DEFAULT_MAX_RANK_FRACTION`` and ``kdrc.control.dp.DEFAULT_CACHE_BYTES``.
BLOCK_BYTES = 64 * 2**20
MAX_RANK_FRACTION = 0.25
CACHE_BYTES = 1536 * 2**20
#: The query-Gram cache a solve may take beyond :data:`CACHE_BYTES`: this fraction of the
#: available memory (:func:`cache_budget`), at most :data:`MAX_CACHE_BYTES`.
CACHE_FRACTION = 0.4
MAX_CACHE_BYTES = 16 * 2**30
#: Flops of one kernel evaluation per state dimension, plus the exponential (order of magnitude).
KERNEL_FLOPS = 20

_UNITS = {
    "": 1,
    "b": 1,
    "k": 10**3,
    "kb": 10**3,
    "m": 10**6,
    "mb": 10**6,
    "g": 10**9,
    "gb": 10**9,
    "t": 10**12,
    "tb": 10**12,
    "kib": 2**10,
    "mib": 2**20,
    "gib": 2**30,
    "tib": 2**40,
}
_SIZE = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE]([+-]?[0-9]+))?\s*([A-Za-z]*)\s*$")


def parse_size(text: str, what: str = MEMORY_ENV) -> int:
    """Parse a memory size such as ``"8GB"``, ``"500MB"``, ``"1.5GiB"`` or ``"1048576"``.

    Units (case-insensitive): none or ``B`` (bytes); ``K``/``KB``, ``M``/``MB``,
    ``G``/``GB``, ``T``/``TB`` (powers of 1000); ``KiB``, ``MiB``, ``GiB``,
    ``TiB`` (powers of 1024).

    Parameters
    ----------
    text : str
    what : str
        Named in the error message (the variable or key that gave the text).

    Returns
    -------
    int
        Bytes, at least 1.

    Raises
    ------
    ConfigError
        Not a positive size with a known unit.
    """
    hint = 'expected a size such as "8GB", "500MB" or "1.5GiB"'
    match = _SIZE.match(str(text))
    if not match or match.group(3).lower() not in _UNITS:
        raise ConfigError(f"{what}: {hint}, got {text!r}")
    number = float(match.group(1)) * 10.0 ** int(match.group(2) or 0)
    value = number * _UNITS[match.group(3).lower()]
    if not math.isfinite(value) or value < 1:
        raise ConfigError(f"{what}: {hint} (at least 1 byte), got {text!r}")
    return int(value)


def _meminfo_available(path: str = "/proc/meminfo") -> int | None:
    try:
        with open(path, encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _sysconf_available() -> int | None:
    try:
        pages, size = os.sysconf("SC_AVPHYS_PAGES"), os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None
    return int(pages) * int(size) if pages > 0 and size > 0 else None


def _cgroup_available(root: str = "/sys/fs/cgroup") -> int | None:
    try:
        with open(os.path.join(root, "memory.max"), encoding="ascii") as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open(os.path.join(root, "memory.current"), encoding="ascii") as f:
            current = int(f.read().strip())
        return max(int(limit) - current, 0)
    except (OSError, ValueError):
        return None


def memory_available() -> tuple[int | None, str]:
    """The memory a solve may use, in bytes, and where the figure comes from.

    :data:`MEMORY_ENV` when set (parsed by :func:`parse_size`); otherwise the
    smaller of ``MemAvailable`` (``/proc/meminfo``, or ``SC_AVPHYS_PAGES ×
    SC_PAGE_SIZE`` where there is no ``/proc``) and the room left under a cgroup v2
    memory limit.  ``(None, ...)`` when nothing is known.

    Raises
    ------
    ConfigError
        :data:`MEMORY_ENV` is set to something that is not a size.
    """
    env = os.environ.get(MEMORY_ENV)
    if env is not None and env.strip():
        return parse_size(env), f"{MEMORY_ENV}={env.strip()}"
    found = [v for v in (_meminfo_available() or _sysconf_available(), _cgroup_available()) if v]
    if not found:
        return None, "unknown"
    return min(found), "available"


# ------------------------------------------------------------------ formatting

_SUPERSCRIPT = str.maketrans("0123456789-", "⁰¹²³⁴⁵⁶⁷⁸⁹⁻")


def format_count(n: float) -> str:
    """A count in words: ``35``, ``100000``, ``10⁸``, ``2.5 × 10⁸`` (from 10⁶ on)."""
    if n < 10**6:
        return f"{int(n)}" if float(n).is_integer() else f"{n:.3g}"
    e = math.floor(math.log10(n))
    mant = n / 10.0**e
    power = "10" + str(e).translate(_SUPERSCRIPT)
    return power if round(mant, 2) == 1.0 else f"{mant:.2g} × {power}"


def format_bytes(n: float) -> str:
    """Bytes in decimal units: ``512 B``, ``3.2 MB``, ``80 GB``, ``1.2 × 10⁶ TB``."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            v = n / size
            if v >= 1e4:
                return f"{format_count(v)} {unit}"
            return f"{v:.2g} {unit}" if v < 10 else f"{v:.0f} {unit}"
    return f"{int(n)} B"


def format_seconds(s: float) -> str:
    """A duration in words: ``40 s``, ``12 minutes``, ``3 hours``, ``5 days``, ``2 years``."""
    for unit, size in (("years", 3.15e7), ("days", 86400.0), ("hours", 3600.0), ("minutes", 60)):
        if s >= 2 * size:
            return f"{s / size:.0f} {unit}"
    return f"{s:.0f} s"


# ------------------------------------------------------------------- estimates


def grid_size(points: Sequence[int]) -> int:
    """G, the number of points of a tensor grid with ``points[i]`` values per dimension
    (an exact integer, however large)."""
    return math.prod(int(k) for k in points)


def grid_bytes(points: int, dim: int) -> int:
    """Peak bytes of building a tensor grid of ``points`` states in ``dim`` dimensions.

    ``GridConfig.array`` makes ``dim`` meshgrid arrays of G numbers, then stacks them
    into a (G, d) array: ``2 × G × d × 8`` bytes.
    """
    return 2 * int(points) * int(dim) * F8


def factor_bytes(
    blocks: Sequence[int],
    *,
    factorization: str = "auto",
    rank: int | None = None,
    block_bytes: int = BLOCK_BYTES,
    max_rank_fraction: float = MAX_RANK_FRACTION,
) -> int:
    """Peak bytes of factorising the state-action Gram ``K_Y + λI``, block by block.

    ``factorization="dense"``: each block's Gram is built and factorised in place and
    kept, so ``8 Σ b²``, plus the row-block temporaries of building it (three arrays of
    ``block_bytes``).

    ``"auto"`` with the low-rank path's total ``rank`` r known (an approximation, or a
    fitted embedding): the factors are ``8 m r``, plus the pivoted Cholesky's work
    array of the largest block, ``8 b × ⌊max_rank_fraction · b⌋`` (reserved, filled
    one column per pivot).

    ``"auto"`` with the rank unknown (before the fit): the dense fallback, the worst
    case, ``8 Σ b²`` plus that work array of the last block, which is still held while
    the dense Gram is built (:func:`kdrc.kernels.lowrank.factorize_kernel`).
    """
    sizes = [int(b) for b in blocks]
    if not sizes:
        return 0
    temp = 3 * block_bytes
    dense = F8 * sum(b * b for b in sizes)
    if factorization == "dense":
        return dense + temp
    work = F8 * max(b * int(max_rank_fraction * b) for b in sizes)
    if rank is not None:
        return F8 * sum(sizes) * int(rank) + work
    return dense + work + temp


def factor_flops(
    blocks: Sequence[int],
    *,
    dim: int,
    factorization: str = "auto",
    rank: int | None = None,
    subsample: int = 1000,
) -> float:
    """Flops of the fit: the Gram (or its pivot columns), the factorisation and the
    automatic selection.

    Dense: ``Σ (b³/3 + KERNEL_FLOPS · d · b²)``.  Low rank of total rank r:
    ``Σ b r² + KERNEL_FLOPS · d · m r`` (pivoted Cholesky).  The selection (λ and
    bandwidth by leave-one-out on ``s = min(m, subsample)`` transitions, which fall
    into the blocks in proportion) is counted as ``6 × 9 Σ (s b / m)³`` (one symmetric
    eigendecomposition of each block per bandwidth candidate).
    """
    sizes = [int(b) for b in blocks]
    m = sum(sizes)
    s = min(m, int(subsample))
    select = 6 * 9.0 * sum((s * b / m) ** 3 for b in sizes) if m else 0.0
    if rank is not None and factorization != "dense":
        r = int(rank)
        return select + sum(b * r * r for b in sizes) + KERNEL_FLOPS * dim * m * r
    return select + sum(b**3 / 3.0 + KERNEL_FLOPS * dim * b * b for b in sizes)


def cache_budget() -> int:
    """The largest query Gram the DP keeps across its stages, in bytes.

    ``max(CACHE_BYTES, min(MAX_CACHE_BYTES, CACHE_FRACTION × memory_available()))``:
    1.5 GiB at least, and up to 40 % of the available memory (16 GiB at most), so that
    a machine with room keeps the Gram of m = 2·10⁴ transitions (3.2 GB) instead of
    rebuilding it at every stage (``benchmarks/bench_cache.py``, the 4-D CWH at
    m = 1.5·10⁴, 10 stages, one thread, in one run: 19.0 s with the 1.8 GB Gram kept
    against 94.6 s rebuilt, 5.0 ×).  :data:`MEMORY_ENV` caps it like every other
    estimate.
    """
    try:
        available, _ = memory_available()
    except Exception:  # an unparsable KDRC_MEMORY is reported by check(), not here
        return CACHE_BYTES
    if available is None:
        return CACHE_BYTES
    return int(max(CACHE_BYTES, min(MAX_CACHE_BYTES, CACHE_FRACTION * available)))


def query_gram_bytes(n: int, width: int, cache_bytes: int = CACHE_BYTES) -> int:
    """Bytes of the query Gram the DP holds: ``8 n w`` (n = m + G + support points rows,
    w = m, or the rank of the query features on the low-rank path) when it fits
    ``cache_bytes``; otherwise one block of rows at a time, ``8 w × rows`` with
    ``rows = max(2²⁶, cache_bytes / 4) / (8 w)`` (``kdrc.kernels.base.row_blocks``)."""
    full = F8 * int(n) * int(width)
    if full <= cache_bytes:
        return full
    rows = max(1, max(2**26, cache_bytes // 4) // (F8 * max(int(width), 1)))
    return F8 * min(int(n), rows) * int(width)


@dataclass(frozen=True)
class Need:
    """What one heavy step needs: bytes, flops, and the input that drives it.

    Attributes
    ----------
    key : str
        The key or argument to name (``"output.grid"``, ``"problem.horizon"``, ``"points"``).
    subject : str
        That input in words (``"10⁸ points"``).
    bytes : int
    flops : float
    detail : str
        What the memory is, in words (``"the DP's values: 11 stages × 10⁸ rows × 3 radii"``).
    seconds : float
        Time that is not arithmetic (writing files), added to ``flops`` at
        :data:`FLOPS_PER_SECOND`.
    """

    key: str
    subject: str
    bytes: int
    flops: float = 0.0
    detail: str = ""
    seconds: float = 0.0

    @property
    def time(self) -> float:
        """Estimated seconds: ``flops / FLOPS_PER_SECOND + seconds``."""
        return self.flops / FLOPS_PER_SECOND + self.seconds


def dp_need(
    m: int,
    points: int,
    horizon: int,
    actions: int,
    radii: int,
    *,
    extra: int = 0,
    width: int | None = None,
    robust: bool = True,
    other_side: bool = False,
    blocked: bool = False,
    solve_flops: float | None = None,
    worst_case_flops: float = 0.0,
    worst_case_bytes: int = 0,
    cache_bytes: int = CACHE_BYTES,
    keys: tuple[str, str, str] = ("points", "problem.horizon", "cme"),
) -> Need:
    """Bytes and flops of :func:`kdrc.control.dp.solve`, named after its driving input.

    With ``n = m + G + E`` value rows (E: an ambiguity set's own support points) and
    query-Gram width w (m, or the feature rank), the DP holds, in float64:

    - the values ``V``: ``(N+1) n R``; the decisions: ``N G R`` (int64);
    - the nominal values that break ties (``robust``): ``(N+1) n``;
    - both sides of the bounds (``other_side``): ``2 (N+1) G R``;

    and the result copies them once more (``(N+1)(n R + m) + N G R + 2 (N+1) G R``),
    so the peak is about twice that; plus the query Gram (:func:`query_gram_bytes`)
    and the per-stage Q-values of one block of rows, ``8 × rows × M × R × 8``
    (values, Q-values, both sides, the weight sums), plus what the ambiguity set holds
    across the stages, ``worst_case_bytes`` (:func:`kdrc.ambiguity.base.stage_bytes`:
    ``calibrated``'s explicit weights).

    Flops: per stage, the expectations ``2 n m M R`` (the query Gram times the
    coefficients: every action meets every transition; ``2 n m R`` when ``blocked``,
    a delta action kernel, where each action meets only its own block) and the solve
    with the factor, ``solve_flops`` per radius (default ``2 m²``, the dense factor's two
    triangular solves; ``4 m r`` on a low-rank path); a query Gram rebuilt by blocks at
    every stage adds ``KERNEL_FLOPS · n m`` per stage; an ambiguity set's own
    programmes add ``worst_case_flops`` per stage
    (:func:`kdrc.ambiguity.base.stage_flops`: ``mmd-support``'s convex programmes).

    ``keys`` names the output points, the horizon and the data; the need is named after
    the largest of (N + 1, G, m): the horizon, the points, or the data.
    """
    m, G, N, M, R, E = (int(x) for x in (m, points, horizon, actions, radii, extra))
    n = m + G + E
    w = m if width is None else int(width)
    held = (N + 1) * n * R + N * G * R
    held += (N + 1) * n if robust else 0
    held += 2 * (N + 1) * G * R if other_side else 0
    gram = query_gram_bytes(n, w, cache_bytes)
    cached = gram == F8 * n * w
    rows = n if cached else max(1, gram // (F8 * max(w, 1)))
    total = 2 * F8 * held + gram + 8 * F8 * rows * M * R + int(worst_case_bytes)
    solve = 2.0 * m * m if solve_flops is None else float(solve_flops)
    pairs = m if blocked else m * M
    per_stage = 2.0 * n * pairs * R + solve * R + (0 if cached else KERNEL_FLOPS * n * m)
    per_stage += float(worst_case_flops)
    flops = N * per_stage + KERNEL_FLOPS * n * m
    key_points, key_horizon, key_data = keys
    detail = f"{format_count(N + 1)} stages × {format_count(n)} rows × {_radii(R)}"
    biggest = max(N + 1, G, m)
    if biggest == G:
        return Need(key_points, f"{format_count(G)} points", total, flops, detail)
    if biggest == N + 1:
        return Need(key_horizon, f"{format_count(N)} stages", total, flops, detail)
    return Need(key_data, f"{format_count(m)} transitions", total, flops, detail)


#: Rates of writing a result folder (:func:`kdrc.control.store.save_result`), measured on
#: this project's 2-core machines with a horizon of 10⁴ (10⁶ rows of ``values.csv``):
#: rows of ``values.csv`` a second, and bytes a second that ``result.npz``'s compression takes.
CSV_ROWS_PER_SECOND = 5e5
NPZ_BYTES_PER_SECOND = 4e7


def write_need(
    points: int,
    horizon: int,
    radii: int,
    rows: int,
    m: int,
    dim: int,
    *,
    keys: tuple[str, str] = ("points", "problem.horizon"),
) -> Need:
    """Time of writing a result: ``values.csv`` (``R (N+1) G`` rows, at
    :data:`CSV_ROWS_PER_SECOND`) and the compressed ``result.npz`` (the values at every
    value row, ``R (N+1) n`` with the tie-break values ``(N+1) n``, the decisions
    ``N G R`` and the transitions ``m (2d + 1)``, at :data:`NPZ_BYTES_PER_SECOND`).

    The memory is the DP's (counted by :func:`dp_need`): the CSV is written a block
    of rows at a time.  Named after the larger of the horizon and the points (``keys``).
    """
    G, N, R, n = int(points), int(horizon), int(radii), int(rows)
    csv_rows = R * (N + 1) * G
    arrays = F8 * (R * (N + 1) * n + (N + 1) * n + N * G * R + int(m) * (2 * int(dim) + 1))
    seconds = csv_rows / CSV_ROWS_PER_SECOND + arrays / NPZ_BYTES_PER_SECOND
    detail = f"writing {format_count(csv_rows)} rows of values.csv and {format_bytes(arrays)}"
    if G > N + 1:
        return Need(keys[0], f"{format_count(G)} points", 0, 0.0, detail, seconds)
    return Need(keys[1], f"{format_count(N)} stages", 0, 0.0, detail, seconds)


def _radii(R: int) -> str:
    return "1 radius" if R == 1 else f"{R} radii"


# ---------------------------------------------------------------------- checks

_WARNED: contextvars.ContextVar[bool] = contextvars.ContextVar(
    "kdrc_resources_warned", default=False
)


@contextlib.contextmanager
def warned() -> Iterator[None]:
    """Inside: :func:`check` refuses but does not warn again (a caller that checked the
    whole solve already, e.g. :func:`kdrc.pipeline.solve_config`, wraps the DP in it)."""
    token = _WARNED.set(True)
    try:
        yield
    finally:
        _WARNED.reset(token)


def check(needs: Sequence[Need], *, warn: bool = True, stacklevel: int = 2) -> None:
    """Refuse a run whose steps together need more memory than is available; warn when long.

    The memory of the steps is summed (they coexist) and compared with
    :func:`memory_available`; the error names the step that needs the most.  The
    flops are summed too: above :data:`LONG_SECONDS` at :data:`FLOPS_PER_SECOND`, a
    :class:`~kdrc.core.errors.KdrcResourceWarning` names the step with the most flops.

    Raises
    ------
    ResourceError
        ``"output.grid: 10⁸ points need ≈ 35 GB (…); this machine has 23 GB available"``.
    ConfigError
        :data:`MEMORY_ENV` is not a size.
    """
    needs = [n for n in needs if n is not None]
    if not needs:
        return
    total = sum(n.bytes for n in needs)
    available, source = memory_available()
    if available is not None and total > available:
        top = max(needs, key=lambda n: n.bytes)
        detail = f" ({top.detail})" if top.detail else ""
        where = (
            f"this machine has {format_bytes(available)} available"
            if source == "available"
            else f"{source} allows {format_bytes(available)}"
        )
        raise ResourceError(
            f"{top.key}: {top.subject} need ≈ {format_bytes(total)}{detail}; {where}"
        )
    seconds = sum(n.time for n in needs)
    if warn and seconds > LONG_SECONDS and not _WARNED.get():
        top = max(needs, key=lambda n: n.time)
        flops = sum(n.flops for n in needs)
        writing = sum(n.seconds for n in needs)
        also = f", + {format_seconds(writing)} to write the result" if writing >= 1 else ""
        warnings.warn(
            f"{top.key}: {top.subject} will take roughly {format_seconds(seconds)} "
            f"(≈ {format_count(flops)} flop at {format_count(FLOPS_PER_SECOND)} flop/s{also}; "
            f"memory ≈ {format_bytes(total)})",
            KdrcResourceWarning,
            stacklevel=stacklevel + 1,
        )
