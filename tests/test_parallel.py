"""factorcal.parallel: pieces of a solve side by side, results in item order, bit for bit the
one-thread solve."""
import os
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


def _pid_after(seconds):
    def piece(k):
        time.sleep(seconds)
        return k, os.getpid()
    return piece


def test_forked_pieces_run_in_two_processes_and_come_back_in_item_order(monkeypatch):
    monkeypatch.setenv("FACTORCAL_THREADS", "2")
    out = parallel.map_forked(_pid_after(0.1), range(6))
    assert [k for k, _ in out] == list(range(6))
    pids = {pid for _, pid in out}
    assert os.getpid() in pids and len(pids) == 2
    with pytest.raises(ChildProcessError):  # the child was waited for
        os.waitpid(-1, os.WNOHANG)


def test_what_the_child_fails_at_is_done_by_the_parent(monkeypatch):
    """A piece that fails only in the child (as anything the child cannot finish) is done
    again here: the result is complete; one that fails everywhere raises here, as the loop."""
    monkeypatch.setenv("FACTORCAL_THREADS", "2")
    parent = os.getpid()

    def piece(k):
        time.sleep(0.05)
        if os.getpid() != parent:
            raise RuntimeError("only in the child")
        return k * 10

    assert parallel.map_forked(piece, range(5)) == [0, 10, 20, 30, 40]

    def bad(k):
        time.sleep(0.05)
        if k == 3:
            raise ValueError("three")
        return k

    with pytest.raises(ValueError, match="three"):
        parallel.map_forked(bad, range(6))
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)


def test_one_worker_does_not_fork(monkeypatch):
    monkeypatch.setenv("FACTORCAL_THREADS", "1")
    assert {pid for _, pid in parallel.map_forked(_pid_after(0.0), range(4))} == {os.getpid()}


def test_the_report_is_byte_for_byte_the_one_process_report(tmp_path, monkeypatch):
    """write_report draws its figures in two processes (map_forked): the same files, byte
    for byte, as drawn in one."""
    from factorcal.report import write_diagnostics
    from factorcal.report_html import write_report
    from factorcal.result import write_result

    sol = calibrate(simulate("crosswire_tracked", tmp_path / "d", seed=0, outliers=0.1))
    files = {}
    for threads in ("1", "2"):
        monkeypatch.setenv("FACTORCAL_THREADS", threads)
        out = tmp_path / f"out{threads}"
        write_result(sol, out)
        write_diagnostics(sol, out)
        write_report(out, name="r")
        files[threads] = {p.name: p.read_bytes() for p in sorted(out.iterdir())}
    assert len([n for n in files["1"] if n.endswith(".png")]) >= 4
    assert files["1"] == files["2"]


def test_children_map_in_item_order_while_this_process_does_its_own_work():
    """map_children: the results in item order from two processes, done() counting every item,
    and meanwhile() run here while the children work (it ends before the last of them)."""
    counted, marks = [], {}

    def meanwhile():
        marks["meanwhile"] = (os.getpid(), time.perf_counter())

    def piece(k):
        time.sleep(0.02)
        return k, os.getpid(), time.perf_counter()

    out = parallel.map_children(piece, range(40), 2, chunk=3, done=counted.append,
                                meanwhile=meanwhile)
    assert [k for k, _, _ in out] == list(range(40)) and sum(counted) == 40
    assert len({pid for _, pid, _ in out}) == 2 and os.getpid() not in {p for _, p, _ in out}
    assert marks["meanwhile"][0] == os.getpid()
    assert marks["meanwhile"][1] < max(t for _, _, t in out)
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)


def test_children_stop_at_a_failure_and_the_first_error_in_item_order_is_raised_here():
    parent = os.getpid()

    def piece(k):
        time.sleep(0.01)
        if k in (7, 30):
            raise KeyError(f"item {k}")
        return k

    with pytest.raises(KeyError, match="item 7"):
        parallel.map_children(piece, range(60), 2, chunk=2)
    with pytest.raises(ChildProcessError):
        os.waitpid(-1, os.WNOHANG)

    def dies_in_a_child(k):  # a child killed outright (no message): its items done here
        if k == 5 and os.getpid() != parent:
            os.kill(os.getpid(), 9)
        return k * 2

    assert parallel.map_children(dies_in_a_child, range(20), 2, chunk=2) == \
        [k * 2 for k in range(20)]


def test_no_process_to_fork_leaves_the_work_here(monkeypatch):
    """os.fork refused (a process limit): the items are done in this process."""
    def refused():
        raise OSError(11, "Resource temporarily unavailable")

    monkeypatch.setattr(os, "fork", refused)
    ran = []
    assert parallel.map_children(lambda k: k + 1, range(10), 2, chunk=3,
                                 meanwhile=lambda: ran.append(1)) == list(range(1, 11))
    assert ran == [1]
