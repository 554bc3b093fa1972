"""Temporal calibration from a probe moved up and down over a flat water-tank bottom (PLUS's check).

PLUS (``vtkPlusTemporalCalibrationAlgo``) records a probe moved perpendicular to the flat bottom
of a water tank, with the tracker and the video in two buffers, and compares two 1-D signals over
time: the probe's position along its principal axis of motion (tracker) and the position of the
bright bottom line in the image (video). The lag ``L`` is what aligns them:

    video(t)  ~  a + b * tracker(t + L)          (t: video timestamps, s)

so ``L`` is PLUS's ``TrackerLagSec`` and, equally, factorcal's ``dt`` of the image sensor
(observation time ``t`` maps to stream time ``t + dt``, DESIGN §6).

PLUS searches ``L`` on a grid (the video frame period, then 1 ms) for the best SSD of the
normalised signals. Here the grid search gives only the start; ``a, b, L`` are then fitted by
least squares (SciPy) with the tracker signal interpolated linearly at ``t + L``, which gives
``L`` to sub-millisecond resolution and its standard error. The residuals of such a fit are
correlated in time (the line detector and the motion are smooth), so the formal sigma is inflated
by the residuals' lag-1 autocorrelation (effective sample count ``n (1 - rho) / (1 + rho)``).

The video metric is PLUS's: the row where the line crosses the image's middle column (the depth of
the bottom below the transducer's centre). It matters: the probe also rocks by a degree or two, and
the line's perpendicular distance from the image corner, which turns with the line's angle about a
~400 px lever, gave a lag 78 ms away (+0.014 s) on PLUS's recording, with a worse fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from .plus import read_sequence

#: PLUS's defaults: the lag is searched in +-MAX_LAG_S; each signal must swing at least this much.
MAX_LAG_S = 0.5
MIN_TRACKER_SWING_MM = 8.0
MIN_VIDEO_SWING_PX = 30.0
#: Line detection: a column counts where its peak is above this share of the frame's brightest
#: column peak; its line position is the intensity centroid of the pixels above
#: PEAK_SHARE x its own peak (PLUS: 0.5); a frame needs this many columns.
COLUMN_PEAK_SHARE = 0.3
PEAK_SHARE = 0.5
MIN_COLUMNS = 20
#: A line whose direction has a smaller x component is (nearly) vertical: not a tank bottom.
MIN_LINE_DX = 0.01
#: Column step of the scan (px): every 4th column, as PLUS's 4x down-sampling.
COLUMN_STEP = 4
#: Tracker matrices in the PLUS water-tank buffers are orthonormal to ~2e-4 only.
TRACKER_ROT_TOL = 1e-3


@dataclass
class LagEstimate:
    lag_s: float  # L: video(t) ~ a + b tracker(t + L); PLUS's TrackerLagSec
    std_s: float  # standard error of L (autocorrelation-inflated)
    std_formal_s: float  # the least-squares sigma assuming independent residuals
    scale: float  # b, px per mm (sign: which way the line moves)
    rms_px: float  # residual RMS of the fit
    n_frames: int  # video frames used
    rho: float  # lag-1 autocorrelation of the residuals


def line_position(image: np.ndarray) -> float:
    """Row (px) where the bright bottom line crosses the image's middle column, NaN if none
    (PLUS's video position metric).

    Every ``COLUMN_STEP``-th column is a scan line: where its peak is bright enough, the line's
    row there is the intensity centroid of the pixels above ``PEAK_SHARE`` of that peak; OpenCV's
    robust ``fitLine`` (Huber) fits the line through those points.
    """
    img = cv2.GaussianBlur(image, (5, 5), 0).astype(float)
    cols = np.arange(0, img.shape[1], COLUMN_STEP)
    prof = img[:, cols]  # (H, C)
    peak = prof.max(axis=0)
    use = peak >= COLUMN_PEAK_SHARE * max(peak.max(), 1.0)
    if peak.max() <= 0 or use.sum() < MIN_COLUMNS:
        return float("nan")
    w = np.where(prof >= PEAK_SHARE * peak, prof, 0.0)[:, use]
    rows = np.arange(img.shape[0], dtype=float)
    v = (w * rows[:, None]).sum(axis=0) / w.sum(axis=0)
    pts = np.column_stack([cols[use], v]).astype(np.float32)
    vx, vy, x0, y0 = cv2.fitLine(pts, cv2.DIST_HUBER, 0, 0.01, 0.01).reshape(-1)
    if abs(vx) < MIN_LINE_DX:  # (nearly) vertical: no crossing of the middle column to speak of
        return float("nan")
    return float(y0 + (0.5 * (img.shape[1] - 1) - x0) * vy / vx)


def tracker_position(positions_mm: np.ndarray) -> np.ndarray:
    """Projection (mm) of the probe positions (N, 3) on their principal axis of motion (PCA)."""
    c = positions_mm - positions_mm.mean(axis=0)
    _, _, Vt = np.linalg.svd(c, full_matrices=False)
    return c @ Vt[0]


def estimate_lag(t_video, video_px, t_tracker, tracker_mm, max_lag_s: float = MAX_LAG_S):
    """Fit ``video(t) = a + b tracker(t + L)`` (tracker interpolated linearly); see the module
    docstring. Only video frames whose ``t + L`` stays inside the tracker's range for every
    ``|L| <= max_lag_s`` are used, so the residual set does not change with L."""
    t_video, video_px = np.asarray(t_video, float), np.asarray(video_px, float)
    t_tracker, tracker_mm = np.asarray(t_tracker, float), np.asarray(tracker_mm, float)
    keep = (np.isfinite(video_px) & (t_video - max_lag_s >= t_tracker[0])
            & (t_video + max_lag_s <= t_tracker[-1]))
    tv, yv = t_video[keep], video_px[keep]
    if np.ptp(yv) < MIN_VIDEO_SWING_PX or np.ptp(tracker_mm) < MIN_TRACKER_SWING_MM:
        raise ValueError("the signals do not swing enough for a temporal calibration")

    def h(L):
        return np.interp(tv + L, t_tracker, tracker_mm)

    def linear_fit(L):
        A = np.column_stack([np.ones_like(tv), h(L)])
        coef, *_ = np.linalg.lstsq(A, yv, rcond=None)
        return coef, yv - A @ coef

    # coarse start: the grid at 1 ms (the linear fit absorbs offset, scale and sign)
    grid = np.arange(-max_lag_s, max_lag_s + 1e-9, 1e-3)
    cost = [float(np.sum(linear_fit(L)[1] ** 2)) for L in grid]
    L0 = float(grid[int(np.argmin(cost))])
    (a0, b0), _ = linear_fit(L0)

    def residual(x):
        a, b, L = x
        return a + b * h(L) - yv

    def jac(x):
        a, b, L = x
        # d h / d L: the tracker signal's slope on each interpolation interval
        k = np.clip(np.searchsorted(t_tracker, tv + L) - 1, 0, len(t_tracker) - 2)
        slope = (tracker_mm[k + 1] - tracker_mm[k]) / (t_tracker[k + 1] - t_tracker[k])
        return np.column_stack([np.ones_like(tv), h(L), b * slope])

    sol = least_squares(residual, [a0, b0, L0], jac=jac, method="lm")
    r = sol.fun
    n, p = len(r), 3
    s2 = float(r @ r) / (n - p)
    cov = s2 * np.linalg.inv(sol.jac.T @ sol.jac)
    std_formal = float(np.sqrt(cov[2, 2]))
    rho = float(np.corrcoef(r[:-1], r[1:])[0, 1])
    inflate = np.sqrt((1 + rho) / (1 - rho)) if rho > 0 else 1.0
    return LagEstimate(lag_s=float(sol.x[2]), std_s=std_formal * inflate,
                       std_formal_s=std_formal, scale=float(sol.x[1]),
                       rms_px=float(np.sqrt(np.mean(r**2))), n_frames=n, rho=rho)


def water_tank_lag(tracker_file, video_file, transform: str = "ProbeToTracker",
                   max_lag_s: float = MAX_LAG_S) -> LagEstimate:
    """PLUS's temporal calibration on a water-tank recording: the tracker buffer (probe poses)
    and the video buffer (B-mode frames of the tank bottom), both PLUS sequence metafiles."""
    tr = read_sequence(tracker_file, load_images=False, rot_tol=TRACKER_ROT_TOL)
    vi = read_sequence(video_file)
    ok = tr.ok[transform]
    t_tr = tr.timestamps[ok]
    # PLUS computes the principal axis inside the common time range only
    common = (t_tr >= vi.timestamps[0] - max_lag_s) & (t_tr <= vi.timestamps[-1] + max_lag_s)
    pos = tracker_position(tr.transforms[transform][ok][common, :3, 3])
    t_tr = t_tr[common]
    frames = np.flatnonzero(vi.image_ok)
    y = np.array([line_position(vi.images[k]) for k in frames])
    return estimate_lag(vi.timestamps[frames], y, t_tr, pos, max_lag_s)
