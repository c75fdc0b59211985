"""Speed of the calibrated DP at paper size against the nominal DP, in the same run.

Workload: the ``defaults`` method of ``kdrc reproduce tcl`` (TCL, m = 7000 transitions,
2 actions, 18 stages, 35 output points, the library-default embedding: product kernel,
delta action kernel, bandwidth and λ by LOO), parsed and built through the library's
normal path (:func:`_tcl_workload.tcl_workload`), its ``[ambiguity]`` replaced by
``nominal`` and by ``calibrated`` (confidence 0.95).  The embedding is fitted once
(timed apart); each DP is run ``--repeats`` times, alternating, and the median is
reported, in wall-clock seconds and in the process's CPU seconds (``time.process_time``:
on a shared machine the wall clock also counts the time other jobs held the cores, so
the CPU ratio is the steadier one; both are printed, and the user-mode CPU seconds,
which leave out the kernel's time), after ``--warmup`` untimed rounds.  The warm-up
matters on this project's machines: a process's first touch of memory it has not used
before is slow there (about 7-10 ms per MB, against 0.3 ms once touched), so the first
solves of a process run up to twice as long as later ones; later solves still swing by
up to a second when the kernel's page faults of their fresh arrays are slow (the user
CPU seconds do not).
What one CLI run pays is measured apart: each method's first solve in a fresh process
(which also fills the calibrated set's Clopper–Pearson table,
:class:`kdrc.solvers.band.CPTable`, about 0.5 s).
Peak memory of each solve is traced with ``tracemalloc`` (numpy allocations included)
in one more solve of its own, untimed: tracing slows the many-allocation calibrated
solve by far more than the nominal one, which inflated the ratio of earlier runs.

``--additive`` also fits :class:`kdrc.AdditiveNoiseModel` to the same transitions and
times its nominal DP and construction (c) (``kdrc.solve_additive`` without and with
``Calibrated``), alternating with the others.

Run:  .venv/bin/python benchmarks/bench_calibrated.py [--samples 7000] [--threads 1]
      [--repeats 3] [--additive]
"""

from __future__ import annotations

import argparse
import resource
import statistics
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

from threadpoolctl import threadpool_limits

import kdrc
from _tcl_workload import tcl_workload  # benchmarks/, on sys.path when run as a script
from kdrc.control.dp import solve


def _timed(call, cpu: dict | None = None, name: str = ""):
    """``call()`` timed, untraced: wall clock; with ``cpu``, the process's CPU seconds
    into ``cpu[name]`` and its user-mode CPU seconds into ``cpu[name + " user"]`` (the
    CPU time less the kernel's, which on this project's VMs is mostly the page faults of
    freshly mapped memory and swings by a second between identical solves)."""
    t0, c0 = time.perf_counter(), time.process_time()
    u0 = resource.getrusage(resource.RUSAGE_SELF).ru_utime
    res = call()
    sec = time.perf_counter() - t0
    if cpu is not None:
        cpu.setdefault(name, []).append(time.process_time() - c0)
        user = resource.getrusage(resource.RUSAGE_SELF).ru_utime - u0
        cpu.setdefault(name + " user", []).append(user)
    return res, sec


def _peak(call) -> int:
    """Peak traced memory (bytes) of ``call()``, in a run of its own: tracing every numpy
    allocation slows a solve that makes many (the calibrated one by 0.7-1.8 s at paper
    size, the nominal one by under 0.2 s), so no timed run is traced."""
    tracemalloc.start()
    try:
        call()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _first_solve(args) -> float:
    """Seconds of the first solve (``args.first``: nominal or calibrated) in this process."""
    with threadpool_limits(args.threads), tempfile.TemporaryDirectory() as tmp:
        problem, _, points, cme, _ = tcl_workload(args.samples, args.seed, "defaults", Path(tmp))
        amb = kdrc.Nominal() if args.first == "nominal" else kdrc.Calibrated(args.confidence)
        return _timed(lambda: solve(problem, cme, amb, points=points))[1]


def _fresh(method: str, args) -> float:
    """:func:`_first_solve` in a new Python process (nothing allocated or tabulated yet)."""
    cmd = [sys.executable, __file__, "--first", method, "--samples", str(args.samples)]
    cmd += ["--seed", str(args.seed), "--threads", str(args.threads)]
    cmd += ["--confidence", str(args.confidence)]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
    return float(out.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=7000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--confidence", type=float, default=0.95)
    p.add_argument(
        "--levels", default="64", help="comma list of Calibrated.levels, each timed (default 64)"
    )
    p.add_argument(
        "--additive",
        action="store_true",
        help="also time the additive-noise model on the same transitions: its nominal DP "
        "and construction (c) (kdrc.solve_additive with Calibrated)",
    )
    p.add_argument(
        "--warmup",
        type=int,
        default=1,
        help="untimed rounds of every solve before the timed ones (default 1)",
    )
    p.add_argument("--first", default="", help=argparse.SUPPRESS)  # internal: see _fresh
    args = p.parse_args()
    if args.first:
        print(_first_solve(args))
        return
    # each method's first solve in a process of its own: what one CLI run pays
    fresh = {name: _fresh(name, args) for name in ("nominal", "calibrated")}
    with threadpool_limits(args.threads), tempfile.TemporaryDirectory() as tmp:
        problem, _, points, cme, fit_s = tcl_workload(
            args.samples, args.seed, "defaults", Path(tmp)
        )
        levels = [int(x) for x in args.levels.split(",")]
        sets = {"nominal": kdrc.Nominal()}
        for L in levels:
            sets[f"calibrated (levels={L})"] = kdrc.Calibrated(confidence=args.confidence, levels=L)
        first_name = f"calibrated (levels={levels[0]})"
        times: dict[str, list[float]] = {name: [] for name in sets}
        cpu: dict[str, list[float]] = {}
        peaks: dict[str, int] = {}
        model = None
        if args.additive:
            t0 = time.perf_counter()
            model = kdrc.AdditiveNoiseModel().fit(cme.transitions_, actions=problem.action_array)
            add_fit = time.perf_counter() - t0
            cal = kdrc.Calibrated(confidence=args.confidence)
            kdrc.solve_additive(problem, model, cal, points=points)  # fills its CP table
            for name in ("additive nominal", "additive calibrated (c)"):
                times[name] = []
        calls = {
            name: (lambda amb=amb: solve(problem, cme, amb, points=points))
            for name, amb in sets.items()
        }
        if model is not None:
            for name, spec in (("additive nominal", None), ("additive calibrated (c)", cal)):
                calls[name] = lambda spec=spec: kdrc.solve_additive(
                    problem, model, spec, points=points
                )
        for _ in range(args.warmup):
            for call in calls.values():
                res = call()
        for _ in range(args.repeats):
            for name, call in calls.items():
                out, sec = _timed(call, cpu, name)
                times[name].append(sec)
                if name == first_name:
                    res = out
        for name, call in calls.items():
            peaks[name] = _peak(call)
    med = {k: statistics.median(v) for k, v in times.items()}
    cmed = {k: statistics.median(v) for k, v in cpu.items()}
    print(
        f"TCL m = {cme.transitions_.m}, {problem.action_array.shape[0]} actions, "
        f"{problem.horizon} stages, {points.shape[0]} points, {args.threads} thread(s); "
        f"fit {fit_s:.2f} s; n_eff median {res.diagnostics['n_eff']['median']:.0f}"
    )
    for name in times:
        print(
            f"{name:>10}: median {med[name]:.2f} s over {args.repeats} "
            f"({', '.join(f'{t:.2f}' for t in times[name])}); CPU median {cmed[name]:.2f} s "
            f"({', '.join(f'{t:.2f}' for t in cpu[name])}); user CPU median "
            f"{cmed[name + ' user']:.2f} s; peak {peaks[name] / 2**20:.0f} MiB"
        )
    for name in list(sets)[1:]:
        print(
            f"ratio {name} / nominal: {med[name] / med['nominal']:.2f} (wall), "
            f"{cmed[name] / cmed['nominal']:.2f} (CPU), "
            f"{cmed[name + ' user'] / cmed['nominal user']:.2f} (user CPU); "
            f"memory ratio {peaks[name] / peaks['nominal']:.2f}"
        )
    print(
        f"first solve in a fresh process (fit, first-touch of its memory, the CP table): "
        f"nominal {fresh['nominal']:.2f} s, calibrated {fresh['calibrated']:.2f} s, "
        f"ratio {fresh['calibrated'] / fresh['nominal']:.2f}"
    )
    if args.additive:
        a, c = "additive nominal", "additive calibrated (c)"
        print(
            f"additive model: fit {add_fit:.2f} s; ratio (c) / additive nominal: "
            f"{med[c] / med[a]:.2f} (wall), {cmed[c] / cmed[a]:.2f} (CPU), "
            f"{cmed[c + ' user'] / cmed[a + ' user']:.2f} (user CPU); (c) / the "
            f"embedding's nominal DP: {med[c] / med['nominal']:.2f} (wall), "
            f"{cmed[c] / cmed['nominal']:.2f} (CPU), "
            f"{cmed[c + ' user'] / cmed['nominal user']:.2f} (user CPU)"
        )


if __name__ == "__main__":
    main()
