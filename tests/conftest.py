import matplotlib
import pytest
from threadpoolctl import threadpool_limits

matplotlib.use("Agg")


@pytest.fixture(autouse=True, scope="session")
def _single_threaded_blas():
    """Tests run with one BLAS thread (numpy's and scipy's OpenBLAS pools alike): on the
    2-core CI machine this keeps runtimes predictable; results do not depend on it."""
    with threadpool_limits(1):
        yield
