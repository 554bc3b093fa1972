"""ROS-Industrial ``industrial_calibration``'s hand-eye recordings -> ``factorcal-dataset/1``.

The source (Apache-2.0, https://github.com/ros-industrial/industrial_calibration) ships two real
recordings in ``examples/data/<set>/``: ``cal_data.yaml`` lists the stops
(``data: [{pose: poses/<k>.yaml, image: images/<k>.png}, ...]``) with the target finder, a
pinhole camera (``intrinsics: {fx, fy, cx, cy}``, no distortion), ``static_camera`` and two pose
guesses; each ``poses/<k>.yaml`` is ``{x, y, z}`` (metres) and ``{qx, qy, qz, qw}`` (read by
key, never by position).

Frames. The source's ``to_camera_mount`` / ``to_target_mount`` are the robot's wrist pose or the
identity (``examples/extrinsic_hand_eye.cpp``): with ``static_camera: true`` the pose files are
``T_base_wrist`` of the robot that carries the target (eye-to-hand: unknowns
``T_base_camera`` = the source's ``camera_mount_to_camera`` and ``T_flange_board`` = its
``target_mount_to_target``), otherwise ``T_base_wrist`` of the robot that carries the camera
(eye-in-hand: ``T_flange_camera`` and ``T_base_board``). The wrist is called ``flange`` here; the
source calls it "wrist" (``wrist_to_target_guess`` in its first version) and says nothing of a
tool offset. A stop's time is the number in its file name (``poses/7.yaml`` -> t = 7 s): the
listing in cal_data.yaml is sorted as text (0, 1, 10, 11, ...), the numbers are the order of
acquisition.

Targets (both written as a factorcal ``checkerboard`` target: corner ``j = r*cols + c`` at
``(c*square, r*square, 0)``; no new target kind):

- ``CharucoGridTargetFinder`` (``rows`` x ``cols`` squares, ``chessboard_dim``,
  ``aruco_marker_dim``, OpenCV dictionary id): OpenCV's ``CharucoDetector`` with
  ``tryRefineMarkers`` (markers the first pass misses are looked for where the board layout puts
  them; without it 4-24 corners per view, with it 22-24), the ids of factorcal.detect_markers
  (``squares_x = cols``, the source's ``CharucoBoard::create(cols, rows, ...)``). The source
  built with OpenCV < 4.6, whose ChArUco frame has its origin at the board's bottom-left outer
  corner and y up the board: ``T_source_board = (diag(1, -1, -1), (square, (rows-1)*square,
  0))`` (:func:`T_source_board`).
- ``ModifiedCircleGridTargetFinder`` (``rows`` x ``cols`` dots ``spacing`` apart, one big dot):
  OpenCV's ``findCirclesGrid`` (symmetric grid, OpenCV's default blob detector, not the source's
  ``circle_detector_params``), turned so that the big dot is corner 0 and the board's z points at
  the camera. Dot ``j`` then sits where the source puts it (big dot at the origin, x along its
  row, y up the page, z out of it): ``T_source_board`` is the identity. Dot centres are the
  blob detector's centres: a tilted circle's image is an ellipse whose centre is not the
  projected centre; ignored (on a 640 x 480 render of the 1-inch grid at 0.65 m and 20-25 deg of
  tilt the found centres are 0.09 px from the projected ones on average, 0.20 px at worst).

Noise: the source states none; the dataset estimates it (``estimate``) from ROBOT_SIGMA and
CORNER_SIGMA_PX as starts (``noise="stated"`` states them instead).

The second half of this module is a minimal block validation (:func:`block_check`): calibrate
on the first half of the stops and predict the second half from the robot, and the other way
round, for factorcal and OpenCV's closed forms. It is small on purpose, to be replaced by
factorcal.validate's general split.
"""

from __future__ import annotations

import argparse
import csv
import io
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from .baselines import HAND_EYE_METHODS, ROBOT_WORLD_METHODS
from .errors import Finding, InputError, Shown
from .files import OutputFolder, atomic_dir
from .initialize import _mean_pose  # SciPy's rotation mean and the translation mean
from .lie import compose, inverse, se3_log, so3_log
from .png import read_grey

#: Robot pose noise written with the dataset (mm, deg): the arm's absolute pose accuracy, not its
#: repeatability. The hand-eye loop sees the error of the kinematic model over the workspace.
#: Slamani, Nubiola & Bonev (Industrial Robot 39(1), 2012) measured an uncalibrated ABB IRB 1600:
#: position repeatability < 0.037 mm, position accuracy < 0.65 mm, rotation accuracy at worst
#: 2.8 mrad (0.16 deg). With the repeatability-sized 0.05 mm / 0.01 deg instead, the robust step
#: drops 68 of the 382 corners (README).
ROBOT_SIGMA = {"translation": 0.5, "rotation_deg": 0.05}
#: Corner noise (px, per axis): OpenCV's calibrateCamera on the 16 ChArUco views (free board
#: pose per view, so no robot in it) leaves 0.50 px RMS per corner, 0.38 px per axis after its
#: 105 parameters; factorcal.detect_board's default is 0.4 too.
CORNER_SIGMA_PX = 0.4
#: A view with fewer corners is left out: factorcal.initialize starts a pose from 6 or more.
MIN_VIEW_CORNERS = 6
#: A quaternion in a pose file must have this unit norm (it is refused, not normalised, beyond).
QUATERNION_NORM_TOL = 1e-6
#: The pose guesses in cal_data.yaml are rounded to 6 decimals (norms off 1 by up to 1.5e-5).
GUESS_NORM_TOL = 1e-4
SOURCE_REPO = "https://github.com/ros-industrial/industrial_calibration"
FINDERS = ("CharucoGridTargetFinder", "ModifiedCircleGridTargetFinder")


# --- the source's files -------------------------------------------------------------------------


def _yaml(path: Path, field_: str = "file"):
    try:
        return yaml.safe_load(Path(path).read_text())
    except OSError:
        raise InputError(str(path), field_, "a readable YAML file",
                         Shown("no such file" if not Path(path).exists() else "unreadable")) \
            from None
    except yaml.YAMLError as err:
        raise InputError(str(path), field_, "valid YAML",
                         Finding(f"it is not ({str(err).splitlines()[0]})")) from None


def _number(doc, key, path, what="a number"):
    if not isinstance(doc, dict) or key not in doc:
        raise InputError(str(path), key, what, Shown("missing"))
    v = doc[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise InputError(str(path), key, what, v)
    return float(v)


def read_pose(path, doc=None, where: str = "", tol: float = QUATERNION_NORM_TOL):
    """One pose ``{x, y, z, qx, qy, qz, qw}`` (metres; quaternion by key) of a pose file, or of
    ``doc`` (a mapping inside ``path`` at ``where``) -> (R (3, 3), t (3,) metres). A quaternion
    whose norm is off 1 by more than ``tol`` is refused (within it, normalised)."""
    from scipy.spatial.transform import Rotation

    doc = _yaml(path) if doc is None else doc
    pre = f"{where}." if where else ""
    if not isinstance(doc, dict):
        raise InputError(str(path), where or "top level", "a mapping {x, y, z, qx, qy, qz, qw}",
                         doc)
    t = np.array([_number(doc, k, path, f"{pre}{k}: a position in metres")
                  for k in ("x", "y", "z")])
    q = np.array([_number(doc, k, path, f"{pre}{k}: a quaternion component")
                  for k in ("qx", "qy", "qz", "qw")])
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > tol:
        raise InputError(str(path), f"{pre}qx, qy, qz, qw",
                         f"a unit quaternion (norm within {tol:g} of 1)",
                         Finding(f"its norm is {norm:.9g}"))
    return Rotation.from_quat(q).as_matrix(), t


@dataclass
class Source:
    """One recording of the source: its stops in time order and what cal_data.yaml says."""

    root: Path  # folder of cal_data.yaml
    t: list  # stop times (s): the numbers of the pose files
    pose_files: list  # relative to root
    image_files: list  # relative to root
    finder: dict  # the target_finder block
    static_camera: bool
    intrinsics: dict  # {fx, fy, cx, cy}: the source's pinhole camera
    guesses: dict = field(default_factory=dict)  # camera_mount_to_camera_guess, ... (R, t m)


def _stop_time(rel: str, path, k: int) -> float:
    m = re.fullmatch(r"(\d+)", Path(rel).stem)
    if m is None:
        raise InputError(str(path), f"data[{k}].pose", "a pose file named by its stop number "
                         "(poses/<k>.yaml)", rel)
    return float(m.group(1))


def load_source(cal_data) -> Source:
    """Read cal_data.yaml (the pose files are read later, by :func:`robot_poses`)."""
    path = Path(cal_data)
    doc = _yaml(path)
    if not isinstance(doc, dict) or not isinstance(doc.get("data"), list) or not doc["data"]:
        raise InputError(str(path), "data", "a list of {pose, image} stops",
                         None if not isinstance(doc, dict) else doc.get("data"))
    stops = []
    for k, item in enumerate(doc["data"]):
        if not isinstance(item, dict) or not all(isinstance(item.get(x), str)
                                                 for x in ("pose", "image")):
            raise InputError(str(path), f"data[{k}]", "a mapping {pose: FILE, image: FILE}",
                             item)
        t = _stop_time(item["pose"], path, k)
        if Path(item["image"]).stem != Path(item["pose"]).stem:
            raise InputError(str(path), f"data[{k}].image", f"the image of stop "
                             f"{Path(item['pose']).stem} (same number as its pose file)",
                             item["image"])
        stops.append((t, item["pose"], item["image"]))
    stops.sort()
    times = [s[0] for s in stops]
    if len(set(times)) != len(times):
        raise InputError(str(path), "data", "each stop once", Finding("a stop number repeats"))
    finder = doc.get("target_finder")
    if not isinstance(finder, dict) or finder.get("type") not in FINDERS:
        raise InputError(str(path), "target_finder.type", f"one of {', '.join(FINDERS)}",
                         finder.get("type") if isinstance(finder, dict) else finder)
    static = doc.get("static_camera")
    if not isinstance(static, bool):
        raise InputError(str(path), "static_camera", "true or false", static)
    intr = doc.get("intrinsics")
    intrinsics = {k: _number(intr, k, path, f"intrinsics.{k}: a number (px)")
                  for k in ("fx", "fy", "cx", "cy")}
    guesses = {k: read_pose(path, doc[k], k, GUESS_NORM_TOL) for k in
               ("camera_mount_to_camera_guess", "target_mount_to_target_guess") if k in doc}
    return Source(root=path.parent, t=times, pose_files=[s[1] for s in stops],
                  image_files=[s[2] for s in stops], finder=finder, static_camera=static,
                  intrinsics=intrinsics, guesses=guesses)


def board_target(src: Source) -> dict:
    """The factorcal checkerboard target ``{rows, cols, square}`` (square in mm)."""
    f, where = src.finder, src.root / "cal_data.yaml"
    rows = int(_number(f, "rows", where, "target_finder.rows: a count"))
    cols = int(_number(f, "cols", where, "target_finder.cols: a count"))
    if f["type"] == "CharucoGridTargetFinder":
        return {"rows": rows - 1, "cols": cols - 1,
                "square": 1e3 * _number(f, "chessboard_dim", where,
                                        "target_finder.chessboard_dim: metres")}
    return {"rows": rows, "cols": cols,
            "square": 1e3 * _number(f, "spacing", where, "target_finder.spacing: metres")}


def T_source_board(src: Source):
    """Pose of factorcal's board frame in the source's target frame: (R, t mm)."""
    g = board_target(src)
    if src.finder["type"] == "CharucoGridTargetFinder":
        # OpenCV < 4.6 (the source's): origin at the bottom-left outer corner, y up the board,
        # z out of it; OpenCV >= 4.6 (factorcal.detect_markers): top-left, y down, z into it;
        # factorcal's corner 0 is the top-left inner corner.
        return np.diag([1.0, -1.0, -1.0]), np.array([g["square"], g["rows"] * g["square"], 0.0])
    return np.eye(3), np.zeros(3)


# --- detection ----------------------------------------------------------------------------------


def charuco_detector(finder: dict) -> cv2.aruco.CharucoDetector:
    """The source's ChArUco board (``CharucoBoard::create(cols, rows, ...)``, metres -> mm)."""
    board = cv2.aruco.CharucoBoard(
        (int(finder["cols"]), int(finder["rows"])), 1e3 * float(finder["chessboard_dim"]),
        1e3 * float(finder["aruco_marker_dim"]),
        cv2.aruco.getPredefinedDictionary(int(finder["dictionary"])))
    params = cv2.aruco.CharucoParameters()
    params.tryRefineMarkers = True
    return cv2.aruco.CharucoDetector(board, params, cv2.aruco.DetectorParameters())


def detect_circle_grid(grey: np.ndarray, rows: int, cols: int):
    """(rows*cols, 2) dot centres of a modified circle grid in factorcal's order (dot
    ``r*cols + c`` at ``(c, r)`` spacings: big dot first, r up the page), or None.

    findCirclesGrid orders the dots in the image as it likes; of the 8 ways to lay the index grid
    on them, those that keep the board right-handed with z towards the camera (the image of x
    turned to the image of y is a counter-clockwise turn on screen, i.e. du_x dv_y - dv_x du_y
    < 0 with v pointing down) are the 4 turns (2 for a grid that is not square), and the big
    dot picks one.
    """
    found, centres = cv2.findCirclesGrid(grey, (cols, rows), flags=cv2.CALIB_CB_SYMMETRIC_GRID)
    if not found:
        return None
    G = centres.reshape(rows, cols, 2).astype(float)
    layouts = []
    for k in range(4):
        for H in (np.rot90(G, k), np.rot90(G, k).transpose(1, 0, 2)):
            if H.shape[:2] != (rows, cols):
                continue
            dx, dy = H[0, 1] - H[0, 0], H[1, 0] - H[0, 0]
            if dx[0] * dy[1] - dx[1] * dy[0] < 0:  # z of the board towards the camera
                layouts.append(H)
    blobs = cv2.SimpleBlobDetector_create().detect(grey)
    if not blobs:
        return None
    xy = np.array([b.pt for b in blobs])
    size = np.array([b.size for b in blobs])
    first = [size[np.argmin(np.linalg.norm(xy - H[0, 0], axis=1))] for H in layouts]
    return layouts[int(np.argmax(first))].reshape(-1, 2)


def detect_view(grey: np.ndarray, finder: dict, detector=None):
    """(ids, uv) of one grey image, or a reason string when the view is left out."""
    if finder["type"] == "CharucoGridTargetFinder":
        corners, ids, _, _ = (detector or charuco_detector(finder)).detectBoard(grey)
        if ids is None or len(ids) < MIN_VIEW_CORNERS:
            return f"fewer than {MIN_VIEW_CORNERS} ChArUco corners"
        ids = ids.reshape(-1).astype(int)
        order = np.argsort(ids)
        return ids[order], corners.reshape(-1, 2).astype(float)[order]
    uv = detect_circle_grid(grey, int(finder["rows"]), int(finder["cols"]))
    if uv is None:
        return "circle grid not found"
    return np.arange(len(uv)), uv


def detect_corners(src: Source, quiet: bool = True):
    """Rows (t, corner, u, v) of every stop's image, the views left out [(image, reason)] and
    the image size (w, h)."""
    from tqdm import tqdm

    detector = charuco_detector(src.finder) \
        if src.finder["type"] == "CharucoGridTargetFinder" else None
    rows, skipped, size = [], [], None
    for t, rel in tqdm(list(zip(src.t, src.image_files)), desc="detect", unit="image",
                       disable=quiet, leave=False):
        grey = read_grey(src.root / rel)
        if grey is None:
            raise InputError(str(src.root / rel), "image", "an image file OpenCV can read",
                             Shown("missing or not an image"))
        size = size or (grey.shape[1], grey.shape[0])
        found = detect_view(grey, src.finder, detector)
        if isinstance(found, str):
            skipped.append((rel, found))
            continue
        rows += [(t, int(j), float(u), float(v)) for j, (u, v) in zip(*found)]
    return rows, skipped, size


def read_corners(path):
    """Rows (t, corner, u, v) of a corners CSV (the committed detections)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError:
        raise InputError(str(path), "file", "a corners CSV (t,corner,u,v)",
                         Shown("no such file")) from None
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames != ["t", "corner", "u", "v"]:
        raise InputError(str(path), "header", "t,corner,u,v", ",".join(reader.fieldnames or []))
    rows = []
    for k, r in enumerate(reader, start=2):
        try:
            rows.append((float(r["t"]), int(r["corner"]), float(r["u"]), float(r["v"])))
        except (TypeError, ValueError):
            raise InputError(str(path), f"line {k}", "numbers t, corner (an integer), u, v",
                             ",".join(str(x) for x in r.values())) from None
    return rows


# --- writing the dataset ------------------------------------------------------------------------


def robot_poses(src: Source):
    """(t (N,), R (N, 3, 3), p (N, 3) metres) of the pose files: ``T_base_flange``."""
    poses = [read_pose(src.root / rel) for rel in src.pose_files]
    return (np.array(src.t), np.stack([R for R, _ in poses]), np.stack([p for _, p in poses]))


def _quaternion_wxyz(R):
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R).as_quat()  # x, y, z, w
    q = np.array([q[3], q[0], q[1], q[2]])
    return -q if q[0] < 0 else q


def write_dataset(src: Source, out_dir, corners, image_size, *, intrinsics: str = "unknown",
                  cal_data_name: str = "cal_data.yaml", noise: str = "estimate") -> Path:
    """Write the ``factorcal-dataset/1`` (robot.csv, corners.csv, dataset.yaml), atomically.

    ``intrinsics``: ``unknown`` (opencv5, solved with the rest: the images are not rectified,
    k1 about -0.14 on the ChArUco set) or ``source`` (the source's pinhole, held fixed).
    ``noise``: the source records none, so ``estimate`` (the default) writes ROBOT_SIGMA and
    CORNER_SIGMA_PX as the starts of noise estimated from the data; ``stated`` states them.
    """
    if intrinsics not in ("unknown", "source"):
        raise InputError("command line", "--intrinsics", "unknown or source", intrinsics)
    if noise not in ("estimate", "stated"):
        raise InputError("command line", "--noise", "estimate or stated", noise)

    def level(v):
        return {"estimate": v} if noise == "estimate" else v
    t, R, p = robot_poses(src)
    seen = sorted({r[0] for r in corners})
    if not seen:
        raise InputError(str(src.root / cal_data_name), "data", "at least one stop whose "
                         "image shows the target", Finding("none does"))
    g = board_target(src)
    if src.static_camera:
        unknowns = [{"parent": "base", "child": "camera", "unknown": True},
                    {"parent": "flange", "child": "board", "unknown": True}]
        setup = "eye-to-hand: the camera stands still, the robot carries the board"
    else:
        unknowns = [{"parent": "flange", "child": "camera", "unknown": True},
                    {"parent": "base", "child": "board", "unknown": True}]
        setup = "eye-in-hand: the robot carries the camera, the board stands still"
    K = "unknown" if intrinsics == "unknown" else {**src.intrinsics, "dist": [0.0] * 5}
    # from the rows, not from the detector's reasons: the same text when the dataset is
    # rebuilt from committed corners
    left_out = ", ".join(rel for tk, rel in zip(src.t, src.image_files) if tk not in seen) \
        or "none"
    doc = {
        "format": "factorcal-dataset/1",
        "description": (
            f"{SOURCE_REPO} examples/data/{src.root.name} ({setup}), imported by "
            f"factorcal.import_industrial: {len(seen)} of {len(t)} stops, stop k at t = k s; "
            f"{src.finder['type']} corners; views left out: {left_out}; intrinsics "
            + ("solved (opencv5)" if intrinsics == "unknown" else "the source's pinhole")),
        "length_unit": "mm",
        "transforms": [{"parent": "base", "child": "flange", "stream": "robot.csv",
                        "sigma": {k: level(v) for k, v in ROBOT_SIGMA.items()}}] + unknowns,
        "sensors": {"cam": {"kind": "camera", "frame": "camera", "model": "opencv5",
                            "intrinsics": K, "image_size": [int(x) for x in image_size]}},
        "targets": {"board": {"kind": "checkerboard", "frame": "board", **g}},
        "observations": [{"sensor": "cam", "target": "board", "file": "corners.csv",
                          "sigma_px": level(CORNER_SIGMA_PX)}],
    }
    robot = io.StringIO()
    w = csv.writer(robot, lineterminator="\n")
    w.writerow(["t", "x", "y", "z", "qw", "qx", "qy", "qz"])
    for k in range(len(t)):
        w.writerow([f"{t[k]:.6f}"] + [f"{1e3 * x:.6f}" for x in p[k]]
                   + [f"{x:.12f}" for x in _quaternion_wxyz(R[k])])
    obs = io.StringIO()
    w = csv.writer(obs, lineterminator="\n")
    w.writerow(["t", "corner", "u", "v"])
    w.writerows([f"{tt:.6f}", int(j), f"{u:.4f}", f"{v:.4f}"] for tt, j, u, v in sorted(corners))
    with atomic_dir(out_dir) as tmp:
        (tmp / "robot.csv").write_text(robot.getvalue())
        (tmp / "corners.csv").write_text(obs.getvalue())
        (tmp / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False, width=100))
    return Path(out_dir)


def import_industrial(cal_data, out_dir, *, corners=None, image_size=None,
                      intrinsics: str = "unknown", quiet: bool = True,
                      noise: str = "estimate") -> dict:
    """Import one recording: detect the target in its images (or take ``corners``, a CSV of
    earlier detections, with ``image_size`` (w, h)) and write the dataset. Returns a summary."""
    # the folder is replaced whole: a folder of other files is refused before any image is read
    OutputFolder(out_dir, patterns=("dataset.yaml", "*.csv"), marker="dataset.yaml").check()
    src = load_source(cal_data)
    if corners is None:
        rows, skipped, size = detect_corners(src, quiet)
    else:
        if image_size is None:
            raise InputError("command line", "--image-size", "the images' W H with --corners",
                             Shown("missing"))
        rows, skipped, size = read_corners(corners), [], tuple(image_size)
        known = set(src.t)
        bad = sorted({r[0] for r in rows} - known)
        if bad:
            raise InputError(str(corners), "t", "the time of a stop of cal_data.yaml",
                             Finding(f"t = {bad[0]:g} is none"))
    write_dataset(src, out_dir, rows, size, intrinsics=intrinsics,
                  cal_data_name=Path(cal_data).name, noise=noise)
    return {"stops": len(src.t), "views": len({r[0] for r in rows}), "corners": len(rows),
            "skipped": skipped, "dataset": Path(out_dir)}


def source_transforms(src: Source) -> dict:
    """The source's own pose guesses as factorcal's edges: {name: (R, t mm)}.

    The source publishes no result; the ChArUco set's guesses carry 6-7 significant digits, as
    from an earlier solve (with its pinhole camera), and sit 10-15 mm and 0.5-1.6 deg from
    factorcal's estimate (README)."""
    out = {}
    cam = src.guesses.get("camera_mount_to_camera_guess")
    tgt = src.guesses.get("target_mount_to_target_guess")
    names = ("T_base_camera", "T_flange_board") if src.static_camera else \
        ("T_flange_camera", "T_base_board")
    if cam is not None:
        out[names[0]] = (cam[0], 1e3 * cam[1])
    if tgt is not None:
        out[names[1]] = compose(tgt[0], 1e3 * tgt[1], *T_source_board(src))
    return out


# --- block validation (minimal; factorcal.validate's general split is to replace it) -----------


@dataclass
class Views:
    """The views of one block: robot pose, detected corners, board points (SI)."""

    t: np.ndarray  # (n,)
    R_bf: np.ndarray  # (n, 3, 3) T_base_flange
    t_bf: np.ndarray  # (n, 3) m
    obj: list  # per view (k, 3) float32 board points (m)
    img: list  # per view (k, 1, 2) float32 pixels
    size: tuple


def views_of(ds, times=None) -> Views:
    """Views of a loaded dataset (its first stream and observation), restricted to ``times``."""
    obs = ds.observations[0]
    robot = next(e for e in ds.edges if e.kind == "stream").stream
    board = ds.targets[obs.target].board_points()
    tt = np.unique(obs.t) if times is None else np.asarray(times, float)
    idx = np.searchsorted(robot.t, tt)
    return Views(t=tt, R_bf=robot.R[idx], t_bf=robot.p[idx],
                 obj=[board[obs.corner[obs.t == x]].astype(np.float32) for x in tt],
                 img=[obs.uv[obs.t == x].astype(np.float32).reshape(-1, 1, 2) for x in tt],
                 size=tuple(int(x) for x in ds.sensors[obs.sensor].image_size))


def camera_poses(v: Views, K=None, dist=None):
    """(K, dist, R_cb (n, 3, 3), t_cb (n, 3) m): calibrateCamera over the views (K None), else
    solvePnP with (K, dist)."""
    if K is None:
        _, K, dist, rvecs, tvecs = cv2.calibrateCamera(v.obj, v.img, v.size, None, None)
    else:
        rvecs, tvecs = zip(*[cv2.solvePnP(o, i, K, dist)[1:] for o, i in zip(v.obj, v.img)])
    return (K, np.asarray(dist, float).reshape(-1),
            np.stack([cv2.Rodrigues(r)[0] for r in rvecs]),
            np.stack([np.asarray(x, float).reshape(3) for x in tvecs]))


def opencv_hand_eye(v: Views, static_camera: bool, K=None, dist=None) -> dict:
    """OpenCV's closed forms on the views: {method: (X, Z, K, dist)} with X, Z = (R, t m):
    ``T_base_camera``, ``T_flange_board`` (static camera) or ``T_flange_camera``,
    ``T_base_board``. Intrinsics and board poses from calibrateCamera first (seed 003/004's
    recipe), unless K is given.

    AX = XB (calibrateHandEye): eye-in-hand takes ``gripper2base = T_base_flange``; eye-to-hand
    the inverse, ``T_flange_base`` (OpenCV's documented trick), and returns ``T_base_camera``;
    the other unknown is the mean over the views of the chain that closes the loop.
    AX = ZB (calibrateRobotWorldHandEye: ``world2cam`` A = T_camera_board, ``base2gripper``
    B, ``base2world`` X, ``gripper2cam`` Z with A X = Z B): eye-in-hand B = ``T_flange_base``
    gives X = ``T_board_base``, Z = ``T_camera_flange``; eye-to-hand swaps the robot's roles
    (B = ``T_base_flange``: OpenCV's "gripper" is the robot base), giving X =
    ``T_board_flange``, Z = ``T_camera_base``. Both are inverted here.
    """
    K, dist, R_cb, t_cb = camera_poses(v, K, dist)
    R_fb, t_fb = inverse(v.R_bf, v.t_bf)
    out = {}
    for name, method in HAND_EYE_METHODS.items():
        if static_camera:
            R, t = cv2.calibrateHandEye(list(R_fb), list(t_fb[..., None]), list(R_cb),
                                        list(t_cb[..., None]), method=method)
            X = (np.asarray(R), np.asarray(t).reshape(3))  # T_base_camera
            # T_flange_board_i = T_flange_base_i * T_base_camera * T_camera_board_i
            Z = _mean_pose(*compose(*compose(R_fb, t_fb, *X), R_cb, t_cb))
        else:
            R, t = cv2.calibrateHandEye(list(v.R_bf), list(v.t_bf[..., None]), list(R_cb),
                                        list(t_cb[..., None]), method=method)
            X = (np.asarray(R), np.asarray(t).reshape(3))  # T_flange_camera
            Z = _mean_pose(*compose(*compose(v.R_bf, v.t_bf, *X), R_cb, t_cb))
        out[name] = (X, Z, K, dist)
    for name, method in ROBOT_WORLD_METHODS.items():
        Rb, tb = (v.R_bf, v.t_bf) if static_camera else (R_fb, t_fb)
        R_w, t_w, R_c, t_c = cv2.calibrateRobotWorldHandEye(
            list(R_cb), list(t_cb[..., None]), list(Rb), list(tb[..., None]), method=method)
        X = inverse(np.asarray(R_c), np.asarray(t_c).reshape(3))
        Z = inverse(np.asarray(R_w), np.asarray(t_w).reshape(3))
        out[name] = (X, Z, K, dist)
    return out


def predict_camera_board(X, Z, R_bf, t_bf, static_camera: bool):
    """T_camera_board at each robot pose from the two unknowns (R, t m): eye-to-hand
    ``T_base_camera^-1 * T_base_flange * T_flange_board``, eye-in-hand
    ``T_flange_camera^-1 * T_base_flange^-1 * T_base_board``."""
    if static_camera:
        return compose(*compose(*inverse(*X), R_bf, t_bf), *Z)
    return compose(*compose(*inverse(*X), *inverse(R_bf, t_bf)), *Z)


def held_out_errors(X, Z, K, dist, v: Views, static_camera: bool) -> dict:
    """Errors on held-out views of one calibration (X, Z, K, dist), both with its own camera
    model, as it would be used: the predicted T_camera_board against the view's PnP with (K,
    dist), translation and rotation RMS over the views (mm, deg), and the predicted corners
    against the detected ones (px, RMS per corner).

    (A common reference for all methods, PnP with calibrateCamera on the held-out block alone,
    was tried and dropped: 8 views give its fx 2 % low, 12 mm of depth in every error.)"""
    R, t = predict_camera_board(X, Z, v.R_bf, v.t_bf, static_camera)
    _, _, R_ref, t_ref = camera_poses(v, K, dist)
    dt = np.linalg.norm(t - t_ref, axis=1) * 1e3
    dr = np.degrees(np.linalg.norm(so3_log(np.swapaxes(R, 1, 2) @ R_ref), axis=1))
    d2 = []
    for k in range(len(v.t)):
        uv, _ = cv2.projectPoints(v.obj[k].astype(float), cv2.Rodrigues(R[k])[0], t[k], K, dist)
        d2 += list(np.sum((uv.reshape(-1, 2) - v.img[k].reshape(-1, 2)) ** 2, axis=1))
    return {"translation_mm": float(np.sqrt(np.mean(dt**2))),
            "rotation_deg": float(np.sqrt(np.mean(dr**2))),
            "corners_px": float(np.sqrt(np.mean(d2)))}


def keep_stops(dataset_dir, out_dir, times) -> Path:
    """A copy of a dataset with only the rows of its CSVs at ``times`` (a contiguous block)."""
    src, out = Path(dataset_dir), Path(out_dir)
    doc = yaml.safe_load((src / "dataset.yaml").read_text())
    files = [e["stream"] for e in doc["transforms"] if "stream" in e]
    files += [o["file"] for o in doc["observations"]]
    keep = {round(float(x) * 1e6) for x in times}
    out.mkdir(parents=True, exist_ok=True)
    (out / "dataset.yaml").write_text((src / "dataset.yaml").read_text())
    for f in files:
        rows = list(csv.reader(io.StringIO((src / f).read_text())))
        k = rows[0].index("t")
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(rows[0])
        w.writerows(r for r in rows[1:] if round(float(r[k]) * 1e6) in keep)
        (out / f).write_text(buf.getvalue())
    return out


def pose_nees(xa, Ca, xb, Cb) -> float:
    """(d)^T (Ca + Cb)^-1 d with d = Log(T_a^-1 T_b) (GTSAM order, SI): the disagreement of
    two independent estimates of one pose against their covariances (6 dof)."""
    d = se3_log(*compose(*inverse(*xa), *xb))
    return float(d @ np.linalg.solve(Ca + Cb, d))


def _factorcal_fit(sol, static_camera):
    names = ("T_base_camera", "T_flange_board") if static_camera else \
        ("T_flange_camera", "T_base_board")
    cam = next((v for v in sol.problem.variables.values() if v.kind == "intrinsics"), None)
    # intrinsics held fixed (given in the dataset) are no variable
    k = sol.problem.ds.sensors[sol.problem.ds.observations[0].sensor].intrinsics \
        if cam is None else sol.values[cam.name]
    K = np.array([[k[0], 0, k[2]], [0, k[1], k[3]], [0, 0, 1.0]])
    return names, sol.values[names[0]], sol.values[names[1]], K, np.asarray(k[4:9], float)


def block_check(dataset_dir, workdir, *, robust: str = "trim") -> dict:
    """Calibrate on the first half of the stops, predict the second from the robot, and the
    other way round; factorcal against OpenCV's closed forms (intrinsics by calibrateCamera on
    the same block, unless the dataset gives them), scored by :func:`held_out_errors`. Also
    each fit's chi2/dof and the NEES between the two halves' estimates."""
    from .dataset import load_dataset
    from .solve import calibrate

    ds = load_dataset(dataset_dir)
    static = any(e.kind == "unknown" and e.parent == "base" and e.child ==
                 ds.sensors[ds.observations[0].sensor].frame for e in ds.edges)
    given = ds.sensors[ds.observations[0].sensor].intrinsics
    stops = np.unique(ds.observations[0].t)
    half = len(stops) // 2
    blocks = {"first": stops[:half], "second": stops[half:]}
    workdir = Path(workdir)
    fits, out = {}, {"stops": {k: [float(x) for x in v] for k, v in blocks.items()},
                     "static_camera": bool(static), "splits": {}}
    for name, times in blocks.items():
        sub = keep_stops(dataset_dir, workdir / f"block_{name}", times)
        sol = calibrate(sub, robust=robust)
        fits[name] = sol
        out.setdefault("fits", {})[name] = {
            "chi2_dof": sol.chi2 / sol.dof, "dof": sol.dof,
            "downweighted_rows": sum(int(s["downweighted"]) for s in sol.residuals.values())}
    for train, test in (("first", "second"), ("second", "first")):
        v_test = views_of(ds, blocks[test])
        names, X, Z, K, dist = _factorcal_fit(fits[train], static)
        res = {"factorcal": held_out_errors(X, Z, K, dist, v_test, static)}
        v_train = views_of(ds, blocks[train])
        Kg = None if given is None else np.array([[given[0], 0, given[2]],
                                                   [0, given[1], given[3]], [0, 0, 1.0]])
        for method, (Xo, Zo, Ko, do) in opencv_hand_eye(
                v_train, static, Kg, None if given is None else given[4:9]).items():
            res[method] = held_out_errors(Xo, Zo, Ko, do, v_test, static)
        out["splits"][f"{train}->{test}"] = res
    a, b = fits["first"], fits["second"]
    out["nees"] = {n: pose_nees(a.values[n], a.covariance[n], b.values[n], b.covariance[n])
                   for n in names}
    out["names"] = list(names)
    return out


def pose_difference(a, b) -> dict:
    """|t_b - t_a| (mm) and the angle of R_a^T R_b (deg) of two poses (R, t m)."""
    return {"translation_mm": float(1e3 * np.linalg.norm(b[1] - a[1])),
            "rotation_deg": float(np.degrees(np.linalg.norm(so3_log(a[0].T @ b[0]))))}


def full_comparison(dataset_dir, cal_data=None, *, robust: str = "trim") -> dict:
    """factorcal on all stops against OpenCV's closed forms on the same data and, with
    ``cal_data``, the source's own transforms (:func:`source_transforms`): the difference of
    each from factorcal's estimate, per unknown, and factorcal's chi2/dof."""
    from .dataset import load_dataset
    from .solve import calibrate

    ds = load_dataset(dataset_dir)
    sol = calibrate(ds, robust=robust)
    static = "T_base_camera" in sol.values
    names, X, Z, _, _ = _factorcal_fit(sol, static)
    given = ds.sensors[ds.observations[0].sensor].intrinsics
    Kg = None if given is None else np.array([[given[0], 0, given[2]], [0, given[1], given[3]],
                                              [0, 0, 1.0]])
    others = {m: (Xo, Zo) for m, (Xo, Zo, _, _) in opencv_hand_eye(
        views_of(ds), static, Kg, None if given is None else given[4:9]).items()}
    if cal_data is not None:
        src = load_source(cal_data)
        mine = source_transforms(src)
        if all(n in mine for n in names):
            others["source"] = tuple((mine[n][0], 1e-3 * mine[n][1]) for n in names)
    out = {"chi2_dof": sol.chi2 / sol.dof, "dof": sol.dof,
           "downweighted_rows": sum(int(s["downweighted"]) for s in sol.residuals.values()),
           "factorcal": {n: {"translation_mm": [float(1e3 * x) for x in sol.values[n][1]],
                             "std_mm": [float(1e3 * x) for x in
                                        np.sqrt(np.diag(sol.values[n][0] @ sol.covariance[n][3:, 3:]
                                                        @ sol.values[n][0].T))]}
                         for n in names},
           "difference_from_factorcal": {}}
    for m, (Xo, Zo) in others.items():
        out["difference_from_factorcal"][m] = {names[0]: pose_difference(X, Xo),
                                               names[1]: pose_difference(Z, Zo)}
    return out


# --- command line (python -m factorcal.import_industrial) ---------------------------------------


def _parser():
    p = argparse.ArgumentParser(prog="python -m factorcal.import_industrial",
                                description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    i = sub.add_parser("import", help="cal_data.yaml (+ its images) -> factorcal dataset")
    i.add_argument("cal_data", type=Path)
    i.add_argument("out_dir", type=Path)
    i.add_argument("--corners", type=Path, help="earlier detections (t,corner,u,v) instead of "
                   "the images")
    i.add_argument("--image-size", type=int, nargs=2, metavar=("W", "H"))
    i.add_argument("--intrinsics", default="unknown", choices=("unknown", "source"))
    i.add_argument("--quiet", action="store_true")
    c = sub.add_parser("check", help="block validation: halves of the stops, both ways")
    c.add_argument("dataset", type=Path)
    c.add_argument("--work", type=Path, required=True, help="folder for the block datasets")
    c.add_argument("--robust", default="trim", choices=("trim", "huber", "cauchy", "none"))
    c.add_argument("--source", type=Path, help="the source's cal_data.yaml: compare with its "
                   "own transforms too")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "import":
            s = import_industrial(args.cal_data, args.out_dir, corners=args.corners,
                                  image_size=args.image_size, intrinsics=args.intrinsics,
                                  quiet=args.quiet)
            if not args.quiet:
                print(f"{s['views']} of {s['stops']} stops, {s['corners']} corners -> "
                      f"{s['dataset']}" + "".join(f"\nleft out: {a} ({b})"
                                                  for a, b in s["skipped"]))
        else:
            doc = {"all_stops": full_comparison(args.dataset, args.source, robust=args.robust),
                   "blocks": block_check(args.dataset, args.work, robust=args.robust)}
            print(yaml.safe_dump(doc, sort_keys=False, width=100), end="")
    except InputError as err:
        print(f"factorcal: error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
