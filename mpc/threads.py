"""Thread limits for the work of a control loop.

Each control step is many small operations (vectors and matrices of a few hundred entries). On a
small machine numpy's and SciPy's OpenBLAS threads keep spinning after each call and stall
torch's small operations, and with other busy processes every parallel region waits for a
descheduled thread: a closed loop on a 2-core machine took 3.6-5.3 times as long with the
libraries' default threads as with one, and 6.6-8.5 times beside two busy processes
(docs/benchmarks.md, *Threads*).
"""
from __future__ import annotations

import contextlib
import threading

import torch
from threadpoolctl import threadpool_limits

from .errors import ConfigError

#: BLAS and torch threads of a closed loop (:func:`mpc.run_closed_loop`) and of the scripts by default.
LOOP_THREADS = 1


def check_threads(threads) -> int | None:
    """``threads`` as given: an int >= 1, or ``None`` (leave the libraries' threads as they are)."""
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, int) or threads < 1):
        raise ConfigError(f"threads must be an int >= 1 or None, got {threads!r}", field="threads")
    return threads


_LOCK = threading.Lock()
_held = {"depth": 0, "undo": None}                                         # the outermost block's limits


@contextlib.contextmanager
def limited_threads(n: int | None):
    """Limit BLAS (threadpoolctl) and torch to ``n`` threads inside the block (process-wide while it
    runs); ``None``: leave them as they are. Blocks nest, in one thread or across Python threads:
    the outermost one sets the limits (a script's ``--threads``) and the last to end restores what
    was there before it."""
    if check_threads(n) is None:
        yield
        return
    with _LOCK:
        if _held["depth"] == 0:
            before = torch.get_num_threads()
            limits = threadpool_limits(limits=n)
            torch.set_num_threads(n)
            _held["undo"] = (limits, before)
        _held["depth"] += 1
    try:
        yield
    finally:
        with _LOCK:
            _held["depth"] -= 1
            if _held["depth"] == 0:
                limits, before = _held["undo"]
                _held["undo"] = None
                limits.restore_original_limits()
                torch.set_num_threads(before)
