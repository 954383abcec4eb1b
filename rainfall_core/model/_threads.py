"""Run the model's linear algebra on one BLAS thread.

The model's matrices are small (55 x 55 per node, a few thousand rows): OpenBLAS's threads cost
more in synchronization than they gain, and on a busy 2-core machine (a server next to a
training job) they made training 3-5x slower. The limit applies to the whole process while
active, so it is taken only around training and around large inference batches.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

try:
    from threadpoolctl import ThreadpoolController
except ImportError:  # pragma: no cover - optional at run time, a declared dependency
    ThreadpoolController = None

_controller = None


@contextlib.contextmanager
def single_blas_thread() -> Iterator[None]:
    """Context manager: BLAS limited to one thread inside (no-op without threadpoolctl)."""
    global _controller
    if ThreadpoolController is None:
        yield
        return
    if _controller is None:
        _controller = ThreadpoolController()
    with _controller.limit(limits=1, user_api="blas"):
        yield
