"""Solve a dataset: closed-form start, Levenberg-Marquardt, marginal covariances."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import gtsam
import numpy as np

from .dataset import load_dataset
from .engine import ROW_DIM, Problem, make_factor, read_values, write_values
from .errors import InputError
from .initialize import initial_values

LM_MAX_ITERATIONS = 100
LM_RELATIVE_TOL = 1e-10
LM_ABSOLUTE_TOL = 1e-12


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
    warnings: list = field(default_factory=list)


def calibrate(dataset, *, progress=None) -> Solution:
    """Calibrate a ``factorcal-dataset/1`` directory (or a loaded Dataset)."""
    ds = load_dataset(dataset) if isinstance(dataset, (str, Path)) else dataset
    start = time.perf_counter()
    problem = Problem(ds)
    init = initial_values(problem)
    graph = gtsam.NonlinearFactorGraph()
    graph.add(make_factor(problem))
    values0 = write_values(problem, init)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(LM_MAX_ITERATIONS)
    params.setRelativeErrorTol(LM_RELATIVE_TOL)
    params.setAbsoluteErrorTol(LM_ABSOLUTE_TOL)
    optimizer = gtsam.LevenbergMarquardtOptimizer(graph, values0, params)
    initial_error = graph.error(values0)
    result = optimizer.optimize()
    final_error = graph.error(result)
    try:
        marginals = gtsam.Marginals(graph, result)
        keys = gtsam.KeyVector([v.key for v in problem.variables.values()])
        joint = marginals.jointMarginalCovariance(keys).fullMatrix()
    except RuntimeError as err:
        raise InputError(
            str(ds.path / "dataset.yaml"),
            "observations",
            "data that determine every unknown",
            f"the information matrix is singular ({str(err).splitlines()[0]})",
        ) from None
    est = read_values(problem, result)
    cov = {name: joint[sl, sl] for name, sl in problem.var_cols.items()}
    stats, chi2 = residual_statistics(problem, est)
    dof = problem.n_residuals - problem.n_params
    return Solution(
        problem=problem,
        values=est,
        covariance=cov,
        joint_covariance=joint,
        initial=init,
        iterations=optimizer.iterations(),
        initial_error=initial_error,
        final_error=final_error,
        residuals=stats,
        chi2=chi2,
        dof=dof,
        seconds=time.perf_counter() - start,
    )


def residual_statistics(problem: Problem, values: dict):
    """Per observation: count, RMS in its own units, whitened RMS; and the total chi^2."""
    r, J, Jd, valid = problem.evaluate(values)
    rw, _ = problem.whiten(r, J[:, :0], Jd)
    _, std = problem.residual_std(values)
    chi2 = float(rw @ rw)
    stats: dict = {}
    names = [f"{o.sensor}/{o.target}" for o in problem.ds.observations]
    names = [n if names.count(n) == 1 else f"{n}#{k}" for k, n in enumerate(names)]
    for grp in problem.groups:
        m = ROW_DIM[grp.kind]
        res = r[grp.offset : grp.offset + grp.size].reshape(grp.n, m)
        z = (r / std)[grp.offset : grp.offset + grp.size].reshape(grp.n, m)
        if grp.kind == "loop":
            label, source = grp.label, "transforms[%d]" % grp.chain[0][0]
        else:
            label, source = names[grp.obs.index], grp.obs.file
        s = stats.setdefault(
            label, {"kind": grp.kind, "source": source, "parts": [], "z": [], "t": []}
        )
        s["parts"].append(res)
        s["z"].append(z)
        s["t"].append(grp.t)
    for s in stats.values():
        res = np.concatenate(s.pop("parts"))
        z = np.concatenate(s.pop("z"))
        s["t"] = np.concatenate(s["t"])
        s["count"] = len(res)
        s["rms_whitened"] = float(np.sqrt(np.mean(z**2)))
        kind = s["kind"]
        if kind in ("us_point", "us_wire", "corner"):
            s["rms_px"] = float(np.sqrt(np.mean(np.sum(res[:, :2] ** 2, axis=1))))
        if kind == "us_point":
            s["rms_elevation"] = float(np.sqrt(np.mean(res[:, 2] ** 2)))
        if kind == "point_pair":
            s["rms_length"] = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
        if kind == "loop":
            s["rms_rotation_rad"] = float(np.sqrt(np.mean(np.sum(res[:, :3] ** 2, axis=1))))
            s["rms_length"] = float(np.sqrt(np.mean(np.sum(res[:, 3:] ** 2, axis=1))))
    return stats, chi2
