"""The noise model of a problem: noise blocks, their whitening, stream samples at their
posterior, and the noise levels themselves (stated or estimated, as variance components).

Noise blocks
    A stream sample is ``T_measured = T_true * Exp(delta)``, ``delta ~ N(0, diag(sigma))``
    (or the sample's own 6x6 covariance, ``Stream.cov``). Rather than one Pose3 variable per
    sample, the noise is marginalised exactly to first order: all residuals at one time ``t``
    form a block whose covariance is ``Sigma_b = diag(sigma_meas^2 / w) + J_delta Sigma_delta
    J_delta^T`` (``J_delta`` the Jacobian of the block's residuals w.r.t. every stream sample at
    ``t``, ``w`` the robust weights), and the block is whitened by its Cholesky factor. This
    equals the Schur complement of per-sample pose variables with priors, so the marginal
    covariances include the robot's and the tracker's noise, at the cost of one batched factor.

Noise components
    Every noise level of the dataset is one component: the ``sigma_px`` of an observation (or
    its elevation / radius / point-pair sigma), and the rotation and the translation sigma of
    each stream. ``Sigma = sum_k theta_k Q_k`` with ``theta_k = sigma_k^2``. Components the
    dataset marks ``estimate`` are estimated from the residuals by variance-component estimation
    (Foerstner 1979; Koch 1999, ch. 3.6): at the solution, with ``e = Sigma^-1 v`` (v the
    residuals) and ``W = Sigma^-1 - Sigma^-1 J N^-1 J^T Sigma^-1`` (N the information matrix),
    ::

        q_k = e^T (theta_k Q_k) e                         (the component's share of chi^2)
        r_k = tr(W theta_k Q_k)                           (its redundancy; sum_k r_k = M - P)
        theta_k <- theta_k q_k / r_k

    iterated with the solve until it settles (the REML fixed point); ``q_k / r_k`` is the
    component's variance factor, 1 when the data agree with the level. A stated level keeps its
    value, but its factor is reported: how far the data disagree with it. Robust weights enter
    as variance inflation (``Sigma_ii = sigma^2 / w_i``); a measurement row's share of the
    redundancy is multiplied by its weight, so that a rejected row (w = 0) counts neither in q
    nor in r (the weighted-residual scale estimate of M-estimation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factorcal.factors import _kernels

from .parallel import map_ordered

POSE_DOF = 6
#: A row of weight 0 (rejected) is whitened as if its variance were 1/MIN_WEIGHT times larger.
MIN_WEIGHT = 1e-12
#: Variance-component steps per refresh (at one estimate), until no level moves by more than
#: VCE_INNER_TOL (relative); the solver re-solves and refreshes until a refresh's first step
#: moves none by more than its own tolerance.
VCE_STEPS_PER_REFRESH = 8
VCE_INNER_TOL = 1e-3
#: An estimated level with less redundancy (effective observations) than this is reported as
#: weakly determined by the data (NoiseComponent.weakly_determined).
MIN_REDUNDANCY = 3.0
#: The robust step judges rows against the data's own scale where an observation's median row
#: size says its noise is more than this factor (in variance) above what the model states.
ROBUST_SCALE_MIN = 1.5
#: Relative jitter added to a block covariance's diagonal if Cholesky fails (exactly singular).
CHOLESKY_JITTER = 1e-12
#: Noise blocks are factored and whitened this many at a time: a chunk's intermediates stay in
#: the CPU's caches (10,000 blocks of 24 x 24 are 46 MB an array). Factoring the blocks of the
#: bench's scaling rig: 0.19 s -> 0.11 s at 10,000 frames, 0.052 s -> 0.041 s at 3,000 (the same
#: process, best of 3, against all blocks at once); the results are the same to rounding.
BLOCK_CHUNK = 256


@dataclass
class NoiseComponent:
    """One noise level: an observation's pixel (or length) sigma, or a stream's rotation or
    translation sigma."""

    label: str  # e.g. "us/zph (us_wires.csv) sigma_px", "tracker_probe.csv rotation"
    kind: str  # "measurement" | "stream"
    unit: str  # "px" | "m" | "rad"
    stated: float  # the dataset's value (the start of an estimate), in ``unit``
    sigma: float  # the value in use
    estimate: object = None  # dataset.Estimate (start, low, high) or None: stated
    rows: np.ndarray | None = None  # measurement: its residual indices
    cols: np.ndarray | None = None  # stream: its columns of the stream-noise Jacobian
    field: str = ""  # where the dataset states it, e.g. "observations[0].sigma_px"
    #: at the last estimate: the component's chi^2 share q_k and redundancy r_k
    q: float = float("nan")
    redundancy: float = float("nan")
    @property
    def sigma_std(self) -> float:
        """1 sigma of an estimated level: var(theta) ~ 2 theta^2 / r, so sigma / sqrt(2 r)."""
        return self.sigma / np.sqrt(2.0 * self.redundancy) if self.redundancy > 0 else np.inf

    @property
    def weakly_determined(self) -> bool:
        """An estimated level the data say little about: redundancy below MIN_REDUNDANCY
        effective observations (its variance then uncertain by more than ~80 %; REML may put
        it near zero)."""
        return self.estimate is not None and not self.redundancy >= MIN_REDUNDANCY

    @property
    def factor(self) -> float:
        """Variance factor q / r: 1 when the residuals agree with ``sigma``."""
        return self.q / self.redundancy if self.redundancy > 0 else float("nan")


_TERM_UNIT = {"sigma_px": "px", "sigma_radius_px": "px", "sigma_elevation": "m", "sigma": "m"}


class NoiseModel:
    """Noise blocks, whitening and noise components of one ``engine.Problem``."""

    def __init__(self, problem):
        self.p = problem
        self.sigma_meas = problem.sigma_meas.copy()
        self.blocks = problem.blocks
        diag = []
        for i in problem.graph.streams:
            st = problem.graph.edge(i).stream
            diag += [st.sigma_rotation**2] * 3 + [st.sigma_translation**2] * 3
        self.sigma_delta_sq = np.asarray(diag, dtype=float)
        #: Robust re-weighting: a row with weight w is treated as if its variance were 1/w
        #: times larger (IRLS by variance inflation, works inside correlated noise blocks).
        self.weights = np.ones(problem.n_residuals)
        #: per residual: the divisor of its row size z for the robust step (row_sizes)
        self.row_scale = np.ones(problem.n_residuals)
        #: Whitening held fixed (per block size: the inverse Cholesky factors), or None: then
        #: every whitening uses the noise at the point it is given (see freeze).
        self._frozen: dict | None = None
        #: bumped whenever what a whitened evaluation depends on changes (the frozen whitening,
        #: a level, the stream samples): the batched factor's memo keys on it
        self.generation = 0
        self.components: list[NoiseComponent] = self._components()
        self._support: dict = {}  # block size -> parameter columns (support)
        self._sample_rows: dict | None = None  # stream -> each residual's sample (-1: none)
        self._delta_rows: dict | None = None  # stream -> (its rows, their samples)
        self.other_redundancy = 0.0  # see variance_components

    # --- components ------------------------------------------------------------------------
    def _components(self) -> list[NoiseComponent]:
        p = self.p
        out: dict = {}
        names = [f"{o.sensor}/{o.target}" for o in p.ds.observations]
        for grp, terms in p.noise_terms:
            if grp.kind == "loop":
                continue
            obs = grp.obs
            for j, (term, sigma, est) in enumerate(terms):
                key = ("obs", obs.index, term)
                rows = grp.offset + np.arange(grp.n) * grp.m + j
                if key not in out:
                    out[key] = NoiseComponent(
                        f"{names[obs.index]} ({obs.file}) {term}", "measurement",
                        _TERM_UNIT.get(term, "px"), float(sigma), float(sigma), est, [rows],
                        field=f"observations[{obs.index}].{term}")
                else:
                    out[key].rows.append(rows)
        for c in out.values():
            c.rows = np.sort(np.concatenate(c.rows))
        for i, col in p.stream_col.items():
            e = p.graph.edge(i)
            st = e.stream
            if st.cov is not None:
                continue
            for part, sigma, est, off, unit in (
                    ("rotation", st.sigma_rotation, getattr(st, "estimate_rotation", None), 0,
                     "rad"),
                    ("translation", st.sigma_translation,
                     getattr(st, "estimate_translation", None), 3, "m")):
                if sigma == 0 and est is None:
                    continue
                src = st.file if not st.prior_of else f"prior of {st.prior_of}"
                out[("stream", i, part)] = NoiseComponent(
                    f"{src} {part}", "stream", unit, float(sigma), float(sigma), est,
                    cols=col + off + np.arange(3), field=f"transforms[{i}].sigma.{part if part == 'translation' else 'rotation_deg'}")
        return list(out.values())

    @property
    def frozen(self) -> dict | None:
        return self._frozen

    @frozen.setter
    def frozen(self, value: dict | None) -> None:
        self._frozen = value
        self.generation += 1

    @property
    def estimated(self) -> list[NoiseComponent]:
        return [c for c in self.components if c.estimate is not None]

    def set_sigma(self, c: NoiseComponent, sigma: float) -> None:
        self.generation += 1
        c.sigma = float(sigma)
        if c.kind == "measurement":
            self.sigma_meas[c.rows] = c.sigma
        else:
            self.sigma_delta_sq[c.cols] = c.sigma**2

    # --- whitening -------------------------------------------------------------------------
    def freeze(self, values: dict | None) -> None:
        """Hold the noise blocks' whitening at ``values`` (None: release it).

        The block covariance Sigma_b(x) = diag(sigma^2 / w) + J_delta(x) Sigma_delta
        J_delta(x)^T moves with the estimate, and the Jacobian the solver gets leaves out
        d(L_b^-1)/dx. With the whitening free, LM therefore sees a cost whose slope its
        Jacobian does not match and stalls short of the minimum where the stream noise is large
        against the measurement noise (seen on weak scan plans: chi^2 at the truth lower than
        at the stall). Held fixed, each LM run minimises a cost its Jacobian is exact for;
        ``solve.calibrate`` then refreezes at the new estimate until the whitening stops
        moving (a fixed point, the way IRLS treats the robust weights)."""
        if values is None:
            self.frozen = None
            return
        self.frozen = None
        _, _, _, Jd = self.p.residuals(values, want_jacobian=False, want_noise=True)
        self.frozen = self.inverse_factors(Jd)

    def logdet(self) -> float:
        """log det Sigma of the frozen whitening (sum over the noise blocks): the part of -2 log
        likelihood beside chi^2, needed where two fits' noise models differ (an interpolated
        stream's noise shrinks between its samples: factorcal.engine, Temporal offset)."""
        return float(sum(-2.0 * np.sum(np.log(np.abs(np.diagonal(Linv, axis1=1, axis2=2))))
                         for Linv in self.frozen.values()))

    def inverse_factors(self, Jd) -> dict:
        """{block size: L^-1 (nb, d, d)} with L L^T = Sigma_b (see block_factors); by the
        compiled kernel (``cholesky_inverse``) where the blocks hold at least
        ``factors._kernels.MIN_RESIDUALS`` residuals."""
        def inverse(S, compiled):
            if compiled:
                Linv, ok = cholesky_inverse(S)
                if ok.all():
                    return Linv
            return lower_inverse(cholesky(S))  # numpy's, with its jitter where S is not PD

        out = {}
        for d, idx in self.blocks.items():
            compiled = self.p.compiled(idx.size)
            out[d] = np.concatenate(map_ordered(
                lambda c, idx=idx, compiled=compiled: inverse(self._block_cov(Jd, idx[c]),
                                                              compiled),
                _chunks(len(idx))))
        return out

    def block_factors(self, Jd):
        """(block size, L (nb, d, d)) with L L^T = Sigma_b, robust weights included."""
        for d, idx in self.blocks.items():
            yield d, np.concatenate([cholesky(self._block_cov(Jd, idx[c]))
                                     for c in _chunks(len(idx))])

    def _block_cov(self, Jd, idx):
        """Sigma_b (nb, d, d) of the noise blocks whose residual indices are idx (nb, d)."""
        d = idx.shape[1]
        S = self._delta_cov(Jd[idx], idx)  # J Sigma J^T
        diag = S[:, np.arange(d), np.arange(d)] + self.sigma_meas[idx] ** 2
        S[:, np.arange(d), np.arange(d)] = diag / np.maximum(self.weights[idx], MIN_WEIGHT)
        return S

    def whiten(self, r, J, Jd=None):
        """Whiten per noise block: L_b^-1 r_b, L_b^-1 J_b with L_b L_b^T = Sigma_b (J may be
        None or have no columns: an error-only evaluation); with the whitening frozen, Jd is
        not used."""
        rw = np.empty_like(r)
        has_J = J is not None and J.shape[1] > 0
        Jw = np.empty_like(J) if has_J else J
        if self.frozen is not None:
            for d, idx in self.blocks.items():
                Linv = self.frozen[d]
                rw[idx] = np.einsum("bij,bj->bi", Linv, r[idx])
                if has_J:
                    Jw[idx] = Linv @ J[idx]
            return rw, Jw
        for d, L in self.block_factors(Jd):
            idx = self.blocks[d]
            rhs = r[idx][..., None] if not has_J else np.concatenate(
                [r[idx][..., None], J[idx]], axis=2)
            sol = np.linalg.solve(L, rhs)
            rw[idx] = sol[..., 0]
            if has_J:
                Jw[idx] = sol[..., 1:]
        return rw, Jw

    def support(self, d: int) -> np.ndarray:
        """The parameter columns the residuals of the blocks of size d can depend on (the
        variables of the groups with rows there): the rest of J is zero in those blocks."""
        hit = self._support.get(d)
        if hit is None:
            p = self.p
            group_of_row = np.empty(p.n_residuals, dtype=int)
            for k, grp in enumerate(p.groups):
                group_of_row[grp.offset:grp.offset + grp.size] = k
            groups = np.unique(group_of_row[self.blocks[d]])
            cols = np.unique(np.concatenate([p.group_columns(p.groups[k]) for k in groups]))
            hit = self._support[d] = cols.astype(int)
        return hit

    def normal_equations(self, r, J):
        """With the whitening frozen: N = J^T Sigma^-1 J, g = J^T Sigma^-1 r and the cost
        r^T Sigma^-1 r, block by block on each block size's parameter support (support()), so
        that neither the whitened Jacobian nor its zero columns are formed."""
        P = J.shape[1]
        N = np.zeros((P, P))
        g = np.zeros(P)
        cost = 0.0
        for d, idx_all in self.blocks.items():
            cols = self.support(d)

            def chunk(c, d=d, idx_all=idx_all, cols=cols):
                Linv, idx = self.frozen[d][c], idx_all[c]
                rw = np.einsum("bij,bj->bi", Linv, r[idx]).reshape(-1)
                if not len(cols):
                    return float(rw @ rw), None, None
                Jw = (Linv @ _rows(J, idx, cols)).reshape(-1, len(cols))
                return float(rw @ rw), Jw.T @ Jw, Jw.T @ rw

            for cost_c, N_c, g_c in map_ordered(chunk, _chunks(len(idx_all))):
                cost += cost_c
                if N_c is not None:
                    N[np.ix_(cols, cols)] += N_c
                    g[cols] += g_c
        return N, g, cost

    # --- variance components ---------------------------------------------------------------------
    def variance_components(self, r, J, Jd, inv=None) -> None:
        """q_k and r_k of every component (module docstring) at residuals r (M,), parameter
        Jacobian J (M, P) and stream-noise Jacobian Jd, under the current levels and weights;
        stored on the components (``NoiseComponent.q``, ``.redundancy``, ``.factor``).

        Per block, with L L^T = Sigma_b: e = Sigma_b^-1 r, G = Sigma_b^-1 J. A measurement
        component (variances c_i = sigma_k^2 / w_i on its rows) has ``q = sum c_i e_i^2`` and
        ``r = sum c_i (Sigma^-1)_ii - tr(N^-1 G^T C_k G)``; a stream component (columns c of
        J_d, variance sigma_k^2) has ``q = sigma_k^2 sum_b |J_d,b[:, c]^T e_b|^2`` and ``r =
        sigma_k^2 (sum_b |L_b^-1 J_d,b[:, c]|^2 - tr(N^-1 sum_b X_b X_b^T))``, ``X_b = G_b^T
        J_d,b[:, c]``; N = J^T Sigma^-1 J."""
        p = self.p
        inv = inv if inv is not None else self.inverse_factors(Jd)
        M, P = J.shape
        e = np.empty(M)
        sinv_diag = np.empty(M)
        N = np.zeros((P, P))
        n_cols = Jd.shape[1]
        g_sq = np.zeros(n_cols)  # sum_b (J_d,b^T e_b)^2 per column
        u_sq = np.zeros(n_cols)  # sum_b |L_b^-1 J_d,b[:, c]|^2 per column
        XtX = np.zeros((n_cols, P, P))  # sum_b X_b[:, c] X_b[:, c]^T per column c
        var = self.sigma_meas**2 / np.maximum(self.weights, MIN_WEIGHT)
        # per measurement component k: sum over its rows of c_i G_i G_i^T and of w_i c_i G_i
        # G_i^T (G_i the row of G = Sigma^-1 J), accumulated block by block (no M x P G)
        measurement = [c for c in self.components if c.kind == "measurement"]
        comp_of_row = np.full(M, -1)
        for k, comp in enumerate(measurement):
            comp_of_row[comp.rows] = k
        GcG = np.zeros((len(measurement), P, P))
        GwcG = np.zeros((len(measurement), P, P))
        # block by block in chunks (see BLOCK_CHUNK), on each block size's parameter support
        # (J is zero elsewhere in those rows: support())
        for d, idx_all in self.blocks.items():
            cols = self.support(d)

            def chunk(c, d=d, idx_all=idx_all, cols=cols):
                """This chunk's rows of e and diag(Sigma^-1) (written in place: its own rows)
                and its terms of the sums, added by the caller in chunk order."""
                Linv, idx = inv[d][c], idx_all[c]
                rw = np.einsum("bij,bj->bi", Linv, r[idx])
                e[idx] = np.einsum("bji,bj->bi", Linv, rw)
                sinv_diag[idx] = np.einsum("bji,bji->bi", Linv, Linv)
                out = {}
                if n_cols:
                    Jdb = Jd[idx]
                    out["g_sq"] = np.sum(np.einsum("bkj,bk->bj", Jdb, e[idx]) ** 2, axis=0)
                    out["u_sq"] = np.sum((Linv @ Jdb) ** 2, axis=(0, 1))
                if not len(cols):
                    return out
                Jw = Linv @ _rows(J, idx, cols)
                Gb = np.swapaxes(Linv, 1, 2) @ Jw
                Jw = Jw.reshape(-1, len(cols))
                out["N"] = Jw.T @ Jw
                rows, Gf = idx.reshape(-1), Gb.reshape(-1, len(cols))
                ks = comp_of_row[rows]
                out["G"] = []
                for k in np.unique(ks[ks >= 0]):
                    sel = ks == k
                    Gs, c_i = Gf[sel], var[rows[sel]]
                    out["G"].append((k, (Gs * c_i[:, None]).T @ Gs,
                                     (Gs * (c_i * self.weights[rows[sel]])[:, None]).T @ Gs))
                if n_cols:
                    # X_b = G_b^T J_d,b per column c, as one batched product over the columns
                    Xt = np.ascontiguousarray(np.transpose(
                        np.swapaxes(Gb, 1, 2) @ Jdb, (2, 0, 1)))  # (n_cols, nb, |cols|)
                    out["XtX"] = np.swapaxes(Xt, 1, 2) @ Xt
                return out

            for part in map_ordered(chunk, _chunks(len(idx_all))):
                if "g_sq" in part:
                    g_sq += part["g_sq"]
                    u_sq += part["u_sq"]
                if "N" not in part:
                    continue
                N[np.ix_(cols, cols)] += part["N"]
                for k, gcg, gwcg in part["G"]:
                    GcG[k][np.ix_(cols, cols)] += gcg
                    GwcG[k][np.ix_(cols, cols)] += gwcg
                if "XtX" in part:
                    XtX[:, cols[:, None], cols] += part["XtX"]
        N = 0.5 * (N + N.T)
        Ninv = np.linalg.pinv(N)
        # the redundancy of what no component holds (full-covariance streams): the total
        # M - P less every component's (unweighted) share
        rest = float(M - np.linalg.matrix_rank(N))
        for comp in self.components:
            if comp.kind == "measurement":
                i = comp.rows
                c_i = var[i]
                w_i = self.weights[i]
                k = next(j for j, c in enumerate(measurement) if c is comp)
                comp.q = float(np.sum(c_i * e[i] ** 2))
                comp.redundancy = float(np.sum(w_i * c_i * sinv_diag[i])
                                        - np.sum(Ninv * GwcG[k]))
                rest -= float(np.sum(c_i * sinv_diag[i]) - np.sum(Ninv * GcG[k]))
            else:
                s2 = comp.sigma**2
                comp.q = float(s2 * np.sum(g_sq[comp.cols]))
                comp.redundancy = float(s2 * (np.sum(u_sq[comp.cols])
                                              - np.sum(Ninv * XtX[comp.cols].sum(axis=0))))
                rest -= comp.redundancy
        #: redundancy of the full-covariance streams (no component: their levels are given)
        self.other_redundancy = max(rest, 0.0) if p.cov_streams else 0.0

    def estimate_levels(self) -> float:
        """One variance-component step for every ``estimate`` component (sigma_k <- sigma_k
        sqrt(q_k / r_k), kept inside its range), from the last ``variance_components``. Returns
        the largest relative change of a sigma."""
        change = 0.0
        for c in self.estimated:
            if not (c.redundancy > 0 and np.isfinite(c.q)):
                continue
            new = float(np.clip(c.sigma * np.sqrt(max(c.factor, 0.0)), c.estimate.low,
                                c.estimate.high))
            change = max(change, abs(new / c.sigma - 1.0))
            self.set_sigma(c, new)
        return change

    # --- one refresh between LM runs -----------------------------------------------------------
    def refresh(self, values: dict, weights_of, correct: bool, estimate: bool = False,
                stop=None):
        """Everything that is held fixed during an LM run, renewed at ``values`` from one
        evaluation: the noise levels to estimate (``estimate``: variance-component steps), the
        robust weights (``weights_of(z, m)``: per residual, from the standardised row sizes z
        under the new levels and the row dimensions m), the stream samples at their posterior
        (``correct``, see _posterior_delta) and the frozen whitening.

        ``stop(weight_change, level_change)``: asked once the weights and levels are known;
        when it says True the solve has converged, and the stream samples and the whitening
        are left as they are (they belong to the solution). Returns the largest change of a
        weight, the largest relative change of an estimated sigma and whether it stopped."""
        p = self.p
        want_J = estimate and bool(self.estimated)
        r, J, _, Jd = p.residuals(values, want_jacobian=want_J, want_noise=True)
        y = r  # the linear prediction at the measured samples: the residual less J_d delta,
        if p.stream_offset is not None:  # as evaluated at the moved samples, plus the offset
            y = r + p.stream_offset - self._applied(Jd, p.stream_delta)
        level_change = 0.0
        if want_J:
            # variance-component steps at this estimate: the levels hardly move the estimate
            # (only the relative weights of the groups), so most of their fixed-point
            # iteration needs no new solve
            for step in range(VCE_STEPS_PER_REFRESH):
                self.variance_components(y, J, Jd)
                moved = self.estimate_levels()
                level_change = max(level_change, moved) if step == 0 else level_change
                if moved < VCE_INNER_TOL:
                    break
        z, m = self.row_sizes(y, Jd)
        w = weights_of(z, m)
        change = float(np.max(np.abs(w - self.weights))) if len(w) else 0.0
        self.weights = w
        if stop is not None and stop(change, level_change):
            return change, level_change, True
        inv = self.inverse_factors(Jd)
        if correct and self.corrects_streams():
            # J_d taken before the samples move: they move by about their own noise, so the
            # whitening and the offset differ from those at the moved samples to second order
            delta = self._posterior_delta(y, Jd, inv)
            p.stream_delta = delta
            p.stream_offset = self._applied(Jd, delta)
        self.frozen = inv
        return change, level_change, False

    def row_sizes(self, r, Jd, robust_scale: bool = True):
        """Standardised size z of every measurement row (see factorcal.robust) under its full
        marginal noise, expanded to the row's residual dimensions, and each dimension's row
        size m.

        ``robust_scale``: rows are judged against the noise the data show, not only the noise
        stated: per observation (or loop), z is divided by ``sqrt(max(1, f))`` with ``f =
        median(z^2) / median(chi2_m)`` (a scale estimate that gross outliers hardly move), so
        that a stated noise 4x too small does not turn most rows into "outliers"; only where f
        exceeds ROBUST_SCALE_MIN (a correct model's f stays within a few % of 1, so its rows
        are judged as before). Levels that are estimated have f near 1. The divisor of each
        row is kept in ``row_scale``."""
        zz = (r / self.std(r, Jd)) ** 2
        z = np.empty_like(r)
        m_of = np.empty(len(r), dtype=int)
        rows_of: dict = {}
        for grp in self.p.groups:
            sl = slice(grp.offset, grp.offset + grp.size)
            zr = np.sqrt(zz[sl].reshape(grp.n, grp.m).sum(axis=1))
            z[sl] = np.repeat(zr, grp.m)
            m_of[sl] = grp.m
            key = grp.label if grp.obs is None else grp.obs.index
            rows_of.setdefault(key, []).append(np.arange(sl.start, sl.stop))
        scale = np.ones(len(r))
        if robust_scale:
            from .distributions import chi2 as chi2_dist

            for rows in rows_of.values():
                rows = np.concatenate(rows)
                m = int(m_of[rows[0]])
                f = float(np.median(z[rows][::m] ** 2)) / chi2_dist.ppf(0.5, m)
                if f > ROBUST_SCALE_MIN:  # a correct model's median scatters a few % about 1
                    scale[rows] = np.sqrt(f)
        self.row_scale = scale
        return z / scale, m_of

    def _sample_of_row(self):
        """Which sample of each stream every residual row uses (-1: none)."""
        p = self.p
        hit = self._sample_rows
        if hit is None:
            hit = {i: np.full(p.n_residuals, -1) for i in p.graph.streams}
            for grp in p.groups:
                sl = slice(grp.offset, grp.offset + grp.size)
                for i, _ in grp.chain:
                    if p.graph.edge(i).kind == "stream" and grp.interp is None:
                        hit[i][sl] = np.repeat(grp.samples[i][grp.uidx], grp.m)
            self._sample_rows = hit
        return hit

    def _applied(self, Jd, delta) -> np.ndarray:
        """J_d delta (M,): each row's stream-noise Jacobian times its samples' deltas, stream
        by stream on the rows that use one of its samples (no (M, 6 n_s) stack of deltas:
        that cost 5x as much at 3,000 frames)."""
        p = self.p
        out = np.zeros(p.n_residuals)
        if self._delta_rows is None:  # the rows of each stream's samples, and which sample
            self._delta_rows = {}
            for i, k in self._sample_of_row().items():
                rows = np.flatnonzero(k >= 0)
                if len(rows) and rows[-1] - rows[0] + 1 == len(rows):  # one run: a view
                    rows = slice(int(rows[0]), int(rows[-1]) + 1)
                self._delta_rows[i] = (rows, k[k >= 0])
        for i, c in p.stream_col.items():
            if i in delta:
                rows, smp = self._delta_rows[i]
                out[rows] += np.einsum("ij,ij->i", Jd[rows, c:c + POSE_DOF], delta[i][smp])
        return out

    def _posterior_delta(self, y, Jd, inv):
        """delta* = -Sigma_delta J_d^T Sigma_b^-1 y of every stream sample: its posterior mean
        given the estimate (``inv``: the inverse block factors of Jd, inverse_factors).

        The block whitening is the Schur complement of one pose per stream sample, taken at
        the measured sample (delta = 0). The parameter Jacobian is then evaluated at the noisy
        sample, and where it depends on that sample (the pixel spacing against the in-plane
        position, for instance) it correlates with the residual: an errors-in-variables bias
        (seed 002's sweeps on a robot cell: the spacing 3 % off where the explicit per-sample
        model is unbiased). ``refresh`` therefore moves the samples to delta* computed from
        the linear prediction at delta = 0 (y = r - J_d delta_old), evaluates at T_meas *
        Exp(delta*), and subtracts the constant J_d delta* so that the residual still predicts
        the measurement at delta = 0: the same cost to first order, linearised where the
        per-sample model would be. Rows interpolated for a temporal offset share samples
        across times, so a problem with any is left uncorrected (corrects_streams)."""
        p = self.p
        rows_of = self._sample_of_row()
        new_delta = {i: np.zeros((len(p.graph.edge(i).stream.t), POSE_DOF))
                     for i in p.graph.streams}
        for d, Linv in inv.items():
            idx = self.blocks[d]
            z = np.einsum("bji,bj->bi", Linv, np.einsum("bij,bj->bi", Linv, y[idx]))
            g = np.einsum("bkj,bk->bj", Jd[idx], z)  # J_d^T Sigma_b^-1 y per block
            delta_b = -self.sigma_delta_sq * g
            for i in p.cov_streams:  # full-covariance streams: -C_k J_d^T Sigma_b^-1 y
                k = p.cov_sample[i][idx[:, 0]]
                on = np.flatnonzero(k >= 0)
                c = p.stream_col[i]
                delta_b[on, c:c + POSE_DOF] = -np.einsum(
                    "bij,bj->bi", p.graph.edge(i).stream.cov[k[on]], g[on, c:c + POSE_DOF])
            for i, c in p.stream_col.items():
                smp = rows_of[i][idx].max(axis=1)  # the block's sample of stream i
                has = smp >= 0
                new_delta[i][smp[has]] = delta_b[has, c:c + POSE_DOF]
        return new_delta

    # --- stream samples at their posterior ----------------------------------------------------
    def corrects_streams(self) -> bool:
        """Whether the stream samples move to their posterior (_posterior_delta): not in a
        problem with rows interpolated for a temporal offset (they share samples across
        times), nor without streams."""
        p = self.p
        return bool(p.graph.streams) and not any(g.interp is not None for g in p.groups)

    # --- statistics ----------------------------------------------------------------------------
    def residual_std(self, values):
        """Marginal std of each raw residual (measurement and stream noise), for reporting."""
        r, _, _, Jd = self.p.residuals(values, want_jacobian=False, want_noise=True)
        return r, self.std(r, Jd)

    def std(self, r, Jd):
        """Marginal std of each raw residual r (M,) given its stream-noise Jacobian Jd."""
        var = self.sigma_meas**2 + np.einsum("ik,k,ik->i", Jd, self.sigma_delta_sq, Jd)
        if self.p.cov_streams:
            idx = np.arange(len(r))[:, None]
            var += self._delta_cov(Jd[idx], idx, diag=False)[:, 0, 0]
        return np.sqrt(var)

    def _delta_cov(self, Jdb, idx, diag: bool = True):
        """``J_delta Sigma_delta J_delta^T`` per noise block: Jdb (nb, d, 6 * n_streams) the
        blocks' stream-noise Jacobians, idx (nb, d) their residual indices (a block's residuals
        share one time). Diagonal streams by their sigma (``diag``), full-covariance streams
        by the 6x6 covariance of their sample at the block's time."""
        p = self.p
        if diag:
            S = (Jdb * self.sigma_delta_sq) @ np.swapaxes(Jdb, 1, 2)
        else:
            S = np.zeros(Jdb.shape[:2] + (Jdb.shape[1],))
        for i in p.cov_streams:
            k = p.cov_sample[i][idx[:, 0]]
            on = np.flatnonzero(k >= 0)
            if on.size:
                c = p.stream_col[i]
                Jc = Jdb[on, :, c : c + POSE_DOF]
                S[on] += Jc @ p.graph.edge(i).stream.cov[k[on]] @ np.swapaxes(Jc, 1, 2)
        return S


def cholesky(S):
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        d = S.shape[-1]
        scale = np.maximum(np.einsum("bii->b", S) / d, 1e-30)
        return np.linalg.cholesky(S + (CHOLESKY_JITTER * scale)[:, None, None] * np.eye(d))


def _rows(J, idx, cols):
    """J's rows idx (nb, d) on the columns cols: (nb, d, |cols|). Whole rows first (a copy
    per row), then the columns: 2.5x faster than one fancy index over both."""
    return np.take(J, idx, axis=0)[:, :, cols]


def _chunks(nb: int):
    """Slices of at most BLOCK_CHUNK blocks covering range(nb)."""
    return [slice(s, s + BLOCK_CHUNK) for s in range(0, nb, BLOCK_CHUNK)] or [slice(0, 0)]


def _cholesky_inverse_rows(S, Linv, ok):  # pragma: no cover - compiled by numba
    """Per block b of S (nb, d, d) (lower triangle read): the Cholesky factor L (Cholesky-
    Banachiewicz, row by row), then L^-1 into Linv by lower_inverse's forward substitution;
    ok[b] False where a pivot is not positive (Linv[b] then undefined)."""
    nb, d = S.shape[0], S.shape[1]
    L = np.empty((d, d))
    for b in range(nb):
        good = True
        for i in range(d):
            for j in range(i + 1):
                acc = S[b, i, j]
                for k in range(j):
                    acc -= L[i, k] * L[j, k]
                if i == j:
                    if not acc > 0.0:  # also NaN
                        good = False
                        break
                    L[i, i] = np.sqrt(acc)
                else:
                    L[i, j] = acc / L[j, j]
            if not good:
                break
        ok[b] = good
        if not good:
            continue
        for i in range(d):
            inv = 1.0 / L[i, i]
            for j in range(i):
                acc = 0.0
                for k in range(j, i):
                    acc += L[i, k] * Linv[b, k, j]
                Linv[b, i, j] = acc * -inv
            Linv[b, i, i] = inv
            for j in range(i + 1, d):
                Linv[b, i, j] = 0.0


def cholesky_inverse(S):
    """(L^-1 (nb, d, d), ok (nb,)) with L L^T = S per block, compiled (factors._kernels):
    ``lower_inverse(cholesky(S))`` to rounding where every ok; a block that is not positive
    definite has ok False (its caller then takes numpy's path with its jitter)."""
    S = np.ascontiguousarray(S, dtype=float)
    Linv = np.empty_like(S)
    ok = np.empty(len(S), bool)
    _cholesky_inverse_kernel(S, Linv, ok)
    return Linv, ok


_cholesky_inverse_kernel = _kernels.compiled(_cholesky_inverse_rows)


def lower_inverse(L):
    """L^-1 of a stack of lower-triangular matrices (nb, d, d) by forward substitution, row i
    of L X = I at a time over the whole stack: X_i = (e_i - L_i,:i X_:i) / L_ii, on the lower
    triangle only. It equals np.linalg.inv(L) to rounding (tests/test_noise.py) in about half
    its time on the engine's 3,000 blocks of 24 (LU does not know L is triangular)."""
    nb, d, _ = L.shape
    X = np.zeros_like(L)
    if not d:
        return X
    inv_diag = 1.0 / np.diagonal(L, axis1=1, axis2=2)
    X[:, 0, 0] = inv_diag[:, 0]
    for i in range(1, d):  # X is lower triangular too: row i has its first i + 1 columns
        X[:, i, :i] = (L[:, i, None, :i] @ X[:, :i, :i])[:, 0] * -inv_diag[:, i, None]
        X[:, i, i] = inv_diag[:, i]
    return X
