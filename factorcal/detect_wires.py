"""N-wire phantom segmentation: the wire echoes of B-mode frames, labelled with the phantom's wire
indices by the phantom's own geometry, written as a ``us_wires.csv`` observation (DESIGN.md §6).

Pipeline per frame (OpenCV throughout, after the seed paper's section D): Gaussian filter,
threshold (a fraction of the frame's peak, never below an absolute floor), morphological closing,
connected components; each echo's centre is the intensity-weighted centroid (above the threshold)
of its component, in the DESIGN §2 image frame (origin at pixel (0,0), u along columns, v along
rows). The echoes are then grouped into ``n_patterns`` lines of 3 nearly collinear points (one
line per N). A frame whose lines are incomplete or ambiguous is rejected with a reason, never
guessed.

**Labels.** Which line is which N pattern, and which end of a line is the pattern's first wire,
depends on how the probe is held, so it is read from the phantom, not from a convention. The
lines of one frame are parallel cuts of the image plane through the N patterns, so the frame
admits four labellings: the lines in depth order or reversed (``pattern_order``), the points of
each line from left to right or right to left (``wire_order``). Each is tested against the
wires' 3-D geometry (:func:`labelling_fit`): the affine map ``p = u c1 + v c2 + t`` from pixels
to the phantom frame (``c1 = s_u r1``, ``c2 = s_v r2``) that puts every labelled echo on its
wire is fitted by least squares, and its RMS distance from the wires, in pixels of the fitted
spacing, says how well the labelling agrees with the phantom. N patterns are asymmetric (the
middle wire's position along its N tells the diagonal's direction), so on an asymmetric phantom
(PLUS's fCal 1.2 and 2.0) exactly one labelling fits: 1.6-1.8 px against 11-25 px for the other
three. A phantom that is symmetric under a half turn (seed 002's Z phantom, each N centred on one
axis) fits a labelling and its mirror equally well, in every frame: the image alone cannot tell
them apart, the tracked motion can (:func:`tracking_choice`, used by factorcal.pipeline).
:func:`label_sequence` chooses one labelling for a recording, and rejects the frames in which it
fits worse than ``geometry_tol_px``; a labelling the dataset states (``wire_order:
right_to_left``, say) is refused when the geometry contradicts it.

**Speed.** Segmentation runs on windows around the pixels that can pass the threshold, not on
the whole frame (:func:`find_echoes`): a blurred pixel can exceed the threshold (never below
``threshold_min`` nor the background floor) only within the blur kernel's reach of a raw pixel
above it, so the blur, threshold, closing and components are computed exactly, but only there,
in one mosaic of those windows. The frame's background floor (``threshold_snr``) is taken as 0
where that is provable (a black background, as PLUS's frames have); on speckled B-mode frames,
where the floor sets the threshold, it is measured on the whole frame first (a uint8 blur and
its quartiles from a histogram of grey levels, :func:`order_percentiles`). The output is the
whole-frame computation's (:func:`find_echoes_reference`, kept as the definition and tested
against it), on PLUS's 188 + 190 frames the same as before the windows.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import yaml

from factorcal.errors import Finding, InputError
from factorcal.errors import Shown as _Shown
from factorcal.files import write_atomic

#: default parameters of :func:`detect_frame` (pixels unless said otherwise). A dataset sets
#: any of them under its wires target's ``detect:`` key (factorcal.pipeline.target_settings).
DEFAULT_PARAMS: dict = {
    "blur_sigma": 1.5,  # Gaussian filter std
    "threshold_fraction": 0.25,  # of the blurred frame's peak
    "threshold_min": 40.0,  # absolute floor (0..255)
    # and never below the background (median of the blurred frame) plus this many of its
    # spreads ((75th - 50th percentile) / 0.674): speckle of log-compressed B-mode frames stays
    # under it; on PLUS's black background it is under threshold_min (None: no such floor)
    "threshold_snr": 5.0,
    "retry_threshold_fraction": 0.12,  # when too few echoes: once more at this fraction (None: no)
    "retry_threshold_min": 25.0,
    "close_radius": 3,  # elliptic closing kernel radius
    "min_area": 6,  # components smaller than this are speckle
    # a component straight below a brighter one (its centroid within the brighter one's
    # columns), at most this much deeper, is a reverberation of it (comet tail): dropped
    # (None: kept)
    "tail_px": 40.0,
    "max_candidates": 16,  # the strongest components considered for the pattern
    "min_strength_ratio": 0.04,  # a candidate's summed intensity >= ratio * the 9th strongest's
    "line_tol": 6.0,  # max distance of the middle echo from the line through the outer two
    "max_line_angle_deg": 35.0,  # a line's angle from the image u axis
    "max_angle_diff_deg": 10.0,  # lines of one frame are near parallel
    "outer_px": (120.0, 800.0),  # distance between the outer echoes of an N
    "min_mid_fraction": 0.05,  # the middle echo lies strictly between the outer two
    "min_line_gap": 25.0,  # min distance between lines (perpendicular to them)
    "ambiguity_margin": 3.0,  # the best set's cost must beat the runner-up's by this (px)
    # labels (see the module docstring): 'geometry' (from the phantom's wires, which the caller
    # passes), or a stated convention: within a line 'right_to_left' (PLUS's MF orientation) or
    # 'left_to_right'; lines 'top_to_bottom' or 'bottom_to_top' (the wires list's patterns in
    # that order). Without the wires, PLUS's convention is the only one a caller can get.
    "wire_order": "right_to_left",
    "pattern_order": "top_to_bottom",
    "geometry_tol_px": 5.0,  # a labelling whose fit is worse than this (px RMS) is refused
    "geometry_margin": 3.0,  # the chosen labelling's fit beats every other's by this factor
    "roi": None,  # (u0, v0, width, height) clip rectangle, or None for the whole frame
}

WIRE_ORDERS = ("left_to_right", "right_to_left")
PATTERN_ORDERS = ("top_to_bottom", "bottom_to_top")
#: The four labellings a frame's lines admit, as (pattern_order, wire_order).
LABELLINGS = tuple(itertools.product(PATTERN_ORDERS, WIRE_ORDERS))


@dataclass
class Echo:
    """One bright blob: a sub-pixel centre and its quality scores."""

    u: float
    v: float
    area: int  # pixels in the (closed) component
    peak: float  # max blurred intensity
    strength: float  # sum of (blurred intensity - threshold) over the component
    elongation: float  # sqrt(major / minor eigenvalue of the intensity second moments), >= 1


@dataclass
class FrameDetection:
    """The result of :func:`detect_frame`.

    ``ok``: all ``3 * n_patterns`` wires labelled; then ``points[j]`` is the (u, v) of wire j
    (pixels), ``residuals[j]`` its line-fit residual (px, distance from its pattern's line) and
    ``echoes[echo_index[j]]`` its blob. Otherwise ``points`` is None and ``reason`` says why.
    ``lines`` (n_patterns, 3, 2): the N lines found, top to bottom, each left to right (set
    whenever lines were found); ``fits``: labelling -> RMS px of :func:`labelling_fit` (when the
    phantom's wires were given); ``labelling``: the (pattern_order, wire_order) of ``points``.
    """

    ok: bool
    reason: str | None
    echoes: list[Echo]
    points: np.ndarray | None = None  # (3*n_patterns, 2) u, v in wire order
    residuals: np.ndarray | None = None  # (3*n_patterns,) px
    echo_index: list[int] | None = None
    cost: float | None = None
    runner_up_cost: float | None = None
    threshold: float = 0.0
    extra: dict = field(default_factory=dict)
    lines: np.ndarray | None = None  # (n, 3, 2) top to bottom, each left to right
    line_residuals: np.ndarray | None = None  # (n, 3) px, in the order of ``lines``
    line_echoes: list | None = None  # (n, 3) echo indices, in the order of ``lines``
    fits: dict | None = None  # (pattern_order, wire_order) -> RMS px
    labelling: tuple | None = None

    @property
    def wire_ids(self) -> np.ndarray | None:
        return None if self.points is None else np.arange(len(self.points))

    def label(self, labelling: tuple) -> None:
        """Set ``points``, ``residuals`` and ``echo_index`` to ``labelling`` =
        (pattern_order, wire_order) of the lines found (``ok`` becomes True)."""
        self.points = arranged(np.asarray(self.lines, dtype=float), labelling)
        self.residuals = arranged(np.asarray(self.line_residuals, dtype=float), labelling)
        self.echo_index = [int(i) for i in arranged(np.asarray(self.line_echoes), labelling)]
        self.labelling = tuple(labelling)
        self.ok, self.reason = True, None

    def reject(self, reason: str) -> None:
        self.ok, self.reason = False, reason
        self.points = self.residuals = self.echo_index = None


_CHOICES = {"wire_order": ("geometry",) + WIRE_ORDERS,
            "pattern_order": ("geometry",) + PATTERN_ORDERS}


def _params(params: dict | None) -> dict:
    p = dict(DEFAULT_PARAMS)
    if params:
        unknown = set(params) - set(p)
        if unknown:
            raise ValueError(f"unknown detect_frame parameters: {sorted(unknown)}")
        p.update(params)
    for key, choices in _CHOICES.items():
        if p[key] not in choices:
            raise ValueError(f"{key} must be one of {', '.join(choices)}, got {p[key]!r}")
    if not 0.0 <= float(p["threshold_fraction"]) <= 1.0:
        raise ValueError(f"threshold_fraction must be in [0, 1], got {p['threshold_fraction']!r}")
    return p


# --------------------------------------------------------------------------------------------
# echoes
# --------------------------------------------------------------------------------------------


def _crop(image: np.ndarray, p: dict):
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"detect_frame needs a 2-D uint8 image, got {image.dtype} {image.shape}")
    if p["roi"] is None:
        return image, 0, 0
    u0, v0, w, h = (int(x) for x in p["roi"])
    return image[v0:v0 + h, u0:u0 + w], u0, v0


def _blur_radius(sigma: float) -> int:
    """Half the kernel width OpenCV's GaussianBlur uses for a float image of this sigma
    (``ksize = round(8 sigma + 1) | 1``)."""
    return (int(round(sigma * 8.0 + 1.0)) | 1) // 2  # round half to even, as cvRound


def _threshold(blur_peak: float, p: dict, snr_level: float | None) -> float:
    thr = max(float(p["threshold_min"]), float(p["threshold_fraction"]) * blur_peak)
    if snr_level is not None:
        thr = max(thr, snr_level)
    return thr


def _snr_level(img: np.ndarray, p: dict) -> float | None:
    """The background floor ``median + threshold_snr * spread`` of the frame blurred to
    ``blur_sigma``, read at its even pixels, spread = (75th - 50th percentile) / 0.674 (None
    when ``threshold_snr`` is None or the frame is empty). The blur is OpenCV's uint8 -> float32
    filter (:func:`_blur_u8`): 7x faster than blurring the frame as float32, and equal to that
    blur wherever a vector lane computes it (a frame 640 wide: every pixel), to 3e-5 grey
    elsewhere; this statistic is defined on it, for the windows and the whole-frame reference
    alike."""
    if p["threshold_snr"] is None or not img.size:
        return None
    s = float(p["blur_sigma"])
    even = (_blur_u8(img, s) if s > 0 else img.astype(np.float32))[::2, ::2]
    med, q75 = order_percentiles(even, (50.0, 75.0))
    return float(med) + float(p["threshold_snr"]) * float(q75 - med) / 0.6745


def _blur_u8(img: np.ndarray, sigma: float) -> np.ndarray:
    """A uint8 frame blurred to ``sigma`` (px) with GaussianBlur's float32 kernel and border,
    as float32, by OpenCV's uint8 -> float32 separable filter."""
    k = cv2.getGaussianKernel(2 * _blur_radius(sigma) + 1, sigma, cv2.CV_32F)
    return cv2.sepFilter2D(img, cv2.CV_32F, k, k)


def order_percentiles(values: np.ndarray, qs) -> list:
    """``np.percentile(values, list(qs))`` (linear interpolation; finite values of a range under
    2^16) by two order statistics per q: the values are binned by their floor (one histogram),
    and only the bins that hold an order statistic are sorted. The same numbers (the two
    order statistics and numpy's own interpolation between them, tests/test_detect_wires.py) in
    a quarter of the time on a frame's 76,800 even pixels."""
    v = np.ascontiguousarray(values).reshape(-1)  # one copy: the passes below read it 4x
    n = v.size
    if n == 0 or v.dtype.kind != "f":
        return list(np.percentile(v, list(qs)))
    lo = np.floor(v.min())
    span = float(v.max()) - lo if np.isfinite(lo) else np.inf
    if not span < 2 ** 16:
        return list(np.percentile(v, list(qs)))
    if span < 256:  # grey levels: uint8 bins, counted by OpenCV (a third of bincount's time)
        bins = (v - lo if lo else v).astype(np.uint8)
        counts = cv2.calcHist([bins], [0], None, [256], [0, 256]).ravel().astype(np.intp)
    else:
        bins = (v - lo).astype(np.intp)
        counts = np.bincount(bins)
    cum = np.cumsum(counts)
    cache: dict = {}

    def kth(k):  # the k-th smallest value (0-based)
        b = int(np.searchsorted(cum, k, side="right"))
        if b not in cache:
            cache[b] = np.sort(v[bins == b])
        return cache[b][k - (int(cum[b - 1]) if b else 0)]

    out = []
    for q in qs:
        at = float(q) / 100.0 * (n - 1)  # numpy's virtual index
        i = int(np.floor(at))
        a, b = kth(i), kth(min(i + 1, n - 1))
        # numpy's linear interpolation (_lerp) as it runs for a float array and a list of q:
        # the difference in the array's dtype, the rest in float64, from the nearer end
        t, diff = at - i, float(b - a)
        out.append(np.float64(float(a) + diff * t if t < 0.5 else float(b) - diff * (1.0 - t)))
    return out


def find_echoes_reference(image: np.ndarray, params: dict | None = None
                          ) -> tuple[list[Echo], float]:
    """:func:`find_echoes` computed on the whole frame: the definition the windowed computation
    reproduces (kept for the tests, and taken where the windows cannot be proven exact)."""
    p = _params(params)
    img, u0, v0 = _crop(image, p)
    f = img.astype(np.float32)
    s = float(p["blur_sigma"])
    blur = cv2.GaussianBlur(f, (0, 0), s) if s > 0 else f
    peak = float(blur.max()) if blur.size else 0.0
    thr = _threshold(peak, p, _snr_level(img, p))
    _, mask = cv2.threshold(blur, thr, 255, cv2.THRESH_BINARY)
    mask = mask.astype(np.uint8)
    r = int(p["close_radius"])
    if r > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    weight = np.clip(blur - thr, 0, None)
    echoes, cols = [], []  # cols: each echo's component's first and last column
    for i in range(1, n):
        x, y, w, h, area = stats[i]
        if area < p["min_area"]:
            continue
        lab = labels[y:y + h, x:x + w] == i
        wt = np.where(lab, weight[y:y + h, x:x + w], 0).astype(np.float64)
        tot = wt.sum()
        if tot <= 0:
            continue
        yy, xx = np.mgrid[0:h, 0:w]
        cu = (wt * xx).sum() / tot
        cv = (wt * yy).sum() / tot
        duu = (wt * (xx - cu) ** 2).sum() / tot
        dvv = (wt * (yy - cv) ** 2).sum() / tot
        duv = (wt * (xx - cu) * (yy - cv)).sum() / tot
        ev = np.linalg.eigvalsh(np.array([[duu, duv], [duv, dvv]]))
        elong = float(np.sqrt(ev[1] / max(ev[0], 1e-9)))
        echoes.append(Echo(u=float(cu + x + u0), v=float(cv + y + v0), area=int(area),
                           peak=float(blur[y:y + h, x:x + w][lab].max()),
                           strength=float(tot), elongation=elong))
        cols.append((x + u0, x + w - 1 + u0))
    return _drop_tails(echoes, cols, p), thr


def _drop_tails(echoes: list[Echo], cols: list, p: dict) -> list[Echo]:
    """Drop comet tails (see ``tail_px``), then sort the echoes strongest first."""
    if p["tail_px"] is not None and echoes:
        u = np.array([e.u for e in echoes])
        v = np.array([e.v for e in echoes])
        peak = np.array([e.peak for e in echoes])
        c = np.array(cols, dtype=float)
        # tail[i, j]: echo i lies straight below the brighter echo j, within tail_px
        dv = v[:, None] - v[None, :]
        tail = ((peak[None, :] > peak[:, None]) & (c[None, :, 0] <= u[:, None])
                & (u[:, None] <= c[None, :, 1]) & (dv > 0) & (dv <= p["tail_px"]))
        echoes = [e for e, t in zip(echoes, tail.any(axis=1)) if not t]
    echoes.sort(key=lambda e: -e.strength)
    return echoes


#: Candidate pixels are grouped into windows on a grid of this many pixels: candidates within
#: two grid cells (at least 2 * CELL_PX + 1 px apart otherwise) share a window.
CELL_PX = 16
#: The windows are worth it only while the candidate pixels are this sparse.
MAX_CANDIDATE_SHARE = 0.05


def find_echoes(image: np.ndarray, params: dict | None = None) -> tuple[list[Echo], float]:
    """The bright blobs of one uint8 frame (strongest first) and the threshold used: the
    whole-frame computation of :func:`find_echoes_reference`, done on windows (see the module
    docstring), or on the whole frame where the windows cannot be proven to give its answer."""
    return _find_echoes(image, _params(params))


def _find_echoes(image: np.ndarray, p: dict) -> tuple[list[Echo], float]:
    img, u0, v0 = _crop(image, p)
    out = _find_echoes_windowed(img, p, u0, v0)
    return out if out is not None else find_echoes_reference(image, p)


def _find_echoes_windowed(img: np.ndarray, p: dict, u0: int, v0: int):
    """:func:`find_echoes` on windows, or None when they cannot be proven exact.

    Why it is exact: every blurred pixel is a convex combination (kernel weights summing to
    one) of the raw pixels within the kernel's reach ``rk``, so one above the threshold (which
    is never below ``floor = threshold_min``) has a raw pixel of at least ``floor`` (less a
    float rounding margin of one grey level) within ``rk``; the closing reaches ``rc``
    further. Candidate pixels (raw > floor - 1) are grouped (any two within 2 * CELL_PX share a
    group), each group's window is its bounding box grown by :func:`window_grow` (windows that
    overlap are merged), so the mask outside the windows is empty and two windows cannot
    interact through the closing. The peak of the blurred frame, when it is above the floor,
    lies in a window; when it is not, the threshold is the floor either way. The background
    floor (``threshold_snr``) is only taken as 0 where :func:`_background_black` proves it;
    elsewhere (speckle) it is measured on the whole frame (:func:`_snr_level`) and raises the
    floor. None where the candidates are not sparse (the
    caller's fallback: the whole frame)."""
    H, W = img.shape
    s = float(p["blur_sigma"])
    r_close = int(p["close_radius"])
    floor = float(p["threshold_min"])
    if s <= 0 or H * W == 0 or floor < 1.0:
        return None
    rk = _blur_radius(s)
    pool = _max_pool2(img)  # one pass over the frame: the max of each 2 x 2 block
    snr_level = None
    if not _background_black(pool, p, rk):
        # speckle: the background floor may set the threshold (it raises the candidates' floor
        # too); it is a statistic of the whole frame's blur, the components are still found
        # in windows
        snr_level = _snr_level(img, p)
        floor = max(floor, snr_level)
    _, cand = cv2.threshold(pool, floor - 1.0, 255, cv2.THRESH_BINARY,
                            dst=_scratch("candidates", pool.shape))
    blocks = cv2.findNonZero(cand)  # candidate blocks (x, y): a raw pixel > floor - 1 in each
    n_cand = 0 if blocks is None else len(blocks)
    if n_cand > MAX_CANDIDATE_SHARE * pool.size:
        return None
    if n_cand == 0:
        return [], _threshold(0.0, p, snr_level)
    windows = _windows(blocks.reshape(-1, 2), H, W, window_grow(rk, r_close))
    margin = max(rk, r_close)  # raw pixels around a window: the blur and the closing
    # the windows' raw crops (each with its margin) side by side in one mosaic, packed in
    # shelves; nothing crosses from one crop to the next: a window's blur reads its own crop,
    # and its mask (and its closing) stays rc + 1 inside it
    heights = [y1 - y0 + 2 * margin for (y0, y1, x0, x1) in windows]
    widths = [x1 - x0 + 2 * margin for (y0, y1, x0, x1) in windows]
    shelf_w = max(max(widths), int(1.5 * np.sqrt(sum(h * w for h, w in zip(heights, widths)))))
    at, x, y, shelf_h = [None] * len(windows), 0, 0, 0
    for i in sorted(range(len(windows)), key=lambda i: -heights[i]):
        if x + widths[i] > shelf_w:
            x, y, shelf_h = 0, y + shelf_h, 0
        at[i] = (y, x)
        x, shelf_h = x + widths[i], max(shelf_h, heights[i])
    mosaic = np.zeros((y + shelf_h, shelf_w), np.uint8)
    valid = np.zeros(mosaic.shape, np.uint8)
    borders = any(y0 == 0 or y1 == H or x0 == 0 or x1 == W for (y0, y1, x0, x1) in windows)
    outside = np.zeros(mosaic.shape, np.uint8) if borders else None  # beyond the frame's edge
    for (y0, y1, x0, x1), h, w, (oy, ox) in zip(windows, heights, widths, at):
        mosaic[oy:oy + h, ox:ox + w] = _raw_crop(img, y0 - margin, y1 + margin,
                                                 x0 - margin, x1 + margin)
        valid[oy + margin:oy + h - margin, ox + margin:ox + w - margin] = 255
        if borders:
            if y0 == 0:
                outside[oy:oy + margin, ox:ox + w] = 255
            if y1 == H:
                outside[oy + h - margin:oy + h, ox:ox + w] = 255
            if x0 == 0:
                outside[oy:oy + h, ox:ox + margin] = 255
            if x1 == W:
                outside[oy:oy + h, ox + w - margin:ox + w] = 255
    # window i's interior starts at mosaic (oy + margin, ox + margin) = frame (y0, x0)
    top = np.array([oy for oy, _ in at]) + margin
    left = np.array([ox for _, ox in at]) + margin
    shift_y = np.array([w[0] for w in windows]) - top
    shift_x = np.array([w[2] for w in windows]) - left
    bottom = top + np.array(heights) - 2 * margin
    right = left + np.array(widths) - 2 * margin
    blur = cv2.GaussianBlur(mosaic.astype(np.float32), (0, 0), s)
    # the frame's peak where it is above the floor (a pixel there lies in a window); where it
    # is not, the threshold is the floor whichever peak is taken
    peak = cv2.minMaxLoc(blur, mask=valid)[1]
    thr = _threshold(float(peak), p, snr_level)
    _, above = cv2.threshold(blur, thr, 255, cv2.THRESH_BINARY)
    above = cv2.bitwise_and(above.astype(np.uint8), valid)
    mask = above
    if r_close > 0:
        # morphologyEx's closing, in its two steps: beyond the frame's border the dilation
        # sees 0 and the erosion 255 (OpenCV's default border values)
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r_close + 1, 2 * r_close + 1))
        dil = cv2.dilate(above, k)
        if outside is not None:
            dil = cv2.bitwise_or(dil, outside)
        mask = cv2.bitwise_and(cv2.erode(dil, k), valid)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8,
                                                           ltype=cv2.CV_16U)
    if n <= 1:
        return [], thr
    # moments of each component's weights (blur above the threshold), in coordinates
    # relative to its bounding box (as the reference computes them); only the pixels above
    # the threshold weigh, and a component's peak is one of them
    xy = cv2.findNonZero(above).reshape(-1, 2)
    xx, yy = xy[:, 0], xy[:, 1]
    idx = yy * labels.shape[1] + xx
    lab = labels.ravel()[idx].astype(np.intp)
    b = blur.ravel()[idx]
    wt = np.clip(b - thr, 0, None).astype(np.float64)
    xr = (xx - stats[lab, cv2.CC_STAT_LEFT]).astype(np.float64)
    yr = (yy - stats[lab, cv2.CC_STAT_TOP]).astype(np.float64)
    wx, wy = wt * xr, wt * yr
    S = [np.bincount(lab, weights=w, minlength=n) for w in
         (wt, wx, wy, wx * xr, wy * yr, wx * yr)]
    peaks = np.full(n, -np.inf)
    np.maximum.at(peaks, lab, b.astype(np.float64))
    comps = np.flatnonzero((stats[:, cv2.CC_STAT_AREA] >= p["min_area"]) & (S[0] > 0))
    comps = comps[comps > 0]
    cx, cy = stats[comps, cv2.CC_STAT_LEFT], stats[comps, cv2.CC_STAT_TOP]
    win = np.argmax((top <= cy[:, None]) & (cy[:, None] < bottom) & (left <= cx[:, None])
                    & (cx[:, None] < right), axis=1)
    fx, fy = cx + shift_x[win] + u0, cy + shift_y[win] + v0  # bounding box corners (frame)
    tot = S[0][comps]
    cu, cv = S[1][comps] / tot, S[2][comps] / tot
    duu = S[3][comps] / tot - cu * cu
    dvv = S[4][comps] / tot - cv * cv
    duv = S[5][comps] / tot - cu * cv
    mid, half = 0.5 * (duu + dvv), np.hypot(0.5 * (duu - dvv), duv)
    elong = np.sqrt((mid + half) / np.maximum(mid - half, 1e-9))
    echoes = [Echo(u=float(a), v=float(b_), area=int(ar), peak=float(pk), strength=float(t),
                   elongation=float(el))
              for a, b_, ar, pk, t, el in zip(cu + fx, cv + fy, stats[comps, cv2.CC_STAT_AREA],
                                              peaks[comps], tot, elong)]
    cols = [(int(x0), int(x0 + w - 1)) for x0, w in zip(fx, stats[comps, cv2.CC_STAT_WIDTH])]
    return _drop_tails(echoes, cols, p), thr


_SCRATCH = threading.local()


def _scratch(name: str, shape: tuple) -> np.ndarray:
    """A reused uint8 buffer of this shape (per thread): a fresh frame-sized array costs its
    page faults on every frame, more than the threshold written into it."""
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    buf = bufs.get(name)
    if buf is None or buf.shape != tuple(shape):
        buf = bufs[name] = np.empty(shape, np.uint8)
    return buf


def _max_pool2(img: np.ndarray) -> np.ndarray:
    """The maximum of each 2 x 2 block of a uint8 frame ((H + 1) // 2, (W + 1) // 2; a block
    past an odd edge holds what it has): a 2 x 2 dilation anchored at its corner, sampled at
    the even pixels."""
    H, W = img.shape
    shape = ((H + 1) // 2, (W + 1) // 2)
    top_left = cv2.dilate(img, np.ones((2, 2), np.uint8), anchor=(0, 0),
                          dst=_scratch("pool_full", img.shape))
    if H % 2 or W % 2:
        return np.ascontiguousarray(top_left[::2, ::2])
    return cv2.resize(top_left, shape[::-1], dst=_scratch("pool", shape),
                      interpolation=cv2.INTER_NEAREST)


def _raw_crop(img: np.ndarray, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
    """img[y0:y1, x0:x1], the rows and columns beyond the frame filled as GaussianBlur's
    default border (BORDER_REFLECT_101) fills them."""
    H, W = img.shape
    t, b, left, right = max(-y0, 0), max(y1 - H, 0), max(-x0, 0), max(x1 - W, 0)
    crop = img[max(y0, 0):min(y1, H), max(x0, 0):min(x1, W)]
    if t or b or left or right:
        crop = cv2.copyMakeBorder(crop, t, b, left, right, cv2.BORDER_REFLECT_101)
    return crop


def _background_black(pool: np.ndarray, p: dict, rk: int) -> bool:
    """True when the background floor (:func:`_snr_level`) is certainly 0 (or not asked
    for), without blurring the frame: when more than three quarters of the blurred frame's even
    pixels are 0, its median and 75th percentile are. A blurred pixel is 0 only where every
    raw pixel within the kernel's reach ``rk`` is, so the 2 x 2 blocks ``pool`` (one per even
    pixel) that hold a lit pixel, dilated by ceil(rk / 2) blocks, cover every even pixel that
    may not be 0; their count decides. PLUS's frames have such a background (the floor is then
    0, under ``threshold_min``); B-mode speckle does not, and is computed on the whole frame."""
    if p["threshold_snr"] is None:
        return True
    _, lit = cv2.threshold(pool, 0, 255, cv2.THRESH_BINARY, dst=_scratch("lit", pool.shape))
    r = (rk + 1) // 2
    lit = cv2.dilate(lit, np.ones((2 * r + 1, 2 * r + 1), np.uint8),
                     dst=_scratch("lit_reach", pool.shape))
    n = pool.size
    # np.percentile's q75 (linear interpolation) is 0 when the values above 0 are at most
    # n - 1 - ceil(0.75 (n - 1)): the order statistic at and above its point are then 0
    return cv2.countNonZero(lit) <= n - 1 - int(np.ceil(0.75 * (n - 1)))


def window_grow(rk: int, rc: int) -> int:
    """How far a window reaches beyond its candidates' bounding box B, for a blur reaching
    ``rk`` and a closing of radius ``rc`` (px): the closed mask of B's candidates lies within
    ``B + rk + rc`` and its dilation within one more pixel, so ``rk + rc + 1`` keeps them
    inside; and two windows that do not overlap have boxes more than twice this apart, so a
    closed pixel of one is more than ``2 g + 1 - (rk + rc) - rk > 2 rc`` from the other's mask,
    out of the closing's reach: ``g > rk + 1.5 rc - 0.5``."""
    return max(rk + rc + 1, int(np.floor(rk + 1.5 * rc - 0.5)) + 1)


def _windows(blocks: np.ndarray, H: int, W: int, grow: int) -> list[tuple[int, int, int, int]]:
    """Windows (y0, y1, x0, x1), end exclusive, clipped to the frame, around the groups of
    candidate 2 x 2 blocks ``blocks`` (N, 2) x, y (block units): the groups' bounding boxes
    (in pixels) grown by ``grow``, merged while any two overlap."""
    cell = CELL_PX // 2  # in blocks
    gx, gy = blocks[:, 0] // cell, blocks[:, 1] // cell
    grid = np.zeros(((H + CELL_PX - 1) // CELL_PX, (W + CELL_PX - 1) // CELL_PX), np.uint8)
    grid[gy, gx] = 255
    grid = cv2.dilate(grid, np.ones((3, 3), np.uint8))
    _, glab = cv2.connectedComponents(grid, connectivity=8)
    g = glab[gy, gx]
    order = np.argsort(g, kind="stable")
    starts = np.flatnonzero(np.concatenate(([True], np.diff(g[order]) != 0)))
    xs, ys = blocks[order, 0], blocks[order, 1]
    boxes = np.column_stack([2 * np.minimum.reduceat(ys, starts) - grow,
                             2 * np.maximum.reduceat(ys, starts) + 2 + grow,
                             2 * np.minimum.reduceat(xs, starts) - grow,
                             2 * np.maximum.reduceat(xs, starts) + 2 + grow])
    boxes = [list(b) for b in boxes]
    merged = True
    while merged:
        merged = False
        out = []
        for b in boxes:
            for o in out:
                if b[0] < o[1] and o[0] < b[1] and b[2] < o[3] and o[2] < b[3]:
                    o[:] = [min(o[0], b[0]), max(o[1], b[1]), min(o[2], b[2]), max(o[3], b[3])]
                    merged = True
                    break
            else:
                out.append(b)
        boxes = out
    return [(max(b[0], 0), min(b[1], H), max(b[2], 0), min(b[3], W)) for b in boxes]


# --------------------------------------------------------------------------------------------
# N lines
# --------------------------------------------------------------------------------------------

_COMBINATIONS: dict[int, np.ndarray] = {}


def _combinations(m: int) -> np.ndarray:
    if m not in _COMBINATIONS:
        _COMBINATIONS[m] = np.array(list(itertools.combinations(range(m), 3)),
                                    dtype=np.intp).reshape(-1, 3)
    return _COMBINATIONS[m]


def _triples(P: np.ndarray, p: dict) -> list:
    """Every candidate N line from three echoes of ``P`` (m, 2), in the order of
    ``itertools.combinations``: (cost, indices left to right, direction, centre, residuals left
    to right). The direction is the principal axis of the three points (pointing along +u),
    the cost the middle echo's distance from the line through the outer two (px)."""
    idx = _combinations(len(P))
    if not len(idx):
        return []
    pts = P[idx]  # (T, 3, 2)
    T = len(idx)
    c = pts.mean(axis=1)
    q = pts - c[:, None, :]
    sxx = (q[..., 0] ** 2).sum(axis=1)
    syy = (q[..., 1] ** 2).sum(axis=1)
    sxy = (q[..., 0] * q[..., 1]).sum(axis=1)
    theta = 0.5 * np.arctan2(2.0 * sxy, sxx - syy)  # the principal axis, cos >= 0
    d = np.empty((T, 2))  # (cos, sin); numpy's small-array helpers (column_stack,
    d[:, 0] = np.cos(theta)  # take_along_axis, r_) cost more here than the arithmetic
    d[:, 1] = np.sin(theta)
    ang = np.degrees(np.arctan2(d[:, 1], d[:, 0]))
    t = np.einsum("tkd,td->tk", q, d)
    order = np.argsort(t, axis=1)
    rows = np.arange(T)[:, None]
    ts = t[rows, order]  # each triple's points along its line, left to right
    L = ts[:, 2] - ts[:, 0]
    lo, hi = p["outer_px"]
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = (ts[:, 1] - ts[:, 0]) / L
    ps = pts[rows, order]
    e = ps[:, 2] - ps[:, 0]
    dm = ps[:, 1] - ps[:, 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        res_mid = np.abs(e[:, 0] * dm[:, 1] - e[:, 1] * dm[:, 0]) / np.hypot(e[:, 0], e[:, 1])
    mf = p["min_mid_fraction"]
    ok = np.flatnonzero((np.abs(ang) <= p["max_line_angle_deg"]) & (L >= lo) & (L <= hi)
                        & (frac > mf) & (frac < 1 - mf) & (res_mid <= p["line_tol"]))
    if not len(ok):
        return []
    nrm = np.empty((T, 2))
    nrm[:, 0] = -d[:, 1]
    nrm[:, 1] = d[:, 0]
    res = np.abs(np.einsum("tkd,td->tk", q, nrm))[rows, order]
    ids = idx[rows, order][ok].tolist()
    return [(float(res_mid[k]), tuple(i), d[k], c[k], res[k]) for k, i in zip(ok.tolist(), ids)]


def _best_sets(lines: list, n: int, p: dict) -> list[tuple[float, tuple]]:
    """All sets of ``n`` disjoint, near-parallel, non-crossing lines with their summed cost."""
    out = []
    if not lines:
        return out
    D = np.array([ln[2] for ln in lines])
    C = np.array([ln[3] for ln in lines])
    cos = np.clip(np.abs(D @ D.T), None, 1.0)
    nrm = np.column_stack([-D[:, 1], D[:, 0]])
    gap = np.abs(np.einsum("ad,abd->ab", nrm, C[None, :, :] - C[:, None, :]))
    compat = (np.arccos(cos) <= np.radians(p["max_angle_diff_deg"])) & (gap >= p["min_line_gap"])
    ids = [set(ln[1]) for ln in lines]
    costs = [ln[0] for ln in lines]

    def rec(start, chosen, used):
        if len(chosen) == n:
            out.append((sum(costs[k] for k in chosen), tuple(chosen)))
            return
        for k in range(start, len(lines)):
            if ids[k] & used:
                continue
            if all(compat[k, j] for j in chosen):
                rec(k + 1, chosen + [k], used | ids[k])

    rec(0, [], set())
    out.sort(key=lambda x: x[0])
    return out


# --------------------------------------------------------------------------------------------
# frames and labels
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WireGeometry:
    """A phantom's wires prepared for :func:`labelling_fit`: wire j passes through ``a[j]``,
    ``P[j] = I - d_j d_j^T`` removes the component along it (any consistent length unit)."""

    a: np.ndarray  # (J, 3)
    P: np.ndarray  # (J, 3, 3)

    @property
    def n_wires(self) -> int:
        return len(self.a)


def wire_geometry(wires) -> WireGeometry:
    """:class:`WireGeometry` of wires given as (J, 2, 3) end points."""
    w = np.asarray(wires, dtype=float).reshape(-1, 2, 3)
    d = w[:, 1] - w[:, 0]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return WireGeometry(a=w[:, 0].copy(), P=np.eye(3) - d[:, :, None] * d[:, None, :])


def arranged(lines: np.ndarray, labelling: tuple) -> np.ndarray:
    """(3 n, 2) pixels of the lines (n, 3, 2) in wire order under ``labelling`` (any per-echo
    array (n, 3, ...) likewise: its residuals, its echo indices)."""
    pattern_order, wire_order = labelling
    x = lines if pattern_order == "top_to_bottom" else lines[::-1]
    x = x if wire_order == "left_to_right" else x[:, ::-1]
    return x.reshape((-1,) + x.shape[2:])


def labelling_fit(lines: np.ndarray, geometry: WireGeometry) -> dict:
    """How well each labelling of a frame's lines agrees with the phantom.

    ``lines`` (n, 3, 2): the frame's N lines top to bottom, each left to right (pixels). For
    each labelling (pattern_order, wire_order) of :data:`LABELLINGS` the affine map
    ``p = u c1 + v c2 + t`` (9 unknowns; c1 = s_u r1, c2 = s_v r2 for the true labelling) is
    fitted so that every labelled echo lies on its wire, ``P_j (p(u_j, v_j) - a_j) = 0`` (two
    equations a wire, linear least squares), and its RMS distance from the wires is returned
    in pixels of the fitted spacing ``sqrt(|c1| |c2|)``: a dict labelling -> px (NaN when the
    frame cannot tell: fewer than 2 patterns, or a degenerate fit). One frame of
    :func:`labelling_fits`."""
    row = labelling_fits(np.asarray(lines, dtype=float)[None], geometry)[0]
    return {lab: float(x) for lab, x in zip(LABELLINGS, row)}


def labelling_fits(lines: np.ndarray, geometry: WireGeometry) -> np.ndarray:
    """:func:`labelling_fit` of F frames at once: ``lines`` (F, n, 3, 2) -> (F, 4) px, the
    columns in the order of :data:`LABELLINGS`. One batched solve of the 4 F normal equations
    (9 x 9): a recording's 3,000 frames in 85-120 ms, where one call a frame spent 0.4 ms a
    frame (1.2 s) in numpy's small-array overheads."""
    L = np.asarray(lines, dtype=float)
    F, n = L.shape[0], L.shape[1]
    J, H = 3 * n, len(LABELLINGS)
    if geometry.n_wires != J:
        raise ValueError(f"{J} echoes to label, but {geometry.n_wires} wires")
    if F == 0 or 2 * J <= 9:  # one N: the map is not determined
        return np.full((F, H), np.nan)
    # each labelling's echoes in wire order (arranged(), along the frames' axis)
    Q = np.stack([(L if po == "top_to_bottom" else L[:, ::-1])[
        :, :, slice(None) if wo == "left_to_right" else slice(None, None, -1)].reshape(F, J, 2)
        for po, wo in LABELLINGS], axis=1)  # (F, 4, J, 2)
    m = Q[:, 0].mean(axis=1)  # (F, 2)
    s = Q[:, 0].std(axis=(1, 2))
    s[s == 0] = 1.0
    w = np.concatenate([(Q - m[:, None, None]) / s[:, None, None, None],
                        np.ones((F, H, J, 1))], axis=3)  # (F, 4, J, 3)
    Pa = np.einsum("jkl,jl->jk", geometry.P, geometry.a)
    # N_fh = sum_j (w_fhj w_fhj^T) kron P_j, every frame and labelling at once (P_j symmetric)
    ww = w[..., :, None] * w[..., None, :]  # (F, 4, J, 3, 3)
    N = np.tensordot(ww.transpose(0, 1, 3, 4, 2).reshape(-1, J),
                     geometry.P.reshape(J, 9), axes=1)  # (F * 4 * 9, 9): (f, h, a, b), (k, l)
    N = N.reshape(F * H, 3, 3, 3, 3).transpose(0, 1, 3, 2, 4).reshape(-1, 9, 9)
    r = np.einsum("fhja,jk->fhak", w, Pa).reshape(-1, 9)
    try:
        Z = np.linalg.solve(N, r[..., None])[..., 0]
        solved = np.ones(F * H, bool)
    except np.linalg.LinAlgError:  # a degenerate fit in the batch: each on its own
        Z, solved = np.zeros((F * H, 9)), np.zeros(F * H, bool)
        for i in range(F * H):
            try:
                Z[i], solved[i] = np.linalg.solve(N[i], r[i]), True
            except np.linalg.LinAlgError:
                pass
    C = Z.reshape(F, H, 3, 3)  # rows: c1 s, c2 s, t (in the normalised pixels)
    e = np.einsum("jkl,fhjl->fhjk", geometry.P, w @ C - geometry.a)
    spacing = np.sqrt(np.linalg.norm(C[:, :, 0], axis=2)
                      * np.linalg.norm(C[:, :, 1], axis=2)) / s[:, None]
    rms = np.sqrt(np.sum(e * e, axis=(2, 3)) / J)
    ok = solved.reshape(F, H) & (spacing > 0) & np.isfinite(rms)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(ok, rms / np.where(ok, spacing, 1.0), np.nan)


def fit_labellings(dets: list, geometry: WireGeometry | None) -> None:
    """Set ``fits`` (:func:`labelling_fit`) of every detection with lines, by one
    :func:`labelling_fits` over them all (nothing without a ``geometry``)."""
    if geometry is None:
        return
    with_lines = [d for d in dets if d.lines is not None]
    if not with_lines:
        return
    fits = labelling_fits(np.stack([d.lines for d in with_lines]), geometry)
    for d, row in zip(with_lines, fits.tolist()):
        d.fits = dict(zip(LABELLINGS, row))


def _candidates(p: dict) -> list[tuple]:
    return [lab for lab in LABELLINGS
            if p["pattern_order"] in ("geometry", lab[0])
            and p["wire_order"] in ("geometry", lab[1])]


def _fmt_labelling(lab: tuple) -> str:
    return f"{lab[1]}, {lab[0]}"


def detect_frame(image: np.ndarray, n_patterns: int = 3, params: dict | None = None,
                 wires=None) -> FrameDetection:
    """Segment and label the ``3 * n_patterns`` wire echoes of one N-wire frame (uint8, H x W).

    ``wires``: the phantom's wires ((3 n_patterns, 2, 3) end points, any unit, or a
    :class:`WireGeometry`): the labelling is then tested against them (``fits``) and, with
    ``wire_order`` / ``pattern_order`` 'geometry', chosen by them: the labelling that fits,
    when it fits better than ``geometry_tol_px`` and ``geometry_margin`` times better than any
    other (else the frame is rejected as ambiguous: use :func:`label_sequence` to label a
    recording of a symmetric phantom). Without ``wires`` the stated orders (PLUS's by default)
    label the frame.

    Returns a :class:`FrameDetection`; ``ok`` False (with ``reason``) when fewer echoes than
    wires are found, no consistent set of N lines exists, two different sets fit about equally
    well, or no labelling agrees with the phantom.
    """
    p = _params(_orders_default(params, wires))
    det = _detect_lines(image, n_patterns, p)
    fit_labellings([det], _geometry(wires, p))
    if det.lines is None:
        return det
    cands = _candidates(p)
    if len(cands) == 1:
        lab = cands[0]
        fit = det.fits[lab] if det.fits else float("nan")
        if fit > p["geometry_tol_px"]:
            det.reject(_contradiction(det.fits, lab))
        else:
            det.label(lab)
        return det
    fits = {lab: det.fits[lab] for lab in cands if np.isfinite(det.fits[lab])}
    if not fits:
        det.reject(f"labels: the phantom's geometry cannot tell them in one frame "
                   f"({n_patterns} N pattern{'s' if n_patterns > 1 else ''})")
        return det
    ranked = sorted(fits, key=fits.get)
    best = ranked[0]
    if fits[best] > p["geometry_tol_px"]:
        det.reject(f"labels contradict the phantom's geometry: no labelling fits its wires "
                   f"(best {fits[best]:.1f} px)")
    elif len(ranked) > 1 and fits[ranked[1]] < max(p["geometry_margin"] * fits[best],
                                                   p["geometry_tol_px"]):
        det.reject(f"ambiguous labels: {_fmt_labelling(best)} and {_fmt_labelling(ranked[1])} "
                   f"fit the phantom alike ({fits[best]:.1f} vs {fits[ranked[1]]:.1f} px)")
    else:
        det.label(best)
    return det


def _geometry(wires, p: dict) -> WireGeometry | None:
    if wires is None:
        if "geometry" in (p["wire_order"], p["pattern_order"]):
            raise ValueError("wire_order / pattern_order 'geometry' need the phantom's wires")
        return None
    return wires if isinstance(wires, WireGeometry) else wire_geometry(wires)


def _contradiction(fits: dict, lab: tuple) -> str:
    others = {k: v for k, v in fits.items() if k != lab and np.isfinite(v)}
    best = min(others, key=others.get) if others else None
    return (f"labels contradict the phantom's geometry: {_fmt_labelling(lab)} puts the echoes "
            f"{fits[lab]:.1f} px off their wires"
            + (f" ({_fmt_labelling(best)} fits at {others[best]:.1f} px)" if best else ""))


def _detect_lines(image: np.ndarray, n_patterns: int, p: dict) -> FrameDetection:
    """The N lines of one frame (``lines``, unlabelled), with the retry at a lower threshold."""
    det = _detect(image, n_patterns, p)
    if (det.lines is None and det.reason.startswith("too few echoes")
            and p["retry_threshold_fraction"] is not None):
        q = dict(p, threshold_fraction=p["retry_threshold_fraction"],
                 threshold_min=p["retry_threshold_min"])
        det2 = _detect(image, n_patterns, q)
        det2.extra["retried"] = True
        if det2.lines is not None:
            return det2
        det.reason += f" (retried at a lower threshold: {det2.reason})"
    return det


def _detect(image: np.ndarray, n_patterns: int, p: dict) -> FrameDetection:
    echoes, thr = _find_echoes(image, p)
    need = 3 * n_patterns
    det = FrameDetection(ok=False, reason=None, echoes=echoes, threshold=thr)
    if len(echoes) < need:
        det.reason = f"too few echoes: {len(echoes)} of {need}"
        return det
    ref = echoes[need - 1].strength
    cand = [k for k, e in enumerate(echoes[:p["max_candidates"]])
            if e.strength >= p["min_strength_ratio"] * ref]
    P = np.array([[echoes[k].u, echoes[k].v] for k in cand])
    lines = _triples(P, p)
    if len(lines) < n_patterns:
        det.reason = f"too few collinear triples: {len(lines)} of {n_patterns} N lines"
        return det
    sets = _best_sets(lines, n_patterns, p)
    if not sets:
        det.reason = f"no consistent set of {n_patterns} parallel N lines"
        return det
    best_cost, best = sets[0]
    det.cost = best_cost
    best_pts = {frozenset(lines[k][1]) for k in best}
    rival = next((s for s in sets[1:] if {frozenset(lines[k][1]) for k in s[1]} != best_pts), None)
    if rival is not None:
        det.runner_up_cost = rival[0]
        if rival[0] - best_cost < p["ambiguity_margin"]:
            det.reason = (f"ambiguous: two sets of N lines fit alike (cost {best_cost:.2f} vs "
                          f"{rival[0]:.2f} px)")
            return det
    chosen = [lines[k] for k in best]
    # depth order: by the lines' offset perpendicular to their mean direction (v for level lines)
    dmean = np.mean([ln[2] for ln in chosen], axis=0)
    nrm = np.array([-dmean[1], dmean[0]])
    if nrm[1] < 0:
        nrm = -nrm  # points down the image (+v)
    depth = [float(ln[3] @ nrm) for ln in chosen]
    order = np.argsort(depth)
    det.lines = np.array([[P[i] for i in chosen[k][1]] for k in order], dtype=float)
    det.line_residuals = np.array([chosen[k][4] for k in order], dtype=float)
    det.line_echoes = [[cand[i] for i in chosen[k][1]] for k in order]
    det.reason = "not labelled"
    return det


def label_sequence(dets: list[FrameDetection], params: dict | None = None, *,
                   where: tuple[str, str] = ("detect", "wire_order"),
                   choose_by_tracking=None) -> dict:
    """Label every frame of a recording with one labelling (see the module docstring).

    ``dets``: :func:`detect_frame` results of its frames (found with the phantom's wires, so
    that each frame with lines has ``fits``). The labelling is the stated one (``wire_order``
    and ``pattern_order`` both set), else the one whose median fit over the frames is best,
    when it is within ``geometry_tol_px`` and every other is ``geometry_margin`` times worse.
    When several fit alike (a symmetric phantom) ``choose_by_tracking(labellings, dets)`` ->
    (labelling or None, {labelling: px} or None) picks one (a stated labelling the tracking
    refutes is refused)
    (or returns None). Frames in which the labelling fits worse than ``geometry_tol_px`` are
    rejected. Raises InputError ``where`` = (file, field) when the stated labelling contradicts
    the geometry or none can be chosen. Returns {labelling, median_px (labelling -> px),
    rejected (frames)}."""
    with_lines = [d for d in dets if d.lines is not None]
    p = _params(_orders_default(params, True if any(d.fits is not None for d in with_lines)
                                else None))
    file, fld = where
    cands = _candidates(p)
    if not with_lines:
        return {"labelling": cands[0] if len(cands) == 1 else None, "median_px": {},
                "rejected": 0}
    if any(d.fits is None for d in with_lines):
        if len(cands) > 1:
            raise ValueError("label_sequence needs frames detected with the phantom's wires")
        for d in with_lines:
            d.label(cands[0])
        return {"labelling": cands[0], "median_px": {}, "rejected": 0}
    med = {}
    for lab in LABELLINGS:
        vals = np.array([d.fits[lab] for d in with_lines])
        vals = vals[np.isfinite(vals)]
        med[lab] = float(np.median(vals)) if len(vals) else float("nan")
    tol, margin = float(p["geometry_tol_px"]), float(p["geometry_margin"])
    finite = {lab: v for lab, v in med.items() if np.isfinite(v)}
    ranked = sorted((lab for lab in cands if lab in finite), key=finite.get)
    if ranked and finite[ranked[0]] > tol:
        best_all = min(finite, key=finite.get)
        if best_all not in cands and finite[best_all] <= tol:  # the stated order is wrong
            raise InputError(file, fld, "a wire order the phantom's geometry agrees with",
                             Finding(f"{_fmt_labelling(ranked[0])} puts the echoes "
                                     f"{finite[ranked[0]]:.1f} px off their wires (median of "
                                     f"{len(with_lines)} frames), {_fmt_labelling(best_all)} "
                                     f"fits them at {finite[best_all]:.1f} px"))
        raise InputError(file, fld, "N-wire echoes that a labelling puts on the phantom's "
                         "wires (check the wires' geometry and its length unit)",
                         Finding(f"the best labelling, {_fmt_labelling(ranked[0])}, puts "
                                 f"them {finite[ranked[0]]:.1f} px off (median of "
                                 f"{len(with_lines)} frames)"))
    if not ranked:
        raise InputError(file, fld, "N-wire frames whose labelling the phantom's geometry tells",
                         Finding(f"{len(with_lines)} frames with {len(with_lines[0].lines)} N "
                                 "lines each: one N cannot tell its labelling in a frame"))
    # the labellings the images cannot tell from the best one (all four: stated or not)
    alike_all = [k for k in finite if finite[k] < max(margin * finite[ranked[0]], tol)]
    alike = [k for k in ranked if k in alike_all]
    if len(alike_all) > 1 and choose_by_tracking is not None:
        # a symmetric phantom: the tracked motion refutes a stated labelling the images cannot
        _, scores = choose_by_tracking(alike_all, dets)
        if scores:
            best_t = min(scores, key=scores.get)
            best_c = min(alike, key=scores.get)
            if best_t not in cands and scores[best_c] >= margin * scores[best_t]:
                raise InputError(
                    file, fld, "a wire order the tracked motion agrees with",
                    Finding(f"over the recording {_fmt_labelling(best_c)} puts the echoes "
                            f"{scores[best_c]:.1f} px off their wires, "
                            f"{_fmt_labelling(best_t)} {scores[best_t]:.1f} px (the phantom is "
                            "symmetric: each image fits both)"))
    if len(alike) == 1:
        lab = alike[0]
    else:
        lab = choose_by_tracking(alike, dets)[0] if choose_by_tracking is not None else None
        if lab is None:
            shown = " and ".join(_fmt_labelling(x) for x in alike)
            raise InputError(file, fld, "a wire order the phantom's geometry or the tracked "
                             "motion tells (state it: wire_order left_to_right or "
                             "right_to_left, pattern_order top_to_bottom or bottom_to_top)",
                             Finding(f"{shown} fit the images alike (the phantom is "
                                     "symmetric) and the tracking cannot tell them apart"))
    rejected = 0
    for d in with_lines:
        fit = d.fits[lab]
        if np.isfinite(fit) and fit > tol:
            d.reject(_contradiction(d.fits, lab))
            rejected += 1
        else:
            d.label(lab)
    return {"labelling": lab, "median_px": med, "rejected": rejected}


#: tracking_choice scores a labelling by this percentile of its rows' distances from their
#: wires: a mirrored labelling can fit some patterns of every frame (the median does not see
#: it) but not all of them; a few mis-detected echoes stay above it.
TRACKING_PERCENTILE = 90.0


def tracking_choice(labellings: list, dets: list[FrameDetection], R_target_x: np.ndarray,
                    p_target_x: np.ndarray, wires, margin: float = 3.0,
                    fitted: dict | None = None):
    """(The labelling that the tracked motion agrees with, or None when it cannot tell; the
    score of each labelling, px).

    ``dets`` (F frames with lines), ``R_target_x`` (F, 3, 3), ``p_target_x`` (F, 3): the
    measured pose ``T_target_x`` at each frame's time, x the frame that holds the image through
    one constant unknown ``T_x_image``; ``wires`` in the unit of ``p_target_x``. For each
    labelling the linear BXp system of every labelled echo on its wire,
    ``P_j (R (u c1 + v c2 + t_X) + p - a_j) = 0``, is solved over all frames at once (the
    pixel spacing and the pose of the image in x free, least squares, then twice on the rows
    within 3 median distances), and scored by the TRACKING_PERCENTILE of the rows' distances
    from their wires (px of the fitted spacing). A labelling mirrored by a symmetry of the
    phantom fits every frame, but no constant ``T_x_image`` as the probe moves, unless the
    motion commutes with that symmetry (a sweep along the wires does with a phantom whose N
    layers mirror each other in depth). Among labellings that fit alike (within ``margin``),
    the one that puts x, the probe body, above the image's first row (v < 0: rows run from the
    transducer into the medium, DESIGN §2) wins; None when that does not single one out.
    ``fitted``: a dict kept by the caller across calls on the same frames and poses, holding
    each labelling's (score, row of x) once fitted (label_sequence asks twice)."""
    geometry = wires if isinstance(wires, WireGeometry) else wire_geometry(wires)
    lines = [d for d in dets if d.lines is not None]
    if len(lines) < 3:
        return None, None
    fitted = {} if fitted is None else fitted
    todo = [lab for lab in labellings if lab not in fitted]
    # every frame's lines as one per-echo array (n, 3, F, 2): arranged() labels all at once
    stacked = np.stack([d.lines for d in lines], axis=2) if todo else None
    PR = np.einsum("jkl,flm->fjkm", geometry.P, R_target_x) if todo else None  # (F, J, 3, 3)
    b = np.einsum("jkl,fjl->fjk", geometry.P,
                  geometry.a[None] - p_target_x[:, None, :]).reshape(-1, 3) if todo else None
    for lab in todo:
        Q = np.swapaxes(arranged(stacked, lab), 0, 1)  # (F, J, 2)
        m = Q.reshape(-1, 2).mean(axis=0)
        s = float(Q.reshape(-1, 2).std()) or 1.0
        w = np.concatenate([(Q - m) / s, np.ones(Q.shape[:2] + (1,))], axis=2)  # (F, J, 3)
        A = np.einsum("fjkm,fja->fjkam", PR, w).reshape(-1, 3, 9)
        z = _tall_lstsq(A.reshape(-1, 9), b.reshape(-1))
        for _ in range(2):  # least squares on the rows within 3 median distances
            e = np.linalg.norm(np.einsum("rkn,n->rk", A, z) - b, axis=1)
            inl = e <= 3.0 * np.median(e) + 1e-15
            z = _tall_lstsq(A[inl].reshape(-1, 9), b[inl].reshape(-1))
        e = np.linalg.norm(np.einsum("rkn,n->rk", A, z) - b, axis=1)
        spacing = np.sqrt(np.linalg.norm(z[0:3]) * np.linalg.norm(z[3:6])) / s
        score = (float(np.percentile(e, TRACKING_PERCENTILE) / spacing) if spacing > 0
                 else float("inf"))
        # x's origin projected into the image plane: the (u, v) nearest to it
        uv, *_ = np.linalg.lstsq(np.column_stack([z[0:3], z[3:6]]), -z[6:9], rcond=None)
        fitted[lab] = (score, float(uv[1] * s + m[1]))
    scores = {lab: fitted[lab][0] for lab in labellings}
    rows_of_x = {lab: fitted[lab][1] for lab in labellings}
    ranked = sorted(scores, key=scores.get)
    alike = [lab for lab in ranked if scores[lab] < margin * scores[ranked[0]]]
    if len(alike) > 1:
        alike = [lab for lab in alike if rows_of_x[lab] < 0.0]
    return (alike[0] if len(alike) == 1 else None), scores


#: Above this condition number of A^T A, _tall_lstsq leaves the normal equations to SVD least
#: squares (they would lose more than about 6 of the 16 digits).
TALL_LSTSQ_MAX_COND = 1e10


def _tall_lstsq(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """argmin |A z - b| for a tall A (rows >> columns) by the normal equations: 1.0 ms against
    SVD least squares' 6.9 ms on the 81,000 x 9 BXp system of 3,000 frames (one thread). Where
    A^T A is ill-conditioned (TALL_LSTSQ_MAX_COND) or singular, np.linalg.lstsq's minimum-norm
    solution instead."""
    N = A.T @ A
    if np.isfinite(N).all() and np.linalg.cond(N) < TALL_LSTSQ_MAX_COND:
        return np.linalg.solve(N, A.T @ b)
    return np.linalg.lstsq(A, b, rcond=None)[0]


def _orders_default(params: dict | None, wires) -> dict:
    """The caller's parameters, with the labels taken from the geometry wherever the wires are
    known and the caller states no order."""
    p = dict(params or {})
    if wires is not None:
        p.setdefault("wire_order", "geometry")
        p.setdefault("pattern_order", "geometry")
    return p


def target_poses(ds, sensor: str, target: str, times) -> tuple[np.ndarray, np.ndarray]:
    """``T_target_x`` at each time (nearest stream samples; SI), x the frame that holds the
    sensor's image through the one unknown edge of the chain target -> image; ValueError when
    the chain is not of that form (a second unknown on it, or none)."""
    from factorcal.frames import FrameGraph, nearest_sample
    from factorcal.lie import compose, inverse

    graph = FrameGraph(ds.edges)
    chain = graph.static_chain(ds.targets[target].frame, ds.sensors[sensor].frame)
    if not chain:
        raise ValueError("no chain from the target to the image")
    *steps, (last, _) = chain
    if graph.edge(last).kind != "unknown":
        raise ValueError("the image's own edge is not an unknown")
    times = np.asarray(times, dtype=float)
    R = np.broadcast_to(np.eye(3), (len(times), 3, 3)).copy()
    p = np.zeros((len(times), 3))
    for i, forward in steps:
        e = graph.edge(i)
        if e.kind == "stream":
            k = nearest_sample(e.stream.t, times)
            Rs, ps = e.stream.R[k], e.stream.p[k]
        elif e.kind == "known":
            Rs = np.broadcast_to(e.R, (len(times), 3, 3))
            ps = np.broadcast_to(e.p, (len(times), 3))
        else:
            raise ValueError(f"a second unknown ({e.name}) between the target and the image")
        if not forward:
            Rs, ps = inverse(Rs, ps)
        R, p = compose(R, p, Rs, ps)
    return R, p


def tracking_chooser(load, sensor: str, target: str, times, margin: float = 3.0):
    """A ``choose_by_tracking`` for :func:`label_sequence` over frames at ``times``: loads the
    dataset (``load()``) only when asked, and returns :func:`tracking_choice`'s answer on the
    frames' poses ((None, None) where the dataset's chain does not have the form it needs).
    The dataset is loaded, and each labelling fitted, once for the frames with lines
    (label_sequence may ask twice)."""
    loaded: dict = {}

    def choose(labellings, dets):
        with_lines = tuple(d.lines is not None for d in dets)
        if with_lines not in loaded:
            try:
                ds = load()
                loaded[with_lines] = (ds, *target_poses(
                    ds, sensor, target, [t for t, ok in zip(times, with_lines) if ok]), {})
            except (InputError, ValueError):
                loaded[with_lines] = None
        if loaded[with_lines] is None:
            return None, None
        ds, R, p, fitted = loaded[with_lines]
        return tracking_choice(labellings, dets, R, p, ds.targets[target].wires, margin=margin,
                               fitted=fitted)

    return choose


# --------------------------------------------------------------------------------------------
# sequences and datasets
# --------------------------------------------------------------------------------------------


def _usable(sequence) -> np.ndarray:
    """Frames whose image and tracker statuses are all OK (as :func:`factorcal.plus.import_plus`
    keeps them)."""
    from factorcal.plus import PLUS_STREAMS

    ok = np.asarray(sequence.image_ok, dtype=bool).copy()
    for name in PLUS_STREAMS:
        if name in sequence.ok:
            ok &= np.asarray(sequence.ok[name], dtype=bool)
    return ok


def _reason_key(reason: str) -> str:
    return reason.split(":")[0]


def detect_sequence(sequence, config=None, params: dict | None = None, *,
                    n_patterns: int | None = None, progress: bool = False, wires=None,
                    where: tuple[str, str] = ("detect", "wire_order"),
                    choose_by_tracking=None
                    ) -> tuple[list[tuple[float, float, float, int]], dict]:
    """Detect the wires in every frame of a :class:`factorcal.plus.Sequence` (or a metafile path)
    whose image and tracker statuses are OK, and label them by :func:`label_sequence`.

    ``config`` (a :class:`factorcal.plus.Config`, a path, or None) gives the number of N
    patterns (else ``n_patterns``, default 3) and the wires (else ``wires``): with the wires
    the labels follow from the phantom's geometry unless ``params`` states the orders.
    Returns ``rows`` ``(t, u, v, wire)`` (t the frame timestamp, wire the index into the
    config's wires) and a summary: frames, usable, found, rejected, reasons (reason kind ->
    count), rejected_frames (index -> reason), labelling, ms_per_frame (segmentation, wall
    clock). ``progress``: a progress bar on stderr when it is a terminal.
    """
    from factorcal.pipeline import map_frames
    from factorcal.plus import Config, Sequence, read_config, read_sequence

    seq = sequence if isinstance(sequence, Sequence) else read_sequence(sequence)
    if config is not None and not isinstance(config, Config):
        config = read_config(config)
    if n_patterns is None:
        n_patterns = len(config.patterns) if config is not None else 3
    if config is not None:
        flat = [w for pat in config.patterns for w in pat]
        if flat != list(range(3 * n_patterns)):
            raise InputError(str(getattr(config, "path", "config")), "PhantomDefinition",
                             f"N patterns made of consecutive wire triples 0..{3 * n_patterns - 1}",
                             _Shown(f"patterns {config.patterns}"))
        if wires is None:
            wires = config.wires
    if seq.images is None:
        raise ValueError(f"{seq.path}: images not loaded")
    p = _params(_orders_default(params, wires))
    geometry = None if wires is None else wire_geometry(wires)
    use = _usable(seq)
    frames = np.flatnonzero(use)
    t0 = time.perf_counter()
    dets = map_frames(lambda k: detect_frame_lines(seq.images[k], n_patterns, p),
                      frames, "detect", "frame", progress)
    fit_labellings(dets, geometry)  # all frames in one batch (not one call a frame)
    dt = time.perf_counter() - t0
    times = [float(seq.timestamps[k]) for k in frames]
    labels = label_sequence(dets, p, where=where, choose_by_tracking=choose_by_tracking)
    rows: list[tuple[float, float, float, int]] = []
    reasons: Counter = Counter()
    rejected: dict[int, str] = {}
    for k, t, det in zip(frames, times, dets):
        if not det.ok:
            reasons[_reason_key(det.reason)] += 1
            rejected[int(k)] = det.reason
            continue
        rows.extend((t, float(u), float(v), j) for j, (u, v) in enumerate(det.points))
    n_use = int(use.sum())
    summary = {
        "frames": len(seq),
        "usable": n_use,
        "skipped_status": int(len(seq) - n_use),
        "found": n_use - len(rejected),
        "rejected": len(rejected),
        "reasons": dict(reasons),
        "rejected_frames": rejected,
        "labelling": labels["labelling"],
        "ms_per_frame": 1e3 * dt / max(n_use, 1),
    }
    return rows, summary


def detect_frame_lines(image, n_patterns: int, params: dict | None) -> FrameDetection:
    """One frame's N lines, unlabelled: :func:`fit_labellings` then fits a recording's frames
    against the phantom together, and :func:`label_sequence` labels them."""
    return _detect_lines(image, n_patterns, _params(params))


def write_observations(dataset_dir: str | os.PathLike, config=None, params: dict | None = None, *,
                       sigma_px: float | None = None, file: str = "us_wires.csv",
                       sensor: str = "us", target: str = "wires", progress: bool = False) -> dict:
    """Segment the images of a dataset made by :func:`factorcal.plus.import_plus` and add the
    wire observations: writes ``us_wires.csv`` (``t,u,v,wire``; t exactly as the dataset's
    stream CSVs write the frame's timestamp) and adds ``{sensor: us, target: wires, file:
    us_wires.csv, sigma_px: 1.0}`` to ``dataset.yaml`` (rewritten atomically; an existing
    observation of the same file is replaced). ``config`` defaults to the one recorded in
    ``plus_import.yaml``, else the pattern count is the target's wire count / 3. The labels
    follow from the target's wires (and, for a symmetric phantom, the tracking), and the
    target's ``detect:`` settings (factorcal.pipeline.target_settings) override the detector's
    defaults; ``params`` overrides both. Returns the summary of :func:`detect_sequence` (plus
    ``rows``, ``file``).
    """
    from factorcal.dataset import load_dataset
    from factorcal.pipeline import target_settings
    from factorcal.plus import SUMMARY_FILE, read_sequence

    stated_px = sigma_px  # None: keep what the dataset's entry says (e.g. an estimate)
    sigma_px = 1.0 if sigma_px is None else float(sigma_px)
    if not (np.isfinite(sigma_px) and sigma_px > 0):
        raise InputError("command line", "--sigma-px", "a detection noise in pixels (> 0)",
                         sigma_px)
    ds = Path(dataset_dir)
    doc_path = ds / "dataset.yaml"
    doc = yaml.safe_load(doc_path.read_text())
    if not doc.get("images"):
        raise InputError(str(doc_path), "images", "raw images to segment (a PLUS metafile)",
                         _Shown("no images: key"))
    images = (ds / doc["images"]).resolve()
    tdoc = (doc.get("targets") or {}).get(target) or {}
    wires = tdoc.get("wires")
    if wires is None:
        raise InputError(str(doc_path), f"targets.{target}", "a wires target to label",
                         _Shown("none"))
    settings = dict(target_settings(str(doc_path), f"targets.{target}", tdoc), **(params or {}))
    if config is None and (ds / SUMMARY_FILE).is_file():
        rec = yaml.safe_load((ds / SUMMARY_FILE).read_text())
        if rec.get("config") and Path(rec["config"]).is_file():
            config = rec["config"]
    n_patterns = None
    if config is None:
        if len(wires) % 3:
            raise InputError(str(doc_path), f"targets.{target}.wires",
                             "whole N patterns (3 wires each)", _Shown(f"{len(wires)} wires"))
        n_patterns = len(wires) // 3
    seq = read_sequence(images)
    usable = np.flatnonzero(_usable(seq))
    # a symmetric phantom: the tracking tells the labels (loaded only then)
    choose = tracking_chooser(lambda: load_dataset(ds), sensor, target,
                              [float(seq.timestamps[k]) for k in usable])
    rows, summary = detect_sequence(seq, config, settings, n_patterns=n_patterns,
                                    progress=progress, wires=np.asarray(wires, float),
                                    where=(str(doc_path), f"targets.{target}.detect.wire_order"),
                                    choose_by_tracking=choose)
    if not rows:  # an empty observation is no result: refused, nothing written
        reasons = ", ".join(f"{r} {n}" for r, n in summary["reasons"].items())
        raise InputError(str(images), "images", "frames in which all the N-wire echoes are "
                         "found", Finding(f"none of {summary['usable']} usable frames"
                                          + (f" ({reasons})" if reasons else "")))
    # t exactly as the stream CSVs write it
    stream_files = [e["stream"] for e in doc.get("transforms", []) if "stream" in e]
    t_text: dict[float, str] = {}
    if stream_files:
        for line in (ds / stream_files[0]).read_text().splitlines()[1:]:
            s = line.split(",", 1)[0]
            t_text[float(s)] = s
    out = ["t,u,v,wire"]
    n_rows = 0
    for t, u, v, j in rows:
        if stream_files and t not in t_text:
            continue  # a frame the import dropped
        out.append(f"{t_text.get(t, repr(t))},{u:.3f},{v:.3f},{j}")
        n_rows += 1
    write_atomic(ds / file, "\n".join(out) + "\n")
    before = [o for o in (doc.get("observations") or []) if o.get("file") == file]
    obs = [o for o in (doc.get("observations") or []) if o.get("file") != file]
    px = float(sigma_px)
    if stated_px is None and before and "sigma_px" in before[0]:
        px = before[0]["sigma_px"]  # as declared: a number, or noise to estimate
    elif stated_px is None:  # as the dataset treats its noise (estimated where the streams' is)
        from .pipeline import default_observation

        px = default_observation(doc)["sigma_px"]
    obs.append({"sensor": sensor, "target": target, "file": file, "sigma_px": px})
    doc["observations"] = obs
    write_atomic(doc_path, yaml.safe_dump(doc, sort_keys=False, width=100))
    summary = dict(summary, rows=n_rows, file=file)
    return summary
