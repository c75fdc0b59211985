"""The largest problem the resource guards let through, and its peak memory against
the estimate (issue: reliability).

Under a memory limit (``KDRC_MEMORY_LIMIT``, default 2GB here, so the run cannot take
the machine that other work shares), find by bisection the largest ``output.grid``
point count of the TCL example problem file (m transitions, 18 stages, mmd-ball with
3 radii) that :func:`kdrc.pipeline.solve_config`'s checks accept, then run that
``kdrc solve`` (fit, DP and writing the result) in a fresh process and report:

* the estimate (:mod:`kdrc.core.resources`: fit + DP + grid) against the process's
  peak resident memory (``getrusage(RUSAGE_CHILDREN).ru_maxrss``), with the baseline
  RSS of the same command on a 35-point grid measured in the same run (the
  interpreter and libraries, which the estimate does not count);
* the estimated DP and writing time against the measured solve and save seconds;
* one point more than the largest is refused, with its one line.

Run:  .venv/bin/python benchmarks/bench_guards.py [--limit 2GB] [--samples 1000]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
KDRC = [str(Path(sys.executable).with_name("kdrc"))]  # the venv's command


def _problem(directory: Path, points: int, data: Path) -> Path:
    text = (ROOT / "examples" / "tcl" / "problem.toml").read_text()
    text = text.replace('path = "tcl.csv"', f'path = "{data}"')
    text = text.replace("points = [35]", f"points = [{points}]")
    path = directory / f"p{points}.toml"
    path.write_text(text)
    return path


def _accepted(config_path: Path, limit: str) -> tuple[bool, str, float, float]:
    """Whether the checks of solve_config accept it: (ok, message, bytes, seconds)."""
    from kdrc.config import load_config
    from kdrc.core import resources
    from kdrc.core.errors import KdrcResourceWarning, ResourceError
    from kdrc.pipeline import _check_resources

    os.environ[resources.MEMORY_ENV] = limit
    config = load_config(config_path)
    tr = config.load_data()
    warnings.simplefilter("ignore", KdrcResourceWarning)  # the run's own warnings
    try:
        config.check_resources()  # the grid alone (counted below), before the data
        points = config.grid().shape[0]
        cme, ambiguity = config.build_embedding(tr), config.build_ambiguity()
        actions = config.build_problem().action_array
        seen = _check_resources(config, tr, cme, points, ambiguity, actions, writes=True)
    except ResourceError as exc:
        return False, str(exc), 0.0, 0.0
    # the grid's own array is counted by Config.check_resources; it coexists
    grid = resources.grid_bytes(points, tr.state_dim)
    return True, "", sum(n.bytes for n in seen) + grid, sum(n.time for n in seen)


def _run(config_path: Path, out: Path, limit: str) -> tuple[float, float, dict]:
    """Run kdrc solve in a fresh process: (peak RSS bytes, wall seconds, metadata)."""
    env = {**os.environ, "KDRC_MEMORY_LIMIT": limit, "OMP_NUM_THREADS": "1"}
    code = (
        "import resource, subprocess, sys; "
        f"r = subprocess.run({KDRC!r} + sys.argv[1:]); "
        "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); "
        "sys.exit(r.returncode)"
    )
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-c", code, "solve", str(config_path), "--out", str(out), "--quiet"],
        env=env,
        capture_output=True,
        text=True,
    )
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"kdrc solve failed: {proc.stderr.strip()}")
    kib = int(proc.stdout.strip().splitlines()[-1])
    meta = json.loads((out / "metadata.json").read_text())
    return kib * 1024.0, wall, meta


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--limit", default="2GB", help="KDRC_MEMORY_LIMIT for the run")
    p.add_argument("--samples", type=int, default=1000, help="m transitions")
    args = p.parse_args()
    from kdrc.core.resources import format_bytes

    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        data = d / "tcl.csv"
        simulate = ["simulate", "tcl", "--samples", str(args.samples), "--seed", "0"]
        subprocess.run([*KDRC, *simulate, "--out", str(data), "--quiet"], check=True)
        lo, hi = 35, 35
        while _accepted(_problem(d, hi, data), args.limit)[0]:
            lo, hi = hi, hi * 2
        while hi - lo > max(1, lo // 200):  # to 0.5 %
            mid = (lo + hi) // 2
            lo, hi = (mid, hi) if _accepted(_problem(d, mid, data), args.limit)[0] else (lo, mid)
        _, _, est_bytes, est_seconds = _accepted(_problem(d, lo, data), args.limit)
        refused = _accepted(_problem(d, hi, data), args.limit)[1]
        base_rss, _, _ = _run(_problem(d, 35, data), d / "small", args.limit)
        rss, wall, meta = _run(_problem(d, lo, data), d / "big", args.limit)
    print(f"limit {args.limit}, m = {args.samples}, 18 stages, mmd-ball with 3 radii")
    print(f"largest output.grid accepted: {lo} points (refused at {hi}: {refused})")
    print(
        f"memory: estimate {format_bytes(est_bytes)} + baseline RSS {format_bytes(base_rss)} "
        f"(35 points, same run) = {format_bytes(est_bytes + base_rss)}; "
        f"peak RSS {format_bytes(rss)} (ratio measured / estimated "
        f"{rss / (est_bytes + base_rss):.2f})"
    )
    print(
        f"time: estimate {est_seconds:.0f} s (fit + DP + writing); measured wall {wall:.0f} s "
        f"(fit {meta.get('fit_seconds', float('nan')):.1f} s, "
        f"solve {meta.get('solve_seconds', float('nan')):.1f} s, "
        f"save {meta.get('save_seconds', float('nan')):.1f} s)"
    )


if __name__ == "__main__":
    main()
