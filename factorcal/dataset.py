"""Loader for the ``factorcal-dataset/1`` format (DESIGN.md section 6).

A dataset is a directory holding ``dataset.yaml`` and CSV files. :func:`load_dataset` reads it,
validates every field and converts every length to SI (metres; angles to radians) at this
boundary, so that nothing downstream ever sees the dataset's ``length_unit``. Any bad input
raises :class:`factorcal.errors.InputError` naming the file (relative to the dataset directory),
the field (a YAML path such as ``transforms[2].sigma.translation``, or ``line 7, column qw`` for
a CSV, with 1-based file lines and the header on line 1) and what was expected.

Pose-stream noise is either one ``sigma`` per stream in dataset.yaml (diagonal, the same for
every sample) or a full 6x6 covariance per sample in the stream's CSV: the 21 columns
``c00, c01, ..., c05, c11, ..., c55`` (upper triangle, row-major; see ``COV_COLUMNS``) of the
covariance of ``delta`` in ``T_measured = T_true * Exp(delta)``, GTSAM order (rotation rad,
translation length_unit), e.g. a point-cloud registration with the information matrix it gives::

    t,x,y,z,qw,qx,qy,qz,c00,c01,c02,c03,c04,c05,c11,c12,...,c55

Noise that nobody knows is written ``estimate`` (DESIGN.md section 6) and comes back as an
:class:`Estimate` (SI) beside the noise field, whose number is then the estimate's start, so that
code which ignores estimation still works: ``sigma: estimate`` (both parts of a stream),
``sigma: {translation: estimate, rotation_deg: 0.05}`` (one part), ``sigma_px: estimate``,
a point pair's ``sigma: estimate``, a sphere's ``sigma_radius_px: estimate``. Each ``estimate``
may instead be ``{estimate: START}`` or ``{estimate: START, range: [LOW, HIGH]}`` in the field's
file unit (length_unit, degrees, pixels); see ``ESTIMATE_START`` and ``ESTIMATE_RANGE_FACTOR``
for the defaults. A known edge (``value:``) may carry its stated error as ``sigma:
{translation, rotation_deg}`` (numbers only): it stays fixed in the fit, its uncertainty enters
the reported covariances.

Plausibility of the input (each refused naming the file whose numbers are wrong): every pose
stream's translations against ``length_unit`` (:func:`_check_length_unit`), the quaternion
columns of two streams that close a loop through fixed edges (:func:`_check_quaternion_order`),
and every stated noise against what a real sensor can have (``SIGMA_TRANSLATION_MAX_M``,
``SIGMA_ROTATION_MAX_DEG``).
"""

from __future__ import annotations

import csv
import io
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from factorcal.errors import Finding, InputError
from factorcal.errors import Shown as _Shown
from factorcal.pipeline import without_detect_settings

__all__ = [
    "FORMAT",
    "QUAT_NORM_TOL",
    "MM_DATASET_MIN_EXTENT",
    "M_DATASET_MAX_EXTENT",
    "ROT_ORTHO_TOL",
    "UNIT_SCALE",
    "COV_COLUMNS",
    "ESTIMATE_START",
    "ESTIMATE_RANGE_FACTOR",
    "SIGMA_TRANSLATION_MAX_M",
    "SIGMA_ROTATION_MAX_DEG",
    "dataset_dir",
    "Estimate",
    "Stream",
    "Edge",
    "Sensor",
    "Target",
    "Observation",
    "Dataset",
    "load_dataset",
    "quat_wxyz_to_matrix",
]

FORMAT = "factorcal-dataset/1"
DATASET_FILE = "dataset.yaml"
UNIT_SCALE = {"mm": 1e-3, "m": 1.0}
#: files print about 6 digits, so a stored unit quaternion is only unit to ~1e-6; allow 1e-3
QUAT_NORM_TOL = 1e-3
#: max |R^T R - I| allowed for a rotation matrix given in a file (DESIGN.md section 2)
ROT_ORTHO_TOL = 1e-6
#: Length-unit plausibility, judged per pose stream (and over everything for the rest). A real
#: stream measures a frame that sits far from the one measuring it: a robot's flange 0.2-1.5 m
#: from its base, a marker 0.05 m (electromagnetic) to 3 m (optical) from its tracker; every
#: stream of factorcal's rigs, the bundled dataset and the PLUS recordings has a median distance
#: of 200-1800 mm. A ``mm`` stream whose median distance is below this would keep its frame within
#: 5 mm of the measuring one: its numbers are almost surely metres (any cell under 5 m across).
#: Also the floor for the largest translation of the whole dataset (known values and points,
#: which may legitimately be small one by one: a hand-eye offset of a few mm, an identity).
MM_DATASET_MIN_EXTENT = 5.0
#: An ``m`` stream with a median distance above this, or a known translation or point above it,
#: would span a cell over 50 m across: its numbers are almost surely millimetres.
M_DATASET_MAX_EXTENT = 50.0
#: Largest stated (or starting) translation noise of a pose stream or known edge, metres. The
#: noisiest pose sensors a calibration uses are electromagnetic trackers in a distorted field
#: (about 1-3 mm) and uncalibrated robots (1-2 mm); optical trackers give 0.1-0.3 mm. 20 mm is
#: ten times the worst of them; above it the stream holds no usable translation (the solver's
#: degeneracy check then blames the observations: robotic_us with 100 mm on its tracker).
SIGMA_TRANSLATION_MAX_M = 0.020
#: Largest stated (or starting) rotation noise, degrees. Real pose sensors: optical 0.05-0.3,
#: electromagnetic 0.1-1, robots 0.01-0.1, board poses by PnP 0.1-2 deg. The noise model is a
#: Gaussian in the tangent space, T_true * Exp(delta); at 20 deg its 3-sigma tail already
#: reaches half way to where rotations wrap (180 deg), so beyond it the model is no model.
SIGMA_ROTATION_MAX_DEG = 20.0
#: Defaults of a bare ``estimate``, SI: start of a stream's translation noise (0.1 mm whatever
#: length_unit), of its rotation noise (0.1 deg), of pixel noise (0.5 px) and of a point pair's
#: sigma (0.5 mm). The range defaults to [start / ESTIMATE_RANGE_FACTOR, start * FACTOR].
ESTIMATE_START = {"translation": 1e-4, "rotation": math.radians(0.1), "px": 0.5,
                  "point_pair": 5e-4}
ESTIMATE_RANGE_FACTOR = 100.0
ESTIMATE = "estimate"
#: Quaternion order check (two streams in one loop through fixed edges, see
#: _check_quaternion_order): relative motions between sample pairs with an angle in this range
#: (deg) have a well-defined screw axis; at most QUAT_CHECK_SAMPLES samples are used.
QUAT_CHECK_ANGLE_DEG = (10.0, 170.0)
QUAT_CHECK_SAMPLES = 100
QUAT_CHECK_MIN_PAIRS = 10
#: The two streams' relative rotation angles agree to this median (deg) if they really close
#: one loop (noise: ~0.05 deg on the rigs); otherwise the loop assumption is wrong: no check.
QUAT_CHECK_ANGLE_AGREE_DEG = 2.0
#: Refuse when another column order fits the screw pitches this many times better, and the
#: header's order misses by more than QUAT_CHECK_MIN_MISMATCH_M (median).
QUAT_CHECK_RATIO = 10.0
QUAT_CHECK_MIN_MISMATCH_M = 1e-3
DEFAULT_SIGMA_ELEVATION_M = 1e-3  # 1 mm beam thickness, whatever the dataset's unit
DEFAULT_POINT_PAIR_SIGMA_M = 1e-4  # 0.1 mm
#: A detected circle (sphere target) larger than the sphere by this factor, with the spacing
#: known, means a wrong radius or length unit (the noise of a circle fit is far smaller).
SPHERE_CIRCLE_MAX_RATIO = 1.5
#: Per-sample covariance of a pose stream (e.g. a point-cloud registration with the information
#: matrix it gives): the CSV carries the 21 upper-triangle entries ``c<i><j>`` (0 <= i <= j <= 5)
#: of the 6x6 covariance of ``delta`` in ``T_measured = T_true * Exp(delta)`` (right
#: perturbation, GTSAM order: indices 0-2 rotation in rad, 3-5 translation in the dataset's
#: length_unit; so c00 is rad^2, c03 rad*length_unit, c33 length_unit^2). The 15 lower entries
#: ``c<i><j>`` (i > j) may be given too (all of them); they must then equal the upper ones.
#: Each matrix must be positive definite. Such a stream takes no ``sigma`` in dataset.yaml.
COV_COLUMNS = tuple(f"c{i}{j}" for i in range(6) for j in range(i, 6))
COV_LOWER_COLUMNS = tuple(f"c{i}{j}" for i in range(6) for j in range(i))
#: Lower entries must match the upper ones within this fraction of the largest |entry|.
COV_SYMMETRY_TOL = 1e-9
#: Positive definite: the smallest eigenvalue of the correlation matrix (unit-free) above this.
COV_MIN_CORRELATION_EIGENVALUE = 1e-12

# sensor kind, target kind -> observation kind
_PAIRS = {
    ("ultrasound", "point"): "us_point",
    ("ultrasound", "wires"): "us_wire",
    ("ultrasound", "sphere"): "us_sphere",
    ("camera", "checkerboard"): "corner",
    ("pointer", "point"): "point_pair",
}
_PAIRS_TEXT = ", ".join(f"{s}+{t}" for s, t in _PAIRS)
# observation kind -> CSV columns (besides extras, which are ignored)
_OBS_COLUMNS = {
    "us_point": ("t", "u", "v"),
    "us_wire": ("t", "u", "v", "wire"),
    "us_sphere": ("t", "u", "v", "r"),  # r: circle radius in pixels along u
    "corner": ("t", "corner", "u", "v"),
    "point_pair": ("t",),
}
_OBS_KEYS = {
    "us_point": ("sensor", "target", "file", "sigma_px", "sigma_elevation"),
    "us_wire": ("sensor", "target", "file", "sigma_px", "sigma_elevation"),
    "us_sphere": ("sensor", "target", "file", "sigma_px", "sigma_radius_px"),
    "corner": ("sensor", "target", "file", "sigma_px"),
    "point_pair": ("sensor", "target", "file", "sigma"),
}
_TOP_KEYS = ("format", "length_unit", "transforms", "sensors", "targets", "observations",
             "description", "name", "images")


# --------------------------------------------------------------------------------------------
# data model
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Estimate:
    """A noise level to estimate from the residuals (variance components)."""

    start: float  # SI: radians, metres or pixels
    low: float  # range, same unit, 0 < low <= start <= high
    high: float


@dataclass
class Stream:
    """A measured pose stream ``T_parent_child(t)``, SI, sorted by ``t`` (no repeated ``t``)."""

    file: str  # path relative to the dataset directory, as written in dataset.yaml
    t: np.ndarray  # (N,) seconds, strictly ascending
    R: np.ndarray  # (N, 3, 3) rotation matrices
    p: np.ndarray  # (N, 3) translations, metres
    sigma_rotation: float  # rad, std of the rotation part of delta in T_meas = T_true * Exp(delta)
    sigma_translation: float  # m
    #: (N, 6, 6) per-sample covariance of delta (GTSAM order: rotation rad, translation m), SI;
    #: None when the stream's noise is the diagonal ``sigma`` above (see ``COV_COLUMNS``)
    cov: np.ndarray | None = None
    #: (N,) 1-based line in ``file`` of each sample (in the sorted order above); None for a
    #: stream that is not a file (a prior)
    line: np.ndarray | None = None
    #: for the one-sample stream that carries an unknown edge's ``prior:``: that edge's name
    #: ``T_parent_child`` (see _prior_edges); None for a measured stream
    prior_of: str | None = None
    #: the noise to estimate (``sigma: estimate`` or one part of it); sigma_rotation /
    #: sigma_translation then hold its start. None: the stated sigma above holds.
    estimate_rotation: Estimate | None = None
    estimate_translation: Estimate | None = None


@dataclass
class Edge:
    """One entry of ``transforms``: the edge ``T_parent_child`` of the frame graph."""

    index: int  # position in the dataset's ``transforms`` list
    parent: str
    child: str
    kind: str  # 'stream' | 'unknown' | 'known' | 'per_sample' (one unknown pose per time)
    stream: Stream | None = None  # for kind 'stream'
    R: np.ndarray | None = None  # (3, 3) for kind 'known'
    p: np.ndarray | None = None  # (3,) metres, for kind 'known'
    #: a known edge's stated error (``sigma:`` beside ``value:``), std of delta in
    #: T = T_value * Exp(delta) (child axes), rad and m: the edge stays fixed in the fit, its
    #: uncertainty enters the reported covariances. None: exact (and for other kinds).
    sigma_rotation: float | None = None
    sigma_translation: float | None = None

    @property
    def name(self) -> str:
        """``T_<parent>_<child>``, the key the result uses for this edge."""
        return f"T_{self.parent}_{self.child}"


@dataclass
class Sensor:
    name: str
    kind: str  # 'ultrasound' | 'camera' | 'pointer'
    frame: str
    pixel_spacing: np.ndarray | None = None  # (2,) m/px (ultrasound); None = unknown
    intrinsics: np.ndarray | None = None  # (9,) fx,fy,cx,cy,k1,k2,p1,p2,k3 (camera); None = unknown
    image_size: tuple[int, int] | None = None  # (w, h) pixels
    tip: np.ndarray | None = None  # (3,) metres in `frame` (pointer only)
    #: seconds: an observation at time t of this sensor sees the pose streams at t + time_offset
    #: (interpolated on SE(3)); None = not declared (observations match stream samples exactly)
    time_offset: float | None = None
    time_offset_unknown: bool = False  # estimate it (starting from time_offset = 0)


@dataclass
class Target:
    name: str
    kind: str  # 'point' | 'checkerboard' | 'wires' | 'sphere'
    frame: str
    position: np.ndarray | None = None  # (3,) m in `frame` (point, sphere centre); None = unknown
    rows: int | None = None  # inner corners (checkerboard)
    cols: int | None = None
    square: float | None = None  # metres (checkerboard)
    wires: np.ndarray | None = None  # (W, 2, 3) metres in `frame` (wires)
    radius: float | None = None  # metres (sphere)

    def board_points(self) -> np.ndarray:
        """Inner-corner positions in the board frame, (rows*cols, 3): j = r*cols + c at
        (c*square, r*square, 0), as OpenCV's object points."""
        if self.kind != "checkerboard":
            raise ValueError(f"target {self.name!r} is a {self.kind}, not a checkerboard")
        r, c = np.divmod(np.arange(self.rows * self.cols), self.cols)
        pts = np.zeros((self.rows * self.cols, 3))
        pts[:, 0] = c * self.square
        pts[:, 1] = r * self.square
        return pts


@dataclass
class Observation:
    index: int  # position in the dataset's ``observations`` list
    sensor: str
    target: str
    file: str
    kind: str  # 'us_point' | 'us_wire' | 'us_sphere' | 'corner' | 'point_pair'
    t: np.ndarray  # (N,) seconds, in file order
    uv: np.ndarray | None  # (N, 2) pixels (image observations)
    corner: np.ndarray | None  # (N,) int (corner)
    wire: np.ndarray | None  # (N,) int (us_wire)
    line: np.ndarray  # (N,) int, 1-based line in `file` of each row
    sigma_px: float = 0.0  # pixels (image observations; 0 for point_pair)
    sigma_elevation: float = DEFAULT_SIGMA_ELEVATION_M  # metres (ultrasound)
    sigma: float = DEFAULT_POINT_PAIR_SIGMA_M  # metres (point_pair)
    radius_px: np.ndarray | None = None  # (N,) circle radius along u, pixels (us_sphere)
    sigma_radius_px: float | None = None  # pixels (us_sphere; sigma_px unless given)
    #: ``sigma_px: estimate`` (image observations; sigma_px then holds the start)
    estimate_sigma_px: Estimate | None = None
    #: a point pair's ``sigma: estimate`` (metres; sigma then holds the start)
    estimate_sigma: Estimate | None = None
    #: ``sigma_radius_px: estimate`` (us_sphere). None when sigma_radius_px is not given: it
    #: then follows sigma_px, and is the same estimated component as sigma_px's.
    estimate_sigma_radius_px: Estimate | None = None

    def __len__(self) -> int:
        return int(self.t.shape[0])


@dataclass
class Dataset:
    path: Path  # the dataset directory
    length_unit: str  # 'mm' | 'm'
    scale: float  # metres per length_unit
    edges: list[Edge]
    sensors: dict[str, Sensor]
    targets: dict[str, Target]
    observations: list[Observation]
    name: str | None = None
    description: str | None = None
    #: raw images for the image pipelines (``images:``): a folder of PNGs named by timestamp or
    #: a PLUS sequence metafile, as ``dataset dir / images``; None when the dataset has none
    images: Path | None = None

    def to_unit(self, x):
        """SI metres -> the dataset's length unit (for writing results)."""
        return np.asarray(x, dtype=float) / self.scale

    def from_unit(self, x):
        """The dataset's length unit -> SI metres."""
        return np.asarray(x, dtype=float) * self.scale

    def frames(self) -> list[str]:
        """All frame names, in order of first appearance in ``transforms``."""
        seen: dict[str, None] = {}
        for e in self.edges:
            seen.setdefault(e.parent)
            seen.setdefault(e.child)
        return list(seen)

    def edge_between(self, a: str, b: str) -> Edge | None:
        """The edge joining frames a and b (either direction), or None."""
        for e in self.edges:
            if {e.parent, e.child} == {a, b}:
                return e
        return None


# --------------------------------------------------------------------------------------------
# rotations
# --------------------------------------------------------------------------------------------


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternions (N, 4) or (4,) in (w, x, y, z) order -> rotation matrices (SciPy's
    conversion; SciPy takes scalar-last, hence the roll)."""
    # imported here, not with the module: factorcal.pipeline imports this module before a
    # detection starts, and SciPy's 0.3 s import is better spent while the frames are detected
    from scipy.spatial.transform import Rotation

    q = np.asarray(q, dtype=float)
    return Rotation.from_quat(np.roll(q, -1, axis=-1)).as_matrix()


_MISSING = _Shown("nothing (the key is missing)")


# --------------------------------------------------------------------------------------------
# YAML
# --------------------------------------------------------------------------------------------


class _DuplicateKey(yaml.YAMLError):
    def __init__(self, key, mark):
        super().__init__(f"duplicate key {key!r}")
        self.key = key
        self.mark = mark


class _Loader(yaml.SafeLoader):
    """SafeLoader that refuses repeated mapping keys and reads ``1e-3`` as a float (YAML 1.2)."""

    def construct_mapping(self, node, deep=False):
        if isinstance(node, yaml.MappingNode):
            self.flatten_mapping(node)
            seen = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                try:
                    if key in seen:
                        raise _DuplicateKey(key, key_node.start_mark)
                    seen.add(key)
                except TypeError:  # unhashable key: let the base class report it
                    break
        return super().construct_mapping(node, deep)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9][0-9_]*)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _oneline(text: str) -> str:
    return " ".join(text.split())


def _load_yaml(path: Path, shown: str) -> Any:
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(shown, "file", "a readable dataset.yaml", e.strerror or str(e)) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise InputError(shown, f"line {line}", "UTF-8 text", _Shown(f"byte {raw[e.start]:#04x}")) from None
    try:
        return yaml.load(text, Loader=_Loader)  # noqa: S506 (a SafeLoader subclass)
    except _DuplicateKey as e:
        raise InputError(shown, f"line {e.mark.line + 1}, column {e.mark.column + 1}",
                         "each key once per mapping", _Shown(f"key {e.key!r} repeated")) from None
    except yaml.reader.ReaderError as e:
        line = text[: e.position].count("\n") + 1
        ch = e.character if isinstance(e.character, str) else chr(e.character)
        raise InputError(shown, f"line {line}", "printable text (YAML)",
                         _Shown(f"character {ord(ch):#06x}")) from None
    except yaml.MarkedYAMLError as e:
        mark = e.problem_mark or e.context_mark
        where = f"line {mark.line + 1}, column {mark.column + 1}" if mark is not None else "YAML"
        problem = e.problem or e.context or "a syntax error"
        raise InputError(shown, where, "valid YAML", _Shown(_oneline(str(problem)))) from None
    except RecursionError:
        raise InputError(shown, "YAML", "valid YAML", _Shown("nesting too deep")) from None
    except Exception as e:  # noqa: BLE001 (e.g. ValueError from a bad date; never a traceback)
        raise InputError(shown, "YAML", "valid YAML", _Shown(_oneline(str(e)) or type(e).__name__)) from None


# --------------------------------------------------------------------------------------------
# field validation helpers (YAML)
# --------------------------------------------------------------------------------------------


def _fmt_key(key: Any) -> str:
    return key if isinstance(key, str) else repr(key)


class _Ctx:
    """Validation context for dataset.yaml: the shown file name and the length scale."""

    def __init__(self, file: str):
        self.file = file
        self.scale = 1.0
        #: stream file -> its quaternion columns' header names (qw, qx, qy, qz -> name) and
        #: the whole header under "_header", for _check_quaternion_order's message
        self.stream_columns: dict[str, dict] = {}

    def err(self, field: str, expected: str, got: object = None) -> InputError:
        return InputError(self.file, field, expected, got)

    def mapping(self, v, path: str, allowed: tuple[str, ...] | None = None, what="a mapping") -> dict:
        if not isinstance(v, dict):
            raise self.err(path, what, _got(v))
        if allowed is not None:
            for key in v:
                if key not in allowed:
                    raise self.err(f"{path}.{_fmt_key(key)}" if path else _fmt_key(key),
                                   f"one of the keys {', '.join(allowed)} (this key is unknown)")
        return v

    def require(self, d: dict, key: str, path: str, what: str):
        if key not in d:
            raise self.err(_join(path, key), what, _MISSING)
        return d[key]

    def string(self, v, path: str, what="a non-empty string") -> str:
        if not isinstance(v, str) or not v.strip():
            raise self.err(path, what, _got(v))
        return v

    def number(self, v, path: str, *, positive=False, nonneg=False, what=None) -> float:
        if what is None:
            what = ("a number > 0" if positive else "a number >= 0" if nonneg else "a number")
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.err(path, what, _got(v))
        try:
            x = float(v)
        except OverflowError:
            raise self.err(path, f"{what} (finite)", _got(v)) from None
        if not math.isfinite(x):
            raise self.err(path, f"{what} (finite)", _got(v))
        if (positive and not x > 0) or (nonneg and not x >= 0):
            raise self.err(path, what, _got(v))
        return x

    def integer(self, v, path: str, *, minimum: int, what=None) -> int:
        what = what or f"an integer >= {minimum}"
        if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
            raise self.err(path, what, _got(v))
        return int(v)

    def vector(self, v, n: int, path: str, *, positive=False, what=None) -> np.ndarray:
        what = what or f"a list of {n} numbers" + (" > 0" if positive else "")
        if not isinstance(v, list) or len(v) != n:
            raise self.err(path, what, _got(v))
        return np.array([self.number(x, f"{path}[{i}]", positive=positive) for i, x in enumerate(v)])

    def length(self, v, path: str, **kw) -> float:
        return self.number(v, path, **kw) * self.scale

    def noise(self, v, path: str, *, unit: str, to_si: float, default: float,
              nonneg: bool = False, limit: float | None = None,
              limit_why: str = "") -> tuple[float, Estimate | None]:
        """A noise level: a number (``nonneg``: 0 allowed) or ``estimate`` / ``{estimate:
        START}`` / ``{estimate: START, range: [LOW, HIGH]}``, in ``unit`` (file unit; times
        ``to_si`` gives SI). Returns (the value or the estimate's start, SI; the Estimate or
        None). A bare ``estimate`` starts at ``default`` (SI) with the range
        [default / ESTIMATE_RANGE_FACTOR, default * ESTIMATE_RANGE_FACTOR]. ``limit`` (file
        unit): the largest plausible value or start, ``limit_why`` says why."""
        what = (f"a number {'>=' if nonneg else '>'} 0 ({unit}), estimate, or "
                "{estimate: START, range: [LOW, HIGH]}")
        if v == ESTIMATE:
            est = Estimate(default, default / ESTIMATE_RANGE_FACTOR,
                           default * ESTIMATE_RANGE_FACTOR)
            self._noise_limit(default / to_si, path, unit, limit, limit_why)
            return default, est
        if not isinstance(v, dict):
            x = self.number(v, path, positive=not nonneg, nonneg=nonneg, what=what)
            self._noise_limit(x, path, unit, limit, limit_why)
            return x * to_si, None
        d = self.mapping(v, path, (ESTIMATE, "range"), what=what)
        start = self.number(self.require(d, ESTIMATE, path, f"the start ({unit}, a number > 0)"),
                            f"{path}.{ESTIMATE}", positive=True,
                            what=f"a start > 0 ({unit})")
        lo, hi = start / ESTIMATE_RANGE_FACTOR, start * ESTIMATE_RANGE_FACTOR
        if "range" in d:
            rp, r = f"{path}.range", d["range"]
            rwhat = f"[LOW, HIGH], two increasing numbers > 0 ({unit})"
            if not isinstance(r, list) or len(r) != 2:
                raise self.err(rp, rwhat, _got(r))
            lo, hi = (self.number(x, f"{rp}[{k}]", positive=True, what=f"a number > 0 ({unit})")
                      for k, x in enumerate(r))
            if not lo < hi:
                raise self.err(rp, rwhat, _Shown(f"[{r[0]!r}, {r[1]!r}]"))
            if not lo <= start <= hi:
                raise self.err(f"{path}.{ESTIMATE}", f"a start inside its range [{lo:g}, {hi:g}] "
                               f"({unit})", _Shown(repr(d[ESTIMATE])))
        self._noise_limit(start, path, unit, limit, limit_why)
        return start * to_si, Estimate(start * to_si, lo * to_si, hi * to_si)

    def _noise_limit(self, x: float, path: str, unit: str, limit: float | None, why: str):
        if limit is not None and x > limit:
            raise self.err(path, f"a noise of at most {limit:g} {unit} ({why})",
                           _Shown(f"{x:g} {unit}"))

    def no_estimate(self, v, path: str, what: str) -> None:
        """Refuse ``estimate`` where the field is no noise level to estimate."""
        if v == ESTIMATE or (isinstance(v, dict) and ESTIMATE in v):
            raise self.err(path, what, _Shown("estimate"))


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _got(v: object) -> object:
    if v is None:
        return _Shown("null")
    if isinstance(v, str):
        return v
    if isinstance(v, bool):
        return _Shown("true" if v else "false")
    if isinstance(v, (int, float)):
        return _Shown(repr(v))
    if isinstance(v, dict):
        return _Shown("a mapping")
    if isinstance(v, list):
        return _Shown(f"a list of {len(v)}")
    return _Shown(type(v).__name__)


# --------------------------------------------------------------------------------------------
# CSV
# --------------------------------------------------------------------------------------------


class _Table:
    """The rows of a CSV file, with their 1-based file line numbers."""

    def __init__(self, file: str, header: list[str], rows: list[list[str]], lines: list[int]):
        self.file = file
        self.header = header
        self.rows = rows
        self.lines = lines
        self.index: dict[str, int] = {}
        for i, name in enumerate(header):
            self.index.setdefault(name, i)

    def column_index(self, name: str) -> int:
        if name not in self.index:
            raise InputError(self.file, f"line 1, column {name}",
                             f"a header with a column named {name!r}",
                             _Shown(f"header {','.join(self.header)!r}"))
        if self.header.count(name) > 1:
            raise InputError(self.file, f"line 1, column {name}",
                             f"a single column named {name!r}",
                             _Shown(f"{self.header.count(name)} columns of that name"))
        return self.index[name]

    def floats(self, name: str) -> np.ndarray:
        i = self.column_index(name)
        try:
            vals = np.array([float(r[i]) for r in self.rows], dtype=float)
        except ValueError:
            for c, ln in zip((r[i] for r in self.rows), self.lines):
                try:
                    float(c)
                except ValueError:
                    raise InputError(self.file, f"line {ln}, column {name}", "a number",
                                     c.strip() if c.strip() else _Shown("an empty cell")) from None
            raise  # pragma: no cover (float() failed once, so it fails again above)
        bad = ~np.isfinite(vals)
        if bad.any():
            k = int(np.argmax(bad))
            raise InputError(self.file, f"line {self.lines[k]}, column {name}", "a finite number",
                             self.rows[k][i].strip())
        return vals

    def indices(self, name: str, count: int, what: str) -> np.ndarray:
        """A column of integers in [0, count), e.g. corner or wire indices."""
        i = self.column_index(name)
        out = np.empty(len(self.rows), dtype=np.int64)
        for k, row in enumerate(self.rows):
            cell = row[i].strip()
            try:
                v = int(cell)
            except ValueError:
                try:
                    f = float(cell)
                except ValueError:
                    f = math.nan
                if not (math.isfinite(f) and f.is_integer()):
                    raise InputError(self.file, f"line {self.lines[k]}, column {name}",
                                     f"an integer {what}",
                                     cell if cell else _Shown("an empty cell")) from None
                v = int(f)
            if not 0 <= v < count:
                raise InputError(self.file, f"line {self.lines[k]}, column {name}",
                                 f"{what} from 0 to {count - 1}", _Shown(cell))
            out[k] = v
        return out


def _read_table(root: Path, rel: str, ref_ctx: _Ctx, ref_field: str) -> _Table:
    path = root / rel
    if not path.is_file():
        why = "is not a file" if path.exists() else "does not exist"
        raise ref_ctx.err(ref_field, "a CSV file in the dataset directory",
                          _Shown(f"{rel!r}, which {why}"))
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise InputError(rel, "file", "a readable CSV file", _Shown(e.strerror or str(e))) from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw[: e.start].count(b"\n") + 1
        raise InputError(rel, f"line {line}", "UTF-8 text",
                         _Shown(f"byte {raw[e.start]:#04x}")) from None
    if not text.strip():
        raise InputError(rel, "line 1", "a header row naming the columns", _Shown("an empty file"))
    reader = csv.reader(io.StringIO(text, newline=""))
    rows: list[list[str]] = []
    lines: list[int] = []
    header: list[str] | None = None
    try:
        for row in reader:
            if header is None:
                header = [h.strip() for h in row]
                if reader.line_num != 1 or not any(header):
                    raise InputError(rel, "line 1", "a header row naming the columns",
                                     _Shown("a blank line" if not any(header) else "a multi-line header"))
                continue
            if not row or (not row[0].strip() and not any(c.strip() for c in row)):
                continue  # blank line (a first cell with text settles it for most rows)
            if len(row) != len(header):
                raise InputError(rel, f"line {reader.line_num}",
                                 f"{len(header)} comma-separated fields, as in the header",
                                 _Shown(f"{len(row)} fields"))
            rows.append(row)
            lines.append(reader.line_num)
    except csv.Error as e:
        raise InputError(rel, f"line {reader.line_num or 1}", "well-formed CSV", _Shown(str(e))) from None
    assert header is not None
    if not rows:
        raise InputError(rel, "line 2", "at least one data row after the header",
                         _Shown("end of file"))
    return _Table(rel, header, rows, lines)


#: Pose-stream columns (DESIGN §6) and the variants pose loggers write, matched by header name
#: without regard to case, in any order: each must be found under exactly one of its names.
STREAM_COLUMNS = {
    "t": ("t", "time", "timestamp"),
    "x": ("x", "tx"), "y": ("y", "ty"), "z": ("z", "tz"),
    "qw": ("qw", "q_w"), "qx": ("qx", "q_x"), "qy": ("qy", "q_y"), "qz": ("qz", "q_z"),
}
#: Stream times are seconds; larger values are milli-, micro- or nanoseconds since an epoch.
MAX_STREAM_TIME_S = 1e11


def _stream_columns(tab: _Table) -> dict[str, str]:
    """The header name of each column of STREAM_COLUMNS (refused when absent or given twice)."""
    lower = [h.lower() for h in tab.header]
    out = {}
    for canon, names in STREAM_COLUMNS.items():
        hits = [tab.header[i] for i, h in enumerate(lower) if h in names]
        if not hits:
            also = f" (or {' or '.join(repr(n) for n in names[1:])})" if len(names) > 1 else ""
            raise InputError(tab.file, f"line 1, column {canon}",
                             f"a header with a column named {canon!r}{also}: a pose stream has "
                             "t,x,y,z,qw,qx,qy,qz in any order",
                             _Shown(f"header {','.join(tab.header)!r}"))
        if len(hits) > 1:
            raise InputError(tab.file, f"line 1, column {hits[1]}",
                             f"a single column for {canon} (named one of {', '.join(names)})",
                             _Shown(f"columns {', '.join(hits)}"))
        out[canon] = hits[0]
    return out


def _load_stream(root: Path, ctx: _Ctx, rel: str, ref_field: str, sig_rot: float, sig_tr: float,
                 sigma_field: str | None = None, estimated: bool = False) -> Stream:
    tab = _read_table(root, rel, ctx, ref_field)
    names = _stream_columns(tab)
    ctx.stream_columns[rel] = {**names, "_header": list(tab.header)}
    cols = {c: tab.floats(name) for c, name in names.items()}
    q = np.stack([cols["qw"], cols["qx"], cols["qy"], cols["qz"]], axis=1)
    norm = np.linalg.norm(q, axis=1)
    bad = np.abs(norm - 1.0) > QUAT_NORM_TOL
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(rel, f"line {tab.lines[k]}, columns "
                         + ",".join(names[c] for c in ("qw", "qx", "qy", "qz")),
                         f"a unit quaternion (norm 1 within {QUAT_NORM_TOL:g})",
                         _Shown(f"norm {norm[k]:.6g}"))
    q /= norm[:, None]
    t = cols["t"]
    big = np.abs(t) > MAX_STREAM_TIME_S
    if big.any():
        k = int(np.argmax(big))
        raise InputError(rel, f"line {tab.lines[k]}, column {names['t']}",
                         "a time in seconds (this is milli-, micro- or nanoseconds: divide it "
                         "to seconds)", _Shown(repr(float(t[k]))))
    p = np.stack([cols["x"], cols["y"], cols["z"]], axis=1) * ctx.scale
    order = np.argsort(t, kind="stable")
    t = t[order]
    same = np.flatnonzero(np.diff(t) == 0)
    if same.size:
        a, b = sorted((tab.lines[order[same[0]]], tab.lines[order[same[0] + 1]]))
        raise InputError(rel, f"line {b}, column t", f"a timestamp not already used (line {a} has it)",
                         _Shown(repr(float(t[same[0]]))))
    cov = _stream_covariance(tab, ctx, sigma_field, estimated)
    return Stream(file=rel, t=t, R=quat_wxyz_to_matrix(q[order]), p=p[order],
                  sigma_rotation=sig_rot, sigma_translation=sig_tr,
                  cov=None if cov is None else cov[order],
                  line=np.asarray(tab.lines, dtype=int)[order])


def _stream_covariance(tab: _Table, ctx: _Ctx, sigma_field: str | None, estimated: bool):
    """The per-sample covariance columns of a stream (``COV_COLUMNS``), SI, or None if the
    CSV has none. Refuses a partial set, a ``sigma`` next to them (``sigma_field``, the field
    that states it; ``estimated``: it says estimate), asymmetric lower entries and matrices
    that are not positive definite."""
    present = [c for c in COV_COLUMNS + COV_LOWER_COLUMNS if c in tab.index]
    if not present:
        return None
    if sigma_field is not None:
        if estimated:
            raise ctx.err(sigma_field, f"no estimate on a stream whose CSV ({tab.file}) carries "
                          "the covariance columns c00..c55 (they give its noise; drop them to "
                          "estimate it)", _Shown("estimate"))
        raise ctx.err(sigma_field,
                      f"no sigma on a stream whose CSV ({tab.file}) carries the covariance "
                      "columns c00..c55 (they give its noise)")
    n = len(tab.rows)
    C = np.empty((n, 6, 6))
    for c in COV_COLUMNS:  # a missing one is named by column_index
        i, j = int(c[1]), int(c[2])
        C[:, i, j] = C[:, j, i] = tab.floats(c)
    if any(c in tab.index for c in COV_LOWER_COLUMNS):
        big = np.max(np.abs(C), axis=(1, 2))
        for c in COV_LOWER_COLUMNS:
            i, j = int(c[1]), int(c[2])
            low = tab.floats(c)
            off = np.abs(low - C[:, i, j]) > COV_SYMMETRY_TOL * big
            if off.any():
                k = int(np.argmax(off))
                raise InputError(tab.file, f"line {tab.lines[k]}, column {c}",
                                 f"a symmetric covariance ({c} = c{j}{i})",
                                 _Shown(f"{c} = {low[k]!r}, c{j}{i} = {C[k, i, j]!r}"))
    d = np.einsum("nii->ni", C)
    if (d <= 0).any():
        k, i = np.argwhere(d <= 0)[0]
        raise InputError(tab.file, f"line {tab.lines[k]}, column c{i}{i}",
                         "a positive variance (a positive definite covariance)",
                         _Shown(f"c{i}{i} = {d[k, i]!r}"))
    s = 1.0 / np.sqrt(d)
    lam = np.linalg.eigvalsh(C * s[:, :, None] * s[:, None, :])[:, 0]
    bad = lam <= COV_MIN_CORRELATION_EIGENVALUE
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(tab.file, f"line {tab.lines[k]}, columns c00..c55",
                         "a positive definite 6x6 covariance",
                         _Shown(f"a matrix whose correlation matrix has eigenvalue {lam[k]:.3g}"))
    S = np.array([1.0] * 3 + [ctx.scale] * 3)  # translation rows/columns to metres
    return C * S[:, None] * S[None, :]


# --------------------------------------------------------------------------------------------
# sections of dataset.yaml
# --------------------------------------------------------------------------------------------


def _rotation_from_matrix(ctx: _Ctx, v, path: str) -> tuple[np.ndarray, np.ndarray]:
    what = "a 4x4 matrix as a list of 4 rows of 4 numbers"
    if not isinstance(v, list) or len(v) != 4 or not all(isinstance(r, list) and len(r) == 4 for r in v):
        raise ctx.err(path, what, _got(v))
    M = np.array([[ctx.number(x, f"{path}[{i}][{j}]") for j, x in enumerate(r)] for i, r in enumerate(v)])
    if np.max(np.abs(M[3] - [0, 0, 0, 1])) > ROT_ORTHO_TOL:
        raise ctx.err(f"{path}[3]", "[0, 0, 0, 1] as the last row of a rigid transform",
                      _Shown(str(M[3].tolist())))
    R = M[:3, :3]
    off = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if off > ROT_ORTHO_TOL:
        raise ctx.err(path, f"an orthonormal rotation part (max |R^T R - I| <= {ROT_ORTHO_TOL:g})",
                      _Shown(f"max |R^T R - I| = {off:.3g}"))
    if np.linalg.det(R) < 0:
        raise ctx.err(path, "a rotation part with det +1", _Shown("a reflection (det -1)"))
    U, _, Vt = np.linalg.svd(R)  # nearest rotation: removes the <= 1e-6 print noise
    return U @ Vt, M[:3, 3] * ctx.scale


def _known_value(ctx: _Ctx, v, path: str) -> tuple[np.ndarray, np.ndarray]:
    keys = ("translation", "quaternion_wxyz", "quaternion_xyzw", "matrix")
    v = ctx.mapping(v, path, keys, what="a mapping {translation: [x, y, z], quaternion_wxyz: "
                    "[w, x, y, z]} or {matrix: 4x4 rows}")
    if "matrix" in v:
        if len(v) > 1:
            other = next(k for k in v if k != "matrix")
            raise ctx.err(f"{path}.{other}", "either matrix alone or translation with a quaternion")
        return _rotation_from_matrix(ctx, v["matrix"], f"{path}.matrix")
    quats = [k for k in ("quaternion_wxyz", "quaternion_xyzw") if k in v]
    if len(quats) != 1:
        raise ctx.err(path, "exactly one of quaternion_wxyz, quaternion_xyzw (or matrix)",
                      _Shown("both" if quats else "neither"))
    p = ctx.vector(ctx.require(v, "translation", path, "a list of 3 numbers"), 3,
                   f"{path}.translation") * ctx.scale
    qk = quats[0]
    q = ctx.vector(v[qk], 4, f"{path}.{qk}")
    if qk == "quaternion_xyzw":
        q = q[[3, 0, 1, 2]]
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > QUAT_NORM_TOL:
        raise ctx.err(f"{path}.{qk}", f"a unit quaternion (norm 1 within {QUAT_NORM_TOL:g})",
                      _Shown(f"norm {n:.6g}"))
    return quat_wxyz_to_matrix(q / n), p


def _transforms(ctx: _Ctx, root: Path, v) -> list[Edge]:
    if not isinstance(v, list) or not v:
        raise ctx.err("transforms", "a non-empty list of {parent, child, stream|unknown|value}",
                      _got(v))
    keys = ("parent", "child", "stream", "sigma", "unknown", "value", "prior")
    edges: list[Edge] = []
    pairs: dict[frozenset, int] = {}
    for i, item in enumerate(v):
        path = f"transforms[{i}]"
        item = ctx.mapping(item, path, keys, what="a mapping {parent, child, stream|unknown|value}")
        parent = ctx.string(ctx.require(item, "parent", path, "a frame name"), f"{path}.parent",
                            "a frame name (non-empty string)")
        child = ctx.string(ctx.require(item, "child", path, "a frame name"), f"{path}.child",
                           "a frame name (non-empty string)")
        if parent == child:
            raise ctx.err(f"{path}.child", "a frame other than the parent", child)
        pair = frozenset((parent, child))
        if pair in pairs:
            raise ctx.err(path, f"frames {parent!r} and {child!r} joined once only "
                          f"(transforms[{pairs[pair]}] already joins them)")
        pairs[pair] = i
        kinds = [k for k in ("stream", "unknown", "value") if k in item]
        if len(kinds) != 1:
            raise ctx.err(path, "exactly one of stream: FILE, unknown: true, value: {...}",
                          _Shown(", ".join(kinds) if kinds else "none of them"))
        kind = kinds[0]
        if "sigma" in item and kind == "unknown":
            raise ctx.err(f"{path}.sigma", "sigma only on a stream edge or a known (value:) edge "
                          "(an unknown edge takes prior: {value, sigma})")
        if "prior" in item and not (kind == "unknown" and item["unknown"] is True):
            raise ctx.err(f"{path}.prior", "a prior only on an unknown: true edge")
        if kind == "stream":
            rel = ctx.string(item["stream"], f"{path}.stream", "a CSV file name")
            sig_tr = sig_rot = 0.0
            est_tr = est_rot = None
            sigma_field = None  # the field that states a noise (refused beside c00..c55)
            if "sigma" in item:
                sp = sigma_field = f"{path}.sigma"
                s = item["sigma"]
                if s == ESTIMATE:
                    s = {"translation": ESTIMATE, "rotation_deg": ESTIMATE}
                s = ctx.mapping(s, sp, ("translation", "rotation_deg"),
                                what="a mapping {translation: L, rotation_deg: D}, or estimate")
                if "translation" in s:
                    sig_tr, est_tr = _sigma_part(ctx, s, sp, "translation")
                if "rotation_deg" in s:
                    sig_rot, est_rot = _sigma_part(ctx, s, sp, "rotation_deg")
                parts = [k for k in ("translation", "rotation_deg") if k in s and
                         (est_tr if k == "translation" else est_rot) is not None]
                if parts and item["sigma"] != ESTIMATE:
                    sigma_field = f"{sp}.{parts[0]}"
            stream = _load_stream(root, ctx, rel, f"{path}.stream", sig_rot, sig_tr,
                                  sigma_field, estimated=est_tr is not None or est_rot is not None)
            stream.estimate_translation, stream.estimate_rotation = est_tr, est_rot
            edges.append(Edge(i, parent, child, "stream", stream=stream))
        elif kind == "unknown":
            if item["unknown"] is not True and item["unknown"] != "per_sample":
                raise ctx.err(f"{path}.unknown", "true or per_sample (or give stream: or value: "
                              "instead)", _got(item["unknown"]))
            # per_sample: one unknown pose per time, e.g. a hand-held board in each view
            edges.append(Edge(i, parent, child,
                              "unknown" if item["unknown"] is True else "per_sample"))
            if "prior" in item:
                edges += _prior_edges(ctx, item["prior"], f"{path}.prior", i, parent, child,
                                      len(v))
        else:
            R, p = _known_value(ctx, item["value"], f"{path}.value")
            edge = Edge(i, parent, child, "known", R=R, p=p)
            if "sigma" in item:
                edge.sigma_translation, edge.sigma_rotation = _stated_error(
                    ctx, item["sigma"], f"{path}.sigma", "a known edge's stated error (its "
                    "value stays fixed in the fit; only a stream's noise is estimated)")
            edges.append(edge)
    return edges


_SIGMA_WHY = {
    "translation": "no pose sensor is that noisy: 10x an electromagnetic tracker in a "
                   "distorted field; is length_unit right?",
    "rotation_deg": "no pose sensor is that noisy, and the noise model T * Exp(delta) breaks "
                    "down beyond it",
}


def _sigma_part(ctx: _Ctx, s: dict, sp: str, part: str) -> tuple[float, Estimate | None]:
    """One part of a stream's ``sigma`` (number or estimate), SI, bounded by
    SIGMA_TRANSLATION_MAX_M / SIGMA_ROTATION_MAX_DEG."""
    if part == "translation":
        return ctx.noise(s[part], f"{sp}.{part}", unit=_unit_name(ctx), to_si=ctx.scale,
                         default=ESTIMATE_START["translation"], nonneg=True,
                         limit=SIGMA_TRANSLATION_MAX_M / ctx.scale, limit_why=_SIGMA_WHY[part])
    return ctx.noise(s[part], f"{sp}.{part}", unit="deg", to_si=math.pi / 180.0,
                     default=ESTIMATE_START["rotation"], nonneg=True,
                     limit=SIGMA_ROTATION_MAX_DEG, limit_why=_SIGMA_WHY[part])


def _stated_error(ctx: _Ctx, v, sp: str, what: str, *, positive: bool = False,
                  required: bool = False, bounded: bool = True) -> tuple[float, float]:
    """``{translation: L, rotation_deg: D}`` of a known edge or a prior: numbers only (no
    estimate); returns (translation m, rotation rad), a missing part 0 (exact) unless
    ``required``. ``bounded``: like a stream's sigma (a known edge: a value uncertain beyond
    that is not known); a prior is not bounded (a weak prior, a tape measure's 50 mm, is a
    deliberate choice)."""
    ctx.no_estimate(v, sp, f"a mapping {{translation: L, rotation_deg: D}} of numbers: {what}")
    sg = ctx.mapping(v, sp, ("translation", "rotation_deg"),
                     what="a mapping {translation: L, rotation_deg: D}")
    out = []
    for part, unit, to_si, limit in (
            ("translation", _unit_name(ctx), ctx.scale, SIGMA_TRANSLATION_MAX_M / ctx.scale),
            ("rotation_deg", "deg", math.pi / 180.0, SIGMA_ROTATION_MAX_DEG)):
        fp = f"{sp}.{part}"
        if part not in sg:
            if required:
                ctx.require(sg, part, sp, "a length" if part == "translation" else "degrees")
            out.append(0.0)
            continue
        ctx.no_estimate(sg[part], fp, f"a number ({unit}): {what}")
        x = ctx.number(sg[part], fp, positive=positive, nonneg=not positive,
                       what=f"a number {'>' if positive else '>='} 0 ({unit})")
        if bounded:
            ctx._noise_limit(x, fp, unit, limit, _SIGMA_WHY[part])
        out.append(x * to_si)
    return out[0], out[1]


#: The time of a prior's single sample: before anything a dataset records, so that the loop
#: it closes is evaluated alone.
PRIOR_TIME_S = -1.0e9


def _prior_edges(ctx: _Ctx, v, path: str, i: int, parent: str, child: str, n: int) -> list:
    """``prior: {value: {...}, sigma: {translation, rotation_deg}}`` on an unknown edge (e.g. a
    phantom registration refined jointly): a measurement of the edge with that noise. Stored as
    a one-sample stream ``parent -> child@prior`` and a known identity ``child@prior -> child``,
    which close a cycle with the unknown edge: the engine's pose-loop factor with the stream's
    noise is then exactly the prior ``Log(T_prior^-1 T)``, no new factor needed."""
    d = ctx.mapping(v, path, ("value", "sigma"), what="a mapping {value: {...}, sigma: {...}}")
    R, p = _known_value(ctx, ctx.require(d, "value", path, "the prior pose"), f"{path}.value")
    sig_tr, sig_rot = _stated_error(ctx, ctx.require(d, "sigma", path, "its sigma"),
                                    f"{path}.sigma", "a prior's stated width", positive=True,
                                    required=True, bounded=False)
    virtual = f"{child}@prior"
    stream = Stream(file=f"dataset.yaml ({path})", t=np.array([PRIOR_TIME_S]), R=R[None],
                    p=np.asarray(p, float)[None], sigma_rotation=sig_rot,
                    sigma_translation=sig_tr, prior_of=f"T_{parent}_{child}")
    # indices past the list: the result and the report name only the unknown edge
    return [Edge(n + 2 * i, parent, virtual, "stream", stream=stream),
            Edge(n + 2 * i + 1, virtual, child, "known", R=np.eye(3), p=np.zeros(3))]


def _image_size(ctx: _Ctx, v, path: str) -> tuple[int, int]:
    if not isinstance(v, list) or len(v) != 2:
        raise ctx.err(path, "[width, height] in pixels", _got(v))
    w = ctx.integer(v[0], f"{path}[0]", minimum=1, what="a width in pixels (integer >= 1)")
    h = ctx.integer(v[1], f"{path}[1]", minimum=1, what="a height in pixels (integer >= 1)")
    return (w, h)


def _sensors(ctx: _Ctx, v) -> dict[str, Sensor]:
    v = ctx.mapping(v, "sensors", what="a mapping of sensor names to {kind, frame, ...}")
    allowed = {
        "ultrasound": ("kind", "frame", "pixel_spacing", "image_size", "time_offset"),
        "camera": ("kind", "frame", "model", "intrinsics", "image_size", "time_offset"),
        "pointer": ("kind", "frame", "tip", "time_offset"),
    }
    out: dict[str, Sensor] = {}
    for name, s in v.items():
        if not isinstance(name, str) or not name.strip():
            raise ctx.err(f"sensors.{_fmt_key(name)}", "a sensor name (non-empty string)", _got(name))
        path = f"sensors.{name}"
        s = ctx.mapping(s, path, what="a mapping {kind, frame, ...}")
        kind = ctx.require(s, "kind", path, "one of ultrasound, camera, pointer")
        if not isinstance(kind, str) or kind not in allowed:
            raise ctx.err(f"{path}.kind", "one of ultrasound, camera, pointer", _got(kind))
        ctx.mapping(s, path, allowed[kind])
        frame = ctx.string(ctx.require(s, "frame", path, "a frame name"), f"{path}.frame",
                           "a frame name (non-empty string)")
        sensor = Sensor(name=name, kind=kind, frame=frame)
        if "image_size" in s:
            sensor.image_size = _image_size(ctx, s["image_size"], f"{path}.image_size")
        if "time_offset" in s:
            if s["time_offset"] == "unknown":
                sensor.time_offset, sensor.time_offset_unknown = 0.0, True
            else:
                sensor.time_offset = ctx.number(
                    s["time_offset"], f"{path}.time_offset",
                    what="unknown or a number of seconds (stream time = observation time + "
                         "time_offset)")
        if kind == "ultrasound":
            ps = ctx.require(s, "pixel_spacing", path, "unknown or [su, sv]")
            if ps != "unknown":
                sensor.pixel_spacing = ctx.vector(
                    ps, 2, f"{path}.pixel_spacing", positive=True,
                    what=f"unknown or [su, sv] ({_unit_name(ctx)} per pixel, > 0)") * ctx.scale
        elif kind == "camera":
            model = s.get("model", "opencv5")
            if model != "opencv5":
                raise ctx.err(f"{path}.model", "opencv5", _got(model))
            intr = ctx.require(s, "intrinsics", path, "unknown or {fx, fy, cx, cy, dist}")
            if intr != "unknown":
                ip = f"{path}.intrinsics"
                intr = ctx.mapping(intr, ip, ("fx", "fy", "cx", "cy", "dist"),
                                   what="unknown or a mapping {fx, fy, cx, cy, dist}")
                vals = [ctx.number(ctx.require(intr, k, ip, "a number"), f"{ip}.{k}",
                                   positive=k in ("fx", "fy")) for k in ("fx", "fy", "cx", "cy")]
                dist = intr.get("dist", [0.0] * 5)
                if not isinstance(dist, list) or len(dist) not in (4, 5):
                    raise ctx.err(f"{ip}.dist", "[k1, k2, p1, p2] or [k1, k2, p1, p2, k3]", _got(dist))
                d = [ctx.number(x, f"{ip}.dist[{j}]") for j, x in enumerate(dist)]
                sensor.intrinsics = np.array(vals + d + [0.0] * (5 - len(d)))
        else:
            sensor.tip = (ctx.vector(s["tip"], 3, f"{path}.tip") * ctx.scale
                          if "tip" in s else np.zeros(3))
        out[name] = sensor
    return out


def _unit_name(ctx: _Ctx) -> str:
    return {1e-3: "mm", 1.0: "m"}.get(ctx.scale, "length unit")


def _targets(ctx: _Ctx, v) -> dict[str, Target]:
    v = ctx.mapping(v, "targets", what="a mapping of target names to {kind, frame, ...}")
    allowed = {
        "point": ("kind", "frame", "position"),
        "checkerboard": ("kind", "frame", "rows", "cols", "square"),
        "wires": ("kind", "frame", "wires"),
        "sphere": ("kind", "frame", "radius", "position"),
    }
    out: dict[str, Target] = {}
    for name, g in v.items():
        if not isinstance(name, str) or not name.strip():
            raise ctx.err(f"targets.{_fmt_key(name)}", "a target name (non-empty string)", _got(name))
        path = f"targets.{name}"
        g = ctx.mapping(g, path, what="a mapping {kind, frame, ...}")
        g = without_detect_settings(ctx.file, path, g)  # the optional detect: key (pipeline.py)
        kind = ctx.require(g, "kind", path, "one of point, checkerboard, wires, sphere")
        if not isinstance(kind, str) or kind not in allowed:
            raise ctx.err(f"{path}.kind", "one of point, checkerboard, wires, sphere", _got(kind))
        ctx.mapping(g, path, allowed[kind])
        frame = ctx.string(ctx.require(g, "frame", path, "a frame name"), f"{path}.frame",
                           "a frame name (non-empty string)")
        target = Target(name=name, kind=kind, frame=frame)
        if kind in ("point", "sphere"):
            if "position" in g:
                target.position = ctx.vector(g["position"], 3, f"{path}.position") * ctx.scale
        if kind == "sphere":
            target.radius = ctx.length(
                ctx.require(g, "radius", path, f"the sphere radius ({_unit_name(ctx)}, > 0)"),
                f"{path}.radius", positive=True,
                what=f"the sphere radius ({_unit_name(ctx)}, a number > 0)")
        elif kind == "checkerboard":
            target.rows = ctx.integer(ctx.require(g, "rows", path, "an integer >= 2"),
                                      f"{path}.rows", minimum=2,
                                      what="a count of inner corners (integer >= 2)")
            target.cols = ctx.integer(ctx.require(g, "cols", path, "an integer >= 2"),
                                      f"{path}.cols", minimum=2,
                                      what="a count of inner corners (integer >= 2)")
            target.square = ctx.length(ctx.require(g, "square", path, "a number > 0"),
                                       f"{path}.square", positive=True)
        elif kind == "wires":
            wp = f"{path}.wires"
            ws = ctx.require(g, "wires", path, "a list of wires [[x,y,z],[x,y,z]]")
            if not isinstance(ws, list) or not ws:
                raise ctx.err(wp, "a non-empty list of wires [[x,y,z],[x,y,z]]", _got(ws))
            arr = np.empty((len(ws), 2, 3))
            for k, w in enumerate(ws):
                if not isinstance(w, list) or len(w) != 2:
                    raise ctx.err(f"{wp}[{k}]", "a wire as two points [[x,y,z],[x,y,z]]", _got(w))
                for e in range(2):
                    arr[k, e] = ctx.vector(w[e], 3, f"{wp}[{k}][{e}]")
                if np.array_equal(arr[k, 0], arr[k, 1]):
                    raise ctx.err(f"{wp}[{k}]", "two distinct points", _Shown("the same point twice"))
            target.wires = arr * ctx.scale
        out[name] = target
    return out


def _observations(ctx: _Ctx, root: Path, v, sensors: dict[str, Sensor],
                  targets: dict[str, Target]) -> list[Observation]:
    # An empty list is allowed: a cell of pose streams alone (tracker-robot AX = YB) has no
    # image observations; its pose-chain factors come from the transforms (DESIGN.md section 5).
    if not isinstance(v, list):
        raise ctx.err("observations", "a list of {sensor, target, file, ...} (may be [])", _got(v))
    every = ("sensor", "target", "file", "sigma_px", "sigma_elevation", "sigma",
             "sigma_radius_px")
    out: list[Observation] = []
    for i, item in enumerate(v):
        path = f"observations[{i}]"
        item = ctx.mapping(item, path, every, what="a mapping {sensor, target, file, ...}")
        sname = ctx.string(ctx.require(item, "sensor", path, "a sensor name"), f"{path}.sensor",
                           "a sensor name")
        if sname not in sensors:
            raise ctx.err(f"{path}.sensor", "a sensor declared under sensors"
                          + (f" ({', '.join(sensors)})" if sensors else " (none are)"), sname)
        tname = ctx.string(ctx.require(item, "target", path, "a target name"), f"{path}.target",
                           "a target name")
        if tname not in targets:
            raise ctx.err(f"{path}.target", "a target declared under targets"
                          + (f" ({', '.join(targets)})" if targets else " (none are)"), tname)
        sensor, target = sensors[sname], targets[tname]
        kind = _PAIRS.get((sensor.kind, target.kind))
        if kind is None:
            raise ctx.err(path, f"a sensor+target pair of kinds {_PAIRS_TEXT}",
                          _Shown(f"{sensor.kind}+{target.kind} (sensor {sname!r}, target {tname!r})"))
        ctx.mapping(item, path, _OBS_KEYS[kind])
        rel = ctx.string(ctx.require(item, "file", path, "a CSV file name"), f"{path}.file",
                         "a CSV file name")
        sigma_px, est_px = 0.0, None
        if kind != "point_pair":
            sigma_px, est_px = ctx.noise(
                ctx.require(item, "sigma_px", path, "a number > 0 (pixels), or estimate"),
                f"{path}.sigma_px", unit="pixels", to_si=1.0, default=ESTIMATE_START["px"])
        sig_el = DEFAULT_SIGMA_ELEVATION_M
        if "sigma_elevation" in item:
            ctx.no_estimate(item["sigma_elevation"], f"{path}.sigma_elevation",
                            f"a number > 0 ({_unit_name(ctx)}): the beam thickness is stated, "
                            "not estimated")
            sig_el = ctx.length(item["sigma_elevation"], f"{path}.sigma_elevation", positive=True)
        sig, est_sig = DEFAULT_POINT_PAIR_SIGMA_M, None
        if "sigma" in item:
            sig, est_sig = ctx.noise(item["sigma"], f"{path}.sigma", unit=_unit_name(ctx),
                                     to_si=ctx.scale, default=ESTIMATE_START["point_pair"])
        sig_r, est_r = None, None
        if "sigma_radius_px" in item:
            sig_r, est_r = ctx.noise(item["sigma_radius_px"], f"{path}.sigma_radius_px",
                                     unit="pixels", to_si=1.0, default=ESTIMATE_START["px"])
        tab = _read_table(root, rel, ctx, f"{path}.file")
        t = tab.floats("t")
        uv = corner = wire = None
        if kind != "point_pair":
            uv = np.stack([tab.floats("u"), tab.floats("v")], axis=1)
        if kind == "corner":
            n = target.rows * target.cols
            corner = tab.indices("corner", n, f"corner index of the {target.rows}x{target.cols} "
                                 f"board {tname!r}")
        if kind == "us_wire":
            wire = tab.indices("wire", len(target.wires), f"wire index of target {tname!r}")
        radius_px = _circle_radii(tab, sensor, target) if kind == "us_sphere" else None
        line = np.asarray(tab.lines, dtype=np.int64)
        _check_unique(tab, t, corner if corner is not None else wire,
                      "corner" if corner is not None else "wire")
        out.append(Observation(index=i, sensor=sname, target=tname, file=rel, kind=kind, t=t,
                               uv=uv, corner=corner, wire=wire, line=line, sigma_px=sigma_px,
                               sigma_elevation=sig_el, sigma=sig, radius_px=radius_px,
                               sigma_radius_px=sigma_px if sig_r is None else sig_r,
                               estimate_sigma_px=est_px, estimate_sigma=est_sig,
                               estimate_sigma_radius_px=est_r))
    return out


def _circle_radii(tab: _Table, sensor: Sensor, target: Target) -> np.ndarray:
    """Column ``r`` of a sphere observation: circle radii in pixels along u, each > 0; with the
    spacing known, none may exceed the sphere's radius by SPHERE_CIRCLE_MAX_RATIO."""
    r = tab.floats("r")
    bad = ~(r > 0)
    if bad.any():
        k = int(np.argmax(bad))
        raise InputError(tab.file, f"line {tab.lines[k]}, column r",
                         "a circle radius in pixels > 0", _Shown(repr(float(r[k]))))
    if sensor.pixel_spacing is not None:
        limit = SPHERE_CIRCLE_MAX_RATIO * target.radius / sensor.pixel_spacing[0]
        big = r > limit
        if big.any():
            k = int(np.argmax(big))
            raise InputError(tab.file, f"line {tab.lines[k]}, column r",
                             f"a circle radius of at most {limit:.1f} px (the radius of "
                             f"sphere {target.name!r} is "
                             f"{target.radius / sensor.pixel_spacing[0]:.1f} px along u)",
                             _Shown(repr(float(r[k]))))
    return r


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_IMAGES_WHAT = ("a folder of PNG images named by timestamp (e.g. 12.345.png) or a PLUS sequence "
                "metafile (.mha), as a path relative to the dataset directory")


#: The image folders whose PNG signatures were checked (path, mtime, names): the last few.
_CHECKED_IMAGE_FOLDERS: list = []


def _images(ctx: _Ctx, root: Path, v) -> Path:
    """``images:``: a folder holding PNGs whose names are timestamps in seconds, or a PLUS
    sequence metafile (``.mha``, a MetaImage header first). Only checked to exist and look
    right; the image pipelines read it."""
    rel = ctx.string(v, "images", _IMAGES_WHAT)
    if Path(rel).is_absolute():
        raise ctx.err("images", _IMAGES_WHAT, _Shown(f"{rel!r}, an absolute path"))
    p = root / rel
    if not p.exists():
        raise ctx.err("images", _IMAGES_WHAT, _Shown(f"{rel!r}, which does not exist"))
    if p.is_dir():
        # names, not Paths (their sort order within one folder is the names'), and the
        # directory entries' own file type (no stat per frame)
        with os.scandir(p) as entries:
            pngs = sorted(e.name for e in entries
                          if os.path.splitext(e.name)[1].lower() == ".png" and e.is_file())
        if not pngs:
            raise ctx.err("images", _IMAGES_WHAT, _Shown(f"{rel!r}, a folder without PNG files"))
        # a folder whose listing this process has already checked is not read again (the
        # detection loads its dataset twice: 3,000 signatures cost 80 ms a load)
        seen = (str(p.resolve()), os.stat(p).st_mtime_ns, tuple(pngs))
        if seen in _CHECKED_IMAGE_FOLDERS:
            return p
        for name in pngs:
            try:
                ok = math.isfinite(float(os.path.splitext(name)[0]))
            except ValueError:
                ok = False
            if not ok:
                raise ctx.err("images", "PNG files named by their timestamp in seconds "
                              "(e.g. 12.345.png)", _Shown(f"{rel}/{name}"))
            with open(os.path.join(p, name), "rb") as fh:  # the signature only
                magic = fh.read(len(PNG_SIGNATURE))
            if magic != PNG_SIGNATURE:
                raise InputError(f"{rel}/{name}", "images",
                                 "a PNG image (file signature 89 50 4E 47 0D 0A 1A 0A)",
                                 _Shown("a file that is not a PNG image"))
        _CHECKED_IMAGE_FOLDERS.append(seen)
        del _CHECKED_IMAGE_FOLDERS[:-4]
        return p
    if not p.name.lower().endswith(".mha"):
        raise ctx.err("images", _IMAGES_WHAT, _Shown(f"{rel!r}, neither a folder nor a .mha file"))
    try:
        with open(p, "rb") as fh:
            head = fh.read(64)
    except OSError as e:
        raise ctx.err("images", f"{_IMAGES_WHAT} (readable)", _Shown(e.strerror or str(e))) from None
    if not head.lstrip().startswith(b"ObjectType"):
        raise ctx.err("images", "a sequence metafile starting with a MetaImage header "
                      "('ObjectType = Image')", _Shown(f"{rel!r}, which does not"))
    return p


def _check_unique(tab: _Table, t: np.ndarray, idx: np.ndarray | None, idx_name: str) -> None:
    """Refuse a repeated row key: (t, corner), (t, wire), or t alone."""
    if idx is None:
        order = np.argsort(t, kind="stable")
        dup = np.flatnonzero(np.diff(t[order]) == 0)
    else:
        order = np.lexsort((idx, t))
        dup = np.flatnonzero((np.diff(t[order]) == 0) & (np.diff(idx[order]) == 0))
    if dup.size:
        a, b = sorted((tab.lines[order[dup[0]]], tab.lines[order[dup[0] + 1]]))
        what = "t" if idx is None else f"t and {idx_name}"
        raise InputError(tab.file, f"line {b}", f"each {what} once (line {a} has the same {what})",
                         _Shown(f"t = {float(t[order[dup[0]]])!r}" + ("" if idx is None else
                                f", {idx_name} = {int(idx[order[dup[0]]])}")))


def _check_length_unit(unit: str, scale: float, edges: list[Edge],
                       targets: dict[str, Target]) -> None:
    """Refuse a ``length_unit`` that the numbers contradict, naming the file whose numbers do.

    Each pose stream by itself: its median distance (``|p|`` over its samples, file units;
    the median, so that a few outlier rows do not decide) below MM_DATASET_MIN_EXTENT in a
    ``mm`` dataset (metres), above M_DATASET_MAX_EXTENT in an ``m`` one (millimetres). Each
    known translation and known point position by itself above M_DATASET_MAX_EXTENT in an
    ``m`` dataset. A known value may legitimately be small (an identity, a few mm of hand-eye
    offset), so in a ``mm`` dataset only the largest translation of all (streams, known
    values, points) is held to MM_DATASET_MIN_EXTENT. Translations that are all zero (or
    absent) say nothing about the unit and pass; pixels, sigmas and target geometry are not
    looked at. One vectorised norm per stream."""
    dist = {}  # stream file -> median distance, file units
    for e in edges:
        if e.kind != "stream" or e.stream.prior_of is not None or not e.stream.p.size:
            continue
        n = np.linalg.norm(e.stream.p, axis=1) / scale
        if np.any(n > 0):
            dist[e.stream.file] = (e, float(np.median(n)))
    others = sorted(dist.values(), key=lambda x: -x[1])

    def contrast(file):
        rest = [(o.stream.file, d) for o, d in others if o.stream.file != file]
        return f"; {rest[0][0]} has {rest[0][1]:.4g}" if rest else ""

    for e, d in dist.values():
        where = f"{e.stream.file} ({e.parent} -> {e.child})"
        if unit == "mm" and d < MM_DATASET_MIN_EXTENT:
            raise InputError(e.stream.file, "length_unit",
                             f"mm lengths (the median distance of {where} is {d:.3g}, which "
                             f"would keep {e.child} within {MM_DATASET_MIN_EXTENT:g} mm of "
                             f"{e.parent}{contrast(e.stream.file)}: are these metres?)")
        if unit == "m" and d > M_DATASET_MAX_EXTENT:
            raise InputError(e.stream.file, "length_unit",
                             f"m lengths (the median distance of {where} is {d:.6g}, which "
                             f"would put {e.child} {d:.0f} m from {e.parent}"
                             f"{contrast(e.stream.file)}: are these millimetres?)")
    fixed = []  # (field, |p| in file units) of known translations and points
    for e in edges:
        if e.kind == "known" and e.p is not None:
            fixed.append((f"transforms[{e.index}].value.translation", e.p))
        elif e.kind == "stream" and e.stream.prior_of is not None:
            fixed.append((f"{e.stream.file.split('(')[-1].rstrip(')')}.value.translation",
                          e.stream.p[0]))
    fixed += [(f"targets.{name}.position", g.position) for name, g in targets.items()
              if g.position is not None]
    for field, p in fixed:
        n = float(np.linalg.norm(p)) / scale
        if unit == "m" and n > M_DATASET_MAX_EXTENT:
            raise InputError(DATASET_FILE, field,
                             f"m lengths, as length_unit says (this one is {n:.6g}, which would "
                             f"put it {n:.0f} m from its frame's origin: are these millimetres?)")
    largest = max([d for _, d in dist.values()]
                  + [float(np.linalg.norm(p)) / scale for _, p in fixed], default=0.0)
    if unit == "mm" and 0.0 < largest < MM_DATASET_MIN_EXTENT:
        raise InputError(DATASET_FILE, "length_unit",
                         f"mm lengths (the largest translation in the data is {largest:.3g}, which "
                         f"would make the cell {largest:.2g} mm across: are these metres?)")


def _rotvec_angle_axis(R: np.ndarray):
    """(N, 3, 3) -> angle (N,) in [0, pi] and unit axis (N, 3) (SciPy's rotation vector)."""
    from scipy.spatial.transform import Rotation

    rv = Rotation.from_matrix(R).as_rotvec()
    th = np.linalg.norm(rv, axis=1)
    return th, rv / np.maximum(th, 1e-300)[:, None]


def _screw_invariants(R: np.ndarray, p: np.ndarray, i: np.ndarray, j: np.ndarray):
    """Angle theta (rad) and pitch d = t . n (m) of the relative motions
    ``T_i^-1 T_j = (R_rel, t)`` with screw axis n (theta in [0, pi]).

    Both are invariant under conjugation (``X A X^-1`` has A's angle and pitch: with
    ``n' = R_X n``, ``t' = R_X t + (I - R') p_X`` and ``n'^T (I - R') = 0``) and under
    inversion, and the body-frame relative motion ``T_i^-1 T_j`` is conjugate to the
    spatial one ``T_j T_i^-1``. So two streams that close one loop through fixed edges
    (``S1(t) = C2^-1 S2(t)^-1 C1^-1``, whatever the edges' directions) give the same angle and
    pitch for every pair of common times (Chen's screw congruence, as hand-eye solvers use)."""
    Rr = np.einsum("nji,njk->nik", R[i], R[j])
    t = np.einsum("nji,nj->ni", R[i], p[j] - p[i])
    th, n = _rotvec_angle_axis(Rr)
    return th, np.einsum("ni,ni->n", t, n)


def _reorder_quaternions(R: np.ndarray, shift: int) -> np.ndarray:
    """The rotations a stream would have with its quaternion columns read ``shift`` places
    further: q_true = roll(q_read, shift) in (w, x, y, z) order (+1: the file holds x, y, z, w
    under a w, x, y, z header; -1: the other way round)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()[:, [3, 0, 1, 2]]  # w, x, y, z
    return quat_wxyz_to_matrix(np.roll(q, shift, axis=1))


def _loop_pairs(edges: list[Edge]) -> list[tuple[Edge, Edge]]:
    """Pairs of measured streams that close one loop whose other edges are all fixed
    (unknown or known; a per-sample unknown is not fixed): their ends lie in the same two
    components of the graph of fixed edges."""
    parent: dict[str, str] = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            a = parent[a]
        return a

    for e in edges:
        if e.kind in ("unknown", "known"):
            parent[find(e.parent)] = find(e.child)
    streams = [e for e in edges if e.kind == "stream" and e.stream.prior_of is None
               and len(e.stream.t) >= 3 and find(e.parent) != find(e.child)]
    out = []
    for k, a in enumerate(streams):
        for b in streams[k + 1:]:
            if {find(a.parent), find(a.child)} == {find(b.parent), find(b.child)}:
                out.append((a, b))
    return out


def _check_quaternion_order(edges: list[Edge], columns: dict[str, list[str]]) -> None:
    """Refuse quaternion columns whose header does not match the data (``qw,qx,qy,qz`` over
    x, y, z, w values, or the other way round), naming the file.

    A reordering of a stream's quaternion columns is an orthogonal map of the unit
    quaternions: it keeps every angle between samples, so the stream stays exactly as smooth as
    it was and its own samples cannot tell (nor can "w is never the largest": a flange pointing
    down has w near 0 in every sample). What it breaks is the screw axis of each relative
    motion, and with it the pitch (see _screw_invariants). For every pair of streams in one
    loop through fixed edges (_loop_pairs), at up to QUAT_CHECK_SAMPLES common times, the
    median pitch mismatch over sample pairs of angle QUAT_CHECK_ANGLE_DEG is computed for
    each stream read as its header says and read with the columns rolled by one place either
    way; refused when a rolled reading fits QUAT_CHECK_RATIO times better and the header's
    misses by more than QUAT_CHECK_MIN_MISMATCH_M. Streams in no such loop (a still phantom, a
    PLUS recording) are not judged here; their misread rotations show only in the solve."""
    lo, hi = np.radians(QUAT_CHECK_ANGLE_DEG)
    for a, b in _loop_pairs(edges):
        ta, tb = a.stream.t, b.stream.t
        from factorcal.frames import matched_sample

        k = matched_sample(tb, ta)  # common times, as observations match samples
        ia, ib = np.flatnonzero(k >= 0), k[k >= 0]
        if len(ia) < 3:
            continue
        pick = np.unique(np.linspace(0, len(ia) - 1, min(QUAT_CHECK_SAMPLES, len(ia))).astype(int))
        ia, ib = ia[pick], ib[pick]
        I, J = np.triu_indices(len(ia), 1)
        inv = {}
        for name, e, idx in (("a", a, ia), ("b", b, ib)):
            for shift in (0, 1, -1):
                R = e.stream.R[idx] if shift == 0 else _reorder_quaternions(e.stream.R[idx], shift)
                inv[name, shift] = _screw_invariants(R, e.stream.p[idx], I, J)
        th_a, th_b = inv["a", 0][0], inv["b", 0][0]
        use = (th_a > lo) & (th_a < hi) & (th_b > lo) & (th_b < hi)
        if use.sum() < QUAT_CHECK_MIN_PAIRS:
            continue
        if np.degrees(np.median(np.abs(th_a - th_b)[use])) > QUAT_CHECK_ANGLE_AGREE_DEG:
            continue  # not one rigid loop after all (or not time-aligned): nothing to judge
        miss = {(sa, sb): float(np.median(np.abs(inv["a", sa][1] - inv["b", sb][1])[use]))
                for sa in (0, 1, -1) for sb in (0, 1, -1)}
        (sa, sb), best = min(miss.items(), key=lambda kv: kv[1])
        stated = miss[0, 0]
        if (sa, sb) == (0, 0) or stated <= QUAT_CHECK_MIN_MISMATCH_M or \
                best * QUAT_CHECK_RATIO > stated:
            continue
        bad = [(e, sh) for e, sh in ((a, sa), (b, sb)) if sh != 0]
        e, shift = bad[0]
        other = b if e is a else a
        header = columns[e.stream.file]
        names = [header[c] for c in ("qw", "qx", "qy", "qz")]
        canon = ("qw", "qx", "qy", "qz")
        fixed = {names[c]: canon[(c + shift) % 4] for c in range(4)}
        new_header = ",".join(fixed.get(h, h) for h in header["_header"])
        also = f"; {bad[1][0].stream.file} too" if len(bad) > 1 else ""
        raise InputError(
            e.stream.file, f"line 1, columns {','.join(names)}",
            f"quaternion columns as the header names them, whose rotations close the loop "
            f"with {other.stream.file}",
            Finding(f"the columns look swapped: read as "
                    f"{','.join(fixed[n] for n in names)} the screw pitches of "
                    f"{int(use.sum())} relative motions agree to {best * 1e3:.3g} mm, read as "
                    f"named they miss by {stated * 1e3:.3g} mm (medians){also}; fix the header "
                    f"to {new_header}"))


# --------------------------------------------------------------------------------------------
# entry point
# --------------------------------------------------------------------------------------------


def dataset_dir(path: str | Path) -> Path:
    """The dataset directory ``path`` names: the directory itself, or its ``dataset.yaml``.

    Any other path is refused (InputError): a file that is not ``dataset.yaml`` (issue 12:
    ``calibrate some_dir/robot.csv`` used to calibrate ``some_dir`` without a word), a path
    that does not exist."""
    path = Path(path)
    if path.is_file():
        if path.name == DATASET_FILE:
            return path.parent
        hint = (f" of the dataset in {path.parent}: give that folder (or its {DATASET_FILE})"
                if (path.parent / DATASET_FILE).is_file() else "")
        raise InputError(str(path), "path", f"a dataset directory holding {DATASET_FILE} (or "
                         f"that {DATASET_FILE} itself)", Finding(f"this is a file{hint}"))
    if not path.is_dir():
        raise InputError(str(path), "path", f"a dataset directory holding {DATASET_FILE}",
                         _Shown("no such directory" if not path.exists() else "not a directory"))
    return path


def load_dataset(path: str | Path) -> Dataset:
    """Read and validate a ``factorcal-dataset/1`` directory; everything comes back in SI.

    ``path`` is the dataset directory (or its ``dataset.yaml``; any other file is refused, see
    :func:`dataset_dir`). Raises InputError on any bad input, naming the file, the field and
    what was expected.
    """
    path = dataset_dir(path)
    yml = path / DATASET_FILE
    if not yml.is_file():
        raise InputError(str(yml), "file", f"a {DATASET_FILE} in the dataset directory",
                         _Shown("no such file"))
    ctx = _Ctx(DATASET_FILE)
    doc = _load_yaml(yml, DATASET_FILE)
    if not isinstance(doc, dict):
        raise ctx.err("top level", "a mapping with format, length_unit, transforms, sensors, "
                      "targets, observations",
                      _Shown("an empty file") if doc is None else _got(doc))
    fmt = ctx.require(doc, "format", "", repr(FORMAT))
    if fmt != FORMAT:
        raise ctx.err("format", repr(FORMAT), _got(fmt))
    ctx.mapping(doc, "", _TOP_KEYS)
    unit = ctx.require(doc, "length_unit", "", "mm or m")
    if not isinstance(unit, str) or unit not in UNIT_SCALE:
        raise ctx.err("length_unit", "mm or m", _got(unit))
    ctx.scale = UNIT_SCALE[unit]
    name = description = None
    if "name" in doc:
        name = ctx.string(doc["name"], "name", "a string")
    if "description" in doc:
        if not isinstance(doc["description"], str):
            raise ctx.err("description", "a string", _got(doc["description"]))
        description = doc["description"]
    for key in ("transforms", "sensors", "targets", "observations"):
        ctx.require(doc, key, "", {"transforms": "a non-empty list", "observations":
                                   "a list (may be [])"}.get(key, "a mapping (may be {})"))
    edges = _transforms(ctx, path, doc["transforms"])
    sensors = _sensors(ctx, doc["sensors"])
    targets = _targets(ctx, doc["targets"])
    frames = {e.parent for e in edges} | {e.child for e in edges}
    for kind, items in (("sensors", sensors), ("targets", targets)):
        for n, item in items.items():
            if item.frame not in frames:
                raise ctx.err(f"{kind}.{n}.frame", "a frame that some entry of transforms joins",
                              item.frame)
    observations = _observations(ctx, path, doc["observations"], sensors, targets)
    images = _images(ctx, path, doc["images"]) if "images" in doc else None
    _check_length_unit(unit, ctx.scale, edges, targets)
    _check_quaternion_order(edges, ctx.stream_columns)
    return Dataset(path=path, length_unit=unit, scale=ctx.scale, edges=edges, sensors=sensors,
                   targets=targets, observations=observations, name=name, description=description,
                   images=images)
