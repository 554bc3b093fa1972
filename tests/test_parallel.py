"""factorcal.parallel: pieces of a solve side by side, results in item order, bit for bit the
one-thread solve."""
import pickle
import threading
import time

import pytest

from factorcal import parallel
from factorcal.datasets.rigs import simulate
from factorcal.solve import calibrate


def test_pieces_run_side_by_side_and_come_back_in_item_order(monkeypatch):
    monkeypatch.setenv("FACTORCAL_THREADS", "2")
    both = threading.Barrier(2, timeout=10)  # passes only if two pieces run at once
    seen = set()

    def piece(k):
        if k < 2:
            both.wait()
        seen.add(threading.get_ident())
        return k * k

    assert parallel.map_ordered(piece, range(9)) == [k * k for k in range(9)]
    assert len(seen) == 2 and threading.get_ident() in seen


def test_one_thread_runs_inline(monkeypatch):
    monkeypatch.setenv("FACTORCAL_THREADS", "1")
    seen = set()
    assert parallel.map_ordered(lambda k: seen.add(threading.get_ident()) or k, [3, 1]) == [3, 1]
    assert seen == {threading.get_ident()}


def test_the_first_failure_in_item_order_is_raised_once_every_piece_stopped(monkeypatch):
    monkeypatch.setenv("FACTORCAL_THREADS", "2")
    active = []

    def piece(k):
        active.append(k)
        try:
            time.sleep(0.2 if k == 1 else 0.05)
            if k == 1:
                raise ValueError("one")  # fails last, but first in item order
            if k == 2:
                raise KeyError("two")
            return k
        finally:
            active.remove(k)

    with pytest.raises(ValueError, match="one"):
        parallel.map_ordered(piece, range(6))
    assert active == []  # nothing still runs (or writes) once the caller has the error


def test_a_piece_that_maps_again_runs_its_items_inline(monkeypatch):
    monkeypatch.setenv("FACTORCAL_THREADS", "2")

    def piece(k):
        here = threading.get_ident()
        inner = parallel.map_ordered(lambda j: threading.get_ident(), range(3))
        return k, set(inner) == {here}

    assert parallel.map_ordered(piece, range(4)) == [(k, True) for k in range(4)]


def test_the_solve_is_bit_for_bit_the_one_thread_solve(tmp_path, monkeypatch):
    """The closed-form start (OpenCV's calls side by side), the whitening and the normal
    equations (noise-block chunks side by side: BLOCK_CHUNK 5 makes many) give the same bits
    on two threads as on one."""
    import factorcal.noise as noise_module

    monkeypatch.setattr(noise_module, "BLOCK_CHUNK", 5)
    d = simulate("robotic_us", tmp_path / "d", seed=3, n=60, camera=True)
    out = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("FACTORCAL_THREADS", threads)
        sol = calibrate(d)
        out[threads] = sol
    a, b = out["1"], out["2"]
    assert a.iterations == b.iterations
    # the estimates and their covariance, as bytes: equal bits, not equal to a tolerance
    assert pickle.dumps((a.values, a.covariance)) == pickle.dumps((b.values, b.covariance))
