"""Solve a dataset: closed-form start, Levenberg-Marquardt, marginal covariances."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
from threadpoolctl import ThreadpoolController

from .dataset import load_dataset
from .distributions import chi2, mean_chi2_band
from .engine import ROW_DIM, Problem, make_factor, read_values, write_values
from . import robust as robust_kernels
from .errors import Finding, InputError
from .initialize import initial_values
from .lie import so3_log
from .observability import analyse, sanitized, stream_motion_causes

LM_MAX_ITERATIONS = 100
#: LM stops when a step lowers the cost (1/2 chi^2) by less than this: a Gauss-Newton step that
#: gains 1e-4 was at most ~0.014 sigma (Mahalanobis) from the minimum, and the next would gain
#: far less; the relative tolerance only guards enormous costs.
LM_RELATIVE_TOL = 1e-9
LM_ABSOLUTE_TOL = 1e-4
#: LM's damping is lambda I on the information matrix (GTSAM's default, not Marquardt's
#: diagonal), whose entries reach 1e11 here (242,100 whitened rows per metre): GTSAM's default
#: bound of 1e5 damps nothing, so from a poor start whose Gauss-Newton step raises the cost LM
#: gave up at its first iteration and the solve returned the start (10,000 frames with 16
#: hand-eye samples: 3,560 sigma off, exit 0). The bound is raised until a step small enough
#: to descend is always found; a start LM can move from never reaches it.
LM_LAMBDA_UPPER = 1e30
#: Robust, noise and stream refreshes: at most this many LM runs per kernel; stop when an LM run
#: after a refresh moved the estimate by less than STEP_TOL_SIGMA (Mahalanobis norm of the step
#: in the information metric, sqrt(d^T N d): a bound on every component's step in its sigma)
#: and the refresh changed no robust weight by more than IRLS_WEIGHT_TOL.
IRLS_MAX_ROUNDS = 10
IRLS_WEIGHT_TOL = 1e-3
STEP_TOL_SIGMA = 0.02
#: A stage before the last (Huber before the trim) stops once a refresh changed no weight by
#: more than STAGE_WEIGHT_TOL (after at least one LM run with its own weights): it only has to
#: put the last stage's first weights near their fixed point, which that stage then iterates
#: to from the same point, so the step of its last run does not matter. (It stopped also on a
#: step under 1 sigma before: at 3,000 frames a start from fewer rows gave a 1.07 sigma step
#: with the weights settled to 0.02, and a whole Huber round more.)
STAGE_WEIGHT_TOL = 0.05
#: ... and after its first round (LM to convergence from the closed-form start, whose weights
#: may be far from the fixed point) each of its rounds is this many LM iterations: iteratively
#: reweighted least squares with one Gauss-Newton step per reweighting, as the stage only
#: prepares weights (3,000 frames: 8 -> 7 LM iterations, 10,000: 13 -> 10; the final estimates
#: move by at most 2e-5 sigma on the 9 comparison datasets). One step in the first round too
#: left a sphere recording with 20 % gross outliers (tests/test_robust.py) unobservable after
#: the trim.
STAGE_LM_ITERATIONS = 1
#: Noise levels to estimate have settled when a variance-component step moves none of them by
#: more than this share (their own uncertainty, sigma / sqrt(2 r), is a few % at best).
LEVEL_TOL = 2e-3
#: Before the solve only directions this poorly determined (1 sigma in 1 deg / 1 mm units,
#: observability's "singular") are refused; the others are judged at the solution.
SINGULAR_UNITS = 1e6
#: A time offset counts as supported by the data when the fit without it is worse by a chi^2
#: increase this improbable for 1 dof (likelihood ratio, same noise levels and weights).
OFFSET_EVIDENCE_P = 0.01
#: A row counts as down-weighted in the report when its final weight is below this.
DOWNWEIGHTED = 0.5


@dataclass
class Solution:
    """Estimates (SI), their marginal covariances (GTSAM tangent order) and the fit."""

    problem: Problem
    values: dict  # variable name -> (R, t) or vector
    covariance: dict  # variable name -> (dim, dim)
    joint_covariance: np.ndarray  # all variables, in problem.var_cols order
    initial: dict
    iterations: int
    initial_error: float
    final_error: float
    residuals: dict  # observation label -> statistics (SI)
    chi2: float  # weighted chi^2 of the fit: sum of the noise components' q (factorcal.noise)
    dof: float  # its degrees of freedom: the sum of their redundancies (M - P less rejections)
    seconds: float
    robust: str = "trim"
    warnings: list = field(default_factory=list)
    #: per sensor with an estimated time offset: the test against the fit without it
    #: (likelihood_ratio, p_value, supported), see _offset_evidence
    offset_evidence: dict = field(default_factory=dict)
    #: calibrate --target's verdict (factorcal.active.verdict), None when none was asked
    target: dict | None = None


def calibrate(dataset, *, robust: str = "trim", progress=None, initial: dict | None = None,
              offset_evidence: bool = True) -> Solution:
    """Calibrate a ``factorcal-dataset/1`` directory (or a loaded Dataset).

    ``robust``: ``trim`` (default: Huber, then rows beyond the 99.9 % bound of a correct model
    get weight 0 and the rest full weight, from the Huber solution), ``huber``, ``cauchy``
    (Huber first, then the redescending Cauchy kernel from the Huber solution) or ``none``.
    Weights are iterated to a fixed point (IRLS, each round a full LM solve with the weights
    held fixed, so LM always sees a consistent cost).

    ``progress``: None or a callable ``progress(stage, done, total)`` called as the solve moves
    on (stage a short text, done / total counts or None).

    ``initial``: start values by variable name (SI, as ``Solution.values``) instead of the closed
    forms, e.g. the last solution when data are added (a warm start); every variable needs one.

    ``offset_evidence``: where a sensor's time offset is estimated, also solve without it and
    test the offset (``Solution.offset_evidence``).
    """
    if robust not in robust_kernels.KERNELS:
        raise InputError("command line", "--robust",
                         f"one of {', '.join(robust_kernels.KERNELS)}", robust)
    with one_blas_thread():
        return _calibrate(dataset, robust, progress or (lambda *a: None), initial,
                          offset_evidence)


_BLAS: ThreadpoolController | None = None


def one_blas_thread():
    """``with one_blas_thread():`` BLAS on one thread. Its threads only add overhead on the
    engine's tall, narrow products (74,100 x 41: 2.2 s with the default threads against 8 ms
    with one, measured on this project's 2-core machines). The controller is made once: making
    it scans every loaded library (18 ms with gtsam, OpenCV and open3d loaded, per solve)."""
    global _BLAS
    if _BLAS is None:
        _BLAS = ThreadpoolController()
    return _BLAS.limit(limits=1, user_api="blas")


def _calibrate(dataset, robust, progress, initial=None, offset_evidence=True) -> Solution:
    ds = load_dataset(dataset) if isinstance(dataset, (str, Path)) else dataset
    start = time.perf_counter()
    progress("building the graph", 0, None)
    problem = Problem(ds)
    progress("closed-form start", 0, None)
    init = initial_values(problem) if initial is None else _given_start(problem, initial)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(make_factor(problem))
    batched = problem.batched
    values = write_values(problem, sanitized(problem, init))
    initial_error = None  # at the start, under its first weights and whitening
    stages = {"none": ["none"], "huber": ["huber"], "cauchy": ["huber", "cauchy"],
              "trim": ["huber", "trim"]}[robust]
    iterations = 0
    runs = 0
    for k_stage, kernel in enumerate(stages):
        step = np.inf
        # a stage before the last only prepares the next one's weights (Huber before the
        # trim: which rows are outliers): it need not converge to the last stage's precision
        last = k_stage == len(stages) - 1
        step_tol = STEP_TOL_SIGMA if last else np.inf
        weight_tol = IRLS_WEIGHT_TOL if last else STAGE_WEIGHT_TOL
        for round_ in range(IRLS_MAX_ROUNDS):
            # weights from the current estimate (the closed-form start first), then LM with
            # them held fixed: a gross outlier never gets full weight, not even in step one
            # the stream samples at their posterior and the noise blocks' whitening are held
            # fixed too (NoiseModel.refresh); the closed-form start's misfit is no evidence
            # about the samples, so they move only from the first LM solution on
            est = read_values(problem, values)
            if runs == 0:
                # the start's refresh needs J_d and the unobservability check right after it
                # J at the same point: one evaluation of both (the memo keeps it)
                problem.residuals(est, want_jacobian=True, want_noise=True)
            *_, stopped = problem.noise.refresh(
                est, lambda z, m: robust_kernels_weights(z, m, kernel), correct=runs > 0,
                estimate=runs > 0, stop=lambda change, level_change: round_ > 0 and (
                    step < step_tol and change < weight_tol
                    and (level_change < LEVEL_TOL or not last)))
            if stopped:
                break
            if runs == 0:
                # at the start only an exactly singular system is refused: a poor start can
                # make a direction look unobservable that the solve then determines (judged
                # again at the solution)
                N, _, _ = batched.linearize(sanitized(problem, est))
                _refuse_unobservable(problem, sanitized(problem, est), information=N,
                                     singular_only=True)
                initial_error = graph.error(values)
            progress(f"solving ({kernel}, round {round_ + 1})", runs, None)
            # LM asks for the start's cost, then its linearisation: the linearisation first
            # (it holds the cost) spares the residual-only evaluation before it
            batched.linearize(read_values(problem, values))
            new_values, n_it = _levenberg_marquardt(
                graph, values, None if last or round_ == 0 else STAGE_LM_ITERATIONS)
            step = _step_in_sigma(problem, values, new_values)
            values = new_values
            iterations += n_it
            runs += 1
    progress("marginal covariances", runs, runs)
    est = read_values(problem, values)
    problem.noise.freeze(est)  # the final point's own noise
    final_error = graph.error(values)
    _refuse_rejections(problem)  # before the degeneracy check, which would blame the geometry
    N, _, _ = batched.linearize(est)
    findings = analyse(problem, est, information=N)  # before the marginals: a singular system
    _refuse_unobservable(problem, est, findings)
    try:
        marginals = gtsam.Marginals(graph, values)
        keys = gtsam.KeyVector([v.key for v in problem.variables.values()])
        joint = marginals.jointMarginalCovariance(keys).fullMatrix()
    except RuntimeError as err:
        raise InputError(
            "dataset.yaml",
            "observations",
            "data that determine every unknown",
            Finding(f"the information matrix is singular ({str(err).splitlines()[0]})"),
        ) from None
    joint = joint + _consider_covariance(problem, est, joint)
    cov = {name: joint[sl, sl] for name, sl in problem.var_cols.items()}
    progress("residual statistics", runs, runs)
    stats, chi2_value = residual_statistics(problem, est)
    r, J, _, Jd = problem.residuals(est, want_noise=True)  # the memo's: evaluated once at est
    # the fit's quality, one definition everywhere: the variance factors of the noise levels
    # (factorcal.noise); chi^2 is their sum (the weighted chi^2) and its dof the redundancy
    problem.noise.variance_components(r, J, Jd, inv=problem.noise.frozen)
    dof = float(sum(c.redundancy for c in problem.noise.components)
                + problem.noise.other_redundancy)
    warnings = [f"weak: {f.text}" for f in findings] + consistency_warnings(problem, stats)
    evidence = {}
    if offset_evidence and any(v.kind == "time_offset" for v in problem.variables.values()):
        progress("time offset against none", runs, runs)
        evidence = _offset_evidence(problem, est, chi2_value, cov)
        warnings += [e["warning"] for e in evidence.values() if "warning" in e]
    warnings += _plausibility(problem, est, cov)
    problem.noise.freeze(None)  # later users evaluate elsewhere (e.g. at the truth)
    problem.forget_last_evaluation()  # a solution kept for reporting holds no M x P Jacobian
    return Solution(
        problem=problem,
        values=est,
        covariance=cov,
        joint_covariance=joint,
        initial=init,
        iterations=iterations,
        initial_error=initial_error,
        final_error=final_error,
        residuals=stats,
        chi2=chi2_value,
        dof=dof,
        seconds=time.perf_counter() - start,
        robust=robust,
        warnings=warnings,
        offset_evidence=evidence,
    )


def _step_in_sigma(problem, old: gtsam.Values, new: gtsam.Values) -> float:
    """sqrt(d^T N d) of the step d from ``old`` to ``new`` (tangent coordinates, GTSAM order)
    in the information N of the last linearisation: an upper bound of each component's step
    in its own sigma."""
    a, b = read_values(problem, old), read_values(problem, new)
    d = np.zeros(problem.n_params)
    for v in problem.variables.values():
        sl = problem.var_cols[v.name]
        if v.kind in ("pose", "pose_sample"):
            (Ra, ta), (Rb, tb) = a[v.name], b[v.name]
            d[sl] = np.r_[so3_log(Ra.T @ Rb), Ra.T @ (tb - ta)]
        else:
            d[sl] = np.asarray(b[v.name]) - np.asarray(a[v.name])
    N = problem.batched.last[1]
    return float(np.sqrt(max(d @ N @ d, 0.0)))


def _refuse_rejections(problem):
    """Refuse a fit in which the robust step rejected most rows of an observation: that is no
    outlier problem (a robust estimate breaks down beyond half), and what is left would be
    reported as if it were the data."""
    w = problem.noise.weights
    for obs in problem.ds.observations:
        rows = [np.arange(g.offset, g.offset + g.size, g.m) for g in problem.groups
                if g.obs is obs]
        if not rows:
            continue
        rows = np.concatenate(rows)
        rejected = int(np.sum(w[rows] == 0))
        if rejected > REFUSE_REJECTED_SHARE * len(rows):
            raise InputError(
                obs.file, f"observations[{obs.index}]",
                "data that mostly fit the model (the robust step rejects outliers, not the "
                "majority)",
                Finding(f"{rejected} of {len(rows)} rows would be rejected even against the "
                        "noise the data show: the target geometry, a length unit, the frames "
                        "of a chain or the detections are wrong"))


def _consider_covariance(problem, values: dict, joint: np.ndarray) -> np.ndarray:
    """What known transforms with a stated error add to the covariance of the unknowns: they
    stay fixed in the fit (their value is the best there is), but an error c of theirs moves
    the solution by K c, K = -N^-1 J_w^T J_cw (J_cw the whitened Jacobian w.r.t. their right
    perturbation), so Sigma_x += K Sigma_c K^T (consider parameters). Zero without any."""
    if not problem.consider_col:
        return np.zeros_like(joint)
    Jc = problem.consider_jacobian(values)
    _, J, _ = problem.residuals(values)
    zero = np.zeros(problem.n_residuals)
    _, Jw = problem.noise.whiten(zero, J)
    _, Jcw = problem.noise.whiten(zero, Jc)
    K = -joint @ (Jw.T @ Jcw)
    var = np.zeros(Jc.shape[1])
    for i, c in problem.consider_col.items():
        e = problem.graph.edge(i)
        var[c:c + 3] = (e.sigma_rotation or 0.0) ** 2
        var[c + 3:c + 6] = (e.sigma_translation or 0.0) ** 2
    return (K * var) @ K.T


def _offset_evidence(problem, values: dict, chi2_with: float, cov: dict) -> dict:
    """Per sensor whose time offset was estimated: the same data solved with that offset held
    at 0 (the same noise levels, robust weights and stream samples), and the likelihood-ratio
    test of the offset: the increase of -2 log L (chi^2 + log det Sigma) without it, for 1
    dof. A supported offset makes the
    fit without it worse beyond OFFSET_EVIDENCE_P; an unsupported one is reported with the
    advice to leave it out, however large its value."""
    import copy

    out = {}
    logdet_with = problem.noise.logdet()  # frozen at the solution, as chi2_with
    for v in [v for v in problem.variables.values() if v.kind == "time_offset"]:
        ds0 = copy.copy(problem.ds)
        ds0.sensors = dict(ds0.sensors)
        ds0.sensors[v.ref] = copy.copy(ds0.sensors[v.ref])
        ds0.sensors[v.ref].time_offset, ds0.sensors[v.ref].time_offset_unknown = 0.0, False
        p0 = Problem(ds0)
        if p0.n_residuals != problem.n_residuals:
            continue  # other rows fall inside the streams at 0: no like-for-like test
        for c0, c in zip(p0.noise.components, problem.noise.components):
            p0.noise.set_sigma(c0, c.sigma)
        p0.noise.weights = problem.noise.weights.copy()
        graph = gtsam.NonlinearFactorGraph()
        graph.add(make_factor(p0))
        x0 = {n: values[n] for n in p0.variables}
        for _ in range(3):  # the whitening held at the estimate, refrozen as the solve does
            p0.noise.freeze(x0)
            g, _ = _levenberg_marquardt(graph, write_values(p0, x0))
            x0 = read_values(p0, g)
        p0.noise.freeze(x0)
        rw, _ = p0.noise.whiten(p0.residuals(x0, want_jacobian=False)[0], None)
        # -2 log likelihood, not chi^2 alone: between two stream samples the interpolated
        # pose's noise is smaller ((1 - a)^2 + a^2 of a sample's variance), so the offset
        # changes the noise model as well as the residuals
        increase = (float(rw @ rw) + p0.noise.logdet()) - (chi2_with + logdet_with)
        p = float(chi2.sf(max(increase, 0.0), 1))
        dt, sd = float(values[v.name][0]), float(np.sqrt(cov[v.name][0, 0]))
        entry = {"likelihood_ratio": increase, "p_value": p,
                 "supported": bool(p < OFFSET_EVIDENCE_P)}
        if not entry["supported"]:
            entry["warning"] = (
                f"time offset of {v.ref}: {dt * 1e3:+.1f} +- {sd * 1e3:.1f} ms estimated, but "
                f"the fit without any offset is as good (-2 log L up by {increase:.2f} for 1 dof, "
                f"p = {p:.2f}): the data do not support an offset; treat it as 0")
        out[v.ref] = entry
    return out


def _plausibility(problem, values: dict, cov: dict) -> list[str]:
    """factorcal.plausibility's judgement of the solution: warnings into the result, and an
    impossible value refused (exit 2) rather than written."""
    from .plausibility import check

    out = []
    for severity, text in check(problem.ds, values, cov):
        if severity == "refuse":
            raise InputError("dataset.yaml", "the solution",
                             "a result a real cell can have", Finding(text))
        out.append(f"implausible: {text}")
    return out


def _given_start(problem, initial: dict) -> dict:
    missing = [n for n in problem.variables if n not in initial]
    if missing:
        raise InputError("calibrate", "initial", "a start value for every unknown",
                         Finding(f"none for {', '.join(missing)}"))
    return {n: initial[n] for n in problem.variables}


def _refuse_unobservable(problem, values, findings=None, information=None,
                         singular_only=False):
    findings = analyse(problem, values, information) if findings is None else findings
    bad = [f for f in findings if f.severity == "unobservable"
           and (not singular_only or f.sigma_units > SINGULAR_UNITS)]
    if bad:
        causes = stream_motion_causes(problem)
        text = bad[0].text + (f"; {'; '.join(causes)}" if causes else "")
        raise InputError("dataset.yaml", "observations", "data that determine every unknown",
                         Finding(text))


def _levenberg_marquardt(graph, values, max_iterations: int | None = None):
    """GTSAM's LM from values, to convergence or for at most ``max_iterations`` iterations
    (each one accepted step: LM raises its damping until the cost decreases)."""
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(max_iterations or LM_MAX_ITERATIONS)
    params.setRelativeErrorTol(LM_RELATIVE_TOL)
    params.setAbsoluteErrorTol(LM_ABSOLUTE_TOL)
    params.setlambdaUpperBound(LM_LAMBDA_UPPER)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    return result, optimizer.iterations()


def robust_kernels_weights(z, m_of, kernel):
    w = np.ones_like(z)
    for m in np.unique(m_of):
        sel = m_of == m
        w[sel] = robust_kernels.weights(z[sel], int(m), kernel)
    return w


def group_label(problem, grp) -> str:
    """The label under which :func:`residual_statistics` reports a residual
    group (the keys of ``solution.residuals`` and of result.yaml's ``residuals``):
    ``<sensor>/<target>`` for an observation (``#<index>`` appended when two observations share
    the pair), ``prior/<edge>`` for a loop through the stream of a ``prior:`` on an unknown
    edge, else the loop's own label (``loop/<edge>``)."""
    if grp.kind == "loop":
        for i, _ in grp.chain:
            e = problem.graph.edge(i)
            if e.kind == "stream" and getattr(e.stream, "prior_of", None):
                return f"prior/{e.stream.prior_of}"
        return grp.label
    names = [f"{o.sensor}/{o.target}" for o in problem.ds.observations]
    label = names[grp.obs.index]
    return f"{label}#{grp.obs.index}" if names.count(label) > 1 else label


def residual_statistics(problem: Problem, values: dict):
    """Per observation: count, RMS in its own units, whitened RMS, down-weighted and outlier
    rows; the outliers themselves; and the total (weighted) chi^2."""
    r, _, valid, Jd = problem.residuals(values, want_jacobian=False, want_noise=True)
    rw, _ = problem.noise.whiten(r, None, Jd)
    std = problem.noise.std(r, Jd)
    problem.noise.row_sizes(r, Jd)  # the robust scale of every row (outliers are judged by it)
    scale = problem.noise.row_scale
    chi2_value = float(rw @ rw)
    stats: dict = {}
    for grp in problem.groups:
        m = ROW_DIM[grp.kind]
        sl = slice(grp.offset, grp.offset + grp.size)
        res = r[sl].reshape(grp.n, m)
        z = (r / std)[sl].reshape(grp.n, m)
        zrow = np.sqrt(np.sum(z**2, axis=1))
        w = problem.noise.weights[sl].reshape(grp.n, m)[:, 0]
        label = group_label(problem, grp)
        if grp.kind == "loop":
            source = "transforms[%d]" % grp.chain[0][0]
            lines = key = np.zeros(grp.n, dtype=int)
            for i, _ in grp.chain:
                e = problem.graph.edge(i)
                if e.kind == "stream" and e.stream.prior_of:
                    # a prior (dataset._prior_edges): its source is the prior's own field
                    source = e.stream.file[len("dataset.yaml ("):-1]
                    break
            else:  # a loop row is a sample of the cycle's first stream: its file and line
                first = next((i for i, _ in grp.chain if problem.graph.edge(i).kind == "stream"
                              and problem.graph.edge(i).stream.line is not None), None)
                if first is not None and grp.interp is None:
                    st = problem.graph.edge(first).stream
                    source = st.file
                    lines = st.line[grp.samples[first][grp.uidx]]
        else:
            source = grp.obs.file
            lines = grp.obs.line[grp.rows]
            sub = grp.obs.wire if grp.obs.wire is not None else grp.obs.corner
            key = np.zeros(grp.n, dtype=int) if sub is None else sub[grp.rows]
        s = stats.setdefault(label, {"kind": grp.kind, "source": source, "m": m, "parts": [],
                                     "z": [], "t": [], "w": [], "line": [], "key": [],
                                     "scale": []})
        s["parts"].append(res)
        s["scale"].append(scale[sl][::m])
        s["z"].append(zrow)
        s["t"].append(grp.t)
        s["w"].append(w)
        s["line"].append(lines)
        s["key"].append(key)
    for s in stats.values():
        res = np.concatenate(s.pop("parts"))
        for key in ("z", "t", "w", "line", "key", "scale"):
            s[key] = np.concatenate(s[key])
        order = np.lexsort((s.pop("key"), s["t"]))  # canonical, whatever the file's row order
        for key in ("z", "t", "w", "line", "scale"):
            s[key] = s[key][order]
        res = res[order]
        m = s["m"]
        s["count"] = len(res)
        s["rms_whitened"] = float(np.sqrt(np.mean(s["z"] ** 2) / m))
        s["downweighted"] = int(np.sum(s["w"] < DOWNWEIGHTED))
        s["bound"] = robust_kernels.outlier_bound(m, len(res))
        # judged against the noise the data show where it is far above the stated one
        # (NoiseModel.row_sizes), as the robust step judged them
        s["outlier"] = s["z"] / s.pop("scale") > s["bound"]
        kind = s["kind"]
        if kind in ("us_point", "us_wire", "us_sphere", "corner"):
            s["rms_px"] = float(np.sqrt(np.mean(np.sum(res[:, :2] ** 2, axis=1))))
        if kind == "us_sphere":  # circle radius, apart from its centre
            s["rms_radius_px"] = float(np.sqrt(np.mean(res[:, 2] ** 2)))
        if kind == "us_point":
            s["rms_elevation"] = float(np.sqrt(np.mean(res[:, 2] ** 2)))
        if kind == "point_pair":
            s["rms_length"] = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
        if kind == "loop":
            s["rms_rotation_rad"] = float(np.sqrt(np.mean(np.sum(res[:, :3] ** 2, axis=1))))
            s["rms_length"] = float(np.sqrt(np.mean(np.sum(res[:, 3:] ** 2, axis=1))))
    return stats, chi2_value


#: A noise level is called inconsistent with the data outside this two-sided chi-square band of
#: its variance factor (q_k / r_k with r_k degrees of freedom, factorcal.noise).
CONSISTENCY_PROBABILITY = 0.998
#: The robust step may reject this share of an observation's rows as outliers without comment
#: beyond the outlier line; above it the warning says that so many rejections point to a wrong
#: model or detections rather than outliers; above REFUSE_REJECTED_SHARE the solve is refused
#: (no robust estimate survives a majority of bad rows).
MAX_REJECTED_SHARE = 0.05
REFUSE_REJECTED_SHARE = 0.5


def consistency_band(dof: float) -> tuple[float, float]:
    """Variance factor band (lo, hi) of a correct noise level with ``dof`` degrees of freedom."""
    lo, hi = mean_chi2_band(1, max(dof, 1e-9), CONSISTENCY_PROBABILITY)  # chi^2 / dof
    return float(lo), float(hi)


def _level_text(value: float, scale: float, unit: str) -> str:
    return f"{value / scale:.4g} {unit}"


def noise_verdict(c) -> str:
    """One word for a noise component after the fit: estimated, weak, consistent, too small,
    too large."""
    if c.estimate is not None:
        return "weakly determined" if c.weakly_determined else "estimated"
    lo, hi = consistency_band(c.redundancy)
    if not np.isfinite(c.factor) or c.redundancy < 1:
        return "too few residuals to judge"
    return ("consistent" if lo <= c.factor <= hi else
            "stated noise too small" if c.factor > hi else "stated noise too large")


def consistency_warnings(problem: Problem, stats: dict) -> list[str]:
    """One line per observation with outliers (and what an unusual share of them means), and
    one per noise level the data disagree with: the variance factor q / r of every noise
    component (factorcal.noise), the one figure of the fit's quality."""
    out = []
    ds = problem.ds
    for label, s in stats.items():
        n_out = int(np.sum(s["outlier"]))
        rejected = int(np.sum(s["w"] == 0))
        if n_out:
            times = np.unique(s["t"][s["outlier"]])
            where = f"at t = {', '.join(f'{x:.3f}' for x in times[:8])} s"
            more = f" and {len(times) - 8} more times" if len(times) > 8 else ""
            out.append(f"{label} ({s['source']}): {n_out} of {s['count']} rows are outliers "
                       f"(z > {s['bound']:.1f}) {where}{more}; each is listed under outliers "
                       "with its file line")
        if rejected > MAX_REJECTED_SHARE * s["count"]:
            out.append(f"{label} ({s['source']}): the robust step rejected {rejected} of "
                       f"{s['count']} rows ({100 * rejected / s['count']:.0f} %), judged against "
                       "the noise the data show: more than outliers usually are; the model "
                       "(target geometry, a length unit, a time offset) or the detections are "
                       "likely wrong, and the result rests on the rows left")
    for c in problem.noise.components:
        unit, scale = _display_unit(c, ds)
        verdict = noise_verdict(c)
        if verdict == "weakly determined":
            out.append(f"noise of {c.label}: estimated {_level_text(c.sigma, scale, unit)} "
                       f"but the data hold only {c.redundancy:.1f} effective observations of "
                       "it: the estimate is uncertain and the reported covariances may be "
                       f"optimistic; state it in the dataset ({c.field}) if it is known")
        elif verdict == "estimated" and c.sigma >= c.estimate.high * (1 - 1e-6):
            out.append(f"noise of {c.label}: the estimate stopped at the top of its range "
                       f"({_level_text(c.estimate.high, scale, unit)}): the data want more "
                       f"({c.field}: widen the range, or check the model)")
        elif verdict in ("stated noise too small", "stated noise too large"):
            lo, hi = consistency_band(c.redundancy)
            f = c.factor
            data = _level_text(c.sigma * np.sqrt(f), scale, unit)
            stated = _level_text(c.sigma, scale, unit)
            if f > hi:
                tail = ("the stated noise is too small (or the target geometry or a length "
                        "unit is wrong); the reported sigma are too small")
            else:
                tail = "the stated noise is too large; the reported sigma are pessimistic"
            out.append(f"noise of {c.label}: the residuals show {data} where {stated} is stated "
                       f"({np.sqrt(f):.2f}x; variance factor {f:.2f}, expected {lo:.2f}-"
                       f"{hi:.2f} for {c.redundancy:.0f} dof): {tail}; write {c.field}: "
                       "estimate to have it estimated")
    return out


def _display_unit(c, ds) -> tuple[str, float]:
    """(unit, SI per unit) in which a component is shown: px, the dataset's length unit, deg."""
    if c.unit == "m":
        return ds.length_unit, ds.scale
    if c.unit == "rad":
        return "deg", np.pi / 180.0
    return "px", 1.0
