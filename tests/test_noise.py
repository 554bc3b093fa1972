"""Noise levels (issue 11): variance components against dense formulas, estimated levels
against the truth of a simulation, answers and sigma with estimated noise against those with the
true noise, a stated noise that is wrong called out by its factor, the robust step judging rows
against the noise the data show, an estimated time offset tested against the fit without it,
and known transforms' stated error carried into the covariances (consider parameters)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from scipy.stats import chi2

from factorcal.dataset import load_dataset
from factorcal.datasets.rigs import simulate
from factorcal.lie import se3_exp, so3_log
from factorcal.solve import calibrate

POSE = "T_probe_marker_image"
#: a level's estimate is uncertain by sigma / sqrt(2 r); the checks allow this many of those
LEVEL_SIGMAS = 4.0
#: two solves of the same data whose noise levels converged from different starts
SAME_ANSWER_SIGMA = 1e-3
#: the issue's target: the answer with estimated noise within 0.1 sigma of the answer with the
#: true noise (RMS over seeds; the levels' own sampling error moves the weights a little)
ESTIMATE_VS_TRUE_SIGMA = 0.1


def _truth(d):
    doc = yaml.safe_load((d / "truth.yaml").read_text())["transforms"][POSE]
    M = np.array(doc["matrix"], float)
    return M[:3, :3], M[:3, 3] * 1e-3


def _error(sol, truth):
    """Tangent error (rot rad, trans m) of the pose against the truth, GTSAM order."""
    R, t = sol.values[POSE]
    Rt, tt = truth
    return np.r_[so3_log(R.T @ Rt), R.T @ (tt - t)]


def _edit(d, edit):
    path = d / "dataset.yaml"
    doc = yaml.safe_load(path.read_text())
    edit(doc)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


def _scale_noise(factor, estimate):
    """Every stated sigma times ``factor``; as the start of an estimate when ``estimate``."""
    def edit(doc):
        for e in doc["transforms"]:
            if "stream" in e:
                s = e["sigma"]
                e["sigma"] = {k: ({"estimate": v * factor} if estimate else v * factor)
                              for k, v in s.items()}
        for o in doc["observations"]:
            v = o["sigma_px"] * factor
            o["sigma_px"] = {"estimate": v} if estimate else v
    return edit


def _true_levels(doc):
    out = {}
    for i, e in enumerate(doc["transforms"]):
        if "stream" in e:
            out[f"transforms[{i}].sigma.translation"] = e["sigma"]["translation"] * 1e-3
            out[f"transforms[{i}].sigma.rotation_deg"] = np.radians(e["sigma"]["rotation_deg"])
    for k, o in enumerate(doc["observations"]):
        out[f"observations[{k}].sigma_px"] = o["sigma_px"]
    return out


@pytest.mark.parametrize("chunk", [None, 3])
def test_variance_components_equal_the_dense_formulas(tmp_path, monkeypatch, chunk):
    """q_k = e^T theta_k Q_k e and r_k = tr(W theta_k Q_k) (factorcal.noise) against dense
    matrices of a hand-eye cell (corners and the robot's rotation and translation noise), and
    the redundancies sum to M - P; with the noise blocks taken all at once and 3 at a time
    (BLOCK_CHUNK: the chunks' boundaries, and a last chunk of 2, exercised)."""
    import factorcal.noise as noise_module

    d = simulate("handeye", tmp_path / "d", seed=1, n=8)
    sol = calibrate(d, robust="none")
    p, nm = sol.problem, sol.problem.noise
    if chunk is not None:
        monkeypatch.setattr(noise_module, "BLOCK_CHUNK", chunk)
        assert any(len(idx) > chunk and len(idx) % chunk for idx in nm.blocks.values())
    x = sol.values
    nm.refresh(x, lambda z, m: np.ones_like(z), correct=False)
    r, _, Jd, _ = p.evaluate(x, want_parameters=False)
    _, J, _ = p.residuals(x)
    nm.variance_components(r, J, Jd)
    M = len(r)
    S = np.diag(nm.sigma_meas**2)
    for idx in nm.blocks.values():
        for b in idx:
            S[np.ix_(b, b)] += (Jd[b] * nm.sigma_delta_sq) @ Jd[b].T
    Si = np.linalg.inv(S)
    W = Si - Si @ J @ np.linalg.pinv(J.T @ Si @ J) @ J.T @ Si
    e = Si @ r
    assert len(nm.components) == 3
    for c in nm.components:
        Q = np.zeros((M, M))
        if c.kind == "measurement":
            Q[c.rows, c.rows] = c.sigma**2
        else:
            for idx in nm.blocks.values():
                for b in idx:
                    Jc = Jd[np.ix_(b, c.cols)]
                    Q[np.ix_(b, b)] += c.sigma**2 * Jc @ Jc.T
        assert c.q == pytest.approx(e @ Q @ e, rel=1e-9), c.label
        assert c.redundancy == pytest.approx(np.trace(W @ Q), rel=1e-7, abs=1e-9), c.label
    assert sum(c.redundancy for c in nm.components) == pytest.approx(M - p.n_params, rel=1e-9)
    # the normal equations of the frozen whitening: J^T Sigma^-1 J, J^T Sigma^-1 r, r^T S^-1 r
    N, g, cost = nm.normal_equations(r, J)
    assert np.allclose(N, J.T @ Si @ J, rtol=1e-9, atol=1e-9 * np.abs(N).max())
    assert np.allclose(g, J.T @ Si @ r, rtol=1e-9, atol=1e-9 * np.abs(g).max())
    assert cost == pytest.approx(r @ Si @ r, rel=1e-9)


@pytest.mark.parametrize("factor", [0.25, 4.0])
def test_levels_estimated_from_a_start_4x_off(tmp_path, factor):
    """Every level of a Z-phantom scan started 4x too small or too large: each well-determined
    level lands within a few of its own sigma of the truth; the two starts converge to the
    same levels and the same answer; that answer is within 0.1-0.2 sigma of the one with the
    true noise stated."""
    d = simulate("zphantom_tracked", tmp_path / "d", seed=1)
    true = calibrate(d)
    truth = _true_levels(yaml.safe_load((d / "dataset.yaml").read_text()))
    _edit(d, _scale_noise(factor, estimate=True))
    sol = calibrate(d)
    for c in sol.problem.noise.components:
        assert c.estimate is not None and not c.weakly_determined
        assert abs(c.sigma - truth[c.field]) < LEVEL_SIGMAS * c.sigma_std, c.label
        assert abs(c.factor - 1.0) < 1e-2, c.label  # converged: the factor is 1 by definition
    other = tmp_path / "other"
    other.mkdir()
    d2 = simulate("zphantom_tracked", other / "d", seed=1)
    _edit(d2, _scale_noise(1.0 / factor, estimate=True))
    sol2 = calibrate(d2)
    for c, c2 in zip(sol.problem.noise.components, sol2.problem.noise.components):
        assert c2.sigma == pytest.approx(c.sigma, rel=1e-3)
    sig = np.sqrt(np.diag(true.covariance[POSE]))
    delta = _error(sol, (sol2.values[POSE][0], sol2.values[POSE][1]))
    assert np.all(np.abs(delta) < SAME_ANSWER_SIGMA * sig)
    delta = _error(sol, true.values[POSE])
    assert np.max(np.abs(delta) / sig) < 2 * ESTIMATE_VS_TRUE_SIGMA


def test_every_sigma_estimated_keeps_error_and_nees_over_seeds(tmp_path):
    """Issue 11: with every sigma of the dataset set to ``estimate`` (the bare default starts),
    the RMS error over seeds stays within 1.1x of the run with the true noise stated, the
    answers differ by 0.1 sigma RMS, and the NEES of the estimate-run's covariance against the
    truth is inside its 99 % band."""
    seeds = range(10)
    err_true, err_est, nees, moved = [], [], [], []
    for s in seeds:
        d = simulate("zphantom_tracked", tmp_path / f"d{s}", seed=s, n=80)
        truth = _truth(d)
        true = calibrate(d)

        def bare(doc):
            for e in doc["transforms"]:
                if "stream" in e:
                    e["sigma"] = "estimate"
            for o in doc["observations"]:
                o["sigma_px"] = "estimate"
        _edit(d, bare)
        est = calibrate(d)
        e_t, e_e = _error(true, truth), _error(est, truth)
        err_true.append(e_t)
        err_est.append(e_e)
        nees.append(e_e @ np.linalg.solve(est.covariance[POSE], e_e))
        moved.append(np.abs(_error(est, true.values[POSE]))
                     / np.sqrt(np.diag(true.covariance[POSE])))
    err_true, err_est = np.array(err_true), np.array(err_est)
    rms_true = np.sqrt(np.mean(err_true**2, axis=0))
    rms_est = np.sqrt(np.mean(err_est**2, axis=0))
    # per component the ratio of two 10-seed RMS is itself uncertain (~ +-20 %): the test is
    # on the translation and the rotation norms, each over the 10 seeds
    for part in (slice(0, 3), slice(3, 6)):
        ratio = np.linalg.norm(rms_est[part]) / np.linalg.norm(rms_true[part])
        assert ratio < 1.1, (part, rms_est, rms_true)
    assert np.sqrt(np.mean(np.array(moved) ** 2)) < ESTIMATE_VS_TRUE_SIGMA
    lo, hi = chi2.ppf([0.005, 0.995], 6 * len(seeds)) / len(seeds)
    assert lo < np.mean(nees) < hi, nees


@pytest.mark.parametrize("factor, says", [(0.25, "too small"), (4.0, "too large")])
def test_a_wrong_stated_noise_is_called_out_with_its_factor(tmp_path, factor, says):
    """A stated noise 4x too small or too large stays as stated (the result keeps the user's
    sigma), but the result says it is wrong and by what factor (the data's sqrt(q / r) ~ 1 /
    factor), and the robust step judges rows against the noise the data show: a noise 4x too
    small does not turn the data into outliers."""
    d = simulate("zphantom_tracked", tmp_path / "d", seed=2)
    _edit(d, _scale_noise(factor, estimate=False))
    sol = calibrate(d)
    px = next(c for c in sol.problem.noise.components if c.field.endswith("sigma_px"))
    assert px.estimate is None and px.sigma == pytest.approx(0.5 * factor)
    shown = np.sqrt(px.factor)  # what the residuals say, relative to the stated level
    assert shown == pytest.approx(1.0 / factor, rel=0.1)
    line = next(w for w in sol.warnings if w.startswith("noise of us/zph"))
    assert says in line and f"{shown:.2f}x" in line
    for s in sol.residuals.values():
        assert np.sum(s["w"] == 0) <= 0.01 * s["count"], s["source"]


def test_time_offset_supported_when_there_is_one_and_not_otherwise(tmp_path):
    """An estimated time offset is tested against the same data solved without it: a real
    50 ms lag is supported (the likelihood ratio far beyond chi2(1)), none found on data
    without a lag is not, and the result says to treat it as 0."""
    lagged = simulate("zphantom_tracked", tmp_path / "lag", seed=3, lag=0.05)
    sol = calibrate(lagged)
    ev = sol.offset_evidence["us"]
    assert ev["supported"] and ev["likelihood_ratio"] > 100
    assert abs(sol.values["time_offsets/us"][0] - 0.05) < 4 * np.sqrt(
        sol.covariance["time_offsets/us"][0, 0])
    plain = simulate("zphantom_tracked", tmp_path / "plain", seed=3, lag=1e-9)
    sol = calibrate(plain)
    ev = sol.offset_evidence["us"]
    assert not ev["supported"] and ev["likelihood_ratio"] < chi2.ppf(0.99, 1)
    assert any("do not support an offset" in w for w in sol.warnings)


def test_known_transform_with_a_stated_error_widens_the_sigma_honestly(tmp_path):
    """The phantom registration is known with an error (0.4 mm / 0.3 deg, PLUS's size):
    each seed's dataset holds the true registration moved by a draw of that error. With the
    error stated (``sigma:`` beside ``value:``, consider parameters) the probe calibration's
    NEES over the seeds is inside its band; without it the sigma are far too small."""
    rng = np.random.default_rng(11)
    sig_t, sig_r = 0.4, 0.3  # mm, deg
    seeds = range(10)
    nees_with, nees_without = [], []
    for s in seeds:
        d = simulate("zphantom_tracked", tmp_path / f"d{s}", seed=s, n=80)
        truth = _truth(d)
        doc = yaml.safe_load((d / "dataset.yaml").read_text())
        k = next(i for i, e in enumerate(doc["transforms"]) if "value" in e)
        v = doc["transforms"][k]["value"]
        q = np.array(v["quaternion_wxyz"], float)
        from scipy.spatial.transform import Rotation
        R = Rotation.from_quat(np.r_[q[1:], q[0]]).as_matrix()
        t = np.array(v["translation"], float)
        delta = np.r_[np.radians(sig_r) * rng.normal(size=3), sig_t * rng.normal(size=3)]
        dR, dt = se3_exp(-delta)  # T_value = T_true Exp(-delta): T_true = T_value Exp(delta)
        R2, t2 = R @ dR, t + R @ dt
        qx = Rotation.from_matrix(R2).as_quat()
        doc["transforms"][k]["value"] = {"translation": [float(x) for x in t2],
                                         "quaternion_wxyz": [float(x) for x in
                                                             (qx[3], *qx[:3])]}
        (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
        without = calibrate(d)
        doc["transforms"][k]["sigma"] = {"translation": sig_t, "rotation_deg": sig_r}
        (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
        with_ = calibrate(d)
        for sol, out in ((with_, nees_with), (without, nees_without)):
            e = _error(sol, truth)
            out.append(e @ np.linalg.solve(sol.covariance[POSE], e))
    lo, hi = chi2.ppf([0.005, 0.995], 6 * len(seeds)) / len(seeds)
    assert lo < np.mean(nees_with) < hi, nees_with
    assert np.mean(nees_without) > 3 * hi, nees_without


def test_noise_far_too_small_is_said_not_every_row_an_outlier(tmp_path):
    """Issue 12: with --robust none and the pixel noise stated 100x too small (chi2/dof ~1e4),
    the result says the stated noise is wrong and by what factor; the rows are judged against
    the noise the data show, not listed as 'N of N rows are outliers'."""
    d = simulate("zphantom_tracked", tmp_path / "d", seed=4)
    _edit(d, lambda doc: doc["observations"][0].update(sigma_px=0.005))
    sol = calibrate(d, robust="none")
    line = next(w for w in sol.warnings if w.startswith("noise of us/zph"))
    import re

    factor = float(re.search(r"\(([\d.]+)x;", line).group(1))
    assert "too small" in line and factor == pytest.approx(100, rel=0.1), line
    s = sol.residuals["us/zph"]
    assert np.sum(s["outlier"]) <= 0.01 * s["count"]
    assert not any("rows are outliers" in w and f"of {s['count']} rows" in w and
                   f"{s['count']} of" in w for w in sol.warnings)


@pytest.mark.parametrize("d, nb", [(1, 4), (6, 30), (24, 50), (96, 3)])
def test_lower_inverse_is_the_inverse_of_the_cholesky_factors(d, nb):
    """The whitening's L^-1 by forward substitution against LAPACK's inverse, on noise blocks
    of the engine's sizes (well and badly conditioned)."""
    from factorcal.noise import cholesky, lower_inverse

    rng = np.random.default_rng(d)
    A = rng.normal(size=(nb, d, d)) * np.logspace(-3, 3, d)  # condition numbers up to 1e12
    L = cholesky(A @ np.swapaxes(A, 1, 2) + 1e-9 * np.eye(d))
    X = lower_inverse(L)
    ref = np.linalg.inv(L)
    assert np.allclose(X, ref, rtol=1e-9, atol=1e-12 * np.abs(ref).max())
    assert np.array_equal(np.triu(X, 1), np.zeros_like(X))  # lower triangular, exactly
