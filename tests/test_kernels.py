"""The compiled row kernels (factors._kernels) against the numpy formulas they replace.

Each kernel is held to its factor's numpy reference row by row (values, Jacobians, validity),
on realistic rows, on the degenerate ones (parallel wires, corners behind the camera, NaN and
inf inputs, a spacing that is no scanner's, intrinsics that are not finite) and, for the pose
loop, at every angle regime of SO(3)'s log (series near 0, the near-pi branch, exactly pi);
the noise blocks' Cholesky kernel to numpy's factor and inverse; then the engine with kernels
against the engine without, and whole solves: the issue's bar, the same estimates to 1e-9
relative, the same covariances to 1e-6.
"""

from __future__ import annotations

import numpy as np
import pytest

from factorcal.dataset import load_dataset
from factorcal.datasets.rigs import simulate
from factorcal.engine import Problem
from factorcal.factors import _geometry, _kernels, camera_corner, pose_loop, us_wire
from factorcal.solve import calibrate
from test_engine import moved_start
from test_factors import (K_CAMERA, LOG_TEST_ANGLES_RAD, N_CAMERA_VIEWS, NEAR_PI_OFFSETS_RAD,
                          SPACING_M_PER_PX, camera_scene, poses_with_angles, us_wire_scene)

#: kernel against numpy, relative to each entry's size (and 1): the same operations, with
#: sums in another order (measured about 1e-15 row by row)
KERNEL_ATOL = 1e-12
#: ... and in the engine, whose products reach each row in another order too (the bound
#: test_engine holds the solver's walk to against the reference walk; measured 2e-11 on
#: robotic_us, whose J w.r.t. the pixel spacing has entries of 6e5)
ENGINE_ATOL = 1e-10
#: the issue's bar for a solve with kernels against one without
ESTIMATE_RTOL = 1e-9
COVARIANCE_RTOL = 1e-6


def _close(got, ref, what, atol=KERNEL_ATOL):
    err = float(np.max(np.abs(got - ref) / (1.0 + np.abs(ref)), initial=0.0))
    assert err < atol, f"{what}: {err:.2e}"


def _numpy_path(mod, R, t, time_of_row, data, params):
    """The engine's numpy path for a point factor ``mod``: move its target points by the chain
    of each row's time, measure, then the left Jacobian: r, J_left, J_par, valid."""
    q = {name: _geometry.transform(R[time_of_row], t[time_of_row], data[name])
         for name in mod.TARGET_POINTS}
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        r, J_q, J_par, valid = mod.measure(q, data, params)
        J_left = _geometry.left_jacobian(q, J_q)
    J_left[~valid] = 0.0  # measure zeroes J_q there; a NaN point would still spread through q
    return r, J_left, J_par, valid


def _wire_numpy(R, t, time_of_row, a, b, uv, spacing):
    r, J_left, J_par, valid = _numpy_path(us_wire, R, t, time_of_row,
                                          {"a": a, "b": b, "uv": uv}, {"spacing": spacing})
    return r, J_left, J_par["spacing"], valid


def _degenerate_wires(seed):
    """us_wire_scene's rows, 4 to a time, with rows that no wire can measure."""
    R, t, a, b, _, uv = us_wire_scene(seed, n=24)
    a, b = a.copy(), b.copy()
    b[3] = a[3]  # a == b
    R5, t5 = R[4], t[4]  # row 5's time is row 4's
    b[5] = R5.T @ (R5 @ a[5] + t5 + [0.03, 0.01, 0.0] - t5)  # in the image plane
    a[7, 1] = np.nan
    b[9, 2] = np.inf
    uv = uv.copy()
    uv[11, 0] = np.nan
    # the chain per time: the rows of time k see the pose of row 4k
    time_of_row = np.repeat(np.arange(6), 4)
    return R[::4].copy(), t[::4].copy(), time_of_row, a, b, uv


@pytest.mark.parametrize("seed", (0, 1, 2))
def test_us_wire_kernel_equals_numpy(seed):
    R, t, time_of_row, a, b, uv = _degenerate_wires(seed)
    data = {"a": a, "b": b, "uv": uv}
    for spacing in (SPACING_M_PER_PX, np.array([0.0, 1e-4]), np.array([np.nan, 1e-4])):
        ref = _wire_numpy(R, t, time_of_row, a, b, uv, spacing)
        r, J_left, J_par, valid = us_wire.measure_chain(R, t, time_of_row, data,
                                                        {"spacing": spacing})
        np.testing.assert_array_equal(valid, ref[3])
        for got, want, what in ((r, ref[0], "r"), (J_left, ref[1], "J_left"),
                                (J_par["spacing"], ref[2], "J_spacing")):
            _close(got, want, f"us_wire {what}, spacing {spacing}")
        r_only, none, no_par, valid_only = us_wire.measure_chain(
            R, t, time_of_row, data, {"spacing": spacing}, want_jacobian=False)
        assert none is None and no_par == {}
        np.testing.assert_array_equal(r_only, r)
        np.testing.assert_array_equal(valid_only, valid)
    assert (~valid).all()  # the last spacing is no scanner's
    ref_valid = _wire_numpy(R, t, time_of_row, a, b, uv, SPACING_M_PER_PX)[3]
    assert list(np.flatnonzero(~ref_valid)) == [3, 5, 7, 9, 11]


def test_us_wire_kernel_one_pose_for_all_rows():
    """A chain that reduces to one unknown pose: R (3, 3), t (3,) for every row."""
    R, t, time_of_row, a, b, uv = _degenerate_wires(4)
    data = {"a": a, "b": b, "uv": uv}
    got = us_wire.measure_chain(R[0], t[0], None, data, {"spacing": SPACING_M_PER_PX})
    ref = _wire_numpy(R[:1], t[:1], np.zeros(len(a), int), a, b, uv, SPACING_M_PER_PX)
    np.testing.assert_array_equal(got[3], ref[3])
    _close(got[0], ref[0], "r")
    _close(got[1], ref[1], "J_left")


def _corner_numpy(R, t, time_of_row, p_board, uv, K):
    r, J_left, J_par, valid = _numpy_path(camera_corner, R, t, time_of_row,
                                          {"p_board": p_board, "uv": uv}, {"intrinsics": K})
    return r, J_left, J_par["intrinsics"], valid


@pytest.mark.parametrize("seed", (0, 1, 2))
def test_camera_corner_kernel_equals_numpy(seed):
    """camera_corner.measure_chain against measure on a distorted camera's views, with corners
    behind the camera, at its centre, NaN and inf points and detections, and intrinsics that
    are not finite."""
    R_rows, t_rows, p_board, rng = camera_scene(seed)
    n_corners = len(p_board) // N_CAMERA_VIEWS
    R, t = R_rows[::n_corners].copy(), t_rows[::n_corners].copy()  # one pose a view
    time_of_row = np.repeat(np.arange(N_CAMERA_VIEWS), n_corners)
    p_board = p_board.copy()
    q = _geometry.transform(R[time_of_row], t[time_of_row], p_board)
    uv = camera_corner.project(R[time_of_row], t[time_of_row], p_board, K_CAMERA)
    uv = uv + rng.normal(size=uv.shape)
    # corner 3 behind the camera, corner 5 at its centre (Z = 0), then NaN / inf inputs
    for i, z in ((3, -0.2), (5, 0.0)):
        k = time_of_row[i]
        p_board[i] = R[k].T @ (np.array([q[i, 0], q[i, 1], z]) - t[k])
    p_board[7, 1] = np.nan
    p_board[9, 2] = np.inf
    uv[11, 0] = np.nan
    bad_K = K_CAMERA.copy()
    bad_K[5] = np.nan
    for K in (K_CAMERA, bad_K):
        ref = _corner_numpy(R, t, time_of_row, p_board, uv, K)
        r, J_left, J_par, valid = camera_corner.measure_chain(
            R, t, time_of_row, {"p_board": p_board, "uv": uv}, {"intrinsics": K})
        np.testing.assert_array_equal(valid, ref[3])
        for got, want, what in ((r, ref[0], "r"), (J_left, ref[1], "J_left"),
                                (J_par["intrinsics"], ref[2], "J_K")):
            _close(got, want, f"camera_corner {what}")
        r_only, none, no_par, valid_only = camera_corner.measure_chain(
            R, t, time_of_row, {"p_board": p_board, "uv": uv}, {"intrinsics": K},
            want_jacobian=False)
        assert none is None and no_par == {}
        np.testing.assert_array_equal(r_only, r)
        np.testing.assert_array_equal(valid_only, valid)
    assert (~valid).all()  # the intrinsics are not finite
    assert list(np.flatnonzero(~ref[3])) == list(range(len(uv)))
    ref_valid = _corner_numpy(R, t, time_of_row, p_board, uv, K_CAMERA)[3]
    assert list(np.flatnonzero(~ref_valid)) == [3, 5, 7, 9, 11]
    one = camera_corner.measure_chain(R[0], t[0], None, {"p_board": p_board, "uv": uv},
                                      {"intrinsics": K_CAMERA})  # one pose for every row
    ref = _corner_numpy(R[:1], t[:1], np.zeros(len(uv), int), p_board, uv, K_CAMERA)
    np.testing.assert_array_equal(one[3], ref[3])
    for k, what in ((0, "r"), (1, "J_left")):
        _close(one[k], ref[k], f"camera_corner one pose {what}")


@pytest.mark.parametrize("seed", (0, 1, 2))
def test_pose_loop_kernel_equals_numpy(seed):
    rng = np.random.default_rng(seed)
    angles = (list(LOG_TEST_ANGLES_RAD) + list(np.pi - np.asarray(NEAR_PI_OFFSETS_RAD))
              + [0.0, 1e-9, 9.9e-3, 1.01e-2, np.pi - 0.1 - 1e-9, np.pi - 0.1 + 1e-9, np.pi])
    _, _, R, t = poses_with_angles(rng, angles, per_angle=3)
    R, t = R.copy(), t.copy()
    R[4, 1, 2] = np.nan
    t[8, 0] = np.inf
    ref = pose_loop.measure_pose(R, t)
    got = pose_loop.measure_pose_compiled(R, t)
    np.testing.assert_array_equal(got[2], ref[2])
    assert list(np.flatnonzero(~got[2])) == [4, 8]
    _close(got[0], ref[0], "pose_loop r")
    _close(got[1], ref[1], "pose_loop J_left")
    r_only, none, valid = pose_loop.measure_pose_compiled(R, t, want_jacobian=False)
    assert none is None
    np.testing.assert_array_equal(r_only, got[0])
    np.testing.assert_array_equal(valid, got[2])


def test_kernels_only_for_large_groups_and_when_enabled(monkeypatch):
    monkeypatch.delenv("FACTORCAL_KERNELS", raising=False)
    assert _kernels.use_for(_kernels.MIN_RESIDUALS)
    assert not _kernels.use_for(_kernels.MIN_RESIDUALS - 1)
    monkeypatch.setenv("FACTORCAL_KERNELS", "0")
    assert not _kernels.use_for(10 * _kernels.MIN_RESIDUALS)
    with pytest.raises(RuntimeError, match="FACTORCAL_KERNELS"):
        _kernels.compiled(lambda: None)()
    monkeypatch.delenv("FACTORCAL_KERNELS")
    monkeypatch.setitem(_kernels._STATE, "numba", None)  # as where numba does not import
    assert not _kernels.use_for(10 * _kernels.MIN_RESIDUALS)


def test_kernels_taken_where_they_repay_numbas_load(monkeypatch):
    """FACTORCAL_KERNELS unset: a process's first problem with a large group stays on numpy
    (numba not even imported) unless it is large enough to repay the load in one solve, its
    later ones take the kernels; set to 1, the first does; set to 0, none. A problem without a
    large group neither takes them nor counts."""
    small, large = _kernels.MIN_RESIDUALS - 1, _kernels.MIN_RESIDUALS
    huge = _kernels.LOAD_AT_RESIDUALS
    monkeypatch.delenv("FACTORCAL_KERNELS", raising=False)
    for state, first_large, huge_first in (({}, False, True), ({"numba": object()}, True, True)):
        # a new process; then one where numba is already loaded
        monkeypatch.setattr(_kernels, "_STATE", dict(state))
        monkeypatch.setattr(_kernels, "enabled", lambda: True)
        assert not _kernels.for_problem(small, 10 * huge)
        assert _kernels.for_problem(large, large) is first_large
        assert _kernels.for_problem(large, large)
        monkeypatch.setattr(_kernels, "_STATE", dict(state))
        assert _kernels.for_problem(large, huge) is huge_first
    monkeypatch.setattr(_kernels, "_STATE", {})
    monkeypatch.setenv("FACTORCAL_KERNELS", "1")
    assert _kernels.for_problem(large, large)
    monkeypatch.setenv("FACTORCAL_KERNELS", "0")
    assert not _kernels.for_problem(large, huge) and not _kernels.for_problem(large, huge)
    monkeypatch.setattr(_kernels, "_STATE", {})
    monkeypatch.setenv("FACTORCAL_KERNELS", "auto")
    assert not _kernels.for_problem(large, large)
    assert "numba" not in _kernels._STATE  # the first large problem does not import numba


def _both_ways(monkeypatch, fn):
    """fn() with every group on its kernel, then with none."""
    monkeypatch.setattr(_kernels, "MIN_RESIDUALS", 0)
    monkeypatch.setenv("FACTORCAL_KERNELS", "1")  # from the first problem on
    with_kernels = fn()
    monkeypatch.setenv("FACTORCAL_KERNELS", "0")
    return with_kernels, fn()


@pytest.mark.parametrize("rig", ["zphantom_tracked", "robotic_us", "tracker_robot", "handeye"])
def test_engine_with_kernels_equals_engine_without(tmp_path, monkeypatch, rig):
    """The reference walk (with the stream-noise Jacobian) and the solver's merged walk, at a
    point away from the truth, after the stream samples moved."""
    simulate(rig, tmp_path, seed=3)
    problem = Problem(load_dataset(tmp_path))
    assert {g.kind for g in problem.groups} & {"us_wire", "loop", "corner"}
    rng = np.random.default_rng(5)
    x = moved_start(problem, rng)
    problem.stream_delta = {i: rng.normal(size=(len(problem.graph.edge(i).stream.t), 6)) * 1e-3
                            for i in problem.graph.streams}

    def evaluations():
        problem.kernels = _kernels.for_problem(max(g.size for g in problem.groups),
                                               problem.n_residuals)
        problem.forget_last_evaluation()
        return problem.kernels, problem.evaluate(x), problem.residuals(x, want_noise=True)

    (on, ref_k, merged_k), (off, ref_n, merged_n) = _both_ways(monkeypatch, evaluations)
    assert on and not off
    for k, what in enumerate(("r", "J", "J_delta")):
        _close(ref_k[k], ref_n[k], f"{rig} evaluate {what}", ENGINE_ATOL)
    np.testing.assert_array_equal(ref_k[3], ref_n[3])
    for k, what in ((0, "r"), (1, "J"), (3, "J_delta")):
        _close(merged_k[k], merged_n[k], f"{rig} residuals {what}", ENGINE_ATOL)


@pytest.mark.parametrize("rig", ["zphantom_tracked", "handeye"])
def test_solve_with_kernels_equals_solve_without(tmp_path, monkeypatch, rig):
    simulate(rig, tmp_path, seed=2)
    ds = load_dataset(tmp_path)
    with_kernels, without = _both_ways(monkeypatch, lambda: calibrate(ds))
    assert with_kernels.problem.n_residuals >= 1000
    assert with_kernels.problem.kernels and not without.problem.kernels
    for name, value in without.values.items():
        got = with_kernels.values[name]
        for g, w in zip(*((v if isinstance(v, tuple) else (v,)) for v in (got, value))):
            np.testing.assert_allclose(g, w, rtol=ESTIMATE_RTOL, atol=ESTIMATE_RTOL * 1e-3,
                                       err_msg=name)
        cov = without.covariance[name]
        np.testing.assert_allclose(with_kernels.covariance[name], cov,
                                   rtol=COVARIANCE_RTOL,
                                   atol=COVARIANCE_RTOL * np.abs(cov).max(), err_msg=name)
    assert with_kernels.iterations == without.iterations


@pytest.mark.parametrize("d, nb", [(1, 4), (6, 30), (24, 50), (96, 3)])
def test_cholesky_inverse_kernel_equals_numpy(d, nb):
    """The noise blocks' L^-1 (factorcal.noise.cholesky_inverse) against numpy's Cholesky and
    forward substitution on blocks of the engine's sizes: to 1e-10 where they are well
    conditioned (condition number under 10), and as accurate as numpy's (||L^-1 S L^-T - I||
    at most 10x numpy's) at condition numbers up to 1e12, where two Cholesky factorisations
    may differ by cond * eps; a block that is not positive definite (indefinite, singular,
    NaN) is reported, not inverted."""
    from factorcal.noise import cholesky, cholesky_inverse, lower_inverse

    rng = np.random.default_rng(d)
    for exact in (True, False):
        if exact:  # condition numbers under about 10
            A = rng.normal(size=(nb, d, d))
            S = A @ np.swapaxes(A, 1, 2) / d + np.eye(d)
        else:
            A = rng.normal(size=(nb, d, d)) * np.logspace(-3, 3, d)
            S = A @ np.swapaxes(A, 1, 2) + 1e-9 * np.eye(d)
        Linv, ok = cholesky_inverse(S)
        assert ok.all()
        assert np.array_equal(np.triu(Linv, 1), np.zeros_like(Linv))  # lower triangular
        ref = lower_inverse(cholesky(S))
        if exact:
            _close(Linv / np.abs(ref).max(), ref / np.abs(ref).max(), f"L^-1 d={d}", 1e-10)
        else:
            def backward(X):
                return np.abs(X @ S @ np.swapaxes(X, 1, 2) - np.eye(d)).max(axis=(1, 2))
            assert np.all(backward(Linv) <= 10 * backward(ref) + 1e-12)
    bad = S.copy()
    bad[0] = -np.eye(d)
    if nb > 2:
        bad[1, -1, -1] = 0.0 if d == 1 else bad[1, -1, -1] * -1.0
        bad[2, 0, 0] = np.nan
    _, ok = cholesky_inverse(bad)
    assert list(np.flatnonzero(~ok)) == ([0, 1, 2] if nb > 2 else [0])
