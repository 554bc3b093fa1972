"""Solve a dataset: closed-form start, Levenberg-Marquardt, marginal covariances."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np
from scipy.stats import chi2

from .dataset import load_dataset
from .engine import ROW_DIM, Problem, make_factor, read_values, write_values
from . import robust as robust_kernels
from .errors import Finding, InputError
from .initialize import initial_values
from .observability import analyse, sanitized, stream_motion_causes

LM_MAX_ITERATIONS = 100
LM_RELATIVE_TOL = 1e-10
LM_ABSOLUTE_TOL = 1e-12
#: IRLS: at most this many re-weighting rounds per kernel; stop when no weight moves more.
IRLS_MAX_ROUNDS = 10
IRLS_WEIGHT_TOL = 1e-3
#: The frozen whitening has settled when refreezing it moves the cost by less than this share.
WHITENING_TOL = 1e-6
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
    chi2: float
    dof: int
    seconds: float
    robust: str = "trim"
    warnings: list = field(default_factory=list)


def calibrate(dataset, *, robust: str = "trim") -> Solution:
    """Calibrate a ``factorcal-dataset/1`` directory (or a loaded Dataset).

    ``robust``: ``trim`` (default: Huber, then rows beyond the 99.9 % bound of a correct model
    get weight 0 and the rest full weight, from the Huber solution), ``huber``, ``cauchy``
    (Huber first, then the redescending Cauchy kernel from the Huber solution) or ``none``.
    Weights are iterated to a fixed point (IRLS, each round a full LM solve with the weights
    held fixed, so LM always sees a consistent cost).
    """
    if robust not in robust_kernels.KERNELS:
        raise InputError("command line", "--robust",
                         f"one of {', '.join(robust_kernels.KERNELS)}", robust)
    ds = load_dataset(dataset) if isinstance(dataset, (str, Path)) else dataset
    start = time.perf_counter()
    problem = Problem(ds)
    init = initial_values(problem)
    _refuse_unobservable(problem, sanitized(problem, init))
    graph = gtsam.NonlinearFactorGraph()
    graph.add(make_factor(problem))
    values = write_values(problem, init)
    initial_error = graph.error(values)
    stages = {"none": ["none"], "huber": ["huber"], "cauchy": ["huber", "cauchy"],
              "trim": ["huber", "trim"]}[robust]
    iterations = 0
    for kernel in stages:
        lm_error = None
        for round_ in range(IRLS_MAX_ROUNDS):
            # weights from the current estimate (the closed-form start first), then LM with
            # them held fixed: a gross outlier never gets full weight, not even in step one
            est = read_values(problem, values)
            z, m = row_sizes(problem, est)
            w = robust_kernels_weights(z, m, kernel)
            change = float(np.max(np.abs(w - problem.weights))) if len(w) else 0.0
            problem.weights = w
            # the stream samples at their posterior and the noise blocks' whitening are held
            # fixed too (Problem.correct_streams, Problem.freeze_whitening)
            if lm_error is not None or kernel != stages[0]:
                # not at the closed-form start: its misfit is no evidence about the samples
                problem.correct_streams(est)
            problem.freeze_whitening(est)
            settled = lm_error is not None and abs(graph.error(values) - lm_error) <= \
                WHITENING_TOL * max(lm_error, 1.0)
            if round_ > 0 and change < IRLS_WEIGHT_TOL and settled:
                break
            values, n_it = _levenberg_marquardt(graph, values)
            lm_error = graph.error(values)
            iterations += n_it
    problem.freeze_whitening(read_values(problem, values))  # the final point's own noise
    final_error = graph.error(values)
    est = read_values(problem, values)
    findings = analyse(problem, est)  # before the marginals: a singular system is named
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
    cov = {name: joint[sl, sl] for name, sl in problem.var_cols.items()}
    stats, chi2_value = residual_statistics(problem, est)
    dof = problem.n_residuals - problem.n_params
    warnings = [f"weak: {f.text}" for f in findings] + consistency_warnings(problem, stats)
    problem.freeze_whitening(None)  # later users evaluate elsewhere (e.g. at the truth)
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
    )


def _refuse_unobservable(problem, values, findings=None):
    findings = analyse(problem, values) if findings is None else findings
    bad = [f for f in findings if f.severity == "unobservable"]
    if bad:
        causes = stream_motion_causes(problem)
        text = bad[0].text + (f"; {'; '.join(causes)}" if causes else "")
        raise InputError("dataset.yaml", "observations", "data that determine every unknown",
                         Finding(text))


def _levenberg_marquardt(graph, values):
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(LM_MAX_ITERATIONS)
    params.setRelativeErrorTol(LM_RELATIVE_TOL)
    params.setAbsoluteErrorTol(LM_ABSOLUTE_TOL)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values, params)
    result = optimizer.optimize()
    return result, optimizer.iterations()


def row_sizes(problem: Problem, values: dict):
    """Standardised size z of every measurement row (see factorcal.robust), expanded to the
    row's residual dimensions, and each dimension's row size m."""
    r, std = problem.residual_std(values)
    zz = (r / std) ** 2
    z = np.empty_like(r)
    m_of = np.empty(len(r), dtype=int)
    for grp in problem.groups:
        m = ROW_DIM[grp.kind]
        sl = slice(grp.offset, grp.offset + grp.size)
        zr = np.sqrt(zz[sl].reshape(grp.n, m).sum(axis=1))
        z[sl] = np.repeat(zr, m)
        m_of[sl] = m
    return z, m_of


def robust_kernels_weights(z, m_of, kernel):
    w = np.ones_like(z)
    for m in np.unique(m_of):
        sel = m_of == m
        w[sel] = robust_kernels.weights(z[sel], int(m), kernel)
    return w


def residual_statistics(problem: Problem, values: dict):
    """Per observation: count, RMS in its own units, whitened RMS, down-weighted and outlier
    rows; the outliers themselves; and the total (weighted) chi^2."""
    r, J, Jd, valid = problem.evaluate(values, want_parameters=False)
    rw, _ = problem.whiten(r, J, Jd)
    _, std = problem.residual_std(values)
    chi2_value = float(rw @ rw)
    stats: dict = {}
    names = [f"{o.sensor}/{o.target}" for o in problem.ds.observations]
    names = [n if names.count(n) == 1 else f"{n}#{k}" for k, n in enumerate(names)]
    for grp in problem.groups:
        m = ROW_DIM[grp.kind]
        sl = slice(grp.offset, grp.offset + grp.size)
        res = r[sl].reshape(grp.n, m)
        z = (r / std)[sl].reshape(grp.n, m)
        zrow = np.sqrt(np.sum(z**2, axis=1))
        w = problem.weights[sl].reshape(grp.n, m)[:, 0]
        if grp.kind == "loop":
            label, source = grp.label, "transforms[%d]" % grp.chain[0][0]
            for i, _ in grp.chain:
                e = problem.graph.edge(i)
                if e.kind == "stream" and e.stream.prior_of:
                    # a prior (dataset._prior_edges): named by the unknown edge it constrains
                    label = f"prior/{e.stream.prior_of}"
                    source = e.stream.file[len("dataset.yaml ("):-1]
            lines = key = np.zeros(grp.n, dtype=int)
        else:
            label, source = names[grp.obs.index], grp.obs.file
            lines = grp.obs.line[grp.rows]
            sub = grp.obs.wire if grp.obs.wire is not None else grp.obs.corner
            key = np.zeros(grp.n, dtype=int) if sub is None else sub[grp.rows]
        s = stats.setdefault(label, {"kind": grp.kind, "source": source, "m": m, "parts": [],
                                     "z": [], "t": [], "w": [], "line": [], "key": [],
                                     "chi2_inliers": 0.0, "dims_inliers": 0})
        n_rows = grp.n if grp.kind == "loop" else len(grp.obs.t)
        inlier = zrow <= robust_kernels.outlier_bound(m, n_rows)
        s["chi2_inliers"] += problem.group_chi2(r, Jd, grp, inlier)
        s["dims_inliers"] += int(np.sum(inlier)) * m
        s["parts"].append(res)
        s["z"].append(zrow)
        s["t"].append(grp.t)
        s["w"].append(w)
        s["line"].append(lines)
        s["key"].append(key)
    for s in stats.values():
        res = np.concatenate(s.pop("parts"))
        for key in ("z", "t", "w", "line", "key"):
            s[key] = np.concatenate(s[key])
        order = np.lexsort((s.pop("key"), s["t"]))  # canonical, whatever the file's row order
        for key in ("z", "t", "w", "line"):
            s[key] = s[key][order]
        res = res[order]
        m = s["m"]
        s["count"] = len(res)
        s["rms_whitened"] = float(np.sqrt(np.mean(s["z"] ** 2) / m))
        s["downweighted"] = int(np.sum(s["w"] < DOWNWEIGHTED))
        s["bound"] = robust_kernels.outlier_bound(m, len(res))
        s["outlier"] = s["z"] > s["bound"]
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


#: The fit of a group is called inconsistent with its stated noise outside this two-sided
#: chi-square band (per group, inlier rows).
CONSISTENCY_PROBABILITY = 0.998


def consistency_warnings(problem: Problem, stats: dict) -> list[str]:
    """Chi-square check of every observation group's inlier rows against its stated noise, and
    one line per group that has outliers."""
    out = []
    shrink = max(1.0 - problem.n_params / problem.n_residuals, 1e-3)  # what the fit absorbs
    tail = (1 - CONSISTENCY_PROBABILITY) / 2
    for label, s in stats.items():
        n_out = int(np.sum(s["outlier"]))
        if n_out:
            times = np.unique(s["t"][s["outlier"]])
            where = f"at t = {', '.join(f'{x:.3f}' for x in times[:8])} s"
            more = f" and {len(times) - 8} more times" if len(times) > 8 else ""
            out.append(f"{label} ({s['source']}): {n_out} of {s['count']} rows are outliers "
                       f"(z > {s['bound']:.1f}) {where}{more}; each is listed under outliers "
                       "with its file line")
        dof = s["dims_inliers"] * shrink
        if dof < 1:
            continue
        q = s["chi2_inliers"] / dof
        lo, hi = chi2.ppf(tail, dof) / dof, chi2.ppf(1 - tail, dof) / dof
        if q > hi:
            out.append(
                f"{label} ({s['source']}): residuals are {np.sqrt(q):.2f}x their stated noise "
                f"(chi2/dof {q:.2f}, expected {lo:.2f}-{hi:.2f}): the noise is underestimated, "
                "the target geometry is wrong or a length unit is off; the reported sigma are "
                "too small")
        elif q < lo:
            out.append(
                f"{label} ({s['source']}): residuals are only {np.sqrt(q):.2f}x their stated "
                f"noise (chi2/dof {q:.2f}, expected {lo:.2f}-{hi:.2f}): the stated noise is too "
                "large; the reported sigma are pessimistic")
    return out
