"""Export a ``factorcal-result/1`` file (DESIGN §7) to the formats other tools load.

One writer per format turns the loaded result into the text of one file; :func:`export` picks the
writer, the transform and the output path and writes atomically (temporary file in the same
folder, then ``os.replace``). Every outside convention is converted here and only here:

=================  ===========================================================================
format             what is written
=================  ===========================================================================
``plus``           PLUS toolkit ``<CoordinateDefinitions><Transform From="Image" To="Probe"
                   Matrix=... Error=... Date=.../>``: ``Matrix = T_probe_image @ diag(s_u, s_v,
                   1, 1)`` in mm (the pixel scale inside, as PLUS expects), so that ``Matrix @
                   [u, v, 0, 1]`` is the pixel's point in the probe (marker) frame.
``easy_handeye``   ROS 1 easy_handeye calibration YAML (``~/.ros/easy_handeye/<namespace>.yaml``):
                   ``parameters`` and ``transformation: {x, y, z, qx, qy, qz, qw}`` in metres,
                   the pose of ``tracking_base_frame`` in ``robot_effector_frame`` (eye on hand)
                   or in ``robot_base_frame`` (eye on base), as easy_handeye publishes it.
``easy_handeye2``  ROS 2 easy_handeye2 ``.calib``: ``parameters`` (name, calibration_type, ...)
                   and ``transform: {translation: {x, y, z}, rotation: {x, y, z, w}}``, metres.
``ros1``           ROS 1 launch XML: one ``tf2_ros static_transform_publisher`` node, ``args="x
                   y z qx qy qz qw parent child"`` (metres): T_parent_child.
``ros2``           ROS 2 Python launch file: ``launch_ros.actions.Node(package="tf2_ros",
                   executable="static_transform_publisher", arguments=["--x", ..., "--frame-id",
                   parent, "--child-frame-id", child])`` (metres): T_parent_child.
``urdf``           a minimal ``<robot>``: the two links and one fixed joint whose ``<origin xyz
                   rpy>`` (metres, rad; URDF's fixed-axis ``R = Rz(yaw) Ry(pitch) Rx(roll)``) is
                   T_parent_child.
``itk``            ITK / 3D Slicer ``#Insight Transform File V1.0``, ``AffineTransform_double_3_3``
                   in mm holding the INVERSE, T_child_parent (see :func:`to_itk`).
``json``           every transform (matrix, translation, quaternion_wxyz, std, covariance,
                   parent, child), the length unit, pixel spacings, intrinsics, points.
=================  ===========================================================================

Covariances go into the file where the format has room for them (``json``) and into comments
where it has none (all the others: none of those tools reads a pose covariance).

Frame names. A result names each transform ``T_<parent>_<child>`` and frame names may contain
``_`` (``T_flange_probe_marker``), so the split is resolved against the other transforms of the
same result (the split whose frames recur elsewhere wins), then against factorcal's usual frame
names. A transform entry that carries ``parent`` / ``child`` keys is taken as it says. Output
names default to factorcal's frame names (PLUS: ``Image`` / ``Probe``); ``frame_names`` renames
them: ``{"flange": "tool0", "base": "base_link"}``.
"""

from __future__ import annotations

import inspect
import json
import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np
import yaml

from .errors import InputError
from .lie import skew
from .result import RESULT_FORMAT, write_atomic

#: Length units of a result file, as (units per metre): converting divides, which keeps 1804.5 mm
#: as 1.8045 m instead of 1.8045000000000002.
PER_M = {"mm": 1000.0, "m": 1.0}
#: Largest deviation of R^T R from I (and of det R from 1) accepted in a result's matrix.
ORTHONORMAL_TOLERANCE = 1e-6
#: Significant digits written (the result itself holds 12; 15 keeps unit conversions exact-looking
#: and loses nothing: 1e-15 relative).
DIGITS = 15
#: Usual factorcal frame names (DESIGN §3), used only to break a tie in splitting a name.
KNOWN_FRAMES = frozenset({
    "base", "base1", "base2", "world", "flange", "flange1", "flange2", "tool", "camera",
    "tracker", "marker", "probe", "probe_marker", "phantom", "phantom_marker", "image", "board",
    "target", "wires", "cross", "pointer", "stylus",
})
#: A child frame whose name matches this is taken as an ultrasound image frame.
IMAGE_FRAME = re.compile(r"image|img|bmode|b_mode|ultrasound|^us$", re.IGNORECASE)
#: Frames read as a robot's end effector / base when easy_handeye's roles are worked out.
EFFECTOR_FRAME = re.compile(r"flange|tool|effector|gripper|hand|wrist|tcp|^ee($|_)", re.I)
BASE_FRAME = re.compile(r"base|world|root", re.IGNORECASE)
#: A tracking system's own frame (the tracking base of easy_handeye).
TRACKING_FRAME = re.compile(r"camera|cam|tracker|eye|sensor", re.IGNORECASE)


# --- the loaded result -------------------------------------------------------------------------


@dataclass
class Pose:
    """One transform of a result: ``T`` (4x4, result unit) is T_parent_child; ``cov`` the 6x6
    covariance of delta in T = T_est * Exp(delta), [rot (rad); trans (result unit)], child axes,
    or None when the result has none."""

    name: str
    parent: str
    child: str
    T: np.ndarray
    cov: np.ndarray | None

    @property
    def R(self) -> np.ndarray:
        return self.T[:3, :3]

    @property
    def t(self) -> np.ndarray:
        return self.T[:3, 3]


class Result:
    """A ``factorcal-result/1`` document, checked, with its frames resolved.

    ``doc``: the parsed YAML; ``file``: the name shown in error messages.
    """

    def __init__(self, doc, file: str = "result.yaml"):
        self.file = str(file)
        if not isinstance(doc, dict):
            raise InputError(self.file, "(top level)", f"a {RESULT_FORMAT} mapping",
                             type(doc).__name__)
        if doc.get("format") != RESULT_FORMAT:
            raise InputError(self.file, "format", RESULT_FORMAT, doc.get("format"))
        unit = doc.get("length_unit")
        if unit not in PER_M:
            raise InputError(self.file, "length_unit", "mm or m", unit)
        transforms = doc.get("transforms")
        if not isinstance(transforms, dict):
            raise InputError(self.file, "transforms", "a mapping of T_<parent>_<child> entries",
                             transforms)
        self.doc = doc
        self.unit = unit
        self.per_m = PER_M[unit]
        self.frames = _resolve_frames(transforms, self.file)
        self.poses = {name: self._pose(name, e) for name, e in transforms.items()}
        self.spacing = {}
        spacing = doc.get("pixel_spacing") or {}
        if not isinstance(spacing, dict):
            raise InputError(self.file, "pixel_spacing", "a mapping sensor: {value, std}", spacing)
        for sensor, e in spacing.items():
            field = f"pixel_spacing.{sensor}"
            if not isinstance(e, dict):
                raise InputError(self.file, field, "a mapping {value, std}", e)
            value = _array(self.file, f"{field}.value", e.get("value"), (2,))
            std = _array(self.file, f"{field}.std", e.get("std", [0.0, 0.0]), (2,))
            if np.any(value <= 0):
                raise InputError(self.file, f"{field}.value", "two positive spacings",
                                 value.tolist())
            self.spacing[sensor] = (value, std, e)

    def length(self, x, unit: str):
        """Lengths ``x`` (result unit) in ``unit`` (mm or m), by one exact multiply or divide."""
        x = np.asarray(x, dtype=float)
        r = PER_M[unit] / self.per_m
        return x * r if r >= 1 else x / (1.0 / r)

    def factor(self, unit: str) -> float:
        """Multiplier from the result's length unit to ``unit``."""
        return PER_M[unit] / self.per_m

    def _pose(self, name, e) -> Pose:
        field = f"transforms.{name}"
        if not isinstance(e, dict):
            raise InputError(self.file, field, "a mapping with matrix and covariance", e)
        T = _array(self.file, f"{field}.matrix", e.get("matrix"), (4, 4))
        R = T[:3, :3]
        off = max(np.abs(R.T @ R - np.eye(3)).max(), abs(np.linalg.det(R) - 1.0))
        if off > ORTHONORMAL_TOLERANCE or np.abs(T[3] - [0, 0, 0, 1]).max() > 0:
            raise InputError(self.file, f"{field}.matrix",
                             "a rigid 4x4 matrix (orthonormal rotation, last row 0 0 0 1)",
                             f"rotation off by {off:.2g}")
        cov = None
        if e.get("covariance") is not None:
            cov = _array(self.file, f"{field}.covariance", e["covariance"], (6, 6))
        parent, child = self.frames[name]
        return Pose(name, parent, child, T, cov)

    # -- choosing what to export --

    def image_poses(self) -> list[str]:
        """Transforms into an ultrasound image frame: a pixel_spacing entry's ``frame`` when the
        result names it, else a child frame named like an image (``image``, ``img``, ...)."""
        frames = {e.get("frame") for _, _, e in self.spacing.values() if isinstance(e, dict)}
        frames.discard(None)
        if frames:
            return [n for n, p in self.poses.items() if p.child in frames]
        return [n for n, p in self.poses.items() if IMAGE_FRAME.search(p.child)]

    def tracking_poses(self) -> list[str]:
        """Transforms with a camera / tracker frame at one end (hand-eye, tracker-to-robot)."""
        return [n for n, p in self.poses.items()
                if TRACKING_FRAME.search(p.child) or TRACKING_FRAME.search(p.parent)]

    def pick(self, transform: str | None, fmt: str, prefer=("image", "tracking")) -> Pose:
        """The transform to export: the one named, else the only one, else the only one of the
        first kind in ``prefer`` that has exactly one: ``image`` (into the ultrasound image
        frame, when the result has a pixel spacing), ``tracking`` (a camera / tracker frame)."""
        if transform is not None:
            if transform not in self.poses:
                raise InputError(self.file, "transform",
                                 f"one of {', '.join(self.poses) or '(none)'}", transform)
            return self.poses[transform]
        if len(self.poses) == 1:
            return next(iter(self.poses.values()))
        for kind in prefer:
            names = (self.image_poses() if self.spacing else []) if kind == "image" \
                else self.tracking_poses()
            if len(names) == 1:
                return self.poses[names[0]]
        raise InputError(self.file, "transform",
                         f"--transform naming the one to export as {fmt} "
                         f"(one of {', '.join(self.poses) or '(none)'})", None)


def load_result(path) -> Result:
    """Read and check a ``result.yaml``; InputError (naming the field) when it is not one."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(str(path), "(file)", "a readable factorcal-result/1 file",
                         err.strerror) from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as err:
        raise InputError(str(path), "(file)", "YAML", str(err).splitlines()[0]) from None
    return Result(doc, str(path))


def _array(file, field, value, shape) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        a = None
    if a is None or a.shape != shape or not np.all(np.isfinite(a)):
        raise InputError(file, field, f"{'x'.join(map(str, shape))} finite numbers", value)
    return a


def _splits(name: str) -> list[tuple[str, str]]:
    if not name.startswith("T_"):
        return []
    body = name[2:]
    return [(body[:i], body[i + 1:]) for i, c in enumerate(body)
            if c == "_" and 0 < i < len(body) - 1]


def _resolve_frames(transforms: dict, file: str) -> dict[str, tuple[str, str]]:
    """(parent, child) of every transform name (see the module docstring)."""
    out, cands = {}, {}
    for name, e in transforms.items():
        if isinstance(e, dict) and isinstance(e.get("parent"), str) \
                and isinstance(e.get("child"), str):
            out[name] = (e["parent"], e["child"])
            continue
        cands[name] = _splits(str(name))
        if not cands[name]:
            raise InputError(file, f"transforms.{name}", "a name T_<parent>_<child>", name)
    for name, cs in cands.items():
        seen = {f for n, p in out.items() for f in p}
        seen |= {f for n, c in cands.items() if n != name for s in c for f in s}

        def score(s, seen=seen):
            return (sum(f in seen for f in s), sum(f in KNOWN_FRAMES for f in s))

        best = max(score(s) for s in cs)
        out[name] = [s for s in cs if score(s) == best][-1]
    return out


# --- small helpers -----------------------------------------------------------------------------


def _num(x) -> str:
    """Shortest text that reads back to the same double."""
    x = float(f"{float(x):.{DIGITS}g}")
    if x.is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(x)


def _float(x) -> float:
    """``x`` rounded to DIGITS significant digits (for YAML / JSON writers)."""
    return float(f"{float(x):.{DIGITS}g}")


def _nums(a) -> str:
    return " ".join(_num(x) for x in np.ravel(a))


def _quat_xyzw(R) -> np.ndarray:
    from scipy.spatial.transform import Rotation  # at first use: dataset.quat_wxyz_to_matrix

    q = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    return -q if q[3] < 0 else q


def _rename(frame: str, frame_names: dict | None, default: str | None = None) -> str:
    if frame_names and frame in frame_names:
        return str(frame_names[frame])
    return frame if default is None else default


def _check_frame_name(file, field, name):
    if not name or re.search(r"\s", name):
        raise InputError(file, field, "a frame name without whitespace", name)
    return name


def _cov_lines(cov, to_unit: float, unit: str) -> list[str]:
    """The covariance rows in the output unit, with the convention spelled out."""
    if cov is None:
        return ["covariance: none in the result"]
    S = np.diag([1.0] * 3 + [to_unit] * 3)
    c = S @ cov @ S
    std = np.sqrt(np.diag(c))
    return ([f"covariance (6x6) of delta in T = T_est * Exp(delta), GTSAM order "
             f"[rot_x, rot_y, rot_z (rad), t_x, t_y, t_z ({unit})], child-frame axes:"]
            + ["  " + " ".join(f"{x: .9e}" for x in row) for row in c]
            + [f"1 sigma: rotation {' '.join(f'{np.degrees(x):.4g}' for x in std[:3])} deg, "
               f"translation {' '.join(f'{x:.4g}' for x in std[3:])} {unit} (child axes)"])


def _xml_comment(lines: list[str], indent: str = "") -> str:
    body = "\n".join(f"{indent}  {ln}".rstrip() for ln in lines).replace("--", "- -")
    return f"{indent}<!--\n{body}\n{indent}-->\n"


def _hash_comment(lines: list[str]) -> str:
    return "".join(f"# {ln}".rstrip() + "\n" for ln in lines)


def _header(res: Result, pose: Pose, fmt: str) -> list[str]:
    return [f"{fmt} export of {pose.name} from {res.file} ({RESULT_FORMAT}, factorcal export)",
            f"T_{pose.parent}_{pose.child}: pose of frame '{pose.child}' in frame "
            f"'{pose.parent}' (p_{pose.parent} = T p_{pose.child})"]


# --- PLUS --------------------------------------------------------------------------------------


def image_point_covariance(pose: Pose, spacing, spacing_std, u: float, v: float,
                           to_mm: float = 1.0):
    """Point of pixel (u, v) in the parent frame (mm) and its 3x3 covariance (mm^2).

    p = R [s_u u, s_v v, 0] + t with T = T_est Exp([w; d]): dp = R (-[p_img]x w + d) + R[:, :2]
    diag(u, v) ds. The pose covariance and the spacing std are taken as independent (the result
    holds each unknown's marginal only, not their cross-covariance)."""
    R, t = pose.R, pose.t * to_mm
    s = np.asarray(spacing) * to_mm
    ds = np.asarray(spacing_std) * to_mm
    p_img = np.array([s[0] * u, s[1] * v, 0.0])
    p = R @ p_img + t
    C = np.zeros((3, 3))
    if pose.cov is not None:
        S = np.diag([1.0] * 3 + [to_mm] * 3)
        J = R @ np.hstack([-skew(p_img), np.eye(3)])
        C += J @ (S @ pose.cov @ S) @ J.T
    Js = R[:, :2] @ np.diag([u, v])
    C += Js @ np.diag(ds ** 2) @ Js.T
    return p, C


def to_plus(res: Result, transform: str | None = None, *, frame_names: dict | None = None,
            sensor: str | None = None, image_size=None, date: str | None = None) -> str:
    """PLUS ``CoordinateDefinitions`` fragment with the Image-to-Probe transform.

    ``Matrix`` = T_probe_image @ diag(s_u, s_v, 1, 1), in mm, row-major: ``Matrix @ [u, v, 0,
    1]`` is pixel (u, v)'s point in the probe frame (From = the transform's child, default name
    ``Image``; To = its parent, default ``Probe``). ``Error`` = sqrt(trace(Sigma_p)) in mm, the
    RMS length of the 3-D position error of the image centre pixel (from the pose covariance
    and the spacing std); the centre needs ``image_size`` = (width, height) px (or an
    ``image_size`` in the result's pixel_spacing entry), else Error is given at pixel (0, 0) and
    the comment says so. ``date``: PLUS's ``%m%d%y_%H%M%S`` (default: now, local time).
    """
    if not res.spacing:
        raise InputError(res.file, "pixel_spacing",
                         "a pixel spacing (PLUS's Image-to-Probe matrix carries the pixel scale)",
                         "none in this result")
    pose = res.pick(transform, "plus")
    images = res.image_poses()
    if transform is not None and len(images) == 1 and images[0] != pose.name:
        raise InputError("command line", "transform",
                         f"the transform into the ultrasound image frame ({images[0]}): PLUS's "
                         f"Image-to-Probe matrix carries the pixel spacing", transform)
    if sensor is None:
        if len(res.spacing) != 1:
            raise InputError("command line", "sensor",
                             f"the ultrasound sensor whose spacing to use (one of "
                             f"{', '.join(res.spacing)})", None)
        sensor = next(iter(res.spacing))
    if sensor not in res.spacing:
        raise InputError(res.file, "pixel_spacing",
                         f"an entry for sensor {sensor!r} (has {', '.join(res.spacing)})", None)
    s, s_std, entry = res.spacing[sensor]
    if image_size is None and isinstance(entry, dict):
        image_size = entry.get("image_size")
    frm = _check_frame_name("command line", "frame_names",
                            _rename(pose.child, frame_names, "Image"))
    to = _check_frame_name("command line", "frame_names",
                           _rename(pose.parent, frame_names, "Probe"))
    k = res.factor("mm")
    M = pose.T.copy()
    M[:3, 3] = res.length(pose.t, "mm")
    M = M @ np.diag([*res.length(s, "mm"), 1.0, 1.0])
    if image_size is not None:
        try:
            w, h = (float(x) for x in image_size)
        except (TypeError, ValueError):
            w = h = float("nan")
        if not (w >= 1 and h >= 1 and np.isfinite(w + h)):
            raise InputError("command line", "image_size", "width and height in pixels",
                             image_size)
        uc, vc = (w - 1) / 2, (h - 1) / 2
        where = f"the image centre pixel (u, v) = ({uc:g}, {vc:g}) of a {w:g} x {h:g} image"
    else:
        uc = vc = 0.0
        where = ("pixel (0, 0), the image origin (the result gives no image size; pass "
                 "image_size for the centre)")
    p, C = image_point_covariance(pose, s, s_std, uc, vc, k)
    error = float(np.sqrt(np.trace(C)))
    if date is None:
        date = datetime.now().strftime("%m%d%y_%H%M%S")
    rows = "\n".join("        " + " ".join(_num(x) for x in row) for row in M)
    lines = _header(res, pose, "PLUS") + [
        f"From={frm!r} To={to!r}: Matrix = T_{pose.parent}_{pose.child} (mm) @ diag(s_u, s_v, 1, "
        f"1), row-major; Matrix @ [u, v, 0, 1] = the pixel's point in {to} (mm).",
        f"pixel spacing of sensor {sensor!r}: s_u = {s[0] * k:.9g}, s_v = {s[1] * k:.9g} mm/px "
        f"(1 sigma {s_std[0] * k:.3g}, {s_std[1] * k:.3g}); the third column is left unscaled.",
        f"Error = sqrt(trace(Sigma_p)) = RMS length of the 3-D position error (mm) of {where}; "
        f"per-axis 1 sigma in {to}: {' '.join(f'{x:.4g}' for x in np.sqrt(np.diag(C)))} mm "
        f"(pose and spacing taken as independent).",
        "PLUS reads no covariance; the pose's is:",
    ] + _cov_lines(pose.cov, k, "mm")
    return (_xml_comment(lines)
            + "<CoordinateDefinitions>\n"
            + f"  <Transform From={quoteattr(frm)} To={quoteattr(to)}\n"
            + f"      Matrix=\"\n{rows}\"\n"
            + f"      Error=\"{error:.6g}\" Date={quoteattr(date)} />\n"
            + "</CoordinateDefinitions>\n")


# --- easy_handeye ------------------------------------------------------------------------------


@dataclass
class HandEyeRoles:
    eye_on_hand: bool
    T: np.ndarray  # pose of tracking_base_frame in the robot frame (result unit)
    robot_base_frame: str | None
    robot_effector_frame: str | None
    tracking_base_frame: str
    tracking_marker_frame: str | None
    inverted: bool = False  # T is the inverse of the factorcal transform


def handeye_roles(res: Result, pose: Pose, eye_on_hand: bool | None,
                  frame_names: dict | None) -> HandEyeRoles:
    """easy_handeye's four frames for one factorcal transform.

    easy_handeye publishes ``transformation`` as the pose of ``tracking_base_frame`` (the camera
    or tracker) in ``robot_effector_frame`` (eye on hand) or ``robot_base_frame`` (eye on base).
    The robot side of the transform is the frame named like a flange/tool (eye on hand) or a
    base (eye on base), or ``eye_on_hand`` decides; the transform is inverted when the robot
    frame is its child. The other two frames come from another transform of the result that
    joins the other robot frame to a target (T_base_board, T_flange_probe_marker), else null.
    Keys ``robot_base_frame`` ... ``tracking_marker_frame`` of ``frame_names`` override.
    """
    P, C = pose.parent, pose.child
    tracking_p, tracking_c = bool(TRACKING_FRAME.search(P)), bool(TRACKING_FRAME.search(C))
    robot = other = None
    inverted = False

    def side(f):
        return "hand" if EFFECTOR_FRAME.search(f) else "base" if BASE_FRAME.search(f) else None

    if side(P) and (not side(C) or tracking_c):
        robot, other, inverted = P, C, False
    elif side(C) and (not side(P) or tracking_p):
        robot, other, inverted = C, P, True
    elif side(P):
        robot, other, inverted = P, C, False
    if eye_on_hand is None:
        if robot is None:
            raise InputError("command line", "eye_on_hand",
                             f"eye_on_hand true or false: neither frame of {pose.name} is "
                             f"named like a robot flange/tool or base", None)
        eye_on_hand = side(robot) == "hand"
    if robot is None:  # the user said which; the parent is the robot side
        robot, other, inverted = P, C, False
    T = pose.T
    if inverted:
        T = np.eye(4)
        T[:3, :3] = pose.R.T
        T[:3, 3] = -pose.R.T @ pose.t
    others = [p for n, p in res.poses.items() if n != pose.name]
    want = "base" if eye_on_hand else "hand"
    link, marker = None, None
    for p in others:
        for a, b in ((p.parent, p.child), (p.child, p.parent)):
            if side(a) == want and a not in (robot, other) and b not in (robot, other):
                link, marker = a, b
                break
        if link:
            break
    roles = {
        "robot_base_frame": link if eye_on_hand else robot,
        "robot_effector_frame": robot if eye_on_hand else link,
        "tracking_base_frame": other,
        "tracking_marker_frame": marker,
    }
    for key, f in roles.items():
        if frame_names and key in frame_names:
            roles[key] = str(frame_names[key])
        elif f is not None:
            roles[key] = _rename(f, frame_names)
    return HandEyeRoles(bool(eye_on_hand), T, **roles, inverted=inverted)


def _handeye_comment(res, pose, roles, fmt) -> list[str]:
    robot = roles.robot_effector_frame if roles.eye_on_hand else roles.robot_base_frame
    inv = f" (the inverse of {pose.name})" if roles.inverted else ""
    return _header(res, pose, fmt) + [
        f"{'eye on hand' if roles.eye_on_hand else 'eye on base'}: the transformation is the pose "
        f"of {roles.tracking_base_frame!r} in {robot!r}{inv}, metres, quaternion scalar-last.",
        f"{fmt} reads no covariance; the result's (of {pose.name}) is:",
    ] + _cov_lines(pose.cov, res.factor("m"), "m")


def to_easy_handeye(res: Result, transform: str | None = None, *, frame_names: dict | None = None,
                    eye_on_hand: bool | None = None, namespace: str | None = None) -> str:
    """ROS 1 easy_handeye calibration YAML, the layout of ``HandeyeCalibration.to_dict``:
    ``parameters`` (namespace, move_group_namespace, move_group, eye_on_hand, robot_base_frame,
    robot_effector_frame, tracking_base_frame, tracking_marker_frame) and ``transformation: {x,
    y, z, qx, qy, qz, qw}`` in metres (see :func:`handeye_roles` for the direction). The
    publisher loads ``~/.ros/easy_handeye/<last part of namespace>.yaml``."""
    pose = _pick_handeye(res, transform)
    roles = handeye_roles(res, pose, eye_on_hand, frame_names)
    if namespace is None:
        namespace = "factorcal_" + ("eye_on_hand" if roles.eye_on_hand else "eye_on_base")
    t = res.length(roles.T[:3, 3], "m")
    q = _quat_xyzw(roles.T[:3, :3])
    doc = {
        "parameters": {
            "namespace": "/" + namespace.strip("/") + "/",
            "move_group_namespace": "/",
            "move_group": "manipulator",
            "eye_on_hand": roles.eye_on_hand,
            "robot_base_frame": roles.robot_base_frame,
            "robot_effector_frame": roles.robot_effector_frame,
            "tracking_base_frame": roles.tracking_base_frame,
            "tracking_marker_frame": roles.tracking_marker_frame,
        },
        "transformation": {k: _float(x) for k, x in zip(("x", "y", "z"), t)}
        | {k: _float(x) for k, x in zip(("qx", "qy", "qz", "qw"), q)},
    }
    return (_hash_comment(_handeye_comment(res, pose, roles, "easy_handeye"))
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=False))


def to_easy_handeye2(res: Result, transform: str | None = None, *,
                     frame_names: dict | None = None, eye_on_hand: bool | None = None,
                     namespace: str | None = None) -> str:
    """ROS 2 easy_handeye2 ``.calib`` (an ``easy_handeye2_msgs/HandeyeCalibration`` as YAML):
    ``parameters`` (name, calibration_type eye_in_hand / eye_on_base, the four frames,
    freehand_robot_movement, move_group_namespace, move_group) and ``transform: {translation:
    {x, y, z}, rotation: {x, y, z, w}}`` in metres, same direction as :func:`to_easy_handeye`.
    Unknown frames are written as "" (message strings cannot be null)."""
    pose = _pick_handeye(res, transform)
    roles = handeye_roles(res, pose, eye_on_hand, frame_names)
    if namespace is None:
        namespace = "factorcal_" + ("eye_in_hand" if roles.eye_on_hand else "eye_on_base")
    t = res.length(roles.T[:3, 3], "m")
    q = _quat_xyzw(roles.T[:3, :3])
    doc = {
        "parameters": {
            "name": namespace.strip("/"),
            "calibration_type": "eye_in_hand" if roles.eye_on_hand else "eye_on_base",
            "robot_base_frame": roles.robot_base_frame or "",
            "robot_effector_frame": roles.robot_effector_frame or "",
            "tracking_base_frame": roles.tracking_base_frame,
            "tracking_marker_frame": roles.tracking_marker_frame or "",
            "freehand_robot_movement": True,
            "move_group_namespace": "/",
            "move_group": "manipulator",
        },
        "transform": {
            "translation": {k: _float(x) for k, x in zip("xyz", t)},
            "rotation": {k: _float(x) for k, x in zip("xyzw", q)},
        },
    }
    return (_hash_comment(_handeye_comment(res, pose, roles, "easy_handeye2"))
            + yaml.safe_dump(doc, sort_keys=False, default_flow_style=False))


def _pick_handeye(res: Result, transform):
    """The named transform, the only one, or the only one with a camera / tracker frame."""
    return res.pick(transform, "easy_handeye", prefer=("tracking",))


# --- ROS / URDF --------------------------------------------------------------------------------


def _ros_pose(res: Result, transform, frame_names, fmt):
    pose = res.pick(transform, fmt)
    parent = _check_frame_name("command line", "frame_names", _rename(pose.parent, frame_names))
    child = _check_frame_name("command line", "frame_names", _rename(pose.child, frame_names))
    return pose, parent, child, res.length(pose.t, "m"), _quat_xyzw(pose.R)


def _ros_name(text: str) -> str:
    name = re.sub(r"[^A-Za-z0-9_]", "_", text)
    return name if name[:1].isalpha() else "tf_" + name


def _ros_lines(res, pose, parent, child, fmt) -> list[str]:
    return _header(res, pose, fmt) + [
        f"static transform: the pose of {child!r} in {parent!r} (T_{pose.parent}_{pose.child}), "
        f"metres, quaternion x y z w.",
        "tf2 static transforms carry no covariance; the result's is:",
    ] + _cov_lines(pose.cov, res.factor("m"), "m")


def to_ros1(res: Result, transform: str | None = None, *,
            frame_names: dict | None = None) -> str:
    """ROS 1 launch XML: ``<node pkg="tf2_ros" type="static_transform_publisher" args="x y z
    qx qy qz qw parent child"/>``, metres, T_parent_child."""
    pose, parent, child, t, q = _ros_pose(res, transform, frame_names, "ros1")
    args = f"{_nums(t)} {_nums(q)} {parent} {child}"
    return ('<?xml version="1.0"?>\n<launch>\n'
            + _xml_comment(_ros_lines(res, pose, parent, child, "ROS 1 launch"), "  ")
            + f'  <node pkg="tf2_ros" type="static_transform_publisher" '
              f'name={quoteattr(_ros_name(pose.name))}\n'
            + f"        args={quoteattr(args)} />\n</launch>\n")


def to_ros2(res: Result, transform: str | None = None, *,
            frame_names: dict | None = None) -> str:
    """ROS 2 Python launch file: one ``launch_ros.actions.Node`` running tf2_ros'
    static_transform_publisher with the named arguments ``--x --y --z --qx --qy --qz --qw
    --frame-id --child-frame-id`` (metres), T_parent_child."""
    pose, parent, child, t, q = _ros_pose(res, transform, frame_names, "ros2")
    flags = ["--x", "--y", "--z", "--qx", "--qy", "--qz", "--qw"]
    args = [a for f, x in zip(flags, [*t, *q]) for a in (f, _num(x))]
    args += ["--frame-id", parent, "--child-frame-id", child]
    arg_lines = "".join(f"                {a!r}, {b!r},\n" for a, b in zip(args[::2], args[1::2]))
    return (f'"""tf2 static transform {pose.name}, written by factorcal export."""\n\n'
            + _hash_comment(_ros_lines(res, pose, parent, child, "ROS 2 launch"))
            + "\nfrom launch import LaunchDescription\nfrom launch_ros.actions import Node\n\n\n"
            + "def generate_launch_description():\n    return LaunchDescription([\n"
            + "        Node(\n"
            + "            package='tf2_ros',\n"
            + "            executable='static_transform_publisher',\n"
            + f"            name={_ros_name(pose.name)!r},\n"
            + "            arguments=[\n" + arg_lines + "            ],\n"
            + "        ),\n    ])\n")


def urdf_rpy(R) -> np.ndarray:
    """URDF's rpy of a rotation: fixed-axis roll (x), pitch (y), yaw (z), R = Rz Ry Rx."""
    from scipy.spatial.transform import Rotation  # at first use: dataset.quat_wxyz_to_matrix

    with warnings.catch_warnings():  # gimbal lock still gives a valid triple
        warnings.simplefilter("ignore", UserWarning)
        return Rotation.from_matrix(R).as_euler("xyz")


def to_urdf(res: Result, transform: str | None = None, *,
            frame_names: dict | None = None) -> str:
    """Minimal URDF: ``<robot>`` with the two links and a fixed joint, ``<origin xyz rpy>`` =
    T_parent_child in metres and radians (URDF's rpy: R = Rz(yaw) Ry(pitch) Rx(roll))."""
    pose, parent, child, t, _ = _ros_pose(res, transform, frame_names, "urdf")
    rpy = urdf_rpy(pose.R)
    lines = _header(res, pose, "URDF") + [
        f"joint origin: the pose of link {child!r} in link {parent!r}, metres, rpy in rad "
        f"(fixed axes: R = Rz(yaw) Ry(pitch) Rx(roll)).",
        "URDF carries no covariance; the result's is:",
    ] + _cov_lines(pose.cov, res.factor("m"), "m")
    return ('<?xml version="1.0"?>\n'
            + _xml_comment(lines)
            + f"<robot name={quoteattr(_ros_name('factorcal_' + pose.name))}>\n"
            + f"  <link name={quoteattr(parent)}/>\n"
            + f"  <link name={quoteattr(child)}/>\n"
            + f"  <joint name={quoteattr(_ros_name(parent + '_to_' + child))} type=\"fixed\">\n"
            + f"    <parent link={quoteattr(parent)}/>\n"
            + f"    <child link={quoteattr(child)}/>\n"
            + f"    <origin xyz=\"{_nums(t)}\" rpy=\"{_nums(rpy)}\"/>\n"
            + "  </joint>\n</robot>\n")


# --- ITK / Slicer ------------------------------------------------------------------------------


def to_itk(res: Result, transform: str | None = None) -> str:
    """ITK transform file (``.tfm``), mm: ``AffineTransform_double_3_3``, ``Parameters`` = the 9
    entries of A row-major then the translation b, ``FixedParameters: 0 0 0`` (centre at the
    origin, so x' = A x + b).

    ITK stores the RESAMPLING transform, which maps points of the fixed (parent) space into the
    moving (child) space, i.e. the inverse of the modelling transform: [A | b] = T_child_parent
    = inverse(T_parent_child). 3D Slicer reads such a file as the transform "from parent" in
    LPS; it shows, as "to parent" in RAS, F T_parent_child F with F = diag(-1, -1, 1, 1).
    factorcal's frame axes are written as they are (taken as LPS, no flip applied)."""
    pose = res.pick(transform, "itk")
    A = pose.R.T  # T_child_parent = [R^T, -R^T t]
    b = -A @ res.length(pose.t, "mm")
    lines = _header(res, pose, "ITK") + [
        f"This file holds T_{pose.child}_{pose.parent} = inverse(T_{pose.parent}_{pose.child}) "
        f"in mm: ITK stores the resampling transform (fixed/parent point -> moving/child point), "
        f"the inverse of the modelling transform.",
        "3D Slicer loads ITK transforms in the LPS 'from parent' convention: loaded as is, the "
        f"transform node's 'to parent' (RAS) is F T_{pose.parent}_{pose.child} F, "
        "F = diag(-1, -1, 1, 1).",
        "Parameters: A row-major (9), then the translation (3); FixedParameters: the centre 0 0 0.",
        f"ITK reads no covariance; that of T_{pose.parent}_{pose.child} (not of the inverse) is:",
    ] + _cov_lines(pose.cov, res.factor("mm"), "mm")
    return ("#Insight Transform File V1.0\n"
            + _hash_comment(lines)
            + "#Transform 0\n"
            + "Transform: AffineTransform_double_3_3\n"
            + f"Parameters: {_nums(A)} {_nums(b)}\n"
            + "FixedParameters: 0 0 0\n")


# --- JSON --------------------------------------------------------------------------------------

JSON_FORMAT = "factorcal-export-json/1"


def to_json(res: Result, transform: str | None = None) -> str:
    """Every transform (or the one named) with parent, child, matrix, translation,
    quaternion_wxyz, std_translation, std_rotation_deg, covariance, all in the result's unit,
    plus length_unit, covariance_convention, pixel_spacing, intrinsics, points and time_offsets
    as the result has them."""
    names = list(res.poses) if transform is None else [res.pick(transform, "json").name]
    doc = res.doc
    out = {"format": JSON_FORMAT, "source": res.file, "source_format": RESULT_FORMAT,
           "length_unit": res.unit,
           "covariance_convention": doc.get("covariance_convention"),
           "transforms": {}}
    for name in names:
        p, e = res.poses[name], doc["transforms"][name]
        out["transforms"][name] = {
            "parent": p.parent, "child": p.child,
            "matrix": p.T.tolist(),
            "translation": p.t.tolist(),
            "quaternion_wxyz": e.get("quaternion_wxyz",
                                     np.roll(_quat_xyzw(p.R), 1).tolist()),
            "std_translation": e.get("std_translation"),
            "std_rotation_deg": e.get("std_rotation_deg"),
            "covariance": None if p.cov is None else p.cov.tolist(),
        }
    for key in ("pixel_spacing", "intrinsics", "points", "time_offsets"):
        if doc.get(key):
            out[key] = doc[key]
    text = json.dumps(out, indent=2)
    # vectors (and each matrix row) on one line
    text = re.sub(r"\[\s*([-+0-9.eE]+(?:,\s*[-+0-9.eE]+)*)\s*\]",
                  lambda m: "[" + ", ".join(re.split(r",\s*", m.group(1))) + "]", text)
    return text + "\n"


# --- dispatch ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Format:
    writer: Callable[..., str]
    default_name: Callable[[Result, str | None, dict], str]
    summary: str


def _per_transform(suffix):
    def name(res: Result, transform, options):
        return res.pick(transform, "").name + suffix
    return name


def _handeye_name(suffix, hand, base):
    def name(res: Result, transform, options):
        if options.get("namespace"):
            return options["namespace"].strip("/").split("/")[-1] + suffix
        pose = _pick_handeye(res, transform)
        roles = handeye_roles(res, pose, options.get("eye_on_hand"), options.get("frame_names"))
        return f"factorcal_{hand if roles.eye_on_hand else base}{suffix}"
    return name


FORMATS: dict[str, Format] = {
    "plus": Format(to_plus, _per_transform(".plus.xml"),
                   "PLUS CoordinateDefinitions, Image-to-Probe with the pixel scale, mm"),
    "easy_handeye": Format(to_easy_handeye, _handeye_name(".yaml", "eye_on_hand", "eye_on_base"),
                           "ROS 1 easy_handeye calibration YAML, m"),
    "easy_handeye2": Format(to_easy_handeye2,
                            _handeye_name(".calib", "eye_in_hand", "eye_on_base"),
                            "ROS 2 easy_handeye2 .calib, m"),
    "ros1": Format(to_ros1, _per_transform(".launch"),
                   "ROS 1 launch XML, tf2_ros static_transform_publisher, m"),
    "ros2": Format(to_ros2, _per_transform(".launch.py"),
                   "ROS 2 Python launch file, tf2_ros static_transform_publisher, m"),
    "urdf": Format(to_urdf, _per_transform(".urdf"), "URDF fixed joint, m / rad"),
    "itk": Format(to_itk, _per_transform(".tfm"),
                  "ITK / 3D Slicer affine transform file (inverse, LPS), mm"),
    "json": Format(to_json, lambda res, transform, options: Path(res.file).stem + ".json",
                   "all transforms, covariances, spacings, intrinsics, points"),
}


#: The names :func:`export` gives a file by default (fnmatch patterns): what a result folder may
#: hold besides the result itself (``factorcal.files.RESULT_FOLDER``), replaced with it by the
#: next ``calibrate`` into that folder. A named ``namespace`` gives other names (kept: a
#: folder holding them is refused rather than replaced).
DEFAULT_NAME_PATTERNS = ("T_*.plus.xml", "T_*.launch", "T_*.launch.py", "T_*.urdf", "T_*.tfm",
                         "factorcal_eye_*.yaml", "factorcal_eye_*.calib", "result.json")


def export(result_path, fmt: str, transform: str | None = None, out=None, **options) -> Path:
    """Write ``result_path`` (a ``factorcal-result/1`` file) as ``fmt`` (a key of FORMATS) and
    return the written path.

    ``transform``: the result's transform to export (``T_<parent>_<child>``; default: the only
    one, or the one into the ultrasound image frame, see :meth:`Result.pick`). ``out``: the file
    to write (default: next to the result, named after the transform). ``options`` go to the
    format's writer (``frame_names``, ``sensor``, ``image_size``, ``date``, ``eye_on_hand``,
    ``namespace``); ones left None are dropped, one the format does not take is an InputError.
    """
    if fmt not in FORMATS:
        raise InputError("command line", "--to", f"one of {', '.join(FORMATS)}", fmt)
    spec = FORMATS[fmt]
    res = load_result(result_path)
    accepted = set(inspect.signature(spec.writer).parameters) - {"res", "transform"}
    given = {k: v for k, v in options.items() if v is not None}
    for key in given:
        if key not in accepted:
            raise InputError("command line", key,
                             f"an option of format {fmt} ({', '.join(sorted(accepted)) or 'none'})",
                             given[key])
    text = spec.writer(res, transform, **given)
    path = Path(out) if out is not None else Path(result_path).parent / spec.default_name(
        res, transform, given)
    write_atomic(path, text)
    return path
