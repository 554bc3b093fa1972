"""Independent pieces of work on the cores this process may use.

- :func:`map_ordered`, threads, for a solve's pieces whose numpy, LAPACK and OpenCV calls
  release the GIL: the noise-block chunks of a whitening, of the normal equations and of the
  variance components (each its own blocks), the closed forms of a start. The caller combines
  the results in item order, so a result is bit for bit the one-thread result: no sum depends
  on which thread finished first. (The residual groups of an evaluation side by side gained
  nothing: numpy's many small steps there hold the GIL.)
- :func:`map_children`, forked processes, for per-frame detection while this process does
  other work, and :func:`map_forked` for work that holds the GIL (matplotlib's drawing).

BLAS stays on one thread in a solve (``solve.one_blas_thread``): its own threads only add
overhead on these tall, narrow products. ``FACTORCAL_THREADS=1`` runs everything in this
process, on the calling thread (e.g. to time the one-core path, or where the process shares
its cores).
"""
from __future__ import annotations

import contextlib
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
    cannot run side by side. This process and the child take the items one at a time
    (:func:`map_children` with ``here``); results must pickle. Elsewhere, or with one worker,
    or from inside a piece of :func:`map_ordered`, a plain loop."""
    import sys

    items = list(items)
    if (len(items) < 2 or workers() < 2 or not sys.platform.startswith("linux")
            or getattr(_LOCAL, "inside", False)):
        return [fn(x) for x in items]
    return map_children(fn, items, workers() - 1, chunk=1, here=True)


def map_children(fn, items, n: int, *, chunk: int = 16, done=None, meanwhile=None,
                 here: bool = False) -> list:
    """``[fn(x) for x in items]`` on n forked child processes (Linux): each takes chunks of
    ``chunk`` items from a pipe of chunk indices and sends each chunk's results back pickled
    as soon as it is done (``done(count)`` is then called here, e.g. a progress bar's update).
    Processes, not threads: this process is then free for ``meanwhile()`` (run while the
    children work, e.g. the imports of the next steps), which on a thread would hold the GIL
    the workers need (measured: threads lost more than the imports cost); with ``here`` it
    then takes chunks too.

    A failure (an error in fn, an interrupt, a child that dies) stops every child; the items
    not delivered are then done here in item order, so the first error in item order is
    raised by this process as a loop would raise it. The children write nothing else and
    leave by ``os._exit`` (no exit handlers, no buffers flushed). Where no process can be
    forked, the items are done here."""
    import queue
    import struct

    items = list(items)
    chunks = [range(s, min(s + chunk, len(items))) for s in range(0, len(items), chunk)]
    if len(chunks) > 16384:  # the pipe of indices must take them all before any is read
        return map_children(fn, items, n, chunk=-(-len(items) // 16384), done=done,
                            meanwhile=meanwhile, here=here)
    todo_r, todo_w = os.pipe()
    with os.fdopen(todo_w, "wb") as fh:  # every index before the forks
        fh.write(b"".join(struct.pack("<I", c) for c in range(len(chunks))))
    children, reads = [], []
    inbox: queue.SimpleQueue = queue.SimpleQueue()

    def take():  # the next chunk index from the pipe, or None when none is left
        got = os.read(todo_r, 4)
        return struct.unpack("<I", got)[0] if len(got) == 4 else None

    # OpenCV's worker threads are stopped before the forks and started again after: a child
    # has none of them, and one that asked for its parent's pool waited for ever (seen after
    # a solve had run OpenCV's closed forms on threads); the children are the parallel work
    with opencv_on_one_thread():
        try:
            for _ in range(n):
                read_end, write_end = os.pipe()
                try:
                    pid = os.fork()
                except OSError:  # no more processes allowed: the children so far (or none) do it
                    os.close(read_end)
                    os.close(write_end)
                    break
                if pid == 0:  # a child: take chunks until none is left, then leave
                    _child(fn, items, chunks, take, reads + [read_end], write_end)
                os.close(write_end)
                children.append(pid)
                reads.append(read_end)

            for fd in reads:  # one reader a child: its messages into the inbox, then None
                threading.Thread(target=_read_messages, args=(fd, inbox), daemon=True).start()
            reads = []
            run_meanwhile(meanwhile)
            out: list = [None] * len(items)
            got = [False] * len(items)
            failed = False
            if here:
                try:
                    while (c := take()) is not None:
                        for k in chunks[c]:
                            out[k], got[k] = fn(items[k]), True
                        if done is not None:
                            done(len(chunks[c]))
                except Exception:  # noqa: BLE001 - raised again below, in item order
                    failed = True
            os.close(todo_r)
            todo_r = None
            open_children = 0 if failed else len(children)
            while open_children:
                msg = inbox.get()
                if msg is None:
                    open_children -= 1
                    continue
                c, results = msg
                if results is None:  # a child failed: no more work is handed out
                    break
                for k, res in zip(chunks[c], results):
                    out[k], got[k] = res, True
                if done is not None:
                    done(len(results))
            _stop(children)  # those still running after a failure; the others are reaped
            children = []
            for k in range(len(items)):  # what was not delivered, in item order: the first
                if not got[k]:           # error in item order is raised here
                    out[k] = fn(items[k])
                    if done is not None:
                        done(1)
            return out
        finally:
            if todo_r is not None:
                os.close(todo_r)
            for fd in reads:
                os.close(fd)
            _stop(children)


def run_meanwhile(work) -> None:
    """``work()`` unless None (``meanwhile`` work beside the parallel work); its errors are
    left to the step that needs it (an import that fails here fails again there, with its own
    message)."""
    if work is not None:
        try:
            work()
        except Exception:  # noqa: BLE001
            pass


def _child(fn, items, chunks, take, inherited, write_end) -> None:
    """A forked child of map_children, its whole life: it closes the pipe ends it inherited
    (``inherited``), takes chunk indices (``take()``) until none is left, and sends each
    chunk's results pickled, length first, to ``write_end``: ``(chunk, results)``, or ``(chunk,
    None)`` where fn failed (then it stops). It leaves by ``os._exit``."""
    import pickle
    import struct

    code = 1
    try:
        for fd in inherited:
            os.close(fd)
        with os.fdopen(write_end, "wb") as out:
            while (c := take()) is not None:
                try:
                    results = [fn(items[k]) for k in chunks[c]]
                except BaseException:  # noqa: BLE001 - the parent does it again
                    results = None  # "failed": the parent stops every child
                data = pickle.dumps((c, results), protocol=pickle.HIGHEST_PROTOCOL)
                out.write(struct.pack("<Q", len(data)) + data)
                out.flush()
                if results is None:
                    break
        code = 0
    except BaseException:  # noqa: BLE001 - the parent does these items again
        pass
    finally:
        os._exit(code)


def _read_messages(fd: int, inbox) -> None:
    """A child's messages (as _child sends them) into ``inbox``, then None at its end."""
    import pickle
    import struct

    with os.fdopen(fd, "rb") as fh:
        while len(head := fh.read(8)) == 8:
            inbox.put(pickle.loads(fh.read(struct.unpack("<Q", head)[0])))
    inbox.put(None)


@contextlib.contextmanager
def opencv_on_one_thread():
    """``with opencv_on_one_thread():`` OpenCV's own thread pool set to one thread, and back
    after: where frames (or pieces) are already the parallel work, its threads only compete."""
    import cv2

    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(threads)


def _stop(pids) -> None:
    """Kill and reap child processes still running (an error or an interrupt here)."""
    for pid in pids:
        try:
            os.kill(pid, 9)
        except OSError:
            pass
    for pid in pids:
        try:
            os.waitpid(pid, 0)
        except OSError:
            pass
