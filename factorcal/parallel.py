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


def _forget_pool_in_child() -> None:
    """A forked child has none of its parent's threads: its pool starts afresh if it asks."""
    global _POOL, _POOL_SIZE
    _POOL, _POOL_SIZE = None, 0


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool_in_child)


def map_forked(fn, items) -> list:
    """``[fn(x) for x in items]`` shared with a forked child process (Linux, two or more
    :func:`workers`): for work that holds the GIL, e.g. matplotlib's drawing, where threads
    cannot run side by side. The two processes take the items one at a time from a pipe of
    their indices; the child sends its results back pickled (they must pickle) when it has
    no more to take. Whatever the child does not deliver (it failed, or was stopped) is done
    here afterwards, so an error is raised by this process as the loop would raise it. The
    child writes nothing else (it leaves by ``os._exit``: no exit handlers, no buffers
    flushed)."""
    import pickle
    import struct
    import sys

    items = list(items)
    if (len(items) < 2 or workers() < 2 or not sys.platform.startswith("linux")
            or getattr(_LOCAL, "inside", False) or len(items) > 16384):
        return [fn(x) for x in items]
    queue_r, queue_w = os.pipe()
    with os.fdopen(queue_w, "wb") as fh:  # every index before the fork: reads then see EOF
        fh.write(b"".join(struct.pack("<H", k) for k in range(len(items))))
    result_r, result_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: take, compute, send everything at the end
        code = 1
        try:
            os.close(result_r)
            done = []
            while len(got := os.read(queue_r, 2)) == 2:
                k = struct.unpack("<H", got)[0]
                done.append((k, fn(items[k])))
            with os.fdopen(result_w, "wb") as fh:
                fh.write(pickle.dumps(done, protocol=pickle.HIGHEST_PROTOCOL))
            code = 0
        except BaseException:  # noqa: BLE001 - the parent does these items again
            pass
        finally:
            os._exit(code)
    os.close(result_w)
    out: dict = {}
    waited = False
    with os.fdopen(queue_r, "rb", buffering=0) as queue, os.fdopen(result_r, "rb") as results:
        try:
            while len(got := queue.read(2)) == 2:
                k = struct.unpack("<H", got)[0]
                out[k] = fn(items[k])
            data = results.read()
            _, status = os.waitpid(pid, 0)
            waited = True
            if status == 0 and data:
                out.update(pickle.loads(data))
        finally:
            if not waited:  # an error or an interrupt here: the child's work is not wanted
                try:
                    os.kill(pid, 9)
                    os.waitpid(pid, 0)
                except OSError:
                    pass
    return [out[k] if k in out else fn(items[k]) for k in range(len(items))]
