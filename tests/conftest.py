import os

# Keep BLAS single-threaded per process in tests so timings and memory stay predictable
# on the 2-core CI machine; numerical results do not depend on it.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import matplotlib  # noqa: E402

matplotlib.use("Agg")
