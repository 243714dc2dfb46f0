"""One thread policy for torch, numba and BLAS, chosen once per process from the cores that are free.

Torch's and numba's thread pools each start one thread per core. On a 2-core machine that is
already busy, their threads and the other work fight for the same cores, and a GA3C plan of
0.15 s takes 1.5-1.8 s (measured here). The policy:

* ``OMP_NUM_THREADS`` set by the user wins: every pool gets that many threads;
* otherwise the pools get the cores this process may run on (``os.sched_getaffinity``) minus
  the cores other processes keep busy, measured over a short window from ``/proc/stat``, and at
  least one.

:func:`apply_thread_policy` applies it once per process (later calls return the first choice),
before the first plan or training step; the CLI, the Slicer Logic and the planners call it.
"""

from __future__ import annotations

import os
import time

_APPLIED: dict = {}
SAMPLE_S = 0.05                  # the window in which other processes' load is measured


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _cpu_times() -> tuple[float, float] | None:
    try:
        with open("/proc/stat") as handle:
            fields = [float(v) for v in handle.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)
    return sum(fields), idle


def busy_cores(sample_s: float = SAMPLE_S) -> float:
    """How many cores other processes keep busy now (this process sleeps while it measures)."""
    first = _cpu_times()
    if first is None:
        return 0.0
    time.sleep(sample_s)
    second = _cpu_times()
    total = second[0] - first[0]
    if total <= 0:
        return 0.0
    return (os.cpu_count() or 1) * (1.0 - (second[1] - first[1]) / total)


def choose_threads() -> tuple[int, str]:
    """(threads per pool, why): the user's OMP_NUM_THREADS, or the free cores."""
    user = os.environ.get("OMP_NUM_THREADS", "").strip()
    if user:
        try:
            if int(user) >= 1:
                return int(user), "OMP_NUM_THREADS"
        except ValueError:
            pass
    cores = available_cores()
    busy = busy_cores()
    return max(1, min(cores, int(round(cores - busy)))), f"{cores} cores, {busy:.1f} busy with other work"


def apply_thread_policy() -> dict:
    """Set torch's, numba's and (where threadpoolctl is installed) BLAS's threads once per process.

    Returns the choice: ``{"threads": n, "reason": ...}``; later calls return the same.
    """
    if _APPLIED:
        return dict(_APPLIED)
    threads, reason = choose_threads()
    import numba
    import torch

    torch.set_num_threads(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(threads)
    except ImportError:
        pass
    _APPLIED.update(threads=threads, reason=reason)
    return dict(_APPLIED)
