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

Evaluation
    A chain is walked as a list of items (``Item``): constant poses per time (stream samples and
    known edges), unknown poses, streams interpolated at ``t + dt``, per-sample unknowns. Every
    Jacobian is taken w.r.t. the LEFT perturbation of the chain, ``Exp(eps) T``, in the sensor
    frame: an item walked forward, ``T = P X S``, perturbed on its right, ``X Exp(xi)``, moves
    the chain by ``eps = Ad(P X) xi``; one walked backward (``T = P X^-1 S``) by ``eps = -Ad(P)
    xi``. So each item needs only the product ``P`` of the items before it (one forward pass),
    and a factor only ``dh/dq`` of the points it sees (``factors._geometry``). The solver's
    evaluations (``residuals``) merge consecutive constants and move the factor's target points
    by the chain's constant end once per refresh of the stream samples; a chain that reduces to
    one unknown pose is then one pose for every row. ``evaluate`` walks every edge on its own
    and also gives the Jacobian w.r.t. each stream sample (the noise model needs it): the
    reference both are tested against.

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
from functools import cached_property

import numpy as np

from factorcal.factors import REGISTRY, ROW_DIM, _kernels, pose_loop
from factorcal.factors._geometry import left_jacobian, transform

from .errors import Finding, InputError
from .frames import Chain, FrameGraph, stream_patterns
from .lie import adjoint, compose, inverse, se3_exp, se3_log
from .noise import NoiseModel

POSE_DOF = 6
_I3 = np.eye(3)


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

    @cached_property
    def per_time_rows(self) -> int:
        """k where every time has k rows, contiguous (the canonical order), else 0: per-time
        products then need no gather of per-row copies."""
        nu = len(self.ut)
        if nu and self.n % nu == 0 and np.array_equal(
                self.uidx, np.repeat(np.arange(nu), self.n // nu)):
            return self.n // nu
        return 0

    def moved(self, R, t, p):
        """``R p + t`` of every row's point p (n, 3), R (3, 3) for all rows or (nu, 3, 3) per
        time (then batched per time where per_time_rows allows)."""
        if R.ndim == 2:
            return transform(R, t, p)
        k = self.per_time_rows
        if k:
            return (p.reshape(-1, k, 3) @ np.swapaxes(R, 1, 2) + t[:, None, :]).reshape(-1, 3)
        return transform(R[self.uidx], t[self.uidx], p)

    def times_rotation(self, G, R):
        """Every row's ``G R`` for G (n, m, 3), R (3, 3) or (nu, 3, 3) per time."""
        if R.ndim == 2:
            return G @ R
        k = self.per_time_rows
        if k:
            return (G.reshape(len(self.ut), -1, 3) @ R).reshape(G.shape)
        return np.einsum("nmk,nkj->nmj", G, R[self.uidx])

    @property
    def m(self) -> int:
        """Residual components per row."""
        return ROW_DIM[self.kind]


@dataclass
class Item:
    """One step of a chain as it is evaluated (see the module docstring, Evaluation)."""

    kind: str  # "const" | "var" | "interp" | "per_sample"
    fwd: bool = True  # walked parent -> child; False: the edge's inverse
    edge: int = -1  # the edge (for a merged constant: -1)
    R: np.ndarray | None = None  # const: (nu, 3, 3) per time, or (3, 3) for every time
    t: np.ndarray | None = None
    var: str | None = None  # var: the variable's name
    stream: bool = False  # a single stream edge's samples (its noise has Jacobian columns)
    consider: bool = False  # a known edge with a stated error (consider-parameter columns)
    #: merged constants: each stream edge inside, with its left map relative to the item's
    #: start (Ad(E_1 ... E_j) walked forward, -Ad(E_1 ... E_j-1) backward), per time or one
    streams: list = field(default_factory=list)


class Problem:
    """The assembled problem: variables, residual groups and their layout, and the evaluation of
    every residual with its Jacobians. The noise (blocks, whitening, stream posterior, noise
    levels) is ``self.noise`` (factorcal.noise.NoiseModel)."""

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
        #: Chain items per (group, merged?) with their constant poses, for the current stream
        #: samples (cleared when the samples move: see ``stream_delta``).
        self._item_cache: dict = {}
        #: The last solver evaluation (``residuals``): (point key, r before the stream
        #: offset, J or None, J_d or None, valid).
        self._memo: tuple | None = None
        self._interp_sensors = sorted({g.interp for g in self.groups if g.interp is not None})
        #: whether this problem's large groups take the compiled kernels (factors._kernels)
        self.kernels = _kernels.for_problem(max(g.size for g in self.groups), self.n_residuals)
        self.noise = NoiseModel(self)
        if self.n_residuals < self.n_params:
            raise InputError(
                "dataset.yaml",
                "observations",
                f"at least {self.n_params} residuals for the {self.n_params} unknowns "
                f"({', '.join(self.variables)})",
                Finding(f"there are {self.n_residuals}"),
            )
        #: Stream samples moved to their posterior (see NoiseModel.refresh): stream
        #: edge index -> (n_samples, 6) delta, and the residual offset J_delta * delta that
        #: keeps the residual the linear prediction at the measured samples. None: none.
        self._stream_delta: dict | None = None
        self.stream_offset: np.ndarray | None = None

    def compiled(self, residuals: int) -> bool:
        """Whether a piece of this problem with this many residuals (a group, a block size's
        noise blocks) takes its compiled kernel: the problem takes kernels at all
        (``kernels``) and the piece is large enough (factors._kernels.use_for)."""
        return self.kernels and _kernels.use_for(residuals)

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
            patterns, inverse_idx = stream_patterns(active)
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
        patterns, inverse_idx = stream_patterns(active)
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


    # --- layout ------------------------------------------------------------------------------------
    def _layout(self):
        offset = 0
        sigma_meas, terms, block_time, block_tag = [], [], [], []
        sensors = list(self.ds.sensors)
        for grp in self.groups:
            grp.offset = offset
            offset += grp.size
            mod = REGISTRY[grp.kind]
            t_terms = mod.noise_terms(grp.obs)
            sigma_meas.append(np.tile([s for _, s, _ in t_terms], grp.n))
            terms.append((grp, t_terms))
            block_time.append(np.repeat(grp.t, grp.m))
            # interpolated rows see other samples than the exact rows of the same tick
            block_tag.append(np.full(grp.size, 0 if grp.interp is None
                                     else 1 + sensors.index(grp.interp)))
            if grp.kind != "loop":
                sensor = self.ds.sensors[grp.obs.sensor]
                target = self.ds.targets[grp.obs.target]
                grp.data.update(mod.group_data(grp.obs, grp.rows, sensor, target))
                grp.data["parameters"] = mod.parameters(grp.obs, sensor, target)
        self.n_residuals = offset
        self.sigma_meas = np.concatenate(sigma_meas)
        #: (group, its factor's noise terms): the noise model's components come from these
        self.noise_terms = terms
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
        # Streams with a full covariance per sample: the sample of each residual's time, -1
        # where the stream has none (its Jd columns are 0).
        self.cov_streams = [i for i in self.graph.streams
                            if self.graph.edge(i).stream.cov is not None]
        self.residual_time = np.concatenate(block_time)
        self.cov_sample = {i: self.graph.sample_index(i, self.residual_time)
                           for i in self.cov_streams}
        #: known edges with a stated error (``sigma:`` beside ``value:``): fixed in the fit, their
        #: uncertainty propagated into the covariances (consider parameters): 6 columns each
        self.consider_col = {}
        for e in self.ds.edges:
            if e.kind == "known" and (getattr(e, "sigma_rotation", None) or
                                      getattr(e, "sigma_translation", None)):
                self.consider_col[e.index] = POSE_DOF * len(self.consider_col)
        self.var_cols = {}
        col = 0
        for v in self.variables.values():
            self.var_cols[v.name] = slice(col, col + v.dim)
            col += v.dim
        self.n_params = col

    def group_columns(self, grp: Group) -> np.ndarray:
        """The parameter columns a group's residuals depend on: the unknown poses and
        per-sample poses on its chain, its factor's parameters that are variables, and the
        sensor's time offset when estimated."""
        names = []
        for i, _ in grp.chain:
            e = self.graph.edge(i)
            if e.kind == "unknown":
                names.append(self.pose_var_of_edge[i].name)
            elif e.kind == "per_sample":
                names += list(grp.data["sample_vars"][i])
        for name, _ in grp.data.get("parameters", {}).values():
            names.append(name)
        if grp.interp is not None:
            names.append(f"time_offsets/{grp.interp}")
        cols = [np.arange(self.var_cols[n].start, self.var_cols[n].stop)
                for n in dict.fromkeys(names) if n in self.var_cols]
        return np.concatenate(cols) if cols else np.zeros(0, dtype=int)

    # --- stream samples ----------------------------------------------------------------------------
    @property
    def stream_delta(self) -> dict | None:
        return self._stream_delta

    @stream_delta.setter
    def stream_delta(self, delta: dict | None) -> None:
        self._stream_delta = delta
        self._item_cache.clear()  # the constant poses of every chain moved
        self._memo = None
        self.noise.generation += 1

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


    # --- evaluation ----------------------------------------------------------------------------
    def _items(self, grp: Group, merge: bool):
        """The chain of ``grp`` as Items, and (merged only) the factor's target points moved by
        the chain's constant end (then left out of the items), or None. Cached per refresh."""
        key = (id(grp), merge)
        hit = self._item_cache.get(key)
        if hit is not None:
            return hit
        items: list[Item] = []
        for i, fwd in grp.chain:
            e = self.graph.edge(i)
            if e.kind == "unknown":
                items.append(Item("var", fwd, i, var=self.pose_var_of_edge[i].name))
                continue
            if e.kind == "per_sample":
                items.append(Item("per_sample", fwd, i))
                continue
            if e.kind == "stream" and grp.interp is not None:
                items.append(Item("interp", fwd, i))
                continue
            if e.kind == "stream":
                idx = grp.samples[i]
                R, t = e.stream.R[idx], e.stream.p[idx]
                if self._stream_delta is not None and i in self._stream_delta:
                    R, t = compose(R, t, *se3_exp(self._stream_delta[i][idx]))
            else:  # known: the same pose at every time
                R, t = e.R, e.p
            if not fwd:
                R, t = inverse(R, t)
            if merge and items and items[-1].kind == "const":
                prev = items[-1]
                Rm, tm = compose(prev.R, prev.t, R, t)
                streams = list(prev.streams)
                if e.kind == "stream":
                    streams.append((i, adjoint(Rm, tm) if fwd else -adjoint(prev.R, prev.t)))
                items[-1] = Item("const", R=Rm, t=tm, streams=streams)
            else:
                items.append(Item(
                    "const", fwd, i, R=R, t=t, stream=e.kind == "stream",
                    consider=i in self.consider_col,
                    streams=[(i, adjoint(R, t) if fwd else -np.eye(POSE_DOF))]
                    if merge and e.kind == "stream" else []))
        moved, suffix = None, []
        mod = REGISTRY[grp.kind]
        if (merge and items and items[-1].kind == "const"
                and getattr(mod, "TARGET_POINTS", ()) and not mod.POINT_PARAMETERS):
            # q = T_rest C p: the constant end C moves the target points once per refresh
            C = items.pop()
            Rc, tc = (C.R[grp.uidx], C.t[grp.uidx]) if C.R.ndim == 3 else (C.R, C.t)
            moved = {name: transform(Rc, tc, grp.data[name]) for name in mod.TARGET_POINTS}
            suffix = C.streams  # their maps start where the walked chain ends
        out = (items, moved, suffix)
        self._item_cache[key] = out
        return out

    def _item_pose(self, grp: Group, it: Item, values: dict):
        """(R, t) of one item as walked: per time (nu) or one pose for all."""
        if it.kind == "const":
            return it.R, it.t
        if it.kind == "var":
            R, t = values[it.var]
        elif it.kind == "interp":
            R, t, _, _ = self.stream_interp(grp, it.edge, values)
        else:  # per_sample
            poses = [values[name] for name in grp.data["sample_vars"][it.edge]]
            R, t = np.stack([p[0] for p in poses]), np.stack([p[1] for p in poses])
        return inverse(R, t) if not it.fwd else (np.asarray(R), np.asarray(t))

    @staticmethod
    def _walk(pose_of, items, need, need_before=()):
        """Prefix products along ``items``: the chain (R, t) and, for each index in ``need``, the
        item's left map (Ad(P X) walked forward, -Ad(P) backward; module docstring); for each
        index in ``need_before``, Ad(P) of the product before that item (None: at the start)."""
        R = t = None
        maps = {}
        before = {}
        for k, it in enumerate(items):
            Ri, ti = pose_of(it)
            if k in need_before:
                before[k] = None if R is None else adjoint(R, t)
            if k in need and not it.fwd:
                maps[k] = -np.eye(POSE_DOF) if R is None else -adjoint(R, t)
            R, t = (Ri, ti) if R is None else compose(R, t, Ri, ti)
            if k in need and it.fwd:
                maps[k] = adjoint(R, t)
        if R is None:
            R, t = _I3, np.zeros(3)
        if need_before:
            return R, t, maps, before
        return R, t, maps

    @staticmethod
    def _left_times(grp: Group, J_left: np.ndarray, Mk: np.ndarray, out=None) -> np.ndarray:
        """J_left (n, m, 6) times a left map (6, w): one for all rows, or one per time (nu, 6,
        w); rows of one time are contiguous (the groups' canonical order), so where every time
        has the same number of rows the product is one batched matmul without a gather.
        Returns (n, m, w), or writes it into ``out`` ((n * m, w), e.g. a strided view of the
        group's rows of J)."""
        n, m = J_left.shape[:2]
        w = Mk.shape[-1]
        nu = len(grp.ut)
        regular = Mk.ndim == 2 or grp.per_time_rows > 0
        if Mk.ndim == 2:
            shape, A = (n * m, w), J_left.reshape(-1, POSE_DOF)
        elif regular:
            shape, A = (nu, (n // nu) * m, w), J_left.reshape(nu, (n // nu) * m, POSE_DOF)
        else:
            shape, A = (n, m, w), J_left
        if out is None:
            out = np.empty((n * m, w))
        target = out.view()
        target.shape = shape  # raises rather than copy: the product must land in out
        if regular:
            np.matmul(A, Mk, out=target)
        else:
            np.einsum("nmi,nij->nmj", A, Mk[grp.uidx], out=target)
        return out.reshape(n, m, w)

    def _write_maps(self, grp: Group, J_left: np.ndarray, parts: list, out: np.ndarray):
        """Write ``J_left`` times every map of ``parts`` ((first column, map (6, w) or (nu, 6,
        w))) into ``out`` (the group's rows of J, J_d or the consider Jacobian, still zero
        there): the maps side by side in one matrix over the columns they span (maps on the
        same columns summed), then one product. One (n * m, 6) strided write per map cost
        about 5x as much at 3,000 frames."""
        lo = min(c for c, _ in parts)
        hi = max(c + Mk.shape[-1] for c, Mk in parts)
        per_time = any(Mk.ndim == 3 for _, Mk in parts)
        M_all = np.zeros(((len(grp.ut),) if per_time else ()) + (POSE_DOF, hi - lo))
        for c, Mk in parts:
            M_all[..., c - lo:c - lo + Mk.shape[-1]] += Mk
        self._left_times(grp, J_left, M_all, out=out[:, lo:hi])

    def evaluate(self, values: dict, want_jacobian: bool = True, want_parameters: bool = True,
                 want_noise: bool = True):
        """Raw (unwhitened) residuals r (M,), J w.r.t. the variables (M, P) and w.r.t. the
        stream noise (M, 6 * n_streams), and the per-row validity mask; every edge of every
        chain on its own (the reference path; the noise model's refreshes use it).

        ``want_parameters=False`` (with ``want_jacobian``) leaves J without columns and computes
        only the stream-noise Jacobian; ``want_noise=False`` leaves Jd without columns."""
        return self._evaluate(values, merge=False, want_jacobian=want_jacobian,
                              want_parameters=want_parameters, want_noise=want_noise)

    def consider_jacobian(self, values: dict) -> np.ndarray:
        """Raw Jacobian (M, 6 * n) of the residuals w.r.t. the right perturbation of each known
        edge with a stated error (``consider_col``), GTSAM order."""
        consider = np.zeros((self.n_residuals, POSE_DOF * len(self.consider_col)))
        self._evaluate(values, merge=False, want_jacobian=True, want_parameters=False,
                       want_noise=False, consider=consider)
        return consider

    def residuals(self, values: dict, want_jacobian: bool = True, want_noise: bool = False):
        """The solver's evaluation: r (M,), J (M, P) (or None) and the validity mask, with
        constant chain ends merged (module docstring); with ``want_noise`` also the
        stream-noise Jacobian (as ``evaluate``'s, from the merged constants' stream maps), then
        returned as a fourth value.

        The last point's evaluation is remembered (J and J_d read-only, r a copy): the solve
        asks for the same point several times in a row (a refresh that only checks the stop,
        then the next stage's refresh; at the solution the whitening, the linearisation, the
        residual statistics and the variance components), and a request for a Jacobian the memo
        lacks evaluates that one only. The memo holds the residuals
        before ``stream_offset`` (subtracted on return) and is dropped when the stream samples
        move (``stream_delta``)."""
        key = self.point_key(values)
        memo = self._memo if self._memo is not None and self._memo[0] == key else None
        if memo is None:
            r, J, Jd, valid = self._evaluate(values, merge=True,
                                             want_jacobian=want_jacobian or want_noise,
                                             want_parameters=want_jacobian,
                                             want_noise=want_noise, offset=False)
            for a in (J, Jd, valid):
                a.flags.writeable = False
            memo = self._memo = (key, r, J if want_jacobian else None,
                                 Jd if want_noise else None, valid)
        elif (want_jacobian and memo[2] is None) or (want_noise and memo[3] is None):
            # the same point, a Jacobian the memo lacks: only that one is evaluated (its r and
            # validity are the memo's, computed the same way)
            add_J, add_Jd = want_jacobian and memo[2] is None, want_noise and memo[3] is None
            _, J, Jd, _ = self._evaluate(values, merge=True, want_jacobian=True,
                                         want_parameters=add_J, want_noise=add_Jd, offset=False)
            for a in (J, Jd):
                a.flags.writeable = False
            memo = self._memo = (key, memo[1], J if add_J else memo[2], Jd if add_Jd else memo[3],
                                 memo[4])
        _, r, J, Jd, valid = memo
        r = r - self.stream_offset if self.stream_offset is not None else r.copy()
        if want_noise:
            return r, (J if want_jacobian else None), valid, Jd
        return r, (J if want_jacobian else None), valid

    def forget_last_evaluation(self) -> None:
        """Drop the memo of ``residuals`` (its J is M x P: 80 MB at 10,000 frames), e.g. once a
        solution is final and the problem is only kept for reporting."""
        self._memo = None

    def point_key(self, values: dict) -> tuple:
        """What an evaluation depends on besides the (constant) data: the unknowns' values and
        the declared time offsets of the interpolated sensors, as bytes."""
        parts = [self.time_offset(s, values) for s in self._interp_sensors]
        for v in values.values():
            for a in (v if isinstance(v, tuple) else (v,)):
                parts.append(np.asarray(a).tobytes())
        return tuple(parts)

    def _evaluate(self, values, merge, want_jacobian, want_parameters, want_noise,
                  consider=None, offset=True):
        """r, J, Jd and the mask (``evaluate``); ``consider`` (M, 6 n) or None: filled with the
        Jacobian w.r.t. the known edges with a stated error (``consider_jacobian``)."""
        M = self.n_residuals
        r = np.empty(M)
        J = np.zeros((M, self.n_params if want_parameters and want_jacobian else 0))
        Jd = np.zeros((M, POSE_DOF * len(self.graph.streams)
                       if want_noise and want_jacobian else 0))
        valid = np.ones(M, bool)
        for grp in self.groups:
            self._evaluate_group(grp, values, merge, want_jacobian and want_parameters,
                                 want_jacobian and want_noise, r, J, Jd, valid, consider)
        if offset and self.stream_offset is not None:
            r -= self.stream_offset
        return r, J, Jd, valid

    def _evaluate_group(self, grp, values, merge, want_params, want_noise, r, J, Jd, valid,
                        consider=None):
        items, moved, suffix = self._items(grp, merge)
        dt_name = f"time_offsets/{grp.interp}"
        has_dt = grp.interp is not None and dt_name in self.variables
        need = set()
        for k, it in enumerate(items):
            if (it.kind in ("var", "per_sample") and want_params) or (
                    it.kind == "interp" and ((want_params and has_dt) or want_noise)) or (
                    it.kind == "const" and it.stream and want_noise and not merge) or (
                    it.consider and consider is not None):
                need.add(k)
        # merged constants: their streams' maps from Ad(product before the item)
        need_before = {k for k, it in enumerate(items) if it.streams} if (
            want_noise and merge) else set()
        walked = self._walk(lambda it: self._item_pose(grp, it, values), items, need,
                            need_before)
        R, t, maps = walked[:3]
        if need_before or (want_noise and suffix):
            before = walked[3] if need_before else {}
            Ad_end = adjoint(R, t)
            for k in need_before:
                for edge, partial in items[k].streams:
                    maps[("stream", edge, k)] = partial if before[k] is None else \
                        before[k] @ partial
            for edge, partial in suffix:
                maps[("stream", edge, "end")] = Ad_end @ partial
        per_time = R.ndim == 3
        sl = slice(grp.offset, grp.offset + grp.size)
        m = grp.m
        want_jac = want_params or want_noise or (consider is not None and bool(need))
        point_jac = {}
        if grp.kind == "loop":
            if not per_time:
                Rr, tr = np.broadcast_to(R, (grp.n, 3, 3)), np.broadcast_to(t, (grp.n, 3))
            else:
                Rr, tr = (R, t) if grp.per_time_rows == 1 else (R[grp.uidx], t[grp.uidx])
            compiled = self.compiled(grp.size)
            measure = pose_loop.measure_pose_compiled if compiled else pose_loop.measure_pose
            res, J_left, ok = measure(Rr, tr, want_jac)
        else:
            mod = REGISTRY[grp.kind]
            data = grp.data if moved is None else {**grp.data, **moved}
            if (hasattr(mod, "measure_chain") and not mod.POINT_PARAMETERS
                    and self.compiled(grp.size)):
                # the factor's compiled kernel: chain, residual and left Jacobian in one pass
                params = {role: values[name] if known is None else known
                          for role, (name, known) in grp.data["parameters"].items()}
                res, J_left, J_par, ok = mod.measure_chain(R, t, grp.uidx, data, params, want_jac)
            else:
                q = {name: grp.moved(R, t, data[name]) for name in mod.TARGET_POINTS}
                params = {}
                for role, (name, known) in grp.data["parameters"].items():
                    value = values[name] if known is None else known
                    if role in mod.POINT_PARAMETERS:
                        q[role] = grp.moved(R, t, np.broadcast_to(value, (grp.n, 3)))
                        if want_params and name in self.variables:
                            point_jac[role] = name
                    else:
                        params[role] = value
                res, J_q, J_par, ok = mod.measure(q, data, params, want_jac)
                J_left = left_jacobian(q, J_q) if want_jac else None
        r[sl] = res.reshape(-1)
        valid[sl] = np.repeat(ok, m)
        if not want_jac:
            return
        # the chain maps first: they overwrite the group's (zero) rows, the rest adds to them
        parts: dict = {"J": [], "Jd": [], "consider": []}  # (first column, map) per destination
        per_sample = []
        for k, Mk in maps.items():
            if isinstance(k, tuple):  # a stream inside merged constants: its noise
                parts["Jd"].append((self.stream_col[k[1]], Mk))
                continue
            it = items[k]
            if it.kind == "var":
                parts["J"].append((self.var_cols[it.var].start, Mk))
            elif it.kind == "per_sample":
                per_sample.append((it, Mk))
            elif it.kind == "interp":
                _, _, v, w = self.stream_interp(grp, it.edge, values)
                if want_params and has_dt:  # d r / d dt = J_left M v (per time)
                    parts["J"].append((self.var_cols[dt_name].start, Mk @ v[:, :, None]))
                if want_noise:  # the noise of the two samples around t + dt
                    parts["Jd"].append((self.stream_col[it.edge], Mk * w[:, None, None]))
            elif it.consider:  # a known edge's stated error (sign irrelevant, as below)
                parts["consider"].append((self.consider_col[it.edge], Mk))
            else:  # a stream sample's noise (sign irrelevant: enters as J Sigma J^T)
                parts["Jd"].append((self.stream_col[it.edge], Mk))
        for dest, name in ((J, "J"), (Jd, "Jd"), (consider, "consider")):
            if parts[name]:
                self._write_maps(grp, J_left, parts[name], dest[sl])
        for it, Mk in per_sample:  # each row into the columns of its own time
            JM = self._left_times(grp, J_left, Mk)
            start = np.array([self.var_cols[n].start
                              for n in grp.data["sample_vars"][it.edge]])[grp.uidx]
            rows = (grp.offset + np.arange(grp.size)).reshape(grp.n, m)
            cols = start[:, None] + np.arange(POSE_DOF)
            J[rows[:, :, None], cols[:, None, :]] += JM
        if want_params and grp.kind != "loop":
            for role, Jp in J_par.items():
                name = grp.data["parameters"][role][0]
                if name in self.variables:
                    J[sl, self.var_cols[name]] += Jp.reshape(grp.size, -1)
            for role, name in point_jac.items():  # the point lives in the target frame
                J[sl, self.var_cols[name]] += grp.times_rotation(J_q[role], R).reshape(
                    grp.size, 3)


# --- GTSAM glue: factorcal.factor_graph (kept importable from here) ------------------------------
from .factor_graph import make_factor, read_values, write_values  # noqa: E402,F401
