"""Active calibration: choose the next poses by the information they add, stop when certain.

``factorcal next DATASET --out DIR`` solves the dataset, proposes the K robot (or tracked-probe)
poses that most reduce the uncertainty of the chosen unknowns, and says whether a ``--target``
sigma is met or how many more such poses it needs. ``Session`` is the same as a loop for a robot
program; ``SimulatedCell`` is a robot and its cell in simulation (truth + noise) that drives it.

Which poses
    The dataset's pose streams are sorted once (``Cell``): a stream that moves and that no chain
    of the other edges predicts is *driven* (a robot, a hand-held tracked probe: a candidate pose
    is one of its poses); a moving stream that a chain through a driven stream and fixed edges
    predicts is *dependent* (the tracker's view of a marker the robot carries: at a candidate it
    is predicted from the current estimate, ``T_tracker_marker = T_tracker_base T_base_flange
    T_flange_marker``, and its loop factor adds information like any other row); a stream that
    does not move (a tracked phantom) is *static* and held at its last sample; the one-sample
    streams of priors take no part. Driven streams are preferred in the order robot-like names
    first (``robot``, ``base``, ``flange`` in the file or frame names), then as declared;
    ``--stream`` names them instead. At a candidate of one driven stream the other driven
    streams have no sample (robots take turns, as the seeds' cells do).

Candidates
    ``--candidates POSES.csv`` (a pose list in the stream format) or ``--around CURRENT``:
    ``n`` poses ``T' = [R_d | c - R_d c + d] T_current`` (parent frame of the stream), a rotation
    ``R_d`` of up to ``--max-rotation`` about a uniformly random axis through the pivot ``c`` (the
    target's centre as currently estimated: the fiducial, sphere centre, wire phantom's centre
    or board centre, so that turning keeps the target in view), and a shift ``d`` uniform in the
    ball of radius ``--max-translation``; drawn from a scrambled Sobol sequence (seeded: the same
    command gives the same candidates). Where a point fiducial is observed each candidate is
    then moved along its image normal onto the fiducial as estimated (``Cell.onto_plane``):
    a 1 mm beam would see it from almost no other pose.

    A candidate is kept only where the target would be seen at the current estimate
    (``predict``): a point fiducial within the image and within the beam (``|elevation| <= 2
    sigma_elevation``); a sphere's circle whole inside the image and at least
    ``SPHERE_MIN_CIRCLE_FRACTION`` of the sphere's radius; every wire of a wire phantom cutting
    the image plane inside its segment and inside the frame; every board corner in front of the
    camera, inside the image by ``CORNER_MARGIN_PX`` and the board seen at most
    ``MAX_BOARD_ANGLE_DEG`` off its normal. The image size is the sensor's ``image_size``, else
    the extent of its observed pixels (ultrasound) or twice the principal point (camera).
    Point-pair touches need two robots in contact and are never proposed. Candidates where no
    observation sees its target are skipped with the reason of each observation.

Information
    The information of a candidate is the whitened ``F^T F`` of the rows it would add: the
    candidates are written as one small dataset in memory (each at a time of its own, the
    predicted measurements as its observations, dependent and static streams sampled as above),
    ``engine.Problem`` evaluates its residuals and Jacobians at the current estimate, and
    ``noise.whiten`` whitens them with the stream noise of each time (J_delta Sigma J_delta^T),
    so a candidate's rows carry the robot's and the tracker's noise exactly as ``calibrate``'s
    do. Rows of different times are independent, so ``N_total = N_data + sum_k F_k^T F_k``;
    ``N_data`` is the solve's own information at its solution (the matrix its marginals invert;
    ``predicted_covariance`` of no candidate equals ``Solution.joint_covariance`` but for the
    consider parameters of known edges with a stated error, which are left out here). The
    noise levels are the solve's (estimated ones at their estimate), time offsets are not
    predicted (their columns get no information from a candidate). A weak prior of
    ``PRIOR_UNITS`` units (1 deg / 1 mm / 1 % / 1 px) per parameter keeps an early, singular
    design invertible; it matters only along directions the data leave undetermined.

Criterion: A-optimal
    ``trace(W C)`` of the covariance ``C = N_total^-1``, with ``W`` the inverse squares of the
    scales of the chosen unknowns' parameters (``--for``; others 0, i.e. they are marginalised,
    not ignored): the 1 deg / 1 mm / 1 % / 1 px of the observability check, or the ``--target``
    itself where one is given (then the sum of squared sigma-to-target ratios). A-optimal because
    the stop rule is a sigma per unknown in physical units and the trace is the sum of exactly
    those squared sigmas: it pays most for the worst-determined direction. D-optimal (the log
    determinant of the chosen unknowns' marginal covariance, ``--criterion D``) is scale-free and
    submodular, but it rewards halving an already small sigma as much as halving the largest,
    which is not what a target asks for (measured: greedy at the truth from 2,048 candidates,
    seed 002's cross-wire cell, to the sweep's sigma: A 35 poses, D 44). The gain of a
    candidate comes from Woodbury's identity: ``H = F C``, ``B = I + H F^T``, gain_A =
    ``tr(B^-1 H W H^T)``, gain_D = ``log det B - log det (B - G C_ss^-1 G^T)`` with ``G = H[:,
    chosen]``.

Greedy batch
    The best candidate is added to the design (``C <- C - H^T B^-1 H``), every gain recomputed,
    and the next chosen: the batch accounts for the poses already in it (the same pose twice
    gains less the second time; ``next`` lists distinct poses, the stop rule may repeat them).

Stop when certain (``verdict``)
    Each chosen unknown's sigma is its worst direction: ``sqrt(lambda_max)`` of the 3x3
    translation (mm), rotation (deg) or point (mm) block, the largest relative sigma of a
    spacing (%), of fx, fy, cx, cy (px), a time offset's (ms). Met when each is at most its
    target. Otherwise: with candidates, the greedy design goes on (repeats allowed) until the
    predicted sigma meets the target, and the count is the answer; without, the data's own
    poses repeated (information grows with their number, sigma as 1/sqrt(n)).

First order
    Everything here is the linearisation at the current estimate. Where sigma is large (degrees)
    the prediction is optimistic: seed 002's +-2 mm / +-20 deg cross-wire sweep on a tracked
    cell scatters with a mean NEES of about 25 against 6 (factorcal.plan says so); ``next``
    warns above ``WEAK_DEG``. A point fiducial adds a trap of its own: a pose planned at an
    estimate puts the fiducial where that estimate says, so its true elevation (the
    us_point factor's third row, "0 within the beam") is the estimate's error, and the
    elevation rows of such poses pull later solves back to the estimate they were planned at
    (simulated: NEES ~30 on the active cross-wire set). A robot program should centre each
    pose on the echo (search along the image normal), as ``SimulatedCell`` does.

Simulated robot and the comparison (``bench_cell``, ``compare``; ``factorcal bench``)
    ``SimulatedCell`` records any commanded pose at the truth with the stated noise.
    ``compare`` counts the poses each method needs to reach the seed protocol's sigma (its
    Cramér-Rao bound): the active loop (stopped by calibrate's reported sigma), the protocol,
    random poses of the loop's envelope (judged at the truth); all from the same starting
    poses. ``monte_carlo`` re-records a pose set with other noise and checks the scatter.
"""

from __future__ import annotations

import copy
import csv
import io
import math
import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation
from scipy.stats import qmc

from .errors import Finding, InputError, Shown
from .frames import FrameGraph
from .lie import compose, inverse, se3_exp

MM = 1e-3
DEG = np.pi / 180.0
#: A stream moves when its samples span more than this (else it is held at its last sample).
MOVING_ROTATION_RAD = np.radians(0.5)
MOVING_TRANSLATION_M = 1e-3
#: Names that mark a stream as a robot's (driven in preference to a tracker's view of it).
ROBOT_WORDS = ("robot", "base", "flange")
#: A sphere's circle is detected at least this share of the sphere's radius (datasets.rigs).
SPHERE_MIN_CIRCLE_FRACTION = 0.2
#: A point fiducial is seen within this many sigma_elevation of the image plane (the beam).
BEAM_SIGMAS = 2.0
#: Board corners must lie this far inside the image, the board at most this far off-normal.
CORNER_MARGIN_PX = 10.0
MAX_BOARD_ANGLE_DEG = 60.0
MIN_DEPTH_M = 0.05
#: Wire cut points must lie inside the wire's segment (lambda in [0, 1]), the wire not parallel.
WIRE_PARALLEL_SIN_MIN = 1e-3
#: Weak prior per parameter, in units of 1 deg / 1 mm / 1 % / 1 px (see the module docstring).
PRIOR_UNITS = 1e3
#: The stop rule's greedy count gives up beyond this many more poses.
MAX_MORE_POSES = 2000
#: Above this predicted rotation sigma (deg) the first-order prediction is optimistic.
WEAK_DEG = 1.0
DEFAULT_CANDIDATES = 256
#: The comparison's loops stop here if the target is not met (``compare``).
MAX_LOOP_POSES = 400
#: Display units of the sigma of each kind of unknown, and what one unit is in SI.
UNITS = {"mm": MM, "deg": DEG, "%": 0.01, "px": 1.0, "ms": 1e-3}
_UNIT_ALIASES = {"mm": ("mm", 1.0), "m": ("mm", 1e3), "um": ("mm", 1e-3), "deg": ("deg", 1.0),
                 "rad": ("deg", 180.0 / np.pi), "%": ("%", 1.0), "px": ("px", 1.0),
                 "ms": ("ms", 1.0), "s": ("ms", 1e3)}


# --------------------------------------------------------------------------------------------
# sigma of each unknown, targets, the verdict
# --------------------------------------------------------------------------------------------


def _worst(B: np.ndarray) -> float:
    """1 sigma along the worst direction of a covariance block: sqrt(lambda_max)."""
    return float(np.sqrt(max(np.linalg.eigvalsh(0.5 * (B + B.T))[-1], 0.0)))


def sigma_measures(variables, var_cols: dict, C: np.ndarray, values: dict) -> dict:
    """Per unknown the sigma of each of its parts in display units (module docstring):
    ``{"T_flange_image": {"mm": ..., "deg": ...}, "pixel_spacing/us": {"%": ...}, ...}``."""
    out = {}
    for v in variables:
        if v.kind == "pose_sample":
            continue
        B = C[var_cols[v.name], var_cols[v.name]]
        if v.kind == "pose":
            out[v.name] = {"mm": _worst(B[3:, 3:]) / MM, "deg": _worst(B[:3, :3]) / DEG}
        elif v.kind == "point":
            out[v.name] = {"mm": _worst(B) / MM}
        elif v.kind == "spacing":
            s = np.abs(np.asarray(values[v.name], float))
            out[v.name] = {"%": float(np.max(np.sqrt(np.diag(B)) / np.maximum(s, 1e-12))) * 100}
        elif v.kind == "intrinsics":
            out[v.name] = {"px": float(np.max(np.sqrt(np.diag(B)[:4])))}
        elif v.kind == "time_offset":
            out[v.name] = {"ms": float(np.sqrt(B[0, 0])) / 1e-3}
    return out


def solution_sigma(solution) -> dict:
    """``sigma_measures`` of a Solution's reported covariance."""
    p = solution.problem
    return sigma_measures(p.variables.values(), p.var_cols, solution.joint_covariance,
                          solution.values)


@dataclass(frozen=True)
class TargetTerm:
    """One term of a target: ``[NAME=]VALUE UNIT``; ``name`` None: every chosen unknown."""

    name: str | None
    unit: str  # a key of UNITS
    value: float  # in ``unit``

    def __str__(self) -> str:
        return f"{self.name + '=' if self.name else ''}{self.value:g}{self.unit}"


_TERM = re.compile(r"^\s*(?:([A-Za-z_][\w/@.]*)\s*=\s*)?([0-9.eE+-]+)\s*(mm|m|um|deg|rad|%|px|ms|s)"
                   r"\s*$")


def parse_target(text) -> list[TargetTerm]:
    """``"0.2mm,0.1deg"`` or ``"T_flange_image=0.2mm,pixel_spacing/us=0.5%"`` (units mm, m, um,
    deg, rad, %, px, ms, s) -> terms in display units. A list of terms is returned as it is."""
    if isinstance(text, (list, tuple)):
        return list(text)
    terms = []
    for part in str(text).split(","):
        m = _TERM.match(part)
        value = None
        if m:
            try:
                value = float(m.group(2))
            except ValueError:
                value = None
        if not m or value is None or not (value > 0 and math.isfinite(value)):
            raise InputError("command line", "--target", "terms [NAME=]VALUE UNIT with a value "
                             "> 0 and a unit of mm, m, um, deg, rad, %, px, ms, s, separated by "
                             "commas (e.g. 0.2mm,0.1deg)", part.strip())
        unit, factor = _UNIT_ALIASES[m.group(3)]
        terms.append(TargetTerm(m.group(1), unit, value * factor))
    return terms


def requirements(terms, measures: dict, chosen=None) -> list[tuple[str, str, float]]:
    """(unknown, unit, target) of every term applied to the chosen unknowns (all by default;
    a named term overrides a general one of the same unit). A term naming an unknown that does
    not exist, or that no chosen unknown has a sigma in the unit of, is refused."""
    chosen = list(measures) if chosen is None else list(chosen)
    req: dict = {}
    for term in sorted(terms, key=lambda t: t.name is not None):  # general terms first
        if term.name is not None and term.name not in measures:
            raise InputError("command line", "--target", f"unknowns of the dataset "
                             f"({', '.join(measures)})", term.name)
        names = [term.name] if term.name is not None else chosen
        hit = [n for n in names if term.unit in measures[n]]
        if not hit:
            units = sorted({u for n in names for u in measures[n]})
            raise InputError("command line", "--target", "a unit the chosen unknowns have a "
                             f"sigma in ({', '.join(units)})", str(term))
        for n in hit:
            req[(n, term.unit)] = term.value
    return [(n, u, v) for (n, u), v in req.items()]


def judge(measures: dict, reqs) -> dict:
    """``{"met": bool, "unknowns": {name: {unit: {sigma, target, met}}}, "worst": {...}}``."""
    unknowns: dict = {}
    worst = None
    for name, unit, target in reqs:
        sigma = float(measures[name][unit])
        ok = bool(sigma <= target)
        unknowns.setdefault(name, {})[unit] = {"sigma": sigma, "target": float(target),
                                               "met": ok}
        ratio = sigma / target
        if worst is None or ratio > worst["ratio"]:
            worst = {"unknown": name, "unit": unit, "ratio": float(ratio)}
    return {"met": all(u["met"] for d in unknowns.values() for u in d.values()),
            "unknowns": unknowns, "worst": worst}


def data_poses(dataset) -> int:
    """Poses of a dataset: distinct observation times (stream sample times where there are no
    observations)."""
    times = [o.t for o in dataset.observations if len(o.t)]
    if not times:
        times = [e.stream.t for e in dataset.edges
                 if e.kind == "stream" and e.stream.prior_of is None]
    return int(len(np.unique(np.round(np.concatenate(times) / 1e-6)))) if times else 0


def verdict(solution, target, *, chosen=None, proposal=None) -> dict:
    """Whether ``solution``'s sigma meet ``target`` (a string as ``--target`` takes, or terms),
    and if not how many more poses are predicted to be needed (module docstring, Stop when
    certain): of the kind a ``Proposal`` proposes when one is given (its greedy design
    continued until the target is met), else of the kind already recorded (sigma as 1/sqrt(n)).

    Returns a mapping for result.yaml: ``target`` (text), ``met``, ``unknowns`` (per unknown and
    unit: sigma, target, met), ``worst`` (the unknown and unit furthest from its target and the
    ratio), ``more_poses`` (0 when met, None when not reachable) and ``more_poses_basis``."""
    terms = parse_target(target)
    measures = solution_sigma(solution)
    reqs = requirements(terms, measures, chosen)
    out = {"target": ",".join(str(t) for t in terms), **judge(measures, reqs)}
    if out["met"]:
        out["more_poses"] = 0
        out["more_poses_basis"] = "met"
        return out
    if proposal is not None:
        more = proposal.start.count_to(reqs, proposal.pool, MAX_MORE_POSES)
        out["more_poses"] = more
        out["more_poses_basis"] = (
            f"the proposed kind of pose (greedy over {len(proposal.pool)} candidates, repeats "
            f"allowed; first-order prediction at the current estimate)" if more is not None
            else f"not reached within {MAX_MORE_POSES} poses of the proposed kind: the "
            "candidates leave a direction of these unknowns undetermined")
        return out
    n = data_poses(solution.problem.ds)
    ratio = out["worst"]["ratio"]
    out["more_poses"] = int(max(math.ceil(n * ratio**2 - 1e-9) - n, 1))
    out["more_poses_basis"] = (f"more poses like the {n} recorded (information grows with their "
                               "number, sigma as 1/sqrt(n))")
    return out


# --------------------------------------------------------------------------------------------
# the cell: driven, dependent and static streams; prediction at a pose
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class Candidate:
    """A pose ``T_parent_child`` (SI) of a driven stream, and where it came from."""

    stream: int  # the stream's edge index
    R: np.ndarray
    p: np.ndarray
    label: str = ""


def _broadcast(R, p, n):
    return (np.broadcast_to(np.asarray(R, float), (n, 3, 3)),
            np.broadcast_to(np.asarray(p, float), (n, 3)))


def _moves(st) -> bool:
    if len(st.t) < 2:
        return False
    w = Rotation.from_matrix(np.swapaxes(st.R[0], 0, 1) @ st.R).magnitude()
    return bool(w.max() > MOVING_ROTATION_RAD
                or np.linalg.norm(st.p - st.p[0], axis=1).max() > MOVING_TRANSLATION_M)


def _robot_like(e) -> bool:
    text = f"{e.stream.file} {e.parent} {e.child}".lower()
    return any(w in text for w in ROBOT_WORDS)


@dataclass
class Prediction:
    """What a set of poses of one driven stream would record (``Cell.predict``)."""

    stream: int
    samples: dict  # stream edge index -> (R (n, 3, 3), p (n, 3)) at every candidate
    rows: dict  # observation index -> dict of per-candidate arrays (kind-specific), "seen" (n,)
    reasons: list  # per candidate: list of why an observation would not see its target
    seen: np.ndarray  # (n,) bool: some observation sees its target

    @property
    def n(self) -> int:
        return len(self.seen)


class Cell:
    """A dataset's frame graph with its streams sorted into driven, dependent and static
    (module docstring), and the prediction of what a pose would record."""

    def __init__(self, dataset, driven=None):
        self.ds = dataset
        self.graph = FrameGraph(dataset.edges)
        if any(e.kind == "per_sample" for e in dataset.edges):
            raise InputError("dataset.yaml", "transforms", "no unknown: per_sample edge (one "
                             "pose per view is not a pose a robot can be sent to)",
                             Finding("the dataset has one"))
        streams = [e for e in dataset.edges if e.kind == "stream" and e.stream.prior_of is None]
        self.priors = [e.index for e in dataset.edges
                       if e.kind == "stream" and e.stream.prior_of is not None]
        if driven is not None:
            files = {e.stream.file: e for e in streams}
            bad = [f for f in driven if f not in files]
            if bad:
                raise InputError("command line", "--stream", f"pose streams of the dataset "
                                 f"({', '.join(files)})", bad[0])
            named = [files[f].index for f in driven]
        # a stream without samples (a Session's first dataset) has no motion to judge: it
        # counts as moving
        moving = [e for e in streams if _moves(e.stream) or not len(e.stream.t)]
        moving_idx = {e.index for e in moving}
        self.static = {e.index: (e.stream.R[-1], e.stream.p[-1]) for e in streams
                       if e.index not in moving_idx}
        self.driven: list[int] = [] if driven is None else named
        self.dependent: list[int] = []
        for e in sorted(moving, key=lambda e: (not _robot_like(e), e.index)):
            if e.index in self.driven:
                continue
            chain = self.graph.chain(tuple(self.driven) + tuple(self.static), e.parent, e.child)
            if chain is not None and any(i in self.driven for i, _ in chain):
                self.dependent.append(e.index)
            elif driven is None:
                self.driven.append(e.index)
            # else: a moving stream not named by --stream: no sample at the candidates
        if not self.driven:
            raise InputError("dataset.yaml", "transforms", "a pose stream that moves (a robot "
                             "or a tracked probe) to propose poses for",
                             Finding("every stream is still or predicted by another"))

    # --- values ----------------------------------------------------------------------------------
    def stream_file(self, i: int) -> str:
        return self.graph.edge(i).stream.file

    def _edge_pose(self, i, values, samples, n):
        e = self.graph.edge(i)
        if e.kind == "stream":
            R, p = samples[i]
        elif e.kind == "unknown":
            R, p = values[e.name]
        else:
            R, p = e.R, e.p
        return _broadcast(R, p, n)

    def chain_pose(self, chain, values, samples, n):
        """T_a_b (n, 3, 3), (n, 3) of a chain at ``values`` with the stream samples given."""
        R, t = _broadcast(np.eye(3), np.zeros(3), n)
        for i, fwd in chain:
            Ri, ti = self._edge_pose(i, values, samples, n)
            if not fwd:
                Ri, ti = inverse(Ri, ti)
            R, t = compose(R, t, Ri, ti)
        return R, t

    def samples_at(self, stream: int, R, p, values) -> dict:
        """Every stream's sample at candidates of driven ``stream``: the candidate itself, the
        static streams held, the dependent streams predicted from ``values`` (the others have
        none)."""
        n = len(R)
        samples = {stream: (np.asarray(R, float), np.asarray(p, float))}
        for i, (Rs, ps) in self.static.items():
            samples[i] = _broadcast(Rs, ps, n)
        for i in self.dependent:
            e = self.graph.edge(i)
            chain = self.graph.chain(tuple(samples), e.parent, e.child)
            if chain is not None:
                samples[i] = tuple(np.ascontiguousarray(x) for x in
                                   self.chain_pose(chain, values, samples, n))
        return samples

    def _spacing(self, sensor, values):
        s = sensor.pixel_spacing
        return np.asarray(values[f"pixel_spacing/{sensor.name}"] if s is None else s, float)

    def _intrinsics(self, sensor, values):
        k = sensor.intrinsics
        return np.asarray(values[f"intrinsics/{sensor.name}"] if k is None else k, float)

    def _position(self, target, values):
        p = target.position
        return np.asarray(values[f"points/{target.name}"] if p is None else p, float)

    def image_size(self, sensor) -> tuple[float, float]:
        """(W, H) px: the sensor's image_size, else (module docstring) from its data."""
        if sensor.image_size is not None:
            return float(sensor.image_size[0]), float(sensor.image_size[1])
        if sensor.kind == "camera" and sensor.intrinsics is not None:
            return 2.0 * float(sensor.intrinsics[2]), 2.0 * float(sensor.intrinsics[3])
        uv = [o.uv for o in self.ds.observations if o.sensor == sensor.name and o.uv is not None
              and len(o.uv)]
        if uv:
            top = np.concatenate(uv).max(axis=0)
            return float(np.ceil(top[0]) + 1), float(np.ceil(top[1]) + 1)
        if sensor.kind == "camera":
            return 640.0, 480.0  # no data, no principal point: a VGA guess
        raise InputError("dataset.yaml", f"sensors.{sensor.name}.image_size",
                         "[width, height] in pixels (no observed pixels to take it from)")

    def pivot(self, stream: int, R0, p0, values) -> np.ndarray:
        """The centre of the first target seen from ``stream``, in the stream's parent frame,
        with the stream at (R0, p0) (module docstring, Candidates); the child's origin if none."""
        e = self.graph.edge(stream)
        samples = self.samples_at(stream, np.asarray(R0)[None], np.asarray(p0)[None], values)
        for obs in self.ds.observations:
            target = self.ds.targets[obs.target]
            chain = self.graph.chain(tuple(samples), e.parent, target.frame)
            sensor_chain = self.graph.chain(tuple(samples), self.ds.sensors[obs.sensor].frame,
                                            target.frame)
            if chain is None or sensor_chain is None or obs.kind == "point_pair":
                continue
            if target.kind in ("point", "sphere"):
                c = self._position(target, values)
            elif target.kind == "wires":
                c = target.wires.reshape(-1, 3).mean(axis=0)
            else:
                c = target.board_points().mean(axis=0)
            R, t = self.chain_pose(chain, values, samples, 1)
            return R[0] @ c + t[0]
        return np.asarray(p0, float)

    def point_rows(self, pred: Prediction):
        """The first point-fiducial observation a prediction holds, and its rows (or None)."""
        for obs in self.ds.observations:
            if obs.kind == "us_point" and obs.index in pred.rows:
                return obs, pred.rows[obs.index]
        return None, None

    def shift_along_normal(self, stream, obs, R, p, d, values):
        """Poses of driven ``stream`` moved by d (n,) m along the normal of ``obs``'s image
        plane (a fiducial at elevation z is then at z - d): ``T_parent_child' = T_parent_child
        Trans(R_child_image [0, 0, d])``."""
        e = self.graph.edge(stream)
        chain = self.graph.chain(tuple(self.static), e.child, self.ds.sensors[obs.sensor].frame)
        if chain is None:
            return R, p
        R_ci, _ = self.chain_pose(chain, values, {i: _broadcast(*x, 1)
                                                  for i, x in self.static.items()}, 1)
        shift = np.outer(d, R_ci[0][:, 2])  # (n, 3) in the child frame
        return R.copy(), p + np.einsum("nij,nj->ni", R, shift)

    def onto_plane(self, stream, R, p, values):
        """Candidates moved along the image normal onto a point fiducial as ``values`` place it
        (no other pose would see it)."""
        pred = self.predict(stream, R, p, values, elevation_test=False)
        obs, out = self.point_rows(pred)
        if obs is None:
            return R, p
        return self.shift_along_normal(stream, obs, R, p, out["elevation"], values)

    # --- prediction ------------------------------------------------------------------------------
    def predict(self, stream: int, R, p, values, *, elevation_test: bool = True) -> Prediction:
        """What poses (R (n, 3, 3), p (n, 3)) of driven ``stream`` would record at ``values``
        (module docstring, Candidates): per observation its noise-free measurements and whether
        it sees its target, per candidate the reasons where it does not."""
        R = np.asarray(R, float).reshape(-1, 3, 3)
        p = np.asarray(p, float).reshape(-1, 3)
        n = len(R)
        samples = self.samples_at(stream, R, p, values)
        rows = {}
        reasons = [[] for _ in range(n)]
        seen_any = np.zeros(n, bool)
        for obs in self.ds.observations:
            sensor, target = self.ds.sensors[obs.sensor], self.ds.targets[obs.target]
            label = f"{obs.sensor}/{obs.target}"
            if obs.kind == "point_pair":
                continue  # touches need two robots in contact: never proposed
            chain = self.graph.chain(tuple(samples), sensor.frame, target.frame)
            if chain is None:
                continue  # not seen from this stream (another robot's camera)
            Rc, tc = self.chain_pose(chain, values, samples, n)
            out = _PREDICT[obs.kind](self, obs, sensor, target, Rc, tc, values, elevation_test)
            rows[obs.index] = out
            seen_any |= out["seen"]
            for k in np.flatnonzero(~out["seen"]):
                reasons[k].append(f"{label}: {out['why'][k]}")
        if not any(o.kind != "point_pair" for o in self.ds.observations):
            seen_any[:] = True  # pose streams alone (AX = YB): no target to see
        return Prediction(stream, samples, rows, reasons, seen_any)


def _predict_point(cell, obs, sensor, target, R, t, values, elevation_test):
    W, H = cell.image_size(sensor)
    s = cell._spacing(sensor, values)
    q = np.einsum("nij,j->ni", R, cell._position(target, values)) + t
    uv = q[:, :2] / s
    beam = BEAM_SIGMAS * obs.sigma_elevation
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
    near = np.abs(q[:, 2]) <= beam if elevation_test else np.ones(len(q), bool)
    why = [None if a and b else
           (f"the fiducial is outside the image (u, v = {u:.0f}, {v:.0f} px; image "
            f"{W:.0f} x {H:.0f})" if not a else
            f"the fiducial is {abs(z) / MM:.1f} mm off the image plane (the beam reaches "
            f"{beam / MM:.1f} mm)") for a, b, (u, v), z in zip(inside, near, uv, q[:, 2])]
    return {"seen": inside & near, "why": why, "uv": uv, "elevation": q[:, 2]}


def _predict_sphere(cell, obs, sensor, target, R, t, values, elevation_test):
    W, H = cell.image_size(sensor)
    s = cell._spacing(sensor, values)
    q = np.einsum("nij,j->ni", R, cell._position(target, values)) + t
    rho = np.sqrt(np.maximum(target.radius**2 - q[:, 2] ** 2, 0.0))
    uv = q[:, :2] / s
    ru, rv = rho / s[0], rho / s[1]
    big = rho >= SPHERE_MIN_CIRCLE_FRACTION * target.radius
    inside = (uv[:, 0] - ru >= 0) & (uv[:, 0] + ru <= W) & (uv[:, 1] - rv >= 0) & (
        uv[:, 1] + rv <= H)
    why = [None if a and b else
           (f"the plane cuts the sphere {abs(z) / MM:.1f} mm from its centre: a circle under "
            f"{SPHERE_MIN_CIRCLE_FRACTION:.0%} of its radius" if not a else
            f"the circle leaves the image (centre {u:.0f}, {v:.0f} px, radius {r:.0f} px; "
            f"image {W:.0f} x {H:.0f})")
           for a, b, (u, v), r, z in zip(big, inside, uv, ru, q[:, 2])]
    return {"seen": big & inside, "why": why, "uv": uv, "r": ru}


def _predict_wires(cell, obs, sensor, target, R, t, values, elevation_test):
    W, H = cell.image_size(sensor)
    s = cell._spacing(sensor, values)
    a = np.einsum("nij,wj->nwi", R, target.wires[:, 0]) + t[:, None]
    b = np.einsum("nij,wj->nwi", R, target.wires[:, 1]) + t[:, None]
    D = a[..., 2] - b[..., 2]
    length = np.linalg.norm(target.wires[:, 1] - target.wires[:, 0], axis=1)
    crosses = np.abs(D) >= WIRE_PARALLEL_SIN_MIN * length
    lam = a[..., 2] / np.where(crosses, D, 1.0)
    q = a + lam[..., None] * (b - a)
    uv = q[..., :2] / s
    inside = crosses & (lam >= 0) & (lam <= 1) & (uv[..., 0] >= 0) & (uv[..., 0] < W) & (
        uv[..., 1] >= 0) & (uv[..., 1] < H)
    seen = inside.all(axis=1)
    why = []
    for k in range(len(R)):
        if seen[k]:
            why.append(None)
            continue
        j = int(np.argmin(inside[k]))
        if not crosses[k, j] or not 0 <= lam[k, j] <= 1:
            why.append(f"wire {j} does not cut the image plane inside its length")
        else:
            why.append(f"wire {j} cuts the image plane outside the frame (u, v = "
                       f"{uv[k, j, 0]:.0f}, {uv[k, j, 1]:.0f} px; image {W:.0f} x {H:.0f})")
    return {"seen": seen, "why": why, "uv": uv}


def _predict_corners(cell, obs, sensor, target, R, t, values, elevation_test):
    from factorcal.factors.camera_corner import project

    W, H = cell.image_size(sensor)
    K = cell._intrinsics(sensor, values)
    pts = target.board_points()
    n, J = len(R), len(pts)
    P = np.einsum("nij,cj->nci", R, pts) + t[:, None]  # corners in the camera frame
    front = (P[..., 2] > MIN_DEPTH_M).all(axis=1)
    uv = project(np.repeat(R, J, axis=0), np.repeat(t, J, axis=0), np.tile(pts, (n, 1)),
                 K).reshape(n, J, 2)
    ok = np.isfinite(uv).all(axis=2) & (uv[..., 0] >= CORNER_MARGIN_PX) & (
        uv[..., 0] <= W - CORNER_MARGIN_PX) & (uv[..., 1] >= CORNER_MARGIN_PX) & (
        uv[..., 1] <= H - CORNER_MARGIN_PX)
    centre = P.mean(axis=1)
    normal = R[:, :, 2]
    cosang = np.abs(np.einsum("ni,ni->n", normal, centre)) / np.linalg.norm(centre, axis=1)
    angle = np.degrees(np.arccos(np.clip(cosang, -1, 1)))
    flat = angle <= MAX_BOARD_ANGLE_DEG
    seen = front & ok.all(axis=1) & flat
    why = []
    for k in range(n):
        if seen[k]:
            why.append(None)
        elif not front[k]:
            why.append("the board is not in front of the camera")
        elif not ok[k].all():
            why.append(f"{int(np.sum(~ok[k]))} of {J} corners fall outside the image "
                       f"({W:.0f} x {H:.0f}, {CORNER_MARGIN_PX:.0f} px margin)")
        else:
            why.append(f"the board is seen {angle[k]:.0f} deg off its normal (at most "
                       f"{MAX_BOARD_ANGLE_DEG:.0f} deg detects)")
    return {"seen": seen, "why": why, "uv": uv}


_PREDICT = {"us_point": _predict_point, "us_sphere": _predict_sphere, "us_wire": _predict_wires,
            "corner": _predict_corners}


# --------------------------------------------------------------------------------------------
# candidates
# --------------------------------------------------------------------------------------------


def _ball(u: np.ndarray) -> np.ndarray:
    """Points uniform in the unit ball from uniforms u (n, 3)."""
    z = 2.0 * u[:, 0] - 1.0
    phi = 2.0 * np.pi * u[:, 1]
    r = np.cbrt(u[:, 2])
    s = np.sqrt(np.maximum(1.0 - z**2, 0.0))
    return r[:, None] * np.column_stack([s * np.cos(phi), s * np.sin(phi), z])


def candidates_around(cell: Cell, values: dict, stream: int, R0, p0, max_rotation_deg: float,
                      max_translation_m: float, n: int = DEFAULT_CANDIDATES,
                      seed: int = 0) -> list[Candidate]:
    """``n`` poses about (R0, p0) of driven ``stream`` (module docstring, Candidates)."""
    c = cell.pivot(stream, R0, p0, values)
    m = int(np.ceil(np.log2(max(n, 1))))  # Sobol points come in powers of two
    u = qmc.Sobol(d=6, scramble=True, seed=seed).random_base2(m)[:n]
    rotvec = _ball(u[:, :3]) * np.radians(max_rotation_deg)
    d = _ball(u[:, 3:]) * max_translation_m
    Rd = Rotation.from_rotvec(rotvec).as_matrix()
    R = Rd @ np.asarray(R0, float)
    p = np.einsum("nij,j->ni", Rd, np.asarray(p0, float) - c) + c + d
    R, p = cell.onto_plane(stream, R, p, values)
    return [Candidate(stream, R[k], p[k], f"around #{k}") for k in range(len(R))]


def read_poses(path, cell: Cell, stream: int) -> list[Candidate]:
    """A pose list in the stream format (x, y, z in the dataset's length unit, a quaternion
    named by its columns, ``t`` optional), as candidates of ``stream``."""
    from .dataset import STREAM_COLUMNS

    path = Path(path)
    shown = str(path)
    if not path.is_file():
        raise InputError(shown, "file", "a CSV file of poses (t,x,y,z,qw,qx,qy,qz)",
                         Shown("it does not exist" if not path.exists() else "not a file"))
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(shown, "file", "a readable UTF-8 CSV file", Shown(str(err))) from None
    numbered = [(k, r) for k, r in enumerate(csv.reader(io.StringIO(text)), start=1)
                if any(c.strip() for c in r)]
    if len(numbered) < 2:
        raise InputError(shown, "line 2", "a header row and at least one pose", Shown("none"))
    rows = [r for _, r in numbered]
    header = [h.strip().lower() for h in rows[0]]
    col = {}
    for canon, names in STREAM_COLUMNS.items():
        hits = [k for k, h in enumerate(header) if h in names]
        if canon != "t" and len(hits) != 1:
            raise InputError(shown, f"line {numbered[0][0]}, column {canon}", "one column of "
                             "each of x,y,z,qw,"
                             "qx,qy,qz", Shown(f"header {','.join(rows[0])!r}"))
        if hits:
            col[canon] = hits[0]
    out = []
    for line, row in numbered[1:]:
        if len(row) != len(header):
            raise InputError(shown, f"line {line}", f"{len(header)} fields, as in the header",
                             Shown(f"{len(row)} fields"))
        vals = {}
        for canon, k in col.items():
            try:
                vals[canon] = float(row[k])
            except ValueError:
                raise InputError(shown, f"line {line}, column {rows[0][k].strip()}", "a number",
                                 row[k].strip()) from None
            if not math.isfinite(vals[canon]):
                raise InputError(shown, f"line {line}, column {rows[0][k].strip()}",
                                 "a finite number", row[k].strip())
        q = np.array([vals["qx"], vals["qy"], vals["qz"], vals["qw"]])
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise InputError(shown, f"line {line}, columns qw,qx,qy,qz", "a unit quaternion",
                             Shown(f"norm {np.linalg.norm(q):.6g}"))
        R = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
        p = np.array([vals["x"], vals["y"], vals["z"]]) * cell.ds.scale
        out.append(Candidate(stream, R, p, f"{path.name} line {line}"))
    return out


# --------------------------------------------------------------------------------------------
# information of candidates and the design
# --------------------------------------------------------------------------------------------


def _noise_levels(problem) -> dict:
    return {c.field: c.sigma for c in problem.noise.components}


def data_information(solution) -> np.ndarray:
    """The whitened information J^T Sigma^-1 J of the solution's data at its solution (robust
    weights, noise levels and stream posterior of the solve): what its marginals invert."""
    from .solve import one_blas_thread

    p = solution.problem
    with one_blas_thread():
        p.noise.freeze(solution.values)
        try:
            N, _, _ = p.batched.linearize(solution.values)
        finally:
            p.noise.freeze(None)
    return 0.5 * (N + N.T)


def _empty_stream(st):
    return replace(st, t=np.zeros(0), R=np.zeros((0, 3, 3)), p=np.zeros((0, 3)),
                   cov=None if st.cov is None else np.zeros((0, 6, 6)))


def prediction_dataset(cell: Cell, predictions: list, times: list, only_seen: bool = True):
    """A dataset in memory holding what ``predictions`` (each with its candidate times) would
    record: every stream's samples at those times, every observation's predicted rows (those
    that see their target). Sensors without time offsets; priors left out."""
    ds = cell.ds
    edges = []
    for e in ds.edges:
        if e.kind != "stream":
            edges.append(e)
            continue
        st = e.stream
        if st.prior_of is not None:
            edges.append(replace(e, stream=_empty_stream(st)))
            continue
        ts, Rs, ps = [], [], []
        for pred, t in zip(predictions, times):
            if e.index in pred.samples:
                R, p = pred.samples[e.index]
                ts.append(t)
                Rs.append(R)
                ps.append(p)
        if ts:
            t = np.concatenate(ts)
            order = np.argsort(t, kind="stable")
            cov = None
            if st.cov is not None:  # a full-covariance stream: its typical sample's covariance
                typical = np.median(st.cov, axis=0) if len(st.cov) else np.eye(6) * 1e-6
                cov = np.broadcast_to(typical, (len(t), 6, 6)).copy()
            st2 = replace(st, t=t[order], R=np.concatenate(Rs)[order],
                          p=np.concatenate(ps)[order], cov=cov)
        else:
            st2 = _empty_stream(st)
        edges.append(replace(e, stream=st2))
    observations = []
    for obs in ds.observations:
        parts = {"t": [], "uv": [], "corner": [], "wire": [], "r": []}
        for pred, t in zip(predictions, times):
            out = pred.rows.get(obs.index)
            if out is None:
                continue
            k = np.flatnonzero(out["seen"]) if only_seen else np.arange(pred.n)
            if not len(k):
                continue
            if obs.kind in ("us_point", "us_sphere"):
                parts["t"].append(t[k])
                parts["uv"].append(out["uv"][k])
                if obs.kind == "us_sphere":
                    parts["r"].append(out["r"][k])
            else:  # wires and corners: one row per wire / corner
                m = out["uv"].shape[1]
                parts["t"].append(np.repeat(t[k], m))
                parts["uv"].append(out["uv"][k].reshape(-1, 2))
                parts["corner" if obs.kind == "corner" else "wire"].append(
                    np.tile(np.arange(m), len(k)))
        observations.append(_observation_with(obs, parts))
    sensors = {n: replace(s, time_offset=None, time_offset_unknown=False)
               for n, s in ds.sensors.items()}
    return replace(ds, edges=edges, observations=observations, sensors=sensors, images=None)


def _observation_with(obs, parts, keep_old: bool = False):
    """``obs`` with its rows replaced by (or, ``keep_old``, extended with) ``parts`` (lists of
    arrays by key: t, uv, corner, wire, r)."""
    def cat(key, old, dtype, tail):
        if old is None:
            return None
        arrays = ([old] if keep_old else []) + list(parts.get(key) or [])
        return (np.concatenate(arrays).astype(dtype) if arrays
                else np.zeros((0,) + tail, dtype))

    t = cat("t", obs.t, float, ())
    line = np.arange(len(t), dtype=np.int64) + 2
    if keep_old and len(obs.line):
        line = np.concatenate([obs.line, int(obs.line.max()) + 1
                               + np.arange(len(t) - len(obs.line))])
    return replace(obs, t=t, uv=cat("uv", obs.uv, float, (2,)),
                   corner=cat("corner", obs.corner, np.int64, ()),
                   wire=cat("wire", obs.wire, np.int64, ()),
                   radius_px=cat("r", obs.radius_px, float, ()), line=line)


def candidate_factors(cell: Cell, values: dict, var_cols: dict, n_params: int,
                      predictions: list, noise_levels: dict | None = None) -> list:
    """Per prediction, per candidate: the whitened Jacobian rows F (r, n_params) in the main
    problem's column order (``var_cols``), compressed to at most n_params rows (R of its QR),
    or None where the candidate sees nothing."""
    from .solve import one_blas_thread

    from .engine import Problem

    times, t0 = [], 1.0
    for pred in predictions:
        times.append(t0 + np.arange(pred.n, dtype=float))
        t0 += pred.n
    out = [[None] * pred.n for pred in predictions]
    if not any(pred.seen.any() for pred in predictions):
        return out
    reps, problem = 1, None
    total = int(t0 - 1.0)
    while problem is None:
        preds = predictions * reps
        tt = [times[k % len(times)] + total * (k // len(times)) for k in range(len(preds))]
        try:
            problem = Problem(prediction_dataset(cell, preds, tt))
        except InputError as err:
            if reps >= 64 or "residuals for the" not in err.expected:
                raise
            reps *= 2  # fewer rows than unknowns: the same rows again at other times
    if noise_levels:
        for c in problem.noise.components:
            if c.field in noise_levels:
                problem.noise.set_sigma(c, noise_levels[c.field])
    x = {name: values[name] for name in problem.variables}
    with one_blas_thread():
        r, J, Jd, _ = problem.evaluate(x)
        _, Jw = problem.noise.whiten(r, J, Jd)
    F = np.zeros((len(Jw), n_params))
    for name, sl in problem.var_cols.items():
        if name in var_cols:
            F[:, var_cols[name]] = Jw[:, sl]
    tick = np.round(problem.residual_time).astype(np.int64)  # candidate times are 1, 2, ...
    order = np.argsort(tick, kind="stable")
    bounds = np.searchsorted(tick[order], np.arange(1, total + 2))
    flat = [(b, k) for b, pred in enumerate(predictions) for k in range(pred.n)]
    for j, (b, k) in enumerate(flat):
        rows = order[bounds[j]:bounds[j + 1]]
        if not len(rows) or not predictions[b].seen[k]:
            continue
        Fk = F[rows]
        if len(rows) > n_params:
            Fk = np.linalg.qr(Fk, mode="r")
        out[b][k] = Fk
    return out


def scales(problem, values) -> np.ndarray:
    """1 deg / 1 mm / 1 % / 1 px / 1 ms per parameter (the observability check's units)."""
    from .observability import _scales

    return _scales(problem, values)


def target_scales(problem, values, reqs) -> tuple[np.ndarray, np.ndarray]:
    """(scale per parameter, mask of the parameters a requirement applies to): the target
    value in SI where one applies, else the observability unit."""
    D = scales(problem, values).copy()
    mask = np.zeros(problem.n_params, bool)
    for name, unit, value in reqs:
        v = problem.variables[name]
        sl = problem.var_cols[name]
        idx = np.arange(sl.start, sl.stop)
        if v.kind == "pose":
            idx = idx[3:] if unit == "mm" else idx[:3]
            D[idx] = value * UNITS[unit]
        elif v.kind == "spacing":
            D[idx] = value / 100.0 * np.abs(np.asarray(values[name], float))
        elif v.kind == "intrinsics":
            idx = idx[:4]
            D[idx] = value
        else:
            D[idx] = value * UNITS[unit]
        mask[idx] = True
    return D, mask


class Design:
    """The first-order covariance of the unknowns as poses are added (module docstring)."""

    def __init__(self, problem, values, N0, chosen, D, mask=None, criterion: str = "A"):
        if criterion not in ("A", "D"):
            raise InputError("command line", "--criterion", "A or D", criterion)
        self.problem, self.values, self.criterion = problem, values, criterion
        base = scales(problem, values)
        N = N0 + np.diag((1.0 / (PRIOR_UNITS * base)) ** 2)
        self.C = np.linalg.inv(0.5 * (N + N.T))
        sel = np.zeros(problem.n_params, bool)
        for name in chosen:
            sel[problem.var_cols[name]] = True
        if mask is not None:
            sel &= mask
        self.sel = np.flatnonzero(sel)
        self.w = np.where(sel, 1.0 / D**2, 0.0)
        self.picked: list = []

    def copy(self) -> "Design":
        other = copy.copy(self)
        other.C = self.C.copy()
        other.picked = list(self.picked)
        return other

    def objective(self) -> float:
        if self.criterion == "A":
            return float(np.sum(self.w * np.diag(self.C)))
        Cs = self.C[np.ix_(self.sel, self.sel)] * np.sqrt(np.outer(self.w[self.sel],
                                                                 self.w[self.sel]))
        return float(np.linalg.slogdet(Cs)[1])

    def gains(self, F: np.ndarray) -> np.ndarray:
        """Decrease of the objective by adding each candidate's rows F (K, r, P)."""
        H = F @ self.C  # (K, r, P)
        B = np.eye(F.shape[1]) + H @ np.swapaxes(F, 1, 2)
        if self.criterion == "A":
            M = (H * self.w) @ np.swapaxes(H, 1, 2)
            return np.einsum("kii->k", np.linalg.solve(B, M))
        G = H[:, :, self.sel]
        Cs_inv = np.linalg.inv(self.C[np.ix_(self.sel, self.sel)])
        _, ldB = np.linalg.slogdet(B)
        _, ldS = np.linalg.slogdet(B - G @ Cs_inv @ np.swapaxes(G, 1, 2))
        return ldB - ldS

    def add(self, Fk: np.ndarray, tag=None) -> None:
        H = Fk @ self.C
        B = np.eye(len(Fk)) + H @ Fk.T
        self.C = self.C - H.T @ np.linalg.solve(B, H)
        self.C = 0.5 * (self.C + self.C.T)
        self.picked.append(tag)

    def sigma(self) -> dict:
        p = self.problem
        return sigma_measures(p.variables.values(), p.var_cols, self.C, self.values)

    def count_to(self, reqs, pool, limit: int) -> int | None:
        """Poses the greedy design adds from ``pool`` (repeats allowed), A-optimal on the
        sigma-to-target ratios of ``reqs``, before every requirement is met; None if not within
        ``limit`` (or no candidate gains)."""
        D, mask = target_scales(self.problem, self.values, reqs)
        d = self.copy()
        d.criterion = "A"
        d.w = np.where(mask, 1.0 / D**2, 0.0)
        for n in range(limit + 1):
            if judge(d.sigma(), reqs)["met"]:
                return n
            if not len(pool):
                return None
            g = d.gains(pool.F)
            k = int(np.argmax(g))
            if not g[k] > 1e-15:
                return None
            d.add(pool.F[k])
        return None


@dataclass
class Pool:
    """Candidates that see their target, their stacked rows F (K, r, P) and the skipped."""

    candidates: list
    F: np.ndarray
    skipped: list  # (Candidate, reason)

    def __len__(self) -> int:
        return len(self.candidates)


def make_pool(cell: Cell, values, var_cols, n_params, candidates, noise_levels=None) -> Pool:
    """Predict, check and weigh candidates (any driven streams): the pool of the valid ones."""
    by_stream: dict = {}
    for c in candidates:
        by_stream.setdefault(c.stream, []).append(c)
    preds, groups = [], []
    for s, cs in by_stream.items():
        preds.append(cell.predict(s, np.stack([c.R for c in cs]), np.stack([c.p for c in cs]),
                                  values))
        groups.append(cs)
    factors = candidate_factors(cell, values, var_cols, n_params, preds, noise_levels)
    kept, rows, skipped = [], [], []
    for pred, cs, fs in zip(preds, groups, factors):
        for k, c in enumerate(cs):
            if not pred.seen[k]:
                skipped.append((c, "; ".join(pred.reasons[k])))
            elif fs[k] is None:
                skipped.append((c, "no row of it reaches an unknown"))
            else:
                kept.append(c)
                rows.append(fs[k])
    r = max((len(f) for f in rows), default=1)
    F = np.zeros((len(rows), r, n_params))
    for k, f in enumerate(rows):
        F[k, :len(f)] = f
    return Pool(kept, F, skipped)


@dataclass
class Proposal:
    """``next``'s answer: the poses in the order picked, the predicted sigma after each."""

    poses: list  # Candidate
    gains: list
    sigma_after: list  # sigma_measures after each pose (cumulative)
    sigma_now: dict
    pool: Pool
    design: Design  # after the batch
    start: Design  # before it (the data alone)
    criterion: str
    chosen: list
    n_candidates: int

    @property
    def skipped(self) -> list:
        return self.pool.skipped


def propose(solution, candidates, k: int = 1, *, chosen=None, target=None, criterion="A",
            cell: Cell | None = None, repeat: bool = False, N_data=None) -> Proposal:
    """The ``k`` candidates that most reduce the chosen unknowns' uncertainty, picked greedily
    (module docstring); ``target`` (terms or text) scales the criterion to it."""
    from .solve import one_blas_thread

    problem = solution.problem
    cell = cell or Cell(problem.ds)
    chosen = check_chosen(problem, chosen)
    values = solution.values
    pool = make_pool(cell, values, problem.var_cols, problem.n_params, candidates,
                     _noise_levels(problem))
    N0 = data_information(solution) if N_data is None else N_data
    sigma_now = solution_sigma(solution)
    if target is not None:
        reqs = requirements(parse_target(target), sigma_now, chosen)
        D, mask = target_scales(problem, values, reqs)
    else:
        D, mask = scales(problem, values), None
    design = Design(problem, values, N0, chosen, D, mask, criterion)
    start = design.copy()
    poses, gains, after = [], [], []
    with one_blas_thread():
        left = np.ones(len(pool), bool)
        for _ in range(min(k, len(pool) if not repeat else k)):
            if not len(pool):
                break
            g = design.gains(pool.F)
            g = np.where(left | repeat, g, -np.inf)
            best = int(np.argmax(g))
            if not np.isfinite(g[best]):
                break
            design.add(pool.F[best], best)
            left[best] = False
            poses.append(pool.candidates[best])
            gains.append(float(g[best]))
            after.append(design.sigma())
    return Proposal(poses, gains, after, sigma_now, pool, design, start, criterion, chosen,
                    len(candidates))


def check_chosen(problem, chosen) -> list:
    names = [n for n, v in problem.variables.items() if v.kind != "pose_sample"]
    if chosen is None:
        return names
    chosen = [c.strip() for c in (chosen.split(",") if isinstance(chosen, str) else chosen)
              if c.strip()]
    bad = [c for c in chosen if c not in names]
    if bad or not chosen:
        raise InputError("command line", "--for", f"unknowns of the dataset ({', '.join(names)})",
                         bad[0] if bad else "")
    return chosen


def predicted_covariance(solution, candidates, cell: Cell | None = None,
                         N_data=None) -> np.ndarray:
    """Joint covariance (solution's order) after adding all ``candidates`` that see their
    target, to first order: (N_data + sum_k F_k^T F_k)^-1."""
    problem = solution.problem
    cell = cell or Cell(problem.ds)
    N = data_information(solution) if N_data is None else N_data.copy()
    if candidates:
        pool = make_pool(cell, solution.values, problem.var_cols, problem.n_params, candidates,
                         _noise_levels(problem))
        N = N + np.einsum("kri,krj->ij", pool.F, pool.F)
    return np.linalg.inv(0.5 * (N + N.T))


# --------------------------------------------------------------------------------------------
# samples, the session, the simulated cell
# --------------------------------------------------------------------------------------------


@dataclass
class Sample:
    """What one pose recorded: its time (s), every stream's measured pose there (by stream
    file, SI ``(R, p)``) and the rows of each observation (by observation file: ``uv`` (n, 2) px,
    and ``corner`` / ``wire`` (n,), ``r`` (n,) px as the kind needs; ``{}`` for a touch)."""

    t: float
    poses: dict
    rows: dict = field(default_factory=dict)


def empty_like(dataset):
    """The dataset with no stream sample (priors kept) and no observation row: what a
    ``Session`` starts from before the first poses."""
    edges = [replace(e, stream=_empty_stream(e.stream))
             if e.kind == "stream" and e.stream.prior_of is None else e for e in dataset.edges]
    observations = [_observation_with(o, {}) for o in dataset.observations]
    return replace(dataset, edges=edges, observations=observations)


def add_samples(dataset, samples):
    """A copy of ``dataset`` with ``samples`` appended (stream samples sorted by time)."""
    samples = [samples] if isinstance(samples, Sample) else list(samples)
    files = {e.stream.file: e for e in dataset.edges if e.kind == "stream"}
    by_obs = {o.file: o for o in dataset.observations}
    new_t: dict = {f: [] for f in files}
    new_pose: dict = {f: [] for f in files}
    rows: dict = {o.file: {"t": [], "uv": [], "corner": [], "wire": [], "r": []}
                  for o in dataset.observations}
    for s in samples:
        for f, pose in s.poses.items():
            if f not in files:
                raise InputError("Session.add", "poses", f"pose streams of the dataset "
                                 f"({', '.join(files)})", f)
            new_t[f].append(float(s.t))
            new_pose[f].append(pose)
        for f, r in s.rows.items():
            if f not in by_obs:
                raise InputError("Session.add", "rows", f"observation files of the dataset "
                                 f"({', '.join(by_obs)})", f)
            obs = by_obs[f]
            n = len(r["uv"]) if "uv" in r else 1
            rows[f]["t"].append(np.full(n, float(s.t)))
            for key in ("uv", "corner", "wire", "r"):
                if key in r:
                    rows[f][key].append(np.asarray(r[key]).reshape((n, 2) if key == "uv"
                                                                    else (n,)))
            if obs.kind == "us_sphere" and "r" not in r:
                raise InputError("Session.add", f"rows[{f}]", "r (circle radius, px)", "none")
    edges = []
    for e in dataset.edges:
        f = e.stream.file if e.kind == "stream" else None
        if f is None or not new_t.get(f):
            edges.append(e)
            continue
        st = e.stream
        t = np.concatenate([st.t, new_t[f]])
        R = np.concatenate([st.R, np.stack([np.asarray(x[0], float) for x in new_pose[f]])])
        p = np.concatenate([st.p, np.stack([np.asarray(x[1], float) for x in new_pose[f]])])
        order = np.argsort(t, kind="stable")
        if np.any(np.diff(t[order]) == 0):
            raise InputError("Session.add", f"poses[{f}]", "a time not already used",
                             Shown(f"t = {t[order][np.flatnonzero(np.diff(t[order]) == 0)[0]]}"))
        cov = None
        if st.cov is not None:
            extra = [x[2] if len(x) > 2 else np.median(st.cov, axis=0) for x in new_pose[f]]
            cov = np.concatenate([st.cov, np.stack(extra)])[order]
        edges.append(replace(e, stream=replace(st, t=t[order], R=R[order], p=p[order], cov=cov)))
    observations = [_observation_with(o, rows[o.file], keep_old=True) if rows[o.file]["t"]
                    else o for o in dataset.observations]
    return replace(dataset, edges=edges, observations=observations)


class Session:
    """A calibration loop for a robot program (module docstring)::

        s = Session(dataset)          # a dataset (path or loaded), possibly empty_like(...)
        s.add(samples)                # what the first poses recorded
        s.solve()                     # warm-started from the last solution
        s.sigma()                     # per unknown: {"mm": ..., "deg": ...}
        poses = s.next_poses(k)       # Candidates: where to go next
        s.done("0.2mm,0.1deg")        # certain enough?

    ``next_poses`` draws candidates about the driven stream's last sample (``around``) unless
    given ``candidates``; ``chosen`` / ``target`` / ``criterion`` as for ``propose``."""

    def __init__(self, dataset, *, robust: str = "trim", driven=None, chosen=None,
                 criterion: str = "A", max_rotation_deg: float = 30.0,
                 max_translation_mm: float = 20.0, n_candidates: int = DEFAULT_CANDIDATES,
                 centre: dict | None = None):
        from .dataset import load_dataset

        self.dataset = load_dataset(dataset) if isinstance(dataset, (str, Path)) else dataset
        self.robust, self.driven, self.chosen, self.criterion = robust, driven, chosen, criterion
        self.max_rotation_deg, self.max_translation_mm = max_rotation_deg, max_translation_mm
        self.n_candidates = n_candidates
        #: driven stream edge index -> (R, p) the candidates are drawn about (else its last)
        self.centre = dict(centre or {})
        self.solution = None
        self.last_proposal: Proposal | None = None
        self.calls = 0
        self._cell = None

    def add(self, samples) -> None:
        self.dataset = add_samples(self.dataset, samples)
        self._cell = None

    @property
    def cell(self) -> Cell:
        if self._cell is None:
            self._cell = Cell(self.dataset, self.driven)
        return self._cell

    def solve(self):
        from .solve import calibrate

        initial = self.solution.values if self.solution is not None else None
        self.solution = calibrate(self.dataset, robust=self.robust, initial=initial,
                                  offset_evidence=False)
        self.calls += 1
        return self.solution

    def _solved(self):
        return self.solution if self.solution is not None else self.solve()

    def sigma(self) -> dict:
        return solution_sigma(self._solved())

    def candidates(self, seed: int = 0) -> list[Candidate]:
        sol = self._solved()
        cell = self.cell
        out = []
        for s in cell.driven:
            st = cell.graph.edge(s).stream
            if s in self.centre:
                R0, p0 = self.centre[s]
            elif len(st.t):
                R0, p0 = st.R[-1], st.p[-1]
            else:
                continue
            out += candidates_around(cell, sol.values, s, R0, p0, self.max_rotation_deg,
                                     self.max_translation_mm * MM, self.n_candidates, seed)
        return out

    def next_poses(self, k: int = 1, candidates=None, target=None, seed: int = 0) -> list:
        sol = self._solved()
        cands = self.candidates(seed) if candidates is None else candidates
        self.last_proposal = propose(sol, cands, k, chosen=self.chosen, target=target,
                                     criterion=self.criterion, cell=self.cell)
        return self.last_proposal.poses

    def verdict(self, target) -> dict:
        return verdict(self._solved(), target, chosen=self.chosen)

    def done(self, target) -> bool:
        return bool(self.verdict(target)["met"])


class SimulatedCell:
    """A robot in a simulated cell: the truth (values by variable name, SI) of a dataset's
    unknowns, and what any commanded pose records there with the dataset's stated noise
    (stream samples ``T_true Exp(delta)``, pixels + N(0, sigma_px)); a target is seen by the
    rules of ``Cell.predict`` at the truth. Static streams are held at ``static_truth`` (edge
    index -> (R, p); default their last sample).

    ``servo`` (default, a robot program that stops at each pose): a point fiducial inside the
    image is centred on the echo, as an operator or a search along the image normal does: the
    pose is moved along the normal until the fiducial sits at an elevation drawn from N(0,
    sigma_elevation), the model the solve assumes. This matters: a pose planned at an estimate
    puts the fiducial where that estimate says, so its true elevation is the estimate's error;
    recorded as commanded, the elevation rows then pull every later solve back towards the
    estimate the poses were planned at (a bias: NEES ~30 on the cross-wire cell). Without
    ``servo`` (a sweep, which cannot stop) a pose is recorded as commanded and a fiducial off
    the beam gives no row, as datasets.rigs and factorcal.plan record their sweeps.
    ``true_poses`` lists every pose as really held."""

    def __init__(self, dataset, truth: dict, seed: int = 0, static_truth: dict | None = None,
                 servo: bool = True):
        self.cell = Cell(dataset)
        self.servo = servo
        self.truth = truth
        if static_truth:
            self.cell.static.update(static_truth)
        self.rng = np.random.default_rng(seed)
        #: every pose recorded as the robot really held it (servoed ones moved), and how many
        #: were servoed
        self.true_poses: list[Candidate] = []
        self.servoed = 0
        self.t = 1.0 + max([float(e.stream.t.max()) for e in dataset.edges
                            if e.kind == "stream" and e.stream.prior_of is None
                            and len(e.stream.t)] + [0.0])

    def sees(self, candidates) -> np.ndarray:
        """Whether each candidate sees some target at the truth."""
        out = np.zeros(len(candidates), bool)
        for s in {c.stream for c in candidates}:
            idx = [k for k, c in enumerate(candidates) if c.stream == s]
            pred = self.cell.predict(s, np.stack([candidates[k].R for k in idx]),
                                     np.stack([candidates[k].p for k in idx]), self.truth)
            out[idx] = pred.seen
        return out

    def _servo(self, stream, R, p, pred):
        """Poses whose point fiducial is inside the image, moved along the image normal until
        it sits at a drawn elevation (class docstring). Returns the poses and which moved."""
        obs, out = self.cell.point_rows(pred)
        if obs is None:
            return R, p, np.zeros(len(R), bool)
        moved = out["seen"]  # here: inside the image
        e = self.rng.normal(size=len(R)) * obs.sigma_elevation
        d = np.where(moved, out["elevation"] - e, 0.0)
        R, p = self.cell.shift_along_normal(stream, obs, R, p, d, self.truth)
        return R, p, moved

    def record(self, candidates) -> list[Sample]:
        """One Sample per commanded pose (in order), each at a new time."""
        out = []
        ds = self.cell.ds
        for c in candidates:
            R, p = np.asarray(c.R)[None], np.asarray(c.p)[None]
            if self.servo and any(o.kind == "us_point" for o in ds.observations):
                pred = self.cell.predict(c.stream, R, p, self.truth, elevation_test=False)
                R, p, moved = self._servo(c.stream, R, p, pred)
                self.servoed += int(moved.sum())
                pred = self.cell.predict(c.stream, R, p, self.truth, elevation_test=False)
            else:
                pred = self.cell.predict(c.stream, R, p, self.truth)
            self.true_poses.append(Candidate(c.stream, R[0], p[0], c.label))
            poses = {}
            for i, (Ri, pi) in pred.samples.items():
                st = self.cell.graph.edge(i).stream
                delta = np.concatenate([self.rng.normal(size=3) * st.sigma_rotation,
                                        self.rng.normal(size=3) * st.sigma_translation])
                dR, dp = se3_exp(delta[None])
                Rm, pm = compose(Ri[0], pi[0], dR[0], dp[0])
                poses[st.file] = (Rm, pm)
            rows = {}
            for obs in ds.observations:
                o = pred.rows.get(obs.index)
                if o is None or not o["seen"][0]:
                    continue
                sig = obs.sigma_px
                if obs.kind == "us_point":
                    rows[obs.file] = {"uv": o["uv"][:1] + self.rng.normal(size=(1, 2)) * sig}
                elif obs.kind == "us_sphere":
                    rows[obs.file] = {"uv": o["uv"][:1] + self.rng.normal(size=(1, 2)) * sig,
                                      "r": o["r"][:1] + self.rng.normal(size=1) *
                                      (obs.sigma_radius_px or sig)}
                else:
                    m = o["uv"].shape[1]
                    key = "corner" if obs.kind == "corner" else "wire"
                    rows[obs.file] = {"uv": o["uv"][0] + self.rng.normal(size=(m, 2)) * sig,
                                      key: np.arange(m)}
            out.append(Sample(self.t, poses, rows))
            self.t += 1.0
        return out


# --------------------------------------------------------------------------------------------
# simulated cells of the seeds, and the comparison the bench and the notebook run
# --------------------------------------------------------------------------------------------


def truth_values(problem, truth: dict) -> dict:
    """Values by variable name (SI) from a truth.yaml mapping (mm)."""
    out = {}
    for name, v in problem.variables.items():
        if v.kind == "pose":
            M = np.asarray(truth["transforms"][name]["matrix"], float)
            out[name] = (M[:3, :3], M[:3, 3] * MM)
        elif v.kind == "spacing":
            out[name] = np.asarray(truth["pixel_spacing"][v.ref], float) * MM
        elif v.kind == "point":
            out[name] = np.asarray(truth["points"][v.ref], float) * MM
        elif v.kind == "intrinsics":
            k = truth["intrinsics"][v.ref]
            out[name] = np.array([k["fx"], k["fy"], k["cx"], k["cy"], *k["dist"]], float)
        elif v.kind == "time_offset":
            out[name] = np.array([truth["time_offsets"][v.ref]], float)
    return out


@dataclass
class BenchCell:
    """A seed's cell in simulation: its dataset (the seed's own protocol), the truth, the
    protocol's poses in order, the unknown the comparison is about and the envelope the active
    loop and the random set draw from (about ``centre``)."""

    name: str
    template: object  # Dataset
    truth: dict
    fixed: list  # Candidate
    interest: str
    max_rotation_deg: float
    max_translation_mm: float
    centre: dict  # driven stream -> (R, p)
    starter: int  # poses of the protocol (evenly spread) every method starts from
    protocol: str  # what the fixed protocol is

    def simulator(self, seed: int, servo: bool = True) -> SimulatedCell:
        return SimulatedCell(self.template, self.truth, seed, servo=servo)


def _stream_poses(ds, file) -> list[Candidate]:
    e = next(e for e in ds.edges if e.kind == "stream" and e.stream.file == file)
    return [Candidate(e.index, e.stream.R[k], e.stream.p[k], f"{file} #{k}")
            for k in range(len(e.stream.t))]


def _robot_point_cell(pattern: str, target_kind: str, workdir: Path):
    from . import plan as planning
    from .dataset import load_dataset

    d = Path(workdir) / f"plan_{pattern}_{target_kind}"
    truth, _ = planning.plan_dataset(planning.make_plan(pattern), "robot", 0.5, d)
    ds = load_dataset(d)
    if target_kind == "sphere":  # seed 002's 30 mm sphere where the plan has its fiducial
        from factorcal.datasets.rigs import SPHERE_RADIUS_MM, US_SIGMA_PX

        tg = replace(ds.targets["cross"], name="sphere", kind="sphere",
                     radius=SPHERE_RADIUS_MM * MM)
        obs = ds.observations[0]
        obs = replace(obs, target="sphere", kind="us_sphere", file="us_spheres.csv",
                      radius_px=np.zeros(len(obs.t)), sigma_px=US_SIGMA_PX,
                      sigma_radius_px=US_SIGMA_PX)
        ds = replace(ds, targets={"sphere": tg}, observations=[obs])
        truth = dict(truth)
        truth["points/sphere"] = truth.pop("points/cross")
    return ds, truth


def bench_cell(name: str, seed: int, workdir) -> BenchCell:
    """The cells of issue 14's comparison: ``crosswire_robot`` and ``sphere_robot`` (seed 002's
    +-20 deg / +-2 mm and +-30 deg / +-5 mm sweeps on a robot-held probe, ``factorcal plan``'s
    robot cell, a cross-wire or the 30 mm sphere), ``bxp`` (seed 004, 50 poses), ``handeye``
    (seed 004, 20 views), ``dual_robot`` (seed 003, 15 views per robot)."""
    from factorcal.datasets.rigs import simulate

    from .dataset import load_dataset
    from .engine import Problem

    workdir = Path(workdir)
    if name in ("crosswire_robot", "sphere_robot"):
        kind = "cross" if name == "crosswire_robot" else "sphere"
        pattern = "crosswire" if kind == "cross" else "sphere"
        ds, truth = _robot_point_cell(pattern, kind, workdir)
        fixed = _stream_poses(ds, "robot.csv")
        proto = ("seed 002's sweep, +-20 deg / +-2 mm at 30 Hz" if kind == "cross" else
                 "seed 002's sphere sweep, +-30 deg / +-5 mm at 30 Hz")
        return BenchCell(name, ds, truth, fixed, "T_flange_image", 30.0, 15.0,
                         {fixed[0].stream: (fixed[0].R, fixed[0].p)}, 8, proto)
    rig = {"bxp": "bxp", "handeye": "handeye", "dual_robot": "dual_robot"}[name]
    d = simulate(rig, workdir / f"{name}_{seed}", seed=seed)
    ds = load_dataset(d)
    truth = truth_values(Problem(ds), yaml.safe_load((d / "truth.yaml").read_text()))
    if name == "dual_robot":
        a, b = _stream_poses(ds, "robot1.csv"), _stream_poses(ds, "robot2.csv")
        fixed = [x for pair in zip(a, b) for x in pair]
        centre = {a[0].stream: (a[0].R, a[0].p), b[0].stream: (b[0].R, b[0].p)}
        return BenchCell(name, ds, truth, fixed, "T_base1_base2", 50.0, 150.0, centre, 6,
                         "seed 003: 15 random views per robot")
    fixed = _stream_poses(ds, "robot.csv")
    centre = {fixed[0].stream: (fixed[0].R, fixed[0].p)}
    if name == "bxp":
        return BenchCell(name, ds, truth, fixed, "T_flange_image", 30.0, 30.0, centre, 6,
                         "seed 004: 50 random views, tilts up to 25 deg")
    return BenchCell(name, ds, truth, fixed, "T_flange_camera", 50.0, 150.0, centre, 3,
                     "seed 004: 20 random views of the board")


def _evenly(items, n):
    idx = np.unique(np.round(np.linspace(0, len(items) - 1, n)).astype(int))
    return [items[k] for k in idx]


class FisherAtTruth:
    """The information of pose sets at the truth (the Cramér-Rao bound of the stated noise):
    what the fixed and random sets are judged by without solving."""

    def __init__(self, bc: BenchCell):
        from .engine import Problem

        self.bc = bc
        self.layout = Problem(bc.template)
        self.cell = Cell(bc.template)
        self.base = scales(self.layout, bc.truth)

    def factors(self, poses) -> np.ndarray:
        pool = make_pool(self.cell, self.bc.truth, self.layout.var_cols, self.layout.n_params,
                         poses)
        return pool

    def sigma(self, N) -> dict:
        N = N + np.diag((1.0 / (PRIOR_UNITS * self.base)) ** 2)
        C = np.linalg.inv(0.5 * (N + N.T))
        return sigma_measures(self.layout.variables.values(), self.layout.var_cols, C,
                              self.bc.truth)

    def curve(self, poses) -> list[dict]:
        """sigma after each of ``poses`` (those that do not see the target add nothing)."""
        pool = self.factors(poses)
        ok = {id(c): k for k, c in enumerate(pool.candidates)}
        N = np.zeros((self.layout.n_params,) * 2)
        out = []
        for c in poses:
            k = ok.get(id(c))
            if k is not None:
                N = N + pool.F[k].T @ pool.F[k]
            out.append(self.sigma(N))
        return out


def _meets(sig: dict, name: str, target: dict) -> bool:
    return all(sig[name][u] <= target[u] * (1 + 1e-9) for u in target)


def compare(bc: BenchCell, seed: int = 0, *, max_poses: int | None = None, batch: int = 1,
            n_candidates: int = 512, random_draws: int = 1, mc_seeds: int = 0) -> dict:
    """Poses needed to reach the fixed protocol's sigma of ``bc.interest`` (its Cramér-Rao
    bound at the truth: worst-direction translation and rotation) by the active loop (a
    Session driven by the simulated robot, stopping when calibrate's reported sigma meets the
    target), by the fixed protocol, and by random poses of the active loop's envelope (judged
    at the truth). Every method starts from the same ``bc.starter`` protocol poses.

    ``mc_seeds``: the honesty check: the active set and the fixed protocol recorded again with
    that many other noise draws and calibrated cold; the NEES of ``bc.interest`` under the
    covariance each calibration reports, under the loop's last prediction for the active set
    (``next``'s, at the estimate it was made at) and under the fixed protocol's prediction at
    the truth, and the reported sigma over the predicted."""
    fisher = FisherAtTruth(bc)
    sim = bc.simulator(seed)
    fixed_seen = [c for c, s in zip(bc.fixed, sim.sees(bc.fixed)) if s]  # as the seed records
    full = fisher.curve(fixed_seen)[-1][bc.interest]
    target = {"mm": full["mm"], "deg": full["deg"]}
    target_text = f"{bc.interest}={target['mm']:.6g}mm,{bc.interest}={target['deg']:.6g}deg"
    starter = _evenly(fixed_seen, bc.starter)
    cap = max_poses or min(2 * len(fixed_seen), MAX_LOOP_POSES)
    # random: valid poses of the envelope, in the order drawn
    random_counts = []
    for draw in range(random_draws):
        rng_seed = 1000 * (seed + 1) + draw
        pool = []
        for s, (R0, p0) in bc.centre.items():
            c = candidates_around(fisher.cell, bc.truth, s, R0, p0, bc.max_rotation_deg,
                                  bc.max_translation_mm * MM, 4 * cap // len(bc.centre),
                                  seed=rng_seed)
            pool.append(c)
        rng = np.random.default_rng(rng_seed)
        mixed = [c for group in zip(*pool) for c in group]
        mixed = [mixed[k] for k in rng.permutation(len(mixed))]
        mixed = [c for c, s in zip(mixed, sim.sees(mixed)) if s][:cap]
        robot = bc.simulator(rng_seed)  # held as a robot program holds them (servo)
        robot.record(starter + mixed)
        curve = fisher.curve(robot.true_poses)
        n = next((k + 1 for k, sg in enumerate(curve) if _meets(sg, bc.interest, target)), None)
        random_counts.append(n)
    # active: the loop
    session = Session(empty_like(bc.template), chosen=[bc.interest],
                      max_rotation_deg=bc.max_rotation_deg,
                      max_translation_mm=bc.max_translation_mm, n_candidates=n_candidates,
                      centre=bc.centre)
    commanded = list(starter)
    session.add(sim.record(starter))
    session.solve()
    steps = []
    cpu = time.process_time()
    while True:
        reported = session.sigma()[bc.interest]
        steps.append({"poses": len(commanded), "reported": reported})
        if _meets(session.sigma(), bc.interest, target) or len(commanded) >= cap:
            break
        poses = session.next_poses(batch, target=target_text, seed=len(commanded))
        if not poses:
            break
        steps[-1]["predicted_next"] = session.last_proposal.sigma_after[-1][bc.interest]
        commanded += poses
        session.add(sim.record(poses))
        session.solve()
    cpu = time.process_time() - cpu
    active_n = len(commanded) if _meets(session.sigma(), bc.interest, target) else None
    truth_curve = fisher.curve(sim.true_poses)  # as really held (servoed ones moved)
    for st in steps:
        st["at_truth"] = truth_curve[st["poses"] - 1][bc.interest]
    ratios = [s2["reported"][u] / s1["predicted_next"][u] for s1, s2 in zip(steps, steps[1:])
              if "predicted_next" in s1 for u in ("mm", "deg")]
    mc = {}
    if mc_seeds and session.last_proposal is not None:
        d = session.last_proposal.design
        sl = d.problem.var_cols[bc.interest]
        mc["active"] = monte_carlo(bc, commanded, d.C[sl, sl], mc_seeds, 7000 + 100 * seed)
        N = sum(F.T @ F for F in fisher.factors(fixed_seen).F)
        C_fixed = np.linalg.inv(N + np.diag((1.0 / (PRIOR_UNITS * fisher.base)) ** 2))
        sl = fisher.layout.var_cols[bc.interest]
        mc["fixed"] = monte_carlo(bc, fixed_seen, C_fixed[sl, sl], mc_seeds, 9000 + 100 * seed,
                                  servo=False)
    return {"cell": bc.name, "seed": seed, "interest": bc.interest, "protocol": bc.protocol,
            "target": target, "starter": len(starter), "fixed": len(fixed_seen),
            "random": random_counts,
            "active": active_n, "active_commanded": commanded, "steps": steps,
            "fixed_curve": [sg[bc.interest] for sg in fisher.curve(fixed_seen)],
            "reported_over_predicted": ratios, "loop_cpu_s": cpu, "solves": session.calls,
            "final_nees": _nees(session.solution, bc), "monte_carlo": mc}


def _interest_error(solution, bc) -> np.ndarray:
    from .montecarlo import pose_error

    R, t = solution.values[bc.interest]
    Rt, tt = bc.truth[bc.interest]
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = Rt, tt
    return pose_error(R, t, M)


def _nees(solution, bc) -> float:
    """NEES of the unknown of interest under the solution's own covariance."""
    e = _interest_error(solution, bc)
    return float(e @ np.linalg.solve(solution.covariance[bc.interest], e))


def monte_carlo(bc: BenchCell, poses, C_pred, seeds: int, first_seed: int,
                servo: bool = True) -> dict:
    """``poses`` recorded with ``seeds`` noise draws and calibrated cold: mean NEES of
    ``bc.interest`` under each reported covariance and under ``C_pred`` (GTSAM order, SI),
    their 99 % band, and the reported sigma over the predicted (median). A cold start that is
    refused or ends in a minimum of higher cost than the same data solved from the truth is
    counted (``cold_start_refused`` / ``cold_start_elsewhere``) and the solution from the truth
    used instead: the prediction is about the scatter of the estimate, not the initialiser."""
    from .montecarlo import nees_band
    from .solve import calibrate

    pred = sigma_measures([_PoseVar(bc.interest)], {bc.interest: slice(0, 6)}, C_pred, {})
    own, under_pred, ratio, failed, elsewhere = [], [], [], 0, 0
    for k in range(seeds):
        sim = bc.simulator(first_seed + k, servo)
        ds = add_samples(empty_like(bc.template), sim.record(poses))
        try:
            sol = calibrate(ds, offset_evidence=False)
        except InputError:
            sol = None
        # the same data solved from the truth: a cold start that ends at a higher cost found
        # another minimum (an initialiser's failure, not the prediction's)
        at_truth = calibrate(ds, offset_evidence=False, initial=bc.truth)
        if sol is None:
            failed += 1
            sol = at_truth
        elif sol.final_error > at_truth.final_error * (1 + 1e-6) + 1e-6:
            elsewhere += 1
            sol = at_truth
        e = _interest_error(sol, bc)
        own.append(float(e @ np.linalg.solve(sol.covariance[bc.interest], e)))
        under_pred.append(float(e @ np.linalg.solve(C_pred, e)))
        rep = solution_sigma(sol)[bc.interest]
        ratio += [rep[u] / pred[bc.interest][u] for u in ("mm", "deg")]
    lo, hi = nees_band(6, max(len(own), 1))
    return {"runs": int(len(own)), "cold_start_refused": int(failed),
            "cold_start_elsewhere": int(elsewhere), "nees_reported": float(np.mean(own)),
            "nees_predicted": float(np.mean(under_pred)), "band": [float(lo), float(hi)],
            "reported_over_predicted": float(np.median(ratio)), "predicted": pred[bc.interest]}


@dataclass
class _PoseVar:
    name: str
    kind: str = "pose"


def loop_cost(bc: BenchCell, sizes=(10, 100), repeats: int = 3, seed: int = 0) -> list[dict]:
    """CPU seconds (time.process_time, best of ``repeats``) of one more pose in a Session
    holding ``n`` poses (random valid poses of the envelope): ``add`` + warm ``solve``, and
    ``next_poses(1)`` over the Session's candidates."""
    sim = bc.simulator(seed)
    fisher_cell = Cell(bc.template)
    s0, (R0, p0) = next(iter(bc.centre.items()))
    pool = candidates_around(fisher_cell, bc.truth, s0, R0, p0, bc.max_rotation_deg,
                             bc.max_translation_mm * MM, 4 * max(sizes) + 64, seed=77)
    pool = [c for c, ok in zip(pool, sim.sees(pool)) if ok]
    out = []
    for n in sizes:
        base = empty_like(bc.template)
        base = add_samples(base, sim.record(pool[:n]))
        add_solve, nxt = [], []
        for r in range(repeats):
            s = Session(base, chosen=[bc.interest], max_rotation_deg=bc.max_rotation_deg,
                        max_translation_mm=bc.max_translation_mm, centre=bc.centre)
            s.solve()
            extra = sim.record([pool[n + r]])
            t0 = time.process_time()
            s.add(extra)
            s.solve()
            t1 = time.process_time()
            s.next_poses(1)
            t2 = time.process_time()
            add_solve.append(t1 - t0)
            nxt.append(t2 - t1)
        out.append({"poses": n, "add_solve_s": min(add_solve), "next_s": min(nxt),
                    "candidates": s.n_candidates})
    return out


# --------------------------------------------------------------------------------------------
# factorcal next
# --------------------------------------------------------------------------------------------

_DEFAULT_HEADER = ["t", "x", "y", "z", "qw", "qx", "qy", "qz"]


def _stream_header(ds, stream_file: str) -> list[str]:
    """The stream CSV's own header, its pose columns only (in its order), or the default."""
    from .dataset import STREAM_COLUMNS

    path = Path(ds.path) / stream_file if ds.path is not None else None
    try:
        with open(path, newline="", encoding="utf-8-sig") as fh:
            header = [h.strip() for h in next(csv.reader(fh))]
    except (OSError, StopIteration, TypeError):
        return list(_DEFAULT_HEADER)
    keep = [h for h in header if any(h.lower() in names for names in STREAM_COLUMNS.values())]
    canon = {c for h in keep for c, names in STREAM_COLUMNS.items() if h.lower() in names}
    return keep if canon == set(STREAM_COLUMNS) else list(_DEFAULT_HEADER)


def poses_csv(ds, stream_file: str, poses, t0: float) -> str:
    """Poses as a pose list in the stream's own format (its header, the dataset's length unit,
    times t0 + 1 s, 2 s, ...)."""
    from .dataset import STREAM_COLUMNS

    header = _stream_header(ds, stream_file)
    canon = [next(c for c, names in STREAM_COLUMNS.items() if h.lower() in names)
             for h in header]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    for k, c in enumerate(poses):
        q = _quat_xyzw(c.R)
        x = np.asarray(c.p) / ds.scale
        vals = {"t": t0 + k + 1.0, "x": x[0], "y": x[1], "z": x[2], "qw": q[3], "qx": q[0],
                "qy": q[1], "qz": q[2]}
        w.writerow([f"{vals[c_]:.6f}" if c_ == "t" else f"{vals[c_]:.9f}" for c_ in canon])
    return buf.getvalue()


def _rounded(measures: dict) -> dict:
    return {n: {u: float(f"{v:.6g}") for u, v in d.items()} for n, d in measures.items()}


def _quat_xyzw(R) -> np.ndarray:
    """Quaternion (x, y, z, w) of R with w >= 0 (one of the two signs, for reading)."""
    q = Rotation.from_matrix(R).as_quat()
    return -q if q[3] < 0 else q


def _pose_doc(ds, c: Candidate) -> dict:
    q = _quat_xyzw(c.R)
    return {"translation": [float(f"{x:.6f}") for x in np.asarray(c.p) / ds.scale],
            "quaternion_wxyz": [float(f"{x:.9f}") for x in (q[3], q[0], q[1], q[2])]}


def next_document(ds, cell: Cell, proposal: Proposal, verdict_doc: dict | None,
                  files: dict) -> dict:
    """next.yaml: the criterion, the poses in rank order with the sigma each brings, the
    verdict, every skipped candidate with its reason."""
    worst = max((d.get("deg", 0.0) for d in proposal.sigma_now.values()), default=0.0)
    warnings = []
    if worst > WEAK_DEG:
        warnings.append(f"a weak start (rotation sigma up to {worst:.1f} deg): the first-order "
                        "prediction is optimistic here (seed 002's weak cross-wire sweep: "
                        "NEES about 25 against 6); solve again after these poses")
    doc = {
        "format": "factorcal-next/1",
        "length_unit": ds.length_unit,
        "criterion": ("A-optimal: trace of the chosen unknowns' marginal covariance scaled to "
                      "the target" if proposal.criterion == "A" else
                      "D-optimal: log det of the chosen unknowns' marginal covariance"),
        "chosen": list(proposal.chosen),
        "candidates": proposal.n_candidates,
        "valid": len(proposal.pool),
        "skipped_count": len(proposal.skipped),
        "sigma_now": _rounded(proposal.sigma_now),
        "poses": [{"rank": k + 1, "stream": cell.stream_file(c.stream), "file": files[c.stream],
                   "from": c.label, **_pose_doc(ds, c), "gain": float(f"{g:.6g}"),
                   "sigma_after": _rounded(s)}
                  for k, (c, g, s) in enumerate(zip(proposal.poses, proposal.gains,
                                                    proposal.sigma_after))],
    }
    if verdict_doc is not None:
        doc["verdict"] = verdict_doc
    doc["warnings"] = warnings
    doc["skipped"] = [{"stream": cell.stream_file(c.stream), "from": c.label,
                       **_pose_doc(ds, c), "reason": why} for c, why in proposal.skipped]
    return doc


def add_parser(subparsers, help_text: str) -> None:
    s = subparsers.add_parser(
        "next", help=help_text,
        description="Solve the dataset, rank candidate poses by how much they would reduce the "
        "chosen unknowns' uncertainty (A-optimal, greedy batch), write the K best in the "
        "stream's own format and the sigma each would bring (next.yaml).")
    s.add_argument("dataset", type=Path, help="dataset directory (with dataset.yaml)")
    s.add_argument("--out", type=Path, required=True, help="folder for the pose list(s) and "
                   "next.yaml")
    s.add_argument("--k", type=int, default=5, help="poses to propose (default 5)")
    where = s.add_mutually_exclusive_group()
    where.add_argument("--candidates", type=Path, metavar="POSES.csv", help="candidate poses "
                       "in the stream format (x, y, z in the dataset's unit, a quaternion)")
    where.add_argument("--around", metavar="CURRENT", default="last", help="draw candidates "
                       "about this pose: 'last' (each driven stream's last sample, the "
                       "default) or a CSV of poses in the stream format (its first row)")
    s.add_argument("--max-rotation", type=float, default=30.0, metavar="DEG",
                   help="with --around: rotations up to this (default 30 deg)")
    s.add_argument("--max-translation", type=float, default=20.0, metavar="MM",
                   help="with --around: shifts up to this, in mm (default 20)")
    s.add_argument("--n-candidates", type=int, default=DEFAULT_CANDIDATES,
                   help=f"with --around: candidates per driven stream (default "
                   f"{DEFAULT_CANDIDATES})")
    s.add_argument("--stream", help="the pose stream(s) to propose poses of, by file, comma-"
                   "separated (default: every driven stream, robots first)")
    s.add_argument("--for", dest="chosen", metavar="T_a_b,...", help="unknowns to reduce the "
                   "uncertainty of (default: every unknown)")
    s.add_argument("--target", help="e.g. 0.2mm,0.1deg (all chosen unknowns) or "
                   "T_flange_image=0.2mm,pixel_spacing/us=0.5%%: met, or how many more poses")
    s.add_argument("--criterion", default="A", choices=("A", "D"), help="A-optimal (default) "
                   "or D-optimal")
    s.add_argument("--seed", type=int, default=0, help="seed of the candidate draw")
    s.add_argument("--robust", default="trim", choices=("trim", "huber", "cauchy", "none"),
                   help="robust kernel of the solve (as calibrate)")
    s.add_argument("--quiet", action="store_true", help="nothing on stdout")


def run(args) -> int:
    from .dataset import load_dataset
    from .files import OutputFolder
    from .solve import calibrate

    if args.k < 1 or args.n_candidates < 1:
        raise InputError("command line", "--k / --n-candidates", "positive integers",
                         f"{args.k}, {args.n_candidates}")
    if not (args.max_rotation >= 0 and args.max_translation >= 0):
        raise InputError("command line", "--max-rotation / --max-translation",
                         "numbers >= 0", f"{args.max_rotation}, {args.max_translation}")
    terms = parse_target(args.target) if args.target else None
    folder = OutputFolder(args.out, patterns=("next.yaml", "*.csv"), marker="next.yaml")
    folder.check()
    ds = load_dataset(args.dataset)
    cell = Cell(ds, [f.strip() for f in args.stream.split(",")] if args.stream else None)
    sol = calibrate(ds, robust=args.robust, offset_evidence=False)
    chosen = check_chosen(sol.problem, args.chosen)
    if terms is not None:
        requirements(terms, solution_sigma(sol), chosen)  # refused before any work
    if args.candidates is not None or args.around != "last":
        if len(cell.driven) > 1:
            raise InputError("command line", "--stream", "one stream the poses of "
                             f"{args.candidates or args.around} belong to (the dataset drives "
                             f"{', '.join(cell.stream_file(i) for i in cell.driven)})")
    if args.candidates is not None:
        cands = read_poses(args.candidates, cell, cell.driven[0])
    else:
        cands = []
        for s in cell.driven:
            st = cell.graph.edge(s).stream
            if args.around != "last":
                first = read_poses(args.around, cell, s)[0]
                R0, p0 = first.R, first.p
            else:
                R0, p0 = st.R[-1], st.p[-1]
            cands += candidates_around(cell, sol.values, s, R0, p0, args.max_rotation,
                                       args.max_translation * MM, args.n_candidates, args.seed)
    proposal = propose(sol, cands, args.k, chosen=chosen, target=terms,
                       criterion=args.criterion, cell=cell)
    verdict_doc = verdict(sol, terms, chosen=chosen, proposal=proposal) if terms else None
    files = {}
    for s in cell.driven:
        name = Path(cell.stream_file(s)).name
        files[s] = name if name != "next.yaml" else f"poses_{name}"
    with folder:
        for s in cell.driven:
            poses = [c for c in proposal.poses if c.stream == s]
            if poses:
                t_last = float(cell.graph.edge(s).stream.t[-1])
                (folder.path / files[s]).write_text(poses_csv(ds, cell.stream_file(s), poses,
                                                              t_last))
        doc = next_document(ds, cell, proposal, verdict_doc, files)
        (folder.path / "next.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    for line in next_lines(doc, args.out):
        print(line)
    return 0


def next_lines(doc: dict, out) -> list[str]:
    lines = [f"{doc['valid']} of {doc['candidates']} candidates see the target "
             f"({doc['skipped_count']} skipped, reasons in next.yaml)"]
    for p in doc["poses"]:
        sig = "; ".join(f"{n} " + ", ".join(f"{v:.3g} {u}" for u, v in d.items())
                        for n, d in p["sigma_after"].items() if n in doc["chosen"])
        lines.append(f"  {p['rank']}. {p['file']}: t = {p['translation']} {doc['length_unit']}"
                     f" -> {sig}")
    v = doc.get("verdict")
    if v is not None:
        if v["met"]:
            lines.append(f"target {v['target']}: met by the data")
        else:
            w = v["worst"]
            more = ("not reachable from these candidates" if v["more_poses"] is None
                    else f"about {v['more_poses']} more poses of the proposed kind")
            lines.append(f"target {v['target']}: not met ({w['unknown']} at {w['ratio']:.2f}x "
                         f"its {w['unit']} target); {more}")
    lines += [f"warning: {w}" for w in doc["warnings"]]
    lines.append(f"next: {Path(out) / 'next.yaml'}")
    return lines
