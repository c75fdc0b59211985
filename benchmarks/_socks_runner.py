"""Runs SOCKS's maximal-safety solver (gym-socks, kernel_sr_max) on data from an .npz.

Executed by benchmarks/bench_scale.py inside a throwaway virtual environment
that has gym-socks installed; it imports nothing from kdrc.

    python _socks_runner.py IN.npz OUT.npz
"""

import sys
import time
from functools import partial

import numpy as np
from gym_socks.algorithms.reach.kernel_sr_max import kernel_sr_max
from gym_socks.kernel.metrics import rbf_kernel


def main() -> None:
    src, dst = sys.argv[1], sys.argv[2]
    d = np.load(src)
    X, A, Y, T = d["states"], d["actions"], d["next_states"], d["points"]
    lower, upper = float(d["lower"]), float(d["upper"])
    horizon = int(d["horizon"])  # transitions; SOCKS counts states: horizon + 1
    sigma = float(d["sigma"])

    class Box:  # what SOCKS's indicator_fn reads from a gym.spaces.Box
        low = np.array([lower])
        high = np.array([upper])

    tube = [Box] * (horizon + 1)
    sample = list(zip(X, A, Y, strict=True))
    t0 = time.perf_counter()
    out = kernel_sr_max(
        sample,
        np.array([[0.0], [1.0]]),
        T,
        time_horizon=horizon + 1,
        constraint_tube=tube,
        target_tube=tube,
        problem="THT",
        regularization_param=float(d["regularization"]),
        kernel_fn=partial(rbf_kernel, sigma=sigma),
    )
    elapsed = time.perf_counter() - t0
    np.savez(dst, values=np.asarray(out)[0], seconds=elapsed)


if __name__ == "__main__":
    main()
