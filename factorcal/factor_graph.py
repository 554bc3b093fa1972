"""GTSAM glue: the problem's variables as gtsam.Values, and its one batched factor.

The factor GTSAM sees is the problem compressed to its normal equations. At a linearisation
point the whitened residuals ``r_w`` (M,) and Jacobian ``J_w`` (M, P) satisfy, for every step d,

    ||r_w + J_w d||^2 = ||z + H d||^2 + rho^2,   H^T H = J_w^T J_w,   H^T z = J_w^T r_w,
    rho^2 = ||r_w||^2 - ||z||^2,

so a factor of P + 1 rows ``[z; rho]`` with Jacobian ``[H; 0]`` has exactly the linear model of
the M-row factor (LM's predicted decrease is unchanged), and its error at any point is the full
nonlinear cost: an error-only call returns ``[0, ..., 0, ||r_w(x)||]``. ``gtsam.Marginals`` then
inverts a P x P system instead of converting a 74,100 x 41 dense factor to a Hessian. H is the
Cholesky factor of the column-scaled normal equations (scaling by sqrt(diag N) keeps metres,
radians and pixels on one footing), with an eigen-decomposition for a singular system.
"""

from __future__ import annotations

import gtsam
import numpy as np

#: Row chunk for J^T J: one call over 74,100 rows is slower than chunks of a few thousand rows
#: in OpenBLAS.
NORMAL_EQUATION_CHUNK = 8192
#: Relative eigenvalue below which a direction of a singular system is dropped.
SINGULAR_RELATIVE = 1e-15


def read_values(problem, values: gtsam.Values) -> dict:
    out = {}
    for v in problem.variables.values():
        if v.kind in ("pose", "pose_sample"):
            P = values.atPose3(v.key)
            out[v.name] = (P.rotation().matrix(), P.translation())
        else:
            out[v.name] = np.asarray(values.atVector(v.key), dtype=float)
    return out


def write_values(problem, init: dict) -> gtsam.Values:
    values = gtsam.Values()
    for v in problem.variables.values():
        x = init[v.name]
        if v.kind in ("pose", "pose_sample"):
            values.insert(v.key, gtsam.Pose3(gtsam.Rot3(np.asarray(x[0])), np.asarray(x[1])))
        else:
            values.insert(v.key, np.asarray(x, dtype=float).reshape(-1))
    return values


def normal_equations(Jw: np.ndarray, rw: np.ndarray):
    """``N = J_w^T J_w`` and ``g = J_w^T r_w``, summed over row chunks."""
    P = Jw.shape[1]
    N = np.zeros((P, P))
    g = np.zeros(P)
    for s in range(0, len(rw), NORMAL_EQUATION_CHUNK):
        Jc = Jw[s:s + NORMAL_EQUATION_CHUNK]
        N += Jc.T @ Jc
        g += Jc.T @ rw[s:s + NORMAL_EQUATION_CHUNK]
    return N, g


def compress(N: np.ndarray, g: np.ndarray, cost: float):
    """(H (P, P), z (P,), rho) with ``H^T H = N``, ``H^T z = g``, ``rho^2 = cost - |z|^2``."""
    D = np.sqrt(np.diag(N))
    D = np.where(D > 0, D, 1.0)
    Ns = N / np.outer(D, D)
    try:
        L = np.linalg.cholesky(Ns)
        H = L.T * D[None, :]
        z = np.linalg.solve(L, g / D)
    except np.linalg.LinAlgError:
        lam, V = np.linalg.eigh(Ns)
        keep = lam > SINGULAR_RELATIVE * max(float(lam.max()), 1e-300)
        root = np.sqrt(np.where(keep, lam, 0.0))
        H = (root[:, None] * V.T) * D[None, :]
        z = np.where(keep, (V.T @ (g / D)) / np.where(keep, root, 1.0), 0.0)
    rho = float(np.sqrt(max(cost - float(z @ z), 0.0)))
    return H, z, rho


class BatchedFactor:
    """The problem's one factor (module docstring), and what its last linearisation knew: the
    normal equations N, g at ``last_point`` (the solver reuses them for the step size in sigma
    and the observability check)."""

    def __init__(self, problem):
        self.problem = problem
        self.keys = [v.key for v in problem.variables.values()]
        self.cols = [problem.var_cols[v.name] for v in problem.variables.values()]
        self.last = None  # (point, N, g, cost, key) of the last linearisation
        self._cost = None  # (key, cost) of the last point whose cost was asked
        self.evaluations = 0

    def whitened(self, x: dict, want_jacobian: bool):
        """Whitened residuals (and Jacobian) at x, by the solver's path when the whitening is
        frozen, else by the reference path (which the unfrozen whitening needs)."""
        p = self.problem
        self.evaluations += 1
        if p.noise.frozen is not None:
            r, J, _ = p.residuals(x, want_jacobian=want_jacobian)
            return p.noise.whiten(r, J)
        r, J, _, Jd = p.residuals(x, want_jacobian=want_jacobian, want_noise=True)
        return p.noise.whiten(r, J, Jd)

    def _key(self, x: dict):
        """The point and the noise model's generation: what a whitened evaluation depends on."""
        p = self.problem
        return (p.noise.generation, p.stream_offset is None) + p.point_key(x)

    def linearize(self, x: dict):
        key = self._key(x)
        if self.last is not None and self.last[4] == key:  # LM's last step, then Marginals
            return self.last[1], self.last[2], self.last[3]
        p = self.problem
        if p.noise.frozen is not None:  # block by block, on each block's support
            self.evaluations += 1
            r, J, _ = p.residuals(x, want_jacobian=True)
            N, g, cost = p.noise.normal_equations(r, J)
        else:
            rw, Jw = self.whitened(x, True)
            N, g = normal_equations(Jw, rw)
            cost = float(rw @ rw)
        self.last = (x, N, g, cost, key)
        self._cost = (key, cost)
        return N, g, cost

    def cost(self, x: dict) -> float:
        """||r_w(x)||^2, remembered for the last point asked (LM asks again for the point it
        stopped at, the solver for the error there)."""
        key = self._key(x)
        if self._cost is not None and self._cost[0] == key:
            return self._cost[1]
        rw, _ = self.whitened(x, False)
        self._cost = (key, float(rw @ rw))
        return self._cost[1]

    def error_func(self, this, values, H):
        x = read_values(self.problem, values)
        P = self.problem.n_params
        if H is None:
            e = np.zeros(P + 1)
            e[P] = np.sqrt(self.cost(x))
            return e
        N, g, cost = self.linearize(x)
        Hc, z, rho = compress(N, g, cost)
        full = np.vstack([Hc, np.zeros((1, P))])
        for k, c in enumerate(self.cols):
            H[k] = np.ascontiguousarray(full[:, c])
        return np.concatenate([z, [rho]])

    def factor(self) -> gtsam.CustomFactor:
        noise = gtsam.noiseModel.Unit.Create(self.problem.n_params + 1)
        return gtsam.CustomFactor(noise, self.keys, self.error_func)


def make_factor(problem) -> gtsam.CustomFactor:
    """One batched factor over every residual of the problem (whitened inside, compressed to
    its normal equations: module docstring). The factor object stays reachable as
    ``problem.batched`` (its last linearisation)."""
    problem.batched = BatchedFactor(problem)
    return problem.batched.factor()
