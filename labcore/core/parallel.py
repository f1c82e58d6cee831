"""Running independent jobs in worker processes so that an interrupt really stops them.

``concurrent.futures.ProcessPoolExecutor`` waits for every queued job when its
``with`` block is left by an exception, so an interrupt (JupyterLab's
"interrupt kernel", Ctrl-C) in the middle of a ten-minute collection let it run
to its end. This module keeps the standard library's ``multiprocessing.Pool``
(ordered ``imap`` with chunks, forked workers that inherit what the parent
built) and adds what it lacks for interactive use:

- workers ignore SIGINT, so a Ctrl-C sent to the whole process group reaches
  only the parent, which decides what to stop (no traceback per worker);
- on an interrupt, or any error, the parent terminates every worker at once
  (``Pool.terminate``), waits for them to exit, says what was stopped, and
  re-raises: nothing downstream writes a result;
- on Linux a worker is also told to die with its parent (``PR_SET_PDEATHSIG``),
  so even a parent killed by SIGKILL leaves no orphan computing on.
"""

from __future__ import annotations

import contextlib
import ctypes
import signal
import sys
from multiprocessing import get_context
from typing import Callable, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")

_PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:  # pragma: no cover - no glibc: the parent's terminate() still ends workers
        pass


def _worker_start(initializer: Callable[[], None] | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles interrupts and ends the workers
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    _die_with_parent()
    if initializer is not None:
        initializer()


def map_in_workers(
    fn: Callable[[T], R], items: Sequence[T], workers: int, *, chunksize: int = 1, desc: str = "jobs",
    progress: bool = True, initializer: Callable[[], None] | None = None,
) -> list[R]:
    """``[fn(x) for x in items]`` over ``workers`` forked processes, in order, with a progress bar.

    An interrupt (``KeyboardInterrupt``) or an error in any job terminates every
    worker within a fraction of a second and propagates after printing how many
    of the jobs had finished; ``fn`` and ``items`` must be picklable.
    """
    from labcore.core.progress import tqdm

    results: list[R] = []
    pool = get_context("fork").Pool(processes=workers, initializer=_worker_start, initargs=(initializer,))
    try:
        for result in tqdm(pool.imap(fn, items, chunksize=chunksize), total=len(items), desc=desc, disable=not progress):
            results.append(result)
    except BaseException as err:
        pool.terminate()
        pool.join()
        if isinstance(err, KeyboardInterrupt):
            print(f"interrupted: stopped {desc} after {len(results)} of {len(items)} jobs; "
                  f"its {workers} worker processes were ended and nothing was written.", file=sys.stderr, flush=True)
        raise
    pool.close()
    pool.join()
    return results


@contextlib.contextmanager
def interrupts_stop_the_process():
    """Inside the block, Ctrl-C and SIGTERM both raise ``KeyboardInterrupt``, so the same clean-up runs; the previous
    handlers come back on exit (the command line uses it; tests call the command line in-process).

    SIGINT is set explicitly because a process started in the background by a shell (``cmd &``, CI runners) inherits
    it *ignored*, and Python then installs no ``KeyboardInterrupt`` handler of its own.
    """

    def on_sigterm(signum, frame):  # noqa: ARG001 - signal handler signature
        raise KeyboardInterrupt(f"signal {signal.Signals(signum).name}")

    previous_term = signal.signal(signal.SIGTERM, on_sigterm)
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous_term)
        signal.signal(signal.SIGINT, previous_int)
