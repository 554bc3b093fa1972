"""The engine's assembled problem: chain Jacobians, stream-noise Jacobians, and the equivalence
of block whitening with explicit per-sample pose variables."""

from __future__ import annotations

import copy

import gtsam
import numpy as np
import pytest
import yaml
from scipy.stats import chi2

from factorcal.dataset import load_dataset
from factorcal.datasets.rigs import RIGS, simulate
from factorcal.engine import Problem
from factorcal.frames import stream_patterns
from factorcal.factors import us_point
from factorcal.initialize import initial_values
from factorcal.lie import compose, se3_exp
from factorcal.solve import calibrate

#: Central differences with this step (rad / m, or relative for vectors).
FD_STEP = 1e-6
#: Relative error allowed between analytic and numerical Jacobian columns.
JACOBIAN_RTOL = 1e-5
#: Block whitening vs per-sample pose variables: relative covariance difference, and estimate
#: difference in units of sigma (they differ only by second-order terms).
EQUIVALENCE_COV_RTOL = 0.02
EQUIVALENCE_EST_SIGMA = 0.05
#: ... and the pixel spacing's relative difference (measured 3e-8 on this rig; README: 1e-5)
EQUIVALENCE_SPACING_RTOL = 1e-6
#: The solver's merged walk against the reference walk: the same products in another order
#: (measured 6e-14 on the scaling rig), relative to each entry's size (and 1).
SOLVER_PATH_ATOL = 1e-10


def _perturbed(x, v, c, eps):
    out = dict(x)
    if v.kind in ("pose", "pose_sample"):
        e = np.zeros(6)
        e[c] = eps
        out[v.name] = compose(*x[v.name], *se3_exp(e))
    else:
        e = np.zeros(v.dim)
        e[c] = eps
        out[v.name] = x[v.name] + e
    return out


def moved_start(problem, rng):
    """The closed-form start moved by about 1e-2 (rad, m) on every pose and 1e-3 (relative) on
    every other variable: a point away from the truth."""
    x = initial_values(problem)
    for v in problem.variables.values():
        if v.kind in ("pose", "pose_sample"):
            x[v.name] = compose(*x[v.name], *se3_exp(rng.normal(size=6) * 1e-2))
        else:
            x[v.name] = x[v.name] * (1 + rng.normal(size=v.dim) * 1e-3)
    return x


@pytest.mark.parametrize("rig", sorted(RIGS))
def test_problem_jacobian_matches_central_differences(tmp_path, rig):
    """Every variable's columns, through chains walked forward and backward."""
    simulate(rig, tmp_path, seed=3)
    problem = Problem(load_dataset(tmp_path))
    # away from the (near-zero residual) initial point, not only at identity
    x = moved_start(problem, np.random.default_rng(7))
    r, J, _, _ = problem.evaluate(x)
    for v in problem.variables.values():
        for c in range(v.dim):
            eps = FD_STEP if v.kind in ("pose", "pose_sample") else FD_STEP * max(abs(x[v.name][c]), 1e-3)
            rp = problem.evaluate(_perturbed(x, v, c, eps), want_jacobian=False)[0]
            rm = problem.evaluate(_perturbed(x, v, c, -eps), want_jacobian=False)[0]
            num = (rp - rm) / (2 * eps)
            an = J[:, problem.var_cols[v.name]][:, c]
            err = np.linalg.norm(num - an) / max(np.linalg.norm(an), 1e-12)
            assert err < JACOBIAN_RTOL, f"{rig} {v.name}[{c}]: relative error {err:.2e}"
    _assert_solver_path_is_the_reference(problem, x, rig)


def _assert_solver_path_is_the_reference(problem, x, rig):
    """The solver's evaluation (``residuals``: merged constants, and its memo of the last point)
    equals the reference walk (``evaluate``) at x, asked in any order, and again after the
    stream samples move (the memo must not outlive them)."""
    def close(got, ref, what):
        err = float(np.max(np.abs(got - ref) / (1.0 + np.abs(ref)), initial=0.0))
        assert err < SOLVER_PATH_ATOL, f"{rig} {what}: {err:.2e}"

    def same(tag):
        r, J, Jd, valid = problem.evaluate(x)
        asked = [problem.residuals(x, want_jacobian=False),  # r only, then more at the point
                 problem.residuals(x, want_noise=True), problem.residuals(x)]
        for got in asked:
            close(got[0], r, f"{tag}: r")
            np.testing.assert_array_equal(got[2], valid, err_msg=f"{rig} {tag}: valid")
        close(asked[1][1], J, f"{tag}: J")
        close(asked[2][1], J, f"{tag}: J")
        close(asked[1][3], Jd, f"{tag}: J_delta")
        assert not asked[2][1].flags.writeable  # the memo's J is shared: nobody may edit it

    same("measured samples")
    rng = np.random.default_rng(11)
    Jd = problem.evaluate(x, want_parameters=False)[2]
    problem.stream_delta = {i: rng.normal(size=(len(problem.graph.edge(i).stream.t), 6)) * 1e-3
                            for i in problem.graph.streams}
    problem.stream_offset = rng.normal(size=problem.n_residuals) * 1e-3 * (Jd != 0).any(axis=1)
    same("moved samples")


@pytest.mark.parametrize("rig", ["tracker_robot", "dual_robot", "crosswire_tracked"])
def test_stream_noise_jacobian_matches_perturbed_streams(tmp_path, rig):
    """J_delta predicts how the residuals move when every stream sample is perturbed."""
    simulate(rig, tmp_path, seed=4)
    ds = load_dataset(tmp_path)
    problem = Problem(ds)
    x = initial_values(problem)
    r, _, Jd, _ = problem.evaluate(x)
    rng = np.random.default_rng(1)
    ds2 = copy.deepcopy(ds)
    deltas = []
    for e in ds2.edges:
        if e.kind == "stream":
            d = rng.normal(size=6) * FD_STEP
            deltas.append(d)
            st = e.stream
            st.R, st.p = compose(st.R, st.p, *se3_exp(np.broadcast_to(d, (len(st.t), 6))))
    r2 = Problem(ds2).evaluate(x, want_jacobian=False)[0]
    pred = Jd @ np.concatenate(deltas)
    assert np.linalg.norm((r2 - r) - pred) < JACOBIAN_RTOL * np.linalg.norm(r2 - r)


def _per_sample_reference(ds, init):
    """bxp with one Pose3 variable per robot sample (prior = the measurement, the stream's sigma)
    and one US-point factor per row: the exact joint model the block whitening stands for."""
    edge = next(e for e in ds.edges if e.kind == "stream")
    st = edge.stream
    obs = ds.observations[0]
    sensor_sigma = us_point.sigmas(obs.sigma_px, obs.sigma_elevation)
    X, S, P = 0, 1, 2
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    R0, t0 = init["T_flange_image"]
    values.insert(X, gtsam.Pose3(gtsam.Rot3(R0), t0))
    values.insert(S, np.asarray(init["pixel_spacing/us"]))
    values.insert(P, np.asarray(init["points/cross"]))
    prior_noise = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([st.sigma_rotation] * 3 + [st.sigma_translation] * 3)
    )
    us_noise = gtsam.noiseModel.Diagonal.Sigmas(sensor_sigma)

    def residual(pose_f, pose_x, s, p, uv):
        # T_image_base = (T_base_flange * T_flange_image)^-1
        T = pose_f.compose(pose_x).inverse()
        R, t = T.rotation().matrix()[None], T.translation()[None]
        return us_point.residual(R, t, p[None], uv[None], s)[0][0]

    def make(i, uv):
        key_f = 10 + i

        def err(this, v, H):
            args = [v.atPose3(key_f), v.atPose3(X), v.atVector(S), v.atVector(P)]
            r0 = residual(*args, uv)
            if H is not None:
                for k, a in enumerate(args):
                    dim = 6 if k < 2 else len(a)
                    Hk = np.zeros((3, dim))
                    for c in range(dim):
                        e = np.zeros(dim)
                        e[c] = FD_STEP
                        if k < 2:
                            ap, am = a.retract(e), a.retract(-e)
                        else:
                            ap, am = a + e * max(np.abs(a).max(), 1e-3), a - e * max(
                                np.abs(a).max(), 1e-3)
                        lp, lm = list(args), list(args)
                        lp[k], lm[k] = ap, am
                        step = 2 * FD_STEP * (1 if k < 2 else max(np.abs(a).max(), 1e-3))
                        Hk[:, c] = (residual(*lp, uv) - residual(*lm, uv)) / step
                    H[k] = Hk
            return r0

        return gtsam.CustomFactor(us_noise, [key_f, X, S, P], err)

    for i, (R, p) in enumerate(zip(st.R, st.p)):
        T = gtsam.Pose3(gtsam.Rot3(R), p)
        graph.add(gtsam.PriorFactorPose3(10 + i, T, prior_noise))
        values.insert(10 + i, T)
    sample = {round(t, 6): i for i, t in enumerate(st.t)}
    for t, uv in zip(obs.t, obs.uv):
        graph.add(make(sample[round(float(t), 6)], uv))
    result = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
    marginals = gtsam.Marginals(graph, result)
    return (result.atPose3(X), marginals.marginalCovariance(X), np.asarray(result.atVector(S)),
            marginals.marginalCovariance(S))


def test_block_whitening_equals_per_sample_pose_variables(tmp_path):
    simulate("bxp", tmp_path, seed=5)
    ds = load_dataset(tmp_path)
    sol = calibrate(ds)
    T_ref, cov_ref, s_ref, s_cov_ref = _per_sample_reference(ds, sol.initial)
    cov = sol.covariance["T_flange_image"]
    np.testing.assert_allclose(
        np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov_ref)), rtol=EQUIVALENCE_COV_RTOL
    )
    R, t = sol.values["T_flange_image"]
    d = gtsam.Pose3.Logmap(T_ref.between(gtsam.Pose3(gtsam.Rot3(R), t)))
    assert np.all(np.abs(d) < EQUIVALENCE_EST_SIGMA * np.sqrt(np.diag(cov_ref)))
    # the pixel spacing too (the README: the stream posterior makes it equal the per-sample
    # model's to 1e-5 relative; without it 3 % off on seed 002's robot-cell sweep)
    s = sol.values["pixel_spacing/us"]
    np.testing.assert_allclose(s, s_ref, rtol=EQUIVALENCE_SPACING_RTOL)
    np.testing.assert_allclose(np.sqrt(np.diag(sol.covariance["pixel_spacing/us"])),
                               np.sqrt(np.diag(s_cov_ref)), rtol=EQUIVALENCE_COV_RTOL)


def test_ignoring_stream_noise_is_detected_by_nees(tmp_path):
    """Counter-test of the NEES check: the same data with the tracker's sigma set to zero gives
    a covariance that the errors contradict (mean NEES far above the 99 % band), so the
    consistency test in test_rigs.py would catch an engine that dropped stream noise."""
    n_seeds, dim = 8, 6
    nees = []
    for seed in range(n_seeds):
        d = tmp_path / str(seed)
        simulate("zphantom_tracked", d, seed=seed)
        truth = yaml.safe_load((d / "truth.yaml").read_text())["transforms"]
        ds = load_dataset(d)
        for e in ds.edges:
            if e.kind == "stream":
                e.stream.sigma_rotation = e.stream.sigma_translation = 0.0
        sol = calibrate(ds)
        M = np.asarray(truth["T_probe_marker_image"]["matrix"], float)
        M[:3, 3] *= 1e-3
        R, t = sol.values["T_probe_marker_image"]
        err = gtsam.Pose3.Logmap(gtsam.Pose3(gtsam.Rot3(R), t).between(gtsam.Pose3(M)))
        nees.append(err @ np.linalg.solve(sol.covariance["T_probe_marker_image"], err))
    upper = chi2.ppf(0.995, dim * n_seeds) / n_seeds
    assert np.mean(nees) > 3 * upper


def test_stream_patterns_are_numpys_row_unique():
    """The packed-integer unique of active-stream rows gives numpy's ``unique(axis=0)``: the
    same patterns in the same order and the same row indices, for 1 to 62 streams (and numpy's
    own answer beyond)."""
    rng = np.random.default_rng(3)
    for n_streams in (1, 2, 5, 17, 62, 63):
        for share in (0.1, 0.5, 0.9):
            active = rng.random((500, n_streams)) < share
            active[::7] = active[0]  # repeated patterns
            want_p, want_i = np.unique(active, axis=0, return_inverse=True)
            got_p, got_i = stream_patterns(active)
            assert got_p.dtype == bool and np.array_equal(got_p, want_p)
            assert np.array_equal(got_i, np.asarray(want_i).reshape(-1))
