"""The joint engine: every observation of the cell in ONE GTSAM factor graph.

Building the problem
    For every observation row the engine finds, in the frame graph active at the row's time, the
    chain from the sensor frame to the target frame, and looks up each stream on it at that time.
    Every stream edge that closes a cycle becomes a pose-loop residual at each time all of the
    cycle's streams are sampled. Rows that share one chain are evaluated together (vectorised).

Stream noise
    A stream sample is ``T_measured = T_true * Exp(delta)``, ``delta ~ N(0, diag(sigma))``. Rather
    than one Pose3 variable per sample, the noise is marginalised exactly to first order: all
    residuals at one time ``t`` form a block whose covariance is
    ``Sigma_b = diag(sigma_meas^2) + J_delta Sigma_delta J_delta^T`` (``J_delta`` the Jacobian of
    the block's residuals w.r.t. every stream sample at ``t``), re-evaluated at every
    linearisation, and the block is whitened by its Cholesky factor. A stream whose CSV carries
    a full covariance per sample (``Stream.cov``, e.g. an ICP registration) enters
    ``Sigma_delta`` with that sample's 6x6 block instead of ``diag(sigma^2)``. This equals the
    Schur complement of per-sample pose variables with priors, so the marginal covariances
    include the robot's and the tracker's noise, at the cost of one batched factor (GTSAM_NOTES: batched
    numpy factors are ~45x faster than one CustomFactor per measurement).

Variables
    Pose3 per unknown edge (``T_parent_child`` as declared), Vector2 pixel spacing per ultrasound
    sensor with unknown spacing, Vector9 ``[fx, fy, cx, cy, k1, k2, p1, p2, k3]`` per camera with
    unknown intrinsics, Vector3 per point target with unknown position, Vector1 ``dt`` (s) per
    sensor with an unknown temporal offset. SI units inside.

Temporal offset
    A sensor that declares ``time_offset`` sees every pose stream of its chains at ``s = t + dt``
    (t its observation time), interpolated on SE(3) between the two samples around s:
    ``T(s) = T_k Exp(alpha xi_k)``, ``xi_k = Log(T_k^-1 T_{k+1})``, ``alpha = (s - t_k) / (t_{k+1}
    - t_k)``. The edge's right velocity is ``xi_k / (t_{k+1} - t_k)`` per second of dt; the chain
    maps carry it into the chain's right tangent, so ``d r / d dt = J_chain sum_j M_j v_j``.
    Stream noise of such a row, to first order: ``(1 - alpha) delta_k + alpha delta_{k+1}``; the
    rows of one observation time share k and alpha, so their block covariance is
    ``((1 - alpha)^2 + alpha^2) J Sigma J^T``, i.e. J_delta scaled by ``sqrt((1-alpha)^2 +
    alpha^2)``. Two observation times that share a stream sample are still whitened as
    independent blocks (the correlation through that one sample is neglected: exact when the
    stream samples faster than the sensor, as trackers at 30-60 Hz against images do; the block
    of an interpolated time is kept apart from the exact rows at the same tick). Rows whose
    ``t + dt`` (at the starting dt) falls outside a stream, or in a gap of it, are dropped with a
    warning; during the solve a time beyond a stream's end holds the end sample (alpha clipped),
    never extrapolated. Without ``time_offset`` nothing of this runs: rows match samples exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from factorcal.factors import camera_corner, point_pair, pose_loop, us_point, us_sphere, us_wire

from .errors import Finding, InputError
from .frames import Chain, FrameGraph
from .lie import adjoint, compose, inverse, se3_exp, se3_log

POSE_DOF = 6
#: Residual dimension per row of each kind.
ROW_DIM = {"us_point": 3, "us_wire": 2, "us_sphere": 3, "corner": 2, "point_pair": 3,
           "loop": 6}
#: A row of weight 0 (rejected) is whitened as if its variance were 1/MIN_WEIGHT times larger.
MIN_WEIGHT = 1e-12
#: Relative jitter added to a block covariance's diagonal if Cholesky fails (exactly singular).
CHOLESKY_JITTER = 1e-12


@dataclass
class Variable:
    name: str  # e.g. "T_flange_image", "pixel_spacing/us", "intrinsics/cam", "points/cross"
    kind: str  # "pose" | "pose_sample" | "spacing" | "intrinsics" | "point" | "time_offset"
    dim: int
    key: int
    ref: object = None  # edge index, sensor name or target name
    time: float | None = None  # the sample of a per-sample pose


@dataclass
class Group:
    """Rows of one observation (or of one cycle) that share one chain."""

    kind: str
    chain: Chain
    t: np.ndarray  # (n,) time of each row
    ut: np.ndarray  # (nu,) distinct times: chains are evaluated once per time
    uidx: np.ndarray  # (n,) row -> index into ut
    samples: dict  # stream edge index -> (nu,) sample indices at ut
    obs: object = None  # the dataset Observation, None for a loop
    rows: np.ndarray = None  # (n,) row indices into the observation's arrays
    label: str = ""
    offset: int = 0  # first residual index in the stacked vector
    data: dict = field(default_factory=dict)  # per-kind constant inputs (uv, points, ...)
    #: sensor whose temporal offset applies: its streams are interpolated at ut + dt
    interp: str | None = None

    @property
    def n(self) -> int:
        return len(self.t)

    @classmethod
    def build(cls, kind, chain, t, graph: FrameGraph, *, shift: float | None = None,
              **kw) -> "Group":
        """``shift``: the starting temporal offset of an interpolated group (``interp`` set);
        its ``samples`` are then the interval of each time at that offset (for reference only:
        evaluation re-brackets at the current dt)."""
        ut, uidx = np.unique(t, return_inverse=True)
        streams = [i for i, _ in chain if graph.edge(i).kind == "stream"]
        if shift is None:
            samples = {i: graph.sample_index(i, ut) for i in streams}
        else:
            samples = {i: graph.bracket(i, ut + shift)[0] for i in streams}
        return cls(kind, chain, t, ut, np.asarray(uidx).reshape(-1), samples, **kw)

    @property
    def size(self) -> int:
        return self.n * ROW_DIM[self.kind]


class Problem:
    """The assembled problem: variables, residual groups, noise blocks."""

    def __init__(self, dataset):
        self.ds = dataset
        self.graph = FrameGraph(dataset.edges)
        self.variables: dict[str, Variable] = {}
        self._make_variables()
        self.warnings: list[str] = []  # e.g. rows dropped outside the streams' time range
        self._stream_xi: dict[int, tuple] = {}  # stream -> (xi_k (N-1, 6), t_{k+1} - t_k)
        self.groups: list[Group] = []
        self._make_observation_groups()
        self._make_loop_groups()
        self._make_sample_variables()
        if not self.groups:
            if getattr(dataset, "images", None) is not None:
                raise InputError(
                    "dataset.yaml", "observations",
                    "observation CSVs", Finding(
                        f"the dataset carries only raw images ({dataset.images.name}); this "
                        "version does not segment images yet: give the observations as CSV "
                        "(t,u,v,wire for wires)"))
            raise InputError("dataset.yaml", "observations", "at least one observation row")
        self._layout()
        if self.n_residuals < self.n_params:
            raise InputError(
                "dataset.yaml",
                "observations",
                f"at least {self.n_params} residuals for the {self.n_params} unknowns "
                f"({', '.join(self.variables)})",
                Finding(f"there are {self.n_residuals}"),
            )
        #: Robust re-weighting: a row with weight w is treated as if its variance were 1/w
        #: times larger (IRLS by variance inflation, works inside correlated noise blocks).
        self.weights = np.ones(self.n_residuals)
        #: Whitening held fixed (per block size: the inverse Cholesky factors), or None: then
        #: every evaluation whitens with the noise at its own point (see freeze_whitening).
        self.frozen_whitening: dict | None = None
        #: Stream samples moved to their posterior (see correct_streams): stream edge index ->
        #: (n_samples, 6) delta, and the residual offset J_delta * delta that keeps the
        #: residual the linear prediction at the measured samples. None: no correction.
        self.stream_delta: dict | None = None
        self.stream_offset: np.ndarray | None = None

    # --- variables ---------------------------------------------------------------------------
    def _add(self, name, kind, dim, ref):
        self.variables[name] = Variable(name, kind, dim, len(self.variables), ref)

    def _make_variables(self):
        for e in self.ds.edges:
            if e.kind == "unknown":
                self._add(f"T_{e.parent}_{e.child}", "pose", POSE_DOF, e.index)
        for name, s in self.ds.sensors.items():
            if s.kind == "ultrasound" and s.pixel_spacing is None:
                self._add(f"pixel_spacing/{name}", "spacing", 2, name)
            if s.kind == "camera" and s.intrinsics is None:
                self._add(f"intrinsics/{name}", "intrinsics", 9, name)
        for name, g in self.ds.targets.items():
            if g.kind in ("point", "sphere") and g.position is None:
                self._add(f"points/{name}", "point", 3, name)
        for name, s in self.ds.sensors.items():
            if s.time_offset_unknown:
                self._add(f"time_offsets/{name}", "time_offset", 1, name)
        self.pose_var_of_edge = {
            v.ref: v for v in self.variables.values() if v.kind == "pose"
        }

    def _make_sample_variables(self):
        """One Pose3 per time for each ``unknown: per_sample`` edge, at the times of the rows
        whose chains use it; each group keeps, per such edge, the variable of each of its
        distinct times."""
        self.sample_var: dict[tuple[int, int], Variable] = {}
        per_sample = [e.index for e in self.ds.edges if e.kind == "per_sample"]
        for i in per_sample:
            e = self.graph.edge(i)
            ticks = sorted({int(round(t / 1e-6)) for g in self.groups
                            if any(s == i for s, _ in g.chain) for t in g.ut})
            for tick in ticks:
                name = f"T_{e.parent}_{e.child}@{tick * 1e-6:.6f}"
                self.variables[name] = Variable(name, "pose_sample", POSE_DOF,
                                                len(self.variables), i, tick * 1e-6)
                self.sample_var[(i, tick)] = self.variables[name]
        for g in self.groups:
            self.attach_sample_vars(g)

    def attach_sample_vars(self, g: Group) -> None:
        """Per per-sample edge of the group's chain: the variable name of each distinct time."""
        g.data["sample_vars"] = {
            i: [self.sample_var[(i, int(round(t / 1e-6)))].name for t in g.ut]
            for i, _ in g.chain if self.graph.edge(i).kind == "per_sample"}

    # --- observation groups ------------------------------------------------------------------
    def _make_observation_groups(self):
        g = self.graph
        for obs in self.ds.observations:
            sensor = self.ds.sensors[obs.sensor]
            target = self.ds.targets[obs.target]
            # Canonical row order (time, then corner / wire index): the result does not depend
            # on the order of the CSV rows.
            sub = obs.wire if obs.wire is not None else obs.corner
            order = np.lexsort((np.zeros(len(obs.t)) if sub is None else sub, obs.t))
            shifted = sensor.time_offset is not None
            if shifted:  # streams at t + dt, interpolated (module docstring)
                active = g.covering_streams(obs.t[order] + sensor.time_offset)
            else:
                active = g.active_streams(obs.t[order])
            patterns, inverse_idx = np.unique(active, axis=0, return_inverse=True)
            inverse_idx = np.asarray(inverse_idx).reshape(-1)
            dropped = 0
            for k, pattern in enumerate(patterns):
                rows = order[np.flatnonzero(inverse_idx == k)]
                streams = tuple(s for s, on in zip(g.streams, pattern) if on)
                chain = g.chain(streams, sensor.frame, target.frame)
                if chain is None and shifted and g.static_chain(sensor.frame, target.frame):
                    dropped += len(rows)
                    continue
                if chain is None:
                    self._no_chain(obs, sensor, target, rows[0], streams)
                self.groups.append(Group.build(
                    obs.kind, chain, obs.t[rows], g, obs=obs, rows=rows,
                    label=f"{obs.sensor}/{obs.target}",
                    shift=sensor.time_offset if shifted else None,
                    interp=obs.sensor if shifted else None))
            if dropped:
                self.warnings.append(
                    f"{obs.sensor}/{obs.target} ({obs.file}): {dropped} of {len(obs.t)} rows "
                    f"dropped: their time + time_offset ({sensor.time_offset:+.4f} s at the "
                    "start) lies outside a pose stream of their chain or in a gap of it (not "
                    "extrapolated)")

    def _no_chain(self, obs, sensor, target, row, streams):
        g = self.graph
        full = g.static_chain(sensor.frame, target.frame)
        if full is None:
            raise InputError(
                "dataset.yaml",
                f"observations[{obs.index}]",
                f"a chain of transforms from sensor frame '{sensor.frame}' "
                f"to target frame '{target.frame}'",
                Finding("no transforms join them"),
            )
        missing = [
            g.edge(i).stream.file
            for i, _ in full
            if g.edge(i).kind == "stream" and i not in streams
        ]
        raise InputError(
            obs.file,
            f"line {int(obs.line[row])}, column t",
            f"a sample of {', '.join(missing)} at t = {obs.t[row]:.6f} s (within 1e-6 s)",
            Finding("there is none"),
        )

    # --- loop groups ---------------------------------------------------------------------------
    def _make_loop_groups(self):
        g = self.graph
        if not g.streams:
            return
        times = np.unique(np.concatenate([g.edge(i).stream.t for i in g.streams]))
        active = g.active_streams(times)
        patterns, inverse_idx = np.unique(active, axis=0, return_inverse=True)
        inverse_idx = np.asarray(inverse_idx).reshape(-1)
        by_cycle: dict[Chain, list] = {}
        for k, pattern in enumerate(patterns):
            streams = tuple(s for s, on in zip(g.streams, pattern) if on)
            for cycle in g.topology(streams).cycles:
                by_cycle.setdefault(cycle, []).append(np.flatnonzero(inverse_idx == k))
        for cycle, parts in by_cycle.items():
            t = times[np.sort(np.concatenate(parts))]
            grp = Group.build("loop", cycle, t, g, label="loop/" + g.name(cycle[0][0]))
            sigma = [g.edge(i).stream for i in grp.samples]
            if all(s.sigma_rotation == 0 and s.sigma_translation == 0 and s.cov is None
                   for s in sigma):
                raise InputError(
                    "dataset.yaml",
                    f"transforms[{cycle[0][0]}].sigma",
                    "a non-zero sigma on a stream that closes a cycle "
                    f"({', '.join(g.name(i) for i, _ in cycle)})",
                    Finding("zero noise"),
                )
            self.groups.append(grp)

    # --- layout and noise ------------------------------------------------------------------------
    def _layout(self):
        offset = 0
        sigma_meas, block_time, block_tag = [], [], []
        sensors = list(self.ds.sensors)
        for grp in self.groups:
            grp.offset = offset
            offset += grp.size
            m = ROW_DIM[grp.kind]
            if grp.kind == "loop":
                s = np.zeros(6)
            elif grp.kind == "us_point":
                s = us_point.sigmas(grp.obs.sigma_px, grp.obs.sigma_elevation)
            elif grp.kind == "us_wire":
                s = us_wire.sigmas(grp.obs.sigma_px)
            elif grp.kind == "us_sphere":
                s = us_sphere.sigmas(grp.obs.sigma_px, grp.obs.sigma_radius_px)
            elif grp.kind == "corner":
                s = camera_corner.sigmas(grp.obs.sigma_px)
            else:
                s = np.full(3, grp.obs.sigma)
            sigma_meas.append(np.tile(s, grp.n))
            block_time.append(np.repeat(grp.t, m))
            # interpolated rows see other samples than the exact rows of the same tick
            block_tag.append(np.full(grp.size, 0 if grp.interp is None
                                     else 1 + sensors.index(grp.interp)))
            self._group_data(grp)
        self.n_residuals = offset
        self.sigma_meas = np.concatenate(sigma_meas)
        # Noise blocks: every residual at one time shares that time's stream samples.
        ticks = np.round(np.concatenate(block_time) / 1e-6).astype(np.int64)
        tags = np.concatenate(block_tag)
        if tags.any():
            _, block_id = np.unique(np.stack([ticks, tags], axis=1), axis=0, return_inverse=True)
            block_id = np.asarray(block_id).reshape(-1)
        else:  # no temporal offset anywhere: blocks by tick alone, as always
            _, block_id = np.unique(ticks, return_inverse=True)
        order = np.argsort(block_id, kind="stable")
        sizes = np.bincount(block_id)
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        self.blocks = {}  # block dimension -> (n_blocks, dim) residual indices
        for d in np.unique(sizes):
            which = np.flatnonzero(sizes == d)
            self.blocks[int(d)] = order[starts[which][:, None] + np.arange(d)[None, :]]
        # Stream noise columns: 6 per stream, GTSAM order (rotation rad, translation m).
        self.stream_col = {i: POSE_DOF * k for k, i in enumerate(self.graph.streams)}
        diag = []
        for i in self.graph.streams:
            st = self.graph.edge(i).stream
            diag += [st.sigma_rotation**2] * 3 + [st.sigma_translation**2] * 3
        self.sigma_delta_sq = np.asarray(diag)
        # Streams with a full covariance per sample (their diag entries above are 0): the
        # sample of each residual's time, -1 where the stream has none (its Jd columns are 0).
        self.cov_streams = [i for i in self.graph.streams
                            if self.graph.edge(i).stream.cov is not None]
        residual_time = np.concatenate(block_time)
        self.cov_sample = {i: self.graph.sample_index(i, residual_time) for i in self.cov_streams}
        self.var_cols = {}
        col = 0
        for v in self.variables.values():
            self.var_cols[v.name] = slice(col, col + v.dim)
            col += v.dim
        self.n_params = col

    def _group_data(self, grp: Group):
        if grp.kind == "loop":
            return
        obs, rows = grp.obs, grp.rows
        target = self.ds.targets[obs.target]
        if grp.kind in ("us_point", "us_wire", "us_sphere", "corner"):
            grp.data["uv"] = obs.uv[rows]
        if grp.kind == "us_sphere":
            grp.data["uvr"] = np.column_stack([obs.uv[rows], obs.radius_px[rows]])
            grp.data["sphere_radius"] = target.radius
        if grp.kind == "us_wire":
            w = target.wires[obs.wire[rows]]
            grp.data["a"], grp.data["b"] = w[:, 0], w[:, 1]
        if grp.kind == "corner":
            grp.data["p_board"] = target.board_points()[obs.corner[rows]]
        if grp.kind == "point_pair":
            grp.data["tip"] = np.broadcast_to(self.ds.sensors[obs.sensor].tip, (grp.n, 3))

    # --- evaluation --------------------------------------------------------------------------
    def edge_poses(self, grp: Group, values: dict, step, per_row: bool = True):
        """(R, t) arrays of one chain step, oriented as walked: per row (n) or per time (nu)."""
        i, fwd = step
        e = self.graph.edge(i)
        n = len(grp.ut)
        if e.kind == "stream" and grp.interp is not None:
            R, t, _, _ = self.stream_interp(grp, i, values)
        elif e.kind == "stream":
            idx = grp.samples[i]
            R, t = e.stream.R[idx], e.stream.p[idx]
            if self.stream_delta is not None and i in self.stream_delta:
                R, t = compose(R, t, *se3_exp(self.stream_delta[i][idx]))
        elif e.kind == "per_sample":
            poses = [values[name] for name in grp.data["sample_vars"][i]]
            R, t = np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses])
        elif e.kind == "known":
            R, t = np.broadcast_to(e.R, (n, 3, 3)), np.broadcast_to(e.p, (n, 3))
        else:
            R, t = values[self.pose_var_of_edge[i].name]
            R, t = np.broadcast_to(R, (n, 3, 3)), np.broadcast_to(t, (n, 3))
        if not fwd:
            R, t = inverse(R, t)
        if per_row:
            R, t = R[grp.uidx], t[grp.uidx]
        return R, t

    def time_offset(self, sensor: str, values: dict) -> float:
        """dt of a sensor (s): its variable's value when unknown, else the value declared."""
        name = f"time_offsets/{sensor}"
        if name in self.variables:
            return float(np.asarray(values[name]).reshape(-1)[0])
        return float(self.ds.sensors[sensor].time_offset)

    def stream_interp(self, grp: Group, i: int, values: dict):
        """Stream edge i of an interpolated group at ``s = ut + dt`` (module docstring): R (nu,
        3, 3), t (nu, 3), the edge's right velocity per second of dt (nu, 6; zero where s is
        beyond the stream's end) and the noise scale ``sqrt((1 - alpha)^2 + alpha^2)`` (nu,)."""
        st = self.graph.edge(i).stream
        if i not in self._stream_xi:  # constant data: Log of every interval, once
            Ri, ti = inverse(st.R[:-1], st.p[:-1])
            self._stream_xi[i] = (se3_log(*compose(Ri, ti, st.R[1:], st.p[1:])), np.diff(st.t))
        xi, span = self._stream_xi[i]
        s = grp.ut + self.time_offset(grp.interp, values)
        k, alpha, _ = self.graph.bracket(i, s)
        if len(st.t) < 2:  # a single sample: held
            n = len(s)
            return (np.broadcast_to(st.R[0], (n, 3, 3)), np.broadcast_to(st.p[0], (n, 3)),
                    np.zeros((n, POSE_DOF)), np.ones(n))
        dR, dp = se3_exp(alpha[:, None] * xi[k])
        R, t = compose(st.R[k], st.p[k], dR, dp)
        inside = (s >= st.t[0]) & (s <= st.t[-1])
        v = np.where(inside[:, None], xi[k] / span[k][:, None], 0.0)
        return R, t, v, np.sqrt((1.0 - alpha) ** 2 + alpha**2)

    def chain_pose(self, grp: Group, values: dict):
        """T along the group's chain at each distinct time (nu), and for each step the map from
        that edge's own right perturbation to the chain's right perturbation (nu, 6, 6)."""
        steps = [self.edge_poses(grp, values, s, per_row=False) for s in grp.chain]
        n = len(grp.ut)
        R = np.broadcast_to(np.eye(3), (n, 3, 3))
        t = np.zeros((n, 3))
        maps = [None] * len(steps)
        # Suffix products: S_k = E_{k+1} ... E_n.
        for k in range(len(steps) - 1, -1, -1):
            Sinv = inverse(R, t)
            if grp.chain[k][1]:  # forward: T = A X S  ->  eta = Ad(S^-1) xi
                maps[k] = adjoint(*Sinv)
            else:  # walked backward: T = A X^-1 S -> eta = -Ad((X^-1 S)^-1) xi
                ES = compose(steps[k][0], steps[k][1], R, t)
                maps[k] = -adjoint(*inverse(*ES))
            R, t = compose(steps[k][0], steps[k][1], R, t)
        return R, t, maps

    def evaluate(self, values: dict, want_jacobian: bool = True, want_parameters: bool = True,
                 want_noise: bool = True):
        """Raw (unwhitened) residuals r (M,), J w.r.t. the variables (M, P) and w.r.t. the
        stream noise (M, 6 * n_streams), and the per-row validity mask.

        ``want_parameters=False`` (with ``want_jacobian``) leaves J at zero and computes only
        the stream-noise Jacobian that the whitening needs: what an error-only evaluation
        (LM's trial steps) costs. ``want_noise=False`` leaves Jd at zero (a frozen whitening
        does not need it)."""
        M = self.n_residuals
        r = np.zeros(M)
        J = np.zeros((M, self.n_params if want_parameters else 0))
        Jd = np.zeros((M, POSE_DOF * len(self.graph.streams) if want_noise else 0))
        valid = np.ones(M, bool)
        for grp in self.groups:
            R, t, maps = self.chain_pose(grp, values)
            R, t = R[grp.uidx], t[grp.uidx]
            sl = slice(grp.offset, grp.offset + grp.size)
            m = ROW_DIM[grp.kind]
            res, Jp, ok, extra = self._residual(grp, R, t, values)
            r[sl] = res.reshape(-1)
            valid[sl] = np.repeat(ok, m)
            if not want_jacobian:
                continue
            dt_name = f"time_offsets/{grp.interp}"
            v_chain = None  # d(chain)/d(dt) in the chain's right tangent, per time (nu, 6)
            for (i, _), Mk in zip(grp.chain, maps):
                e = self.graph.edge(i)
                is_stream = e.kind == "stream"
                wants_dt = (is_stream and grp.interp is not None and want_parameters
                            and dt_name in self.variables)
                if (not want_parameters and not is_stream) or (
                        not want_noise and is_stream and not wants_dt):
                    continue
                Jk = (Jp @ Mk[grp.uidx]).reshape(-1, POSE_DOF)
                if is_stream and grp.interp is not None:
                    _, _, v, w = self.stream_interp(grp, i, values)
                    Jk = Jk * np.repeat(w[grp.uidx], m)[:, None]  # noise of the two samples
                    if wants_dt:
                        Mv = np.einsum("nij,nj->ni", Mk, v)
                        v_chain = Mv if v_chain is None else v_chain + Mv
                if e.kind == "unknown":
                    J[sl, self.var_cols[self.pose_var_of_edge[i].name]] += Jk
                elif e.kind == "per_sample":  # each row into the columns of its own time
                    start = np.array([self.var_cols[n].start
                                      for n in grp.data["sample_vars"][i]])[grp.uidx]
                    rows = (grp.offset + np.arange(grp.size)).reshape(grp.n, m)
                    cols = start[:, None] + np.arange(POSE_DOF)
                    J[rows[:, :, None], cols[:, None, :]] += Jk.reshape(grp.n, m, POSE_DOF)
                elif e.kind == "stream" and want_noise:
                    c = self.stream_col[i]
                    Jd[sl, c : c + POSE_DOF] += Jk  # sign irrelevant: enters as J Sigma J^T
            for name, Jx in extra.items() if want_parameters else ():
                J[sl, self.var_cols[name]] += Jx.reshape(-1, self.variables[name].dim)
            if v_chain is not None:
                J[sl, self.var_cols[dt_name]] += np.einsum(
                    "nmk,nk->nm", Jp, v_chain[grp.uidx]).reshape(-1, 1)
        if self.stream_offset is not None:
            r -= self.stream_offset
        return r, J, Jd, valid

    def _residual(self, grp: Group, R, t, values):
        """The group's factor on its chain poses: residual, Jacobian w.r.t. the chain pose, the
        validity mask, and Jacobians w.r.t. the sensor / target variables by name."""
        extra = {}  # variable name -> (n, m, dim) Jacobian

        def param(name, known):
            # a sensor / target quantity: its variable's value when unknown, else the value given
            return values[name] if known is None else known

        if grp.kind == "loop":
            res, Jp, ok = pose_loop.residual(R, t)
            return res, Jp, ok, extra
        sensor = self.ds.sensors[grp.obs.sensor]
        target = self.ds.targets[grp.obs.target]
        s_name = f"pixel_spacing/{grp.obs.sensor}"
        p_name = f"points/{grp.obs.target}"
        k_name = f"intrinsics/{grp.obs.sensor}"
        if grp.kind in ("us_point", "us_sphere", "point_pair"):
            p = np.broadcast_to(param(p_name, target.position), (grp.n, 3))
        if grp.kind == "us_point":
            res, Jp, Jpt, Js, ok = us_point.residual(
                R, t, p, grp.data["uv"], param(s_name, sensor.pixel_spacing))
            extra[s_name], extra[p_name] = Js, Jpt
        elif grp.kind == "us_wire":
            res, Jp, Js, ok = us_wire.residual(
                R, t, grp.data["a"], grp.data["b"], grp.data["uv"],
                param(s_name, sensor.pixel_spacing))
            extra[s_name] = Js
        elif grp.kind == "us_sphere":
            res, Jp, Jpt, Js, ok, _ = us_sphere.residual(
                R, t, p, grp.data["uvr"], param(s_name, sensor.pixel_spacing),
                grp.data["sphere_radius"])
            extra[s_name], extra[p_name] = Js, Jpt
        elif grp.kind == "corner":
            res, Jp, JK, ok = camera_corner.residual(
                R, t, grp.data["p_board"], grp.data["uv"], param(k_name, sensor.intrinsics))
            extra[k_name] = JK
        else:  # point_pair: pointer tip (sensor frame) and target point coincide
            res, Jp, Jpb, _, ok = point_pair.residual(R, t, p, grp.data["tip"])
            extra[p_name] = Jpb
        # keep only the Jacobians of quantities that are variables
        return res, Jp, ok, {n: J for n, J in extra.items() if n in self.variables}

    def freeze_whitening(self, values: dict | None) -> None:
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
            self.frozen_whitening = None
            return
        self.frozen_whitening = None
        r, J, Jd, _ = self.evaluate(values, want_parameters=False)
        self.frozen_whitening = {d: np.linalg.inv(L) for d, L in self._block_factors(Jd)}

    def correct_streams(self, values: dict) -> None:
        """Move every stream sample to its posterior mean given the current estimate, and keep
        the residual the linear prediction at the measured sample.

        The block whitening is the Schur complement of one pose per stream sample, taken at
        the measured sample (delta = 0). The parameter Jacobian is then evaluated at the noisy
        sample, and where it depends on that sample (the pixel spacing against the in-plane
        position, for instance) it correlates with the residual: an errors-in-variables bias
        (seed 002's sweeps on a robot cell: the spacing 3 % off where the explicit per-sample
        model is unbiased). Here each time block's samples get delta* = -Sigma_delta J_d^T
        Sigma_b^-1 (r - J_d delta_old), the residual and Jacobians are evaluated at
        T_meas * Exp(delta*), and the constant J_d delta* is subtracted so that the residual
        still predicts the measurement at delta = 0: the same cost to first order, linearised
        where the per-sample model would be. ``solve.calibrate`` refreshes it with the frozen
        whitening until both settle. Rows interpolated for a temporal offset share samples
        across times, so a problem with any is left uncorrected."""
        if any(g.interp is not None for g in self.groups) or not self.graph.streams:
            return
        n_s = len(self.graph.streams)
        # which sample of each stream every residual row uses (-1: none)
        sample_of_row = {i: np.full(self.n_residuals, -1) for i in self.graph.streams}
        for grp in self.groups:
            sl = slice(grp.offset, grp.offset + grp.size)
            m = ROW_DIM[grp.kind]
            for i, _ in grp.chain:
                if self.graph.edge(i).kind == "stream":
                    sample_of_row[i][sl] = np.repeat(grp.samples[i][grp.uidx], m)
        old_delta = self.stream_delta or {}

        def stacked(delta):  # (M, 6 n_s): each row's samples' deltas
            D = np.zeros((self.n_residuals, POSE_DOF * n_s))
            for i, c in self.stream_col.items():
                if i in delta:
                    rows = sample_of_row[i] >= 0
                    D[rows, c:c + POSE_DOF] = delta[i][sample_of_row[i][rows]]
            return D

        self.stream_offset = None
        self.freeze_whitening(None)
        r, J, Jd, _ = self.evaluate(values, want_parameters=False)
        y = r - np.einsum("ij,ij->i", Jd, stacked(old_delta))  # linear prediction at delta = 0
        new_delta = {i: np.zeros((len(self.graph.edge(i).stream.t), POSE_DOF))
                     for i in self.graph.streams}
        for d, L in self._block_factors(Jd):
            idx = self.blocks[d]
            z = np.linalg.solve(np.swapaxes(L, 1, 2), np.linalg.solve(L, y[idx][..., None]))
            g = np.einsum("bkj,bk->bj", Jd[idx], z[..., 0])  # J_d^T Sigma_b^-1 y per block
            delta_b = -self.sigma_delta_sq * g
            for i in self.cov_streams:  # full-covariance streams: -C_k J_d^T Sigma_b^-1 y
                k = self.cov_sample[i][idx[:, 0]]
                on = np.flatnonzero(k >= 0)
                c = self.stream_col[i]
                delta_b[on, c:c + POSE_DOF] = -np.einsum(
                    "bij,bj->bi", self.graph.edge(i).stream.cov[k[on]], g[on, c:c + POSE_DOF])
            for i, c in self.stream_col.items():
                smp = sample_of_row[i][idx].max(axis=1)  # the block's sample of stream i
                has = smp >= 0
                new_delta[i][smp[has]] = delta_b[has, c:c + POSE_DOF]
        self.stream_delta = new_delta
        r2, J2, Jd2, _ = self.evaluate(values, want_parameters=False)
        self.stream_offset = np.einsum("ij,ij->i", Jd2, stacked(new_delta))

    def _block_factors(self, Jd):
        """(block size, L (nb, d, d)) with L L^T = Sigma_b, robust weights included."""
        var = self.sigma_meas**2
        for d, idx in self.blocks.items():
            S = self._delta_cov(Jd[idx], idx)  # J Sigma J^T
            S[:, np.arange(d), np.arange(d)] += var[idx]
            diag = S[:, np.arange(d), np.arange(d)]
            S[:, np.arange(d), np.arange(d)] = diag / np.maximum(self.weights[idx], MIN_WEIGHT)
            yield d, _cholesky(S)

    def whiten(self, r, J, Jd):
        """Whiten per noise block: L_b^-1 r_b, L_b^-1 J_b with L_b L_b^T = Sigma_b (J may have
        no columns: an error-only evaluation); with the whitening frozen, Jd is not used."""
        rw = np.empty_like(r)
        Jw = np.empty_like(J)
        if self.frozen_whitening is not None:
            for d, idx in self.blocks.items():
                Linv = self.frozen_whitening[d]
                rw[idx] = np.einsum("bij,bj->bi", Linv, r[idx])
                if J.shape[1]:
                    Jw[idx] = Linv @ J[idx]
            return rw, Jw
        for d, L in self._block_factors(Jd):
            idx = self.blocks[d]
            rhs = np.concatenate([r[idx][..., None], J[idx]], axis=2)
            sol = np.linalg.solve(L, rhs)
            rw[idx] = sol[..., 0]
            Jw[idx] = sol[..., 1:]
        return rw, Jw

    def group_chi2(self, r, Jd, grp: Group, keep_rows: np.ndarray) -> float:
        """chi^2 of one group's kept rows under their own marginal noise: at each time, the
        group's rows are correlated through the stream samples they share, so each time's rows
        are whitened together (the marginal of the block, without the other groups' rows)."""
        m = ROW_DIM[grp.kind]
        dims = grp.offset + np.arange(grp.size).reshape(grp.n, m)
        var = self.sigma_meas**2
        total = 0.0
        by_time: dict[int, list] = {}
        for row in np.flatnonzero(keep_rows):
            by_time.setdefault(int(grp.uidx[row]), []).append(dims[row])
        by_size: dict[int, list] = {}
        for rows in by_time.values():
            idx = np.concatenate(rows)
            by_size.setdefault(len(idx), []).append(idx)
        for d, lists in by_size.items():
            idx = np.stack(lists)
            S = self._delta_cov(Jd[idx], idx)  # J Sigma J^T
            S[:, np.arange(d), np.arange(d)] += var[idx]
            x = np.linalg.solve(_cholesky(S), r[idx][..., None])[..., 0]
            total += float(np.sum(x**2))
        return total

    def residual_std(self, values):
        """Marginal std of each raw residual (measurement and stream noise), for reporting."""
        r, J, Jd, _ = self.evaluate(values, want_parameters=False)
        var = self.sigma_meas**2 + np.einsum("ik,k,ik->i", Jd, self.sigma_delta_sq, Jd)
        if self.cov_streams:
            idx = np.arange(len(r))[:, None]
            var += self._delta_cov(Jd[idx], idx, diag=False)[:, 0, 0]
        return r, np.sqrt(var)

    def _delta_cov(self, Jdb, idx, diag: bool = True):
        """``J_delta Sigma_delta J_delta^T`` per noise block: Jdb (nb, d, 6 * n_streams) the
        blocks' stream-noise Jacobians, idx (nb, d) their residual indices (a block's residuals
        share one time). Diagonal streams by their sigma (``diag``), full-covariance streams
        by the 6x6 covariance of their sample at the block's time."""
        if diag:
            S = (Jdb * self.sigma_delta_sq) @ np.swapaxes(Jdb, 1, 2)
        else:
            S = np.zeros(Jdb.shape[:2] + (Jdb.shape[1],))
        for i in self.cov_streams:
            k = self.cov_sample[i][idx[:, 0]]
            on = np.flatnonzero(k >= 0)
            if on.size:
                c = self.stream_col[i]
                Jc = Jdb[on, :, c : c + POSE_DOF]
                S[on] += Jc @ self.graph.edge(i).stream.cov[k[on]] @ np.swapaxes(Jc, 1, 2)
        return S


def _cholesky(S):
    try:
        return np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        d = S.shape[-1]
        scale = np.maximum(np.einsum("bii->b", S) / d, 1e-30)
        return np.linalg.cholesky(S + (CHOLESKY_JITTER * scale)[:, None, None] * np.eye(d))


# --- GTSAM glue --------------------------------------------------------------------------------


def read_values(problem: Problem, values: gtsam.Values) -> dict:
    out = {}
    for v in problem.variables.values():
        if v.kind in ("pose", "pose_sample"):
            P = values.atPose3(v.key)
            out[v.name] = (P.rotation().matrix(), P.translation())
        else:
            out[v.name] = np.asarray(values.atVector(v.key), dtype=float)
    return out


def write_values(problem: Problem, init: dict) -> gtsam.Values:
    values = gtsam.Values()
    for v in problem.variables.values():
        x = init[v.name]
        if v.kind in ("pose", "pose_sample"):
            values.insert(v.key, gtsam.Pose3(gtsam.Rot3(np.asarray(x[0])), np.asarray(x[1])))
        else:
            values.insert(v.key, np.asarray(x, dtype=float).reshape(-1))
    return values


def make_factor(problem: Problem) -> gtsam.CustomFactor:
    """One batched factor over every residual of the problem (whitened inside)."""
    keys = [v.key for v in problem.variables.values()]
    cols = [problem.var_cols[v.name] for v in problem.variables.values()]

    def error_func(this, values, H):
        x = read_values(problem, values)
        # error-only calls (LM's trial steps) need the stream-noise Jacobian for the
        # whitening but not the parameter Jacobian: about half the cost
        r, J, Jd, _ = problem.evaluate(x, want_jacobian=True, want_parameters=H is not None,
                                       want_noise=problem.frozen_whitening is None)
        rw, Jw = problem.whiten(r, J, Jd)
        if H is not None:
            for k, c in enumerate(cols):
                H[k] = np.ascontiguousarray(Jw[:, c])
        return rw

    noise = gtsam.noiseModel.Unit.Create(problem.n_residuals)
    return gtsam.CustomFactor(noise, keys, error_func)
