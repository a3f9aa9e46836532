"""
One BLAS thread for the package's small matrices (2 x 2 to 21 x 21, and identification's).

NumPy's and SciPy's OpenBLAS start a thread per core; on matrices this small a threaded call
costs far more than it saves, and on a loaded machine much more: ``check_pd_gains`` (64
``expm`` of 6 x 6) takes 0.38-0.68 s with OpenBLAS's default threads and 0.013-0.032 s with
one, on the shared 2-core machine (benchmarks/experiment_speed.py). ``threadpoolctl`` (a
requirement; without it the limit is skipped and only the speed differs). The libraries are
those loaded at the first use: the package's modules have imported NumPy and SciPy by then.
Identification's solver takes tens of thousands of SVDs of 100-200 x 50-100 Jacobians: on the
UR5 sample bag ``identify_model`` takes 28 s with one thread, 45 s with OpenBLAS's two.
"""

from contextlib import contextmanager
import functools
from typing import Callable, Iterator, TypeVar

try:
    from threadpoolctl import ThreadpoolController
except ImportError:  # pragma: no cover - declared in requirements.txt; optional under colcon
    ThreadpoolController = None


#: the BLAS libraries found at the first use (finding them costs milliseconds: done once)
_controller = None


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """Run the block with the process's BLAS libraries limited to one thread each."""
    global _controller
    if ThreadpoolController is None:
        yield
        return
    if _controller is None:
        _controller = ThreadpoolController()
    with _controller.limit(limits=1, user_api='blas'):
        yield


F = TypeVar('F', bound=Callable)


def on_one_blas_thread(function: F) -> F:
    """Return ``function`` run with one BLAS thread (:func:`one_blas_thread`) per call."""
    @functools.wraps(function)
    def wrapper(*args, **kwargs):
        with one_blas_thread():
            return function(*args, **kwargs)
    return wrapper  # type: ignore[return-value]


__all__ = ['one_blas_thread', 'on_one_blas_thread']
