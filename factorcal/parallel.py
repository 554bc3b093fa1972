"""Independent pieces of one solve on the cores this process may use.

A solve's heavy steps split into independent pieces whose numpy, LAPACK and OpenCV calls
release the GIL: the residual groups of an evaluation (each writes its own rows), the chunks
of noise blocks of a whitening or of the normal equations (each its own blocks), the closed
forms of a start. :func:`map_ordered` runs them on a few threads, the caller's included, and
returns the results in item order. The caller combines them in that order, so a result is
bit for bit the one-thread result: no sum depends on which thread finished first.

BLAS stays on one thread meanwhile (``solve.one_blas_thread``): its own threads only add
overhead on these tall, narrow products. ``FACTORCAL_THREADS=1`` runs everything on the calling
thread (e.g. to time the one-core path, or where the process shares its cores).
"""
from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
_POOL_LOCK = threading.Lock()
_LOCAL = threading.local()


def workers() -> int:
    """Threads a solve may use: ``FACTORCAL_THREADS`` if set (>= 1), else the cores this
    process may run on."""
    env = os.environ.get("FACTORCAL_THREADS", "").strip()
    if env:
        try:
            return max(1, int(env))
        except ValueError:
            pass  # not a number: as if unset
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _pool(n: int) -> ThreadPoolExecutor:
    """One pool of n worker threads for the process, grown if a later call wants more."""
    global _POOL, _POOL_SIZE
    with _POOL_LOCK:
        if _POOL is None or _POOL_SIZE < n:
            if _POOL is not None:
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(n, thread_name_prefix="factorcal-solve")
            _POOL_SIZE = n
        return _POOL


def map_ordered(fn, items) -> list:
    """``[fn(x) for x in items]`` with the items shared out among :func:`workers` threads (the
    caller is one of them; each takes the next item not yet taken). The first failure in item
    order is raised once every thread has stopped, so nothing still writes into the caller's
    arrays when it returns or raises. A call from inside one of its own pieces runs inline."""
    items = list(items)
    lanes = min(workers(), len(items))
    if lanes <= 1 or getattr(_LOCAL, "inside", False):
        return [fn(x) for x in items]
    out = [None] * len(items)
    order = iter(range(len(items)))
    take = threading.Lock()
    failed: list = []

    def lane():
        _LOCAL.inside = True
        try:
            while not failed:
                with take:
                    k = next(order, None)
                if k is None:
                    return
                try:
                    out[k] = fn(items[k])
                except BaseException as e:  # noqa: BLE001 - re-raised in the caller
                    failed.append((k, e))
                    return
        finally:
            _LOCAL.inside = False

    futures = [_pool(lanes - 1).submit(lane) for _ in range(lanes - 1)]
    try:
        lane()
    finally:
        for f in futures:
            f.result()
    if failed:
        raise min(failed, key=lambda kv: kv[0])[1]
    return out
