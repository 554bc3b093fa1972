"""Checkerboard corners from camera images (OpenCV), written as a factorcal dataset.

Two OpenCV detectors for the ``rows x cols`` inner corners: ``classic``, OpenCV's own sample
pipeline (``findChessboardCorners`` then ``cornerSubPix`` in an 11x11 window), and ``sb``
(``findChessboardCornersSB`` with ``CALIB_CB_ACCURACY``). On OpenCV's left*.jpg they disagree
by ~4 px in fx (536.1 vs 532.3 from ``calibrateCamera`` itself, 4 sigma): a corner bias of one
of them, not of the solver. A view where the whole board is not found is skipped and counted. Corner ``j``
is OpenCV's row-major index, which is DESIGN §6's: it sits at ``(c * square, r * square, 0)``.
The dataset this writes calibrates the intrinsics with one unknown board pose per view
(``unknown: per_sample``): OpenCV's ``calibrateCamera`` problem, in the one engine.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path

import cv2
import numpy as np
import yaml

from . import png
from .errors import Finding, InputError, Shown
from .files import atomic_dir

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: Corner noise written with the observation (px): OpenCV's own RMS on its sample is 0.39 px.
CORNER_SIGMA_PX = 0.4


SUBPIX_WINDOW = (11, 11)
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.01)


def detect_chessboard(image: np.ndarray, rows: int, cols: int, method: str = "classic"):
    """(rows*cols, 2) corner pixels of one grey image, or None when the board is not found."""
    if method == "sb":
        found, corners = cv2.findChessboardCornersSB(image, (cols, rows),
                                                     flags=cv2.CALIB_CB_ACCURACY)
    else:
        found, corners = cv2.findChessboardCorners(image, (cols, rows))
        if found:
            corners = cv2.cornerSubPix(image, corners, SUBPIX_WINDOW, (-1, -1), SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(float) if found else None


def image_files(images_dir) -> list[Path]:
    """The camera images of a folder, sorted by name (view k of the dataset is the k-th)."""
    images_dir = Path(images_dir)
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) \
        if images_dir.is_dir() else []
    if not files:
        raise InputError(str(images_dir), "images", "a folder of camera images",
                         Shown("no image files"))
    return files


def read_grey(path: Path) -> np.ndarray:
    """One image as 8-bit grey (as OpenCV reads it: :func:`factorcal.png.read_grey`), or
    InputError naming the file."""
    img = png.read_grey(path)
    if img is None:
        raise InputError(str(path), "image", "an image file OpenCV can read",
                         Shown("a file that is not an image"))
    return img


def write_corners_dataset(out_dir, *, description: str, image_size, targets: dict,
                          corners: dict, sigma_px: float, intrinsics: dict | None = None) -> Path:
    """Write (atomically) a dataset of checkerboard-corner observations from one camera.

    ``targets``: name -> ``{rows, cols, square}`` (inner corners, square in mm), each a
    ``kind: checkerboard`` target in its own frame (the name) with one unknown pose per view
    (``T_camera_<name>``, ``unknown: per_sample``), or with ``static: True`` one unknown pose
    for all views (camera and target both still; the result then lists it). ``corners``: name -> rows
    ``(t, corner, u, v)`` (s, index j = r*cols + c, px). One target writes ``corners.csv``,
    several ``corners_<name>.csv``. ``intrinsics``: ``{fx, fy, cx, cy, dist}`` of a calibrated
    camera, or None to calibrate them.
    """
    single = len(targets) == 1
    files = {name: "corners.csv" if single else f"corners_{name}.csv" for name in targets}
    doc = {
        "format": "factorcal-dataset/1",
        "description": description,
        "length_unit": "mm",
        "transforms": [{"parent": "camera", "child": name,
                        "unknown": True if g.get("static") else "per_sample"}
                       for name, g in targets.items()],
        "sensors": {"cam": {"kind": "camera", "frame": "camera", "model": "opencv5",
                            "intrinsics": "unknown" if intrinsics is None else intrinsics,
                            "image_size": [int(x) for x in image_size]}},
        "targets": {name: {"kind": "checkerboard", "frame": name, "rows": int(g["rows"]),
                           "cols": int(g["cols"]), "square": float(g["square"])}
                    for name, g in targets.items()},
        "observations": [{"sensor": "cam", "target": name, "file": files[name],
                          "sigma_px": sigma_px} for name in targets],
    }
    with atomic_dir(out_dir) as tmp:
        for name, rows in corners.items():
            buf = io.StringIO()
            w = csv.writer(buf, lineterminator="\n")
            w.writerow(["t", "corner", "u", "v"])
            w.writerows([f"{t:.6f}", int(j), f"{u:.4f}", f"{v:.4f}"] for t, j, u, v in rows)
            (tmp / files[name]).write_text(buf.getvalue())
        (tmp / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return Path(out_dir)


def chessboard_dataset(images_dir, rows: int, cols: int, square_mm: float, out_dir,
                       sigma_px: float = CORNER_SIGMA_PX, method: str = "classic") -> dict:
    """Detect the board in every image of a folder (sorted by name; view k gets t = k s) and
    write a dataset for intrinsics calibration, its corners observed with ``sigma_px``.
    Returns a summary (views found, skipped); InputError, and nothing written, when the board
    is found in no image."""
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    files = image_files(images_dir)
    rows_out, skipped, size = [], [], None
    for k, f in enumerate(files):
        img = read_grey(f)
        size = size or (img.shape[1], img.shape[0])
        corners = detect_chessboard(img, rows, cols, method)
        if corners is None:
            skipped.append(f.name)
            continue
        rows_out += [(float(k), j, u, v) for j, (u, v) in enumerate(corners)]
    if not rows_out:  # nothing to calibrate from: refused before anything is written
        raise InputError(str(images_dir), "images", f"at least one image in which the whole "
                         f"{rows}x{cols} board (inner corners, ROWSxCOLS) is found",
                         Finding(f"it is found in none of the {len(files)} images"))
    write_corners_dataset(
        out_dir,
        description=f"checkerboard corners of {images_dir.name} (factorcal detect_board): "
                    f"{len(files) - len(skipped)} of {len(files)} views; view k at t = k s, "
                    f"in the order {', '.join(f.name for f in files)}",
        image_size=size, targets={"board": {"rows": rows, "cols": cols, "square": square_mm}},
        corners={"board": rows_out}, sigma_px=sigma_px)
    return {"views": len(files), "found": len(files) - len(skipped), "skipped": skipped,
            "files": [f.name for f in files], "dataset": out_dir}


def sigma_px_option(args, default: float, applies: bool = True) -> float:
    """``factorcal detect --sigma-px``: the detection noise written into the dataset (px), or
    ``default`` when it is not given; refused (exit 2) when it is not a number > 0, or given
    where nothing takes it (``applies`` False: a detector that writes a bare CSV)."""
    value = getattr(args, "sigma_px", None)
    if value is None:
        return default
    if not applies:
        raise InputError("command line", "--sigma-px", "--sigma-px only where a dataset is "
                         "written (--chessboard, --charuco, --aruco, a PLUS recording); a CSV "
                         "observation's sigma_px is set in the dataset.yaml that lists it",
                         Finding(f"--sigma-px {value:g} with a CSV output"))
    if not (np.isfinite(value) and value > 0):
        raise InputError("command line", "--sigma-px", "a detection noise in pixels (> 0)",
                         value)
    return float(value)
