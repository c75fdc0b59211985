"""The scale benchmark table (issue: scale) — run by ``make bench``.

Everything is measured in this one run, on this machine; ratios are the claim.

1. exact vs low-rank at m = 7000 (TCL, N(0, 0.4²) noise, 18 transitions, radii
   {0, 0.01, 0.05}, 35 points on [18, 23]): fit + solve time of the dense exact
   path (one O(m³) Cholesky per matrix), of the default exact path (rank-revealing,
   exact to 1e-8) and of Nyström (rank ≤ 500), and the largest value difference.
2. the low-rank path at m = 10⁴, 10⁵, 10⁶ (each in a fresh process: wall time and
   peak resident memory), so the growth is visible.
3. serial vs dask with 2 workers (benchmarks/bench_scale_dask.py).
4. SOCKS (the PyPI package gym-socks, in a separate throwaway venv) against kdrc on
   the same data, horizon and test points: time ratio and both errors against the
   exact ground truth.  Skipped, with the reason, if gym-socks cannot be installed.

Run:  .venv/bin/python benchmarks/bench_scale.py [--skip-socks] [--skip-dask] [--max-m 1000000]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import stats
from threadpoolctl import threadpool_limits

HERE = Path(__file__).resolve().parent
GRID = np.linspace(18.0, 23.0, 35)[:, None]


def _setup(m: int, seed: int = 0):
    import kdrc

    system = kdrc.TCL(noise=stats.norm(0.0, 0.4))
    data = kdrc.sample_transitions(system, m, lower=[19], upper=[22], seed=seed)
    problem = kdrc.SafetyProblem(
        horizon=18, actions=[[0.0], [1.0]], safe_set=kdrc.Box((19.0,), (22.0,))
    )
    return kdrc, system, data, problem


def _fit_solve(kdrc, data, problem, **cme_kwargs):
    cme = kdrc.ConditionalMeanEmbedding(
        kdrc.StateActionKernel(kdrc.Gaussian(100.0), kdrc.Delta()), **cme_kwargs
    )
    t0 = time.perf_counter()
    cme.fit(data)
    res = kdrc.solve(problem, cme, kdrc.MMDBall((0.0, 0.01, 0.05)), points=GRID)
    return res, time.perf_counter() - t0, cme


def exact_vs_lowrank(threads: int) -> list[str]:
    kdrc, _, data, problem = _setup(7000)
    out = []
    with threadpool_limits(threads):
        dense, t_dense, _ = _fit_solve(kdrc, data, problem, factorization="dense")
        auto, t_auto, c_auto = _fit_solve(kdrc, data, problem)
        low, t_low, c_low = _fit_solve(kdrc, data, problem, approximation=kdrc.Nystrom(500))
    d_auto = np.max(np.abs(auto.values - dense.values))
    d_low = np.max(np.abs(low.values - dense.values))
    out.append("1. exact vs low-rank, m = 7000, 3 radii, 18 transitions (fit + solve)")
    out.append(f"   dense exact        {t_dense:7.2f} s   (reference)")
    out.append(
        f"   exact (rank {c_auto.rank_:>4})  {t_auto:7.2f} s   "
        f"dense/this = {t_dense / t_auto:6.1f}x   max |Δv| = {d_auto:.1e}"
    )
    out.append(
        f"   Nyström (rank {c_low.rank_:>3}) {t_low:7.2f} s   dense/this = {t_dense / t_low:6.1f}x"
        f"   exact/this = {t_auto / t_low:5.1f}x   max |Δv| = {d_low:.1e}"
    )
    return out


def _lowrank_child(m: int, threads: int, q) -> None:
    kdrc, _, data, problem = _setup(m)
    with threadpool_limits(threads):
        t0 = time.perf_counter()
        res, _, cme = _fit_solve(kdrc, data, problem, approximation=kdrc.Nystrom(500))
        total = time.perf_counter() - t0
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    q.put((m, total, rss, cme.rank_, float(res.values[0, 0, 17])))


def lowrank_growth(max_m: int, threads: int) -> list[str]:
    ctx = mp.get_context("spawn")
    out = ["2. low-rank path (Nyström rank ≤ 500), fit + solve, fresh process each"]
    base = None
    for m in [10**4, 10**5, 10**6]:
        if m > max_m:
            continue
        q = ctx.Queue()
        p = ctx.Process(target=_lowrank_child, args=(m, threads, q))
        p.start()
        m_, t, rss, rank, v = q.get()
        p.join()
        base = base or t
        out.append(
            f"   m = {m_:>8}  {t:7.2f} s  ({t / base:6.1f}x the m = 10⁴ time)  "
            f"peak RSS {rss / 2**30:5.2f} GB  rank {rank}  v0(20.5 °C) = {v:.3f}"
        )
    out.append("   targets at m = 10⁶: < 60 s wall, < 4 GB peak")
    return out


def dask_rows() -> list[str]:
    sys.path.insert(0, str(HERE))
    import bench_scale_dask

    rows = bench_scale_dask.run(repeat=2)
    out = ["3. serial (1 BLAS thread per task) vs dask LocalCluster (2 workers × 1 thread)"]
    for r in rows:
        out.append(
            f"   {r['job']:<52} serial {r['serial_1thread_s']:6.2f} s  "
            f"dask {r['dask_warm_s']:6.2f} s  "
            f"serial/dask = {r['ratio_serial1_over_dask']:4.2f}x  identical: {r['identical']}"
        )
    out.append(f"   load average now {os.getloadavg()[0]:.2f} (the ratio needs idle cores)")
    return out


def _socks_python(venv: Path) -> tuple[Path | None, str]:
    py = venv / "bin" / "python"
    if py.exists():
        ok = subprocess.run([str(py), "-c", "import gym_socks"], capture_output=True)
        if ok.returncode == 0:
            return py, ""
    try:
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, capture_output=True)
        r = subprocess.run(
            [str(py), "-m", "pip", "install", "-q", "gym-socks"], capture_output=True, text=True
        )
        if r.returncode != 0:
            return None, r.stderr.strip().splitlines()[-1] if r.stderr else "pip failed"
    except (OSError, subprocess.CalledProcessError) as exc:
        return None, str(exc)
    return py, ""


def socks_rows(venv: Path, m: int, threads: int) -> list[str]:
    out = [f"4. SOCKS kernel_sr_max vs kdrc, same data (m = {m}), horizon 18, 35 test points"]
    py, why = _socks_python(venv)
    if py is None:
        return [*out, f"   skipped: gym-socks could not be installed ({why})"]
    kdrc, system, data, problem = _setup(m)
    truth = kdrc.grid_dp(system, problem, 19.0, 22.0, cells=3000).value(GRID)
    inside = problem.safe_set.contains(GRID)
    with threadpool_limits(threads):
        ours, t_ours, cme = _fit_solve(kdrc, data, problem)
    gamma = float(np.atleast_1d(cme.kernel_.state.gamma)[0])
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(
            src,
            states=data.states,
            actions=data.actions,
            next_states=data.next_states,
            points=GRID,
            lower=19.0,
            upper=22.0,
            horizon=18,
            sigma=1.0 / np.sqrt(2.0 * gamma),  # the same state kernel kdrc selected
            regularization=cme.lambda_eff_ / m,  # SOCKS uses (K + λ m I)
        )
        env = {**os.environ, "OMP_NUM_THREADS": str(threads), "OPENBLAS_NUM_THREADS": str(threads)}
        r = subprocess.run(
            [str(py), str(HERE / "_socks_runner.py"), str(src), str(dst)],
            capture_output=True,
            text=True,
            env=env,
        )
        if r.returncode != 0:
            return [*out, f"   SOCKS failed: {r.stderr.strip().splitlines()[-1]}"]
        res = np.load(dst)
        v_socks, t_socks = res["values"], float(res["seconds"])
    e_ours = np.mean(np.abs(ours.values[0, 0] - truth)[inside])
    e_socks = np.mean(np.abs(v_socks - truth)[inside])
    out.append(
        f"   kdrc (defaults; SOCKS given the same γ = {gamma:.3g} and λ)  {t_ours:6.2f} s  "
        f"MAE in S {e_ours:.4f}   (kdrc solves 3 radii, SOCKS 1)"
    )
    out.append(f"   SOCKS{' ' * 45}{t_socks:6.2f} s  MAE in S {e_socks:.4f}")
    out.append(f"   time ratio SOCKS/kdrc = {t_socks / t_ours:.1f}x")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--max-m", type=int, default=10**6)
    p.add_argument("--skip-dask", action="store_true")
    p.add_argument("--skip-socks", action="store_true")
    p.add_argument(
        "--socks-venv", type=Path, default=Path(tempfile.gettempdir()) / "kdrc-socks-venv"
    )
    p.add_argument("--socks-samples", type=int, default=7000)
    args = p.parse_args()
    print(f"kdrc scale benchmark, {os.cpu_count()} cores, BLAS threads {args.threads}\n")
    sections = [
        lambda: exact_vs_lowrank(args.threads),
        lambda: lowrank_growth(args.max_m, args.threads),
    ]
    if not args.skip_dask:
        sections.append(dask_rows)
    if not args.skip_socks:
        sections.append(lambda: socks_rows(args.socks_venv, args.socks_samples, args.threads))
    for section in sections:
        print("\n".join(section()) + "\n", flush=True)


if __name__ == "__main__":
    main()
