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

from .errors import InputError, Shown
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


def chessboard_dataset(images_dir, rows: int, cols: int, square_mm: float, out_dir,
                       sigma_px: float = CORNER_SIGMA_PX, method: str = "classic") -> dict:
    """Detect the board in every image of a folder (sorted by name; view k gets t = k s) and
    write a dataset for intrinsics calibration. Returns a summary (views found, skipped)."""
    images_dir, out_dir = Path(images_dir), Path(out_dir)
    files = sorted(p for p in images_dir.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) \
        if images_dir.is_dir() else []
    if not files:
        raise InputError(str(images_dir), "images", "a folder of camera images",
                         Shown("no image files"))
    rows_out, skipped, size = [], [], None
    for k, f in enumerate(files):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise InputError(str(f), "image", "an image file OpenCV can read",
                             Shown("a file that is not an image"))
        size = size or (img.shape[1], img.shape[0])
        corners = detect_chessboard(img, rows, cols, method)
        if corners is None:
            skipped.append(f.name)
            continue
        rows_out += [[f"{k:.6f}", j, f"{u:.4f}", f"{v:.4f}"] for j, (u, v) in enumerate(corners)]
    doc = {
        "format": "factorcal-dataset/1",
        "description": f"checkerboard corners of {images_dir.name} (factorcal detect_board): "
                       f"{len(files) - len(skipped)} of {len(files)} views; view k at t = k s, "
                       f"in the order {', '.join(f.name for f in files)}",
        "length_unit": "mm",
        "transforms": [{"parent": "camera", "child": "board", "unknown": "per_sample"}],
        "sensors": {"cam": {"kind": "camera", "frame": "camera", "model": "opencv5",
                            "intrinsics": "unknown", "image_size": list(size)}},
        "targets": {"board": {"kind": "checkerboard", "frame": "board", "rows": rows,
                              "cols": cols, "square": square_mm}},
        "observations": [{"sensor": "cam", "target": "board", "file": "corners.csv",
                          "sigma_px": sigma_px}],
    }
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["t", "corner", "u", "v"])
    w.writerows(rows_out)
    with atomic_dir(out_dir) as tmp:
        (tmp / "corners.csv").write_text(buf.getvalue())
        (tmp / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    return {"views": len(files), "found": len(files) - len(skipped), "skipped": skipped,
            "files": [f.name for f in files], "dataset": out_dir}
