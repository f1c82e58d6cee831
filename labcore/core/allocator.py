"""Keep freed activation memory in the process instead of returning it to the OS.

A minibatch of 64 segments x 150 steps through a 256-wide MLP makes
activations of 5-10 MB each. glibc's ``malloc`` serves blocks that large with
``mmap`` and unmaps them on ``free``, so every forward and backward pass
page-faults its activations in again, zero-filled: on this lab's 2-core
machines that was about 15% of a training step (ReLU's forward and backward
were three times slower inside the training loop than on their own).
:func:`keep_freed_memory` raises glibc's mmap and trim thresholds (``mallopt``,
documented in ``man 3 mallopt``), so those blocks come from the heap and are
reused. PyTorch's CPU tuning guide recommends jemalloc or tcmalloc for the same
reason; ``mallopt`` needs neither an extra package nor ``LD_PRELOAD``.

Process-wide and idempotent; a no-op where the C library is not glibc. The
memory kept is at most the peak of the process's own activations.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools

M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
MMAP_THRESHOLD_MAX = 32 * 1024 * 1024
"""glibc's ceiling for ``M_MMAP_THRESHOLD`` on 64-bit systems (``DEFAULT_MMAP_THRESHOLD_MAX``)."""


@functools.cache
def keep_freed_memory() -> bool:
    """Raise glibc's mmap threshold to 32 MB and its trim threshold to 1 GB; ``True`` if it took effect."""
    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (macOS, musl, Windows)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD_MAX)) and bool(mallopt(M_TRIM_THRESHOLD, 1 << 30))
