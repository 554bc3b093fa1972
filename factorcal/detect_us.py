"""Cross-wire and sphere segmentation in B-mode frames (seed 002, section D), with OpenCV.

Both pipelines start as the seed's: Gaussian filter, threshold, morphological closing, then
the connected components (cross-wire) or the Canny edges of the binary image (sphere). Pixels
are in the DESIGN §2 image frame: u along columns, v along rows, (0, 0) the centre of the
top-left pixel.

Thresholds are set from the frame itself: the background level is the median of the blurred
frame and its spread comes from the upper half of its histogram (both robust to the few bright
pixels of a fiducial, the spread also to dark acoustic shadows; both measured on the frame at
half resolution, :func:`background_quartiles`); a frame whose peak is less than ``min_snr``
spreads above the background holds no fiducial, and a threshold is ``background + fraction *
(peak - background)``, so one setting serves log-compressed frames of any gain.

Speed (2 ms a frame on one core): the cross-wire's blur, threshold, closing and components are
the whole frame's, computed only in windows around the pixels that can pass the threshold
(:func:`_segment`, as factorcal.detect_wires does); the sphere's arc is found at half
resolution (:func:`_segment_half`) and measured at full resolution (the ridge), where a
window would cover most of a speckled frame's bright near field.

**Cross-wire** (:func:`detect_crosswire`): the components above half the contrast; a component
that lies straight below a brighter one (within its columns, less than ``tail_px`` deeper) is
part of its comet tail (reverberations) and dropped; so is, by the same rule, a genuine second
echo straight below the first. One echo must remain, or one clearly the brightest: a second one
within ``ambiguity_ratio`` of its contrast makes the frame ambiguous (rejected). The centre is
the vertex of a paraboloid fitted to the raw frame at the echo's peak (+-2 columns, +-1 row):
on a log-compressed frame a Gaussian PSF is exactly a paraboloid, and the window stays above
the first reverberation. A saturated (flat) top is fitted on its unsaturated flanks in a wider
window, restricted to the echo's core (the pixels above ``centre_fraction`` of the contrast
4-connected to the peak, which the valley above the first reverberation cuts off from the
tail); where no paraboloid fits, the intensity-weighted centroid of that core is the centre.

**Sphere** (:func:`detect_sphere`): the largest bright component's upper contour (the topmost
Canny edge pixel of each column, the seed's "upper contour"), an algebraic circle fit (Kasa) to
it; then the ridge of the arc (the brightest point along each ray from that centre, sub-pixel
by a parabola) refined by a geometric fit with a soft-L1 loss (:func:`fit_circle_geometric`,
``scipy.optimize.least_squares``' minimum). The edge lies outside the ridge by half the echo's
width, which biases the radius; the ridge does not. Rejected when the arc spans less than ``min_span_deg`` or fits badly.

A rejected frame returns None from the two functions (and a reason from the ``*_full`` ones);
:func:`detect_folder` counts the reasons.
"""

from __future__ import annotations

import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

from . import png
from .errors import InputError, Shown
from .files import write_atomic

#: :func:`detect_crosswire` parameters (pixels; fractions of the frame's contrast).
CROSSWIRE_PARAMS: dict = {
    "blur_sigma": 1.0,  # the seed's Gaussian filter (wider ones lower a small echo's peak)
    "min_snr": 5.0,  # the peak must stand this many background spreads above the background
    "segment_fraction": 0.5,  # threshold for the components, of (peak - background)
    "centre_fraction": 0.6,  # the core whose centroid is the centre
    "close_radius": 2,  # elliptic closing kernel radius
    "min_area": 4,  # smaller components are speckle
    "tail_px": 80.0,  # how far below an echo its comet tail may reach
    "ambiguity_ratio": 0.8,  # a second echo with this fraction of the contrast: ambiguous
    "max_elongation": 4.0,  # a core longer than this (major / minor std) is no point echo
    "centre": "quadratic",  # 'quadratic': vertex of a paraboloid fitted at the peak (the
    # centroid where it cannot be: saturated or flat top); 'centroid': always the centroid
    "fit_half_width": (2, 1),  # paraboloid window: +-2 columns, +-1 row around the peak
    "fit_half_width_saturated": (6, 2),  # when the core has saturated pixels
    "saturated": 255,  # grey level of a saturated (clipped) pixel
}

#: :func:`detect_sphere` parameters.
SPHERE_PARAMS: dict = {
    "blur_sigma": 1.5,
    "min_snr": 4.0,  # low: an empty frame is refused by the arc's width, span and fit
    "segment_fraction": 0.4,
    "close_radius": 3,
    "min_width_px": 30,  # the arc's component spans at least this many columns
    "aspect": 1.0,  # s_u / s_v: a circle of r px along u spans aspect * r px along v
    "ridge_search_px": 8.0,  # search the ridge this far either side of the first circle
    "ridge_fraction": 0.4,  # ridge points below this fraction of the contrast are dropped
    "ray_step_deg": 1.0,
    "min_points": 20,
    "min_span_deg": 90.0,  # the fitted arc must cover at least this angle
    "max_rms_px": 1.5,  # geometric fit residual
    "radius_px": (15.0, 600.0),  # accepted radius range (along u)
    "ambiguity_ratio": 0.8,  # a second arc this strong (summed contrast): ambiguous
}


@dataclass
class Detection:
    """One frame's result: ``ok`` with the centre (u, v), for a sphere the radius r along u
    (px), and ``quality`` in [0, 1]; otherwise ``reason``. ``extra`` holds diagnostics."""

    ok: bool
    reason: str | None = None
    u: float | None = None
    v: float | None = None
    r: float | None = None
    quality: float = 0.0
    extra: dict = field(default_factory=dict)


def _params(defaults: dict, params: dict | None) -> dict:
    p = dict(defaults)
    if params:
        unknown = set(params) - set(p)
        if unknown:
            raise ValueError(f"unknown parameters: {sorted(unknown)}")
        p.update(params)
    return p


def _grey(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.ndim != 2 or image.dtype != np.uint8:
        raise ValueError(f"need a 2-D uint8 image, got {image.dtype} {image.shape}")
    return image


# --------------------------------------------------------------------------------------------
# cross-wire
# --------------------------------------------------------------------------------------------


def _paraboloid_vertex(img: np.ndarray, mask: np.ndarray, pu: int, pv: int,
                       half) -> tuple[float, float] | None:
    """Vertex of the paraboloid ``a + b du + c dv + d du^2 + e du dv + f dv^2`` fitted (least
    squares) to the pixels of ``img`` where ``mask`` holds, in the (2 hu + 1) x (2 hv + 1)
    window at pixel (pu, pv); None when fewer than 8 pixels, not a maximum, or the vertex
    leaves the window.

    On a log-compressed frame a Gaussian PSF is exactly a paraboloid, so the vertex is the
    echo's centre; a short window stays above a comet tail's first reverberation, and leaving
    saturated pixels out of ``mask`` fits the flanks of a flat top."""
    hu, hv = (int(x) for x in half)
    H, W = img.shape
    r0, r1, c0, c1 = max(pv - hv, 0), min(pv + hv + 1, H), max(pu - hu, 0), min(pu + hu + 1, W)
    m = mask[r0:r1, c0:c1]
    if m.sum() < 8:
        return None
    y, x = np.mgrid[r0 - pv:r1 - pv, c0 - pu:c1 - pu]
    x, y = x[m].astype(np.float64), y[m].astype(np.float64)
    z = img[r0:r1, c0:c1][m].astype(np.float64)
    A = np.column_stack([np.ones_like(x), x, y, x * x, x * y, y * y])
    sol, _, rank, _ = np.linalg.lstsq(A, z, rcond=None)
    if rank < 6:
        return None
    _, bb, cc, d, e, f = sol
    Hm = np.array([[2 * d, e], [e, 2 * f]])
    if not (Hm[0, 0] < 0 and np.linalg.det(Hm) > 0):
        return None
    du, dv = np.linalg.solve(Hm, [-bb, -cc])
    if abs(du) > hu or abs(dv) > hv:
        return None
    return float(pu + du), float(pv + dv)


def _background(img: np.ndarray, sigma: float, half: np.ndarray | None = None
                ) -> tuple[float, float]:
    """Median and robust spread of a frame blurred to ``sigma`` (px), the spread from the
    upper half of the histogram ((75th - 50th percentile) / 0.674, a normal's std): acoustic
    shadows (the dark lower tail) do not widen it, the few bright pixels of a fiducial do not
    move it. Floored at one grey level. See :func:`background_quartiles`."""
    med, q75 = background_quartiles(img, sigma, half)
    return med, max((q75 - med) / 0.6745, 1.0)


def background_quartiles(img: np.ndarray, sigma: float, half: np.ndarray | None = None
                         ) -> tuple[float, float]:
    """Median and 75th percentile of a uint8 frame blurred to ``sigma`` (px), the statistic of
    the speckle every detector sets its threshold from.

    Measured on the frame at half resolution, as a statistic of the speckle needs: OpenCV's
    pyrDown (a 5-tap binomial filter of variance 1 px^2, then every second pixel), blurred
    further at half resolution to the variance ``sigma^2`` of the full-resolution filter; the
    quartiles of its grey levels are read from the histogram, interpolated within the grey
    level (grouped data). A whole-frame blur costs more than the whole detection otherwise.
    ``half``: ``cv2.pyrDown(img)`` when the caller has it."""
    half = cv2.pyrDown(img) if half is None else half
    extra = np.sqrt(max(sigma * sigma - 1.0, 0.0)) / 2.0  # the rest of sigma, in half pixels
    if extra > 0.1:
        half = cv2.GaussianBlur(half, (0, 0), extra)
    hist = cv2.calcHist([half], [0], None, [256], [0, 256]).ravel()
    med, q75 = _grouped_quantiles(hist, (0.5, 0.75))
    return med, q75


def _grouped_quantiles(hist: np.ndarray, qs) -> list[float]:
    """Quantiles of integer grey levels from their histogram, each level spread evenly over
    [level - 0.5, level + 0.5]."""
    cum = np.cumsum(hist)
    n = cum[-1]
    out = []
    for q in qs:
        target = q * n
        k = int(np.searchsorted(cum, target))
        below = cum[k - 1] if k > 0 else 0.0
        out.append(float(k - 0.5 + (target - below) / max(hist[k], 1.0)))
    return out


def _closed_mask(blur: np.ndarray, thr: float, radius: int) -> np.ndarray:
    mask = cv2.compare(blur, thr, cv2.CMP_GT)
    if radius > 0:
        k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    return mask


class _Component(NamedTuple):
    """One connected component of the closed mask: its bounding box in the frame, its area,
    and within the box its pixels (``lab``) and the blurred frame (``blur``)."""

    x: int
    y: int
    w: int
    h: int
    area: int
    lab: np.ndarray  # (h, w) bool
    blur: np.ndarray  # (h, w) float32


class _Segmented(NamedTuple):
    img: np.ndarray  # the frame, uint8 grey
    bg: float  # the frame's background level
    snr: float  # (brightest blurred pixel - bg) / the background's spread
    contrast: float  # brightest blurred pixel - bg
    thr: float  # the segmentation threshold
    components: list  # the closed mask's components (_Component), in no particular order
    sigma: float  # the blur
    windows: list  # ((y0, y1, x0, x1), blurred window) already computed
    half_shape: tuple | None = None  # components at half resolution: its (rows, columns)

    def blur(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray:
        """The blurred frame on [y0, y1) x [x0, x1): a window's where one holds it."""
        for (a0, a1, b0, b1), b in self.windows:
            if a0 <= y0 and y1 <= a1 and b0 <= x0 and x1 <= b1:
                return b[y0 - a0:y1 - a0, x0 - b0:x1 - b0]
        return blur_region(self.img, self.sigma, y0, y1, x0, x1)


def blur_region(img: np.ndarray, sigma: float, y0: int, y1: int, x0: int, x1: int):
    """``cv2.GaussianBlur(img as float32, sigma)[y0:y1, x0:x1]``, computed on that region and
    the kernel's reach around it only (the same numbers: the kernel reads the same pixels, the
    frame's edges reflected as GaussianBlur's default border reflects them)."""
    from .detect_wires import _blur_radius, _raw_crop

    rk = _blur_radius(sigma)
    crop = _raw_crop(img, y0 - rk, y1 + rk, x0 - rk, x1 + rk).astype(np.float32)
    return cv2.GaussianBlur(crop, (0, 0), sigma)[rk:rk + y1 - y0, rk:rk + x1 - x0]


def _segment(image, p: dict, what: str, windows: bool = True):
    """Seed 002's first steps, shared by the detectors: Gaussian blur, the frame's own
    background and spread (:func:`_background`), the echo test, threshold at
    ``segment_fraction`` of the contrast and morphological closing, then the connected
    components. A :class:`_Segmented`, or a rejected :class:`Detection` when nothing stands
    above the speckle.

    The blur, threshold, closing and components are those of the whole frame, computed
    (``windows``) only around the pixels that can pass the threshold, as factorcal.detect_wires
    does (see its module docstring): a blurred pixel above the threshold has a raw pixel above
    it (less one grey level) within the kernel's reach, and the threshold is at least
    ``bg + segment_fraction (peak_low - bg)``, peak_low the exact blur's maximum in a window
    around the half-resolution maximum. Where those pixels are not sparse the whole frame is
    computed instead (the same numbers)."""
    from .detect_wires import MAX_CANDIDATE_SHARE, _max_pool2, _scratch

    img = _grey(image)
    s = float(p["blur_sigma"])
    H, W = img.shape
    half = cv2.pyrDown(img)
    bg, spread = _background(img, s, half)
    frac, radius = float(p["segment_fraction"]), int(p["close_radius"])
    if windows:
        # a lower bound of the peak: the exact blur around the brightest 2 x 2 block
        pool = _max_pool2(img)
        _, _, _, (bx, by) = cv2.minMaxLoc(half)
        y0, x0 = max(2 * by - 6, 0), max(2 * bx - 6, 0)
        peak_low = float(blur_region(img, s, y0, min(2 * by + 7, H), x0,
                                     min(2 * bx + 7, W)).max())
        thr_low = bg + frac * max(peak_low - bg, 0.0)
        _, cand = cv2.threshold(pool, thr_low - 1.0, 255, cv2.THRESH_BINARY,
                                dst=_scratch("us_candidates", pool.shape))
        blocks = cv2.findNonZero(cand)
        if blocks is not None and len(blocks) <= MAX_CANDIDATE_SHARE * pool.size:
            return _segment_windows(img, p, what, bg, spread, blocks.reshape(-1, 2), peak_low)
    blur = cv2.GaussianBlur(img.astype(np.float32), (0, 0), s)
    peak = float(blur.max())
    snr = (peak - bg) / spread
    if snr < p["min_snr"]:
        return Detection(False, f"no {what}: peak {snr:.1f} background spreads above it")
    contrast = peak - bg
    thr = bg + frac * contrast
    mask = _closed_mask(blur, thr, radius)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8,
                                                           ltype=cv2.CV_16U)
    comps = []
    for i in range(1, n):
        x, y, w, h, area = (int(q) for q in stats[i])
        comps.append(_Component(x, y, w, h, area, labels[y:y + h, x:x + w] == i,
                                blur[y:y + h, x:x + w]))
    return _Segmented(img, bg, snr, contrast, thr, comps, s, [((0, H, 0, W), blur)])


def _segment_half(image, p: dict, what: str, min_width: int = 0):
    """:func:`_segment` at half resolution, for a fiducial as large as a sphere's arc: the
    frame reduced by OpenCV's pyrDown (a binomial blur of variance 1 px^2, then every second
    pixel) and blurred there to the variance of ``blur_sigma`` at full resolution; its
    components (``half_shape`` set; ``close_radius`` halved) locate the arc, the background is
    :func:`_background`'s and the peak the full-resolution blur's maximum around the brightest
    half pixel. In the near field of a B-mode frame the speckle passes the arc's threshold
    often enough that exact full-resolution windows would cover most of the frame; the arc's
    position is measured at full resolution afterwards (the ridge along rays). Components
    narrower than ``min_width`` half pixels are left out."""
    img = _grey(image)
    s = float(p["blur_sigma"])
    H, W = img.shape
    half = cv2.pyrDown(img)
    bg, spread = _background(img, s, half)
    extra = np.sqrt(max(s * s - 1.0, 0.0)) / 2.0
    hb = half.astype(np.float32)
    if extra > 0.1:
        hb = cv2.GaussianBlur(hb, (0, 0), extra)
    _, _, _, (bx, by) = cv2.minMaxLoc(hb)
    peak = float(blur_region(img, s, max(2 * by - 6, 0), min(2 * by + 8, H), max(2 * bx - 6, 0),
                             min(2 * bx + 8, W)).max())
    snr = (peak - bg) / spread
    if snr < p["min_snr"]:
        return Detection(False, f"no {what}: peak {snr:.1f} background spreads above it")
    contrast = peak - bg
    thr = bg + float(p["segment_fraction"]) * contrast
    radius = int(p["close_radius"])
    mask = _closed_mask(hb, thr, max(int(round(radius / 2.0)), 1) if radius > 0 else 0)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8,
                                                           ltype=cv2.CV_16U)
    comps = []
    for i in np.flatnonzero(stats[:, cv2.CC_STAT_WIDTH] >= min_width):
        if i == 0:
            continue
        x, y, w, h, area = (int(q) for q in stats[i])
        comps.append(_Component(x, y, w, h, area, labels[y:y + h, x:x + w] == i,
                                hb[y:y + h, x:x + w]))
    return _Segmented(img, bg, snr, contrast, thr, comps, s, [], hb.shape)


def _segment_windows(img, p, what, bg, spread, blocks, peak_low):
    """:func:`_segment` on the windows around the candidate blocks (see there)."""
    from .detect_wires import _blur_radius, _windows, window_grow

    H, W = img.shape
    s = float(p["blur_sigma"])
    radius = int(p["close_radius"])
    rk = _blur_radius(s)
    windows = _windows(blocks, H, W, window_grow(rk, radius))
    blurs = [blur_region(img, s, y0, y1, x0, x1) for (y0, y1, x0, x1) in windows]
    peak = max([peak_low] + [float(b.max()) for b in blurs])
    snr = (peak - bg) / spread
    if snr < p["min_snr"]:
        return Detection(False, f"no {what}: peak {snr:.1f} background spreads above it")
    contrast = peak - bg
    thr = bg + float(p["segment_fraction"]) * contrast
    kernel = (cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
              if radius > 0 else None)
    comps = []
    for (y0, y1, x0, x1), blur in zip(windows, blurs):
        above = cv2.compare(blur, thr, cv2.CMP_GT)
        if not cv2.countNonZero(above):
            continue
        if kernel is not None:
            # the closing in its two steps, the window's margin 0 for the dilation and, past
            # the frame's edge only, 255 for the erosion (OpenCV's default border values)
            dil = cv2.dilate(above, kernel, borderType=cv2.BORDER_CONSTANT, borderValue=0)
            m = radius
            pad = cv2.copyMakeBorder(dil, m, m, m, m, cv2.BORDER_CONSTANT, value=0)
            if y0 == 0:
                pad[:m] = 255
            if y1 == H:
                pad[-m:] = 255
            if x0 == 0:
                pad[:, :m] = 255
            if x1 == W:
                pad[:, -m:] = 255
            above = cv2.erode(pad, kernel, borderType=cv2.BORDER_CONSTANT,
                              borderValue=255)[m:-m, m:-m]
        n, labels, stats, _ = cv2.connectedComponentsWithStats(above, connectivity=8,
                                                               ltype=cv2.CV_16U)
        for i in range(1, n):
            x, y, w, h, area = (int(q) for q in stats[i])
            comps.append(_Component(x + x0, y + y0, w, h, area, labels[y:y + h, x:x + w] == i,
                                    blur[y:y + h, x:x + w]))
    return _Segmented(img, bg, snr, contrast, thr, comps, s, list(zip(windows, blurs)))


def detect_crosswire_full(image: np.ndarray, params: dict | None = None) -> Detection:
    """The cross-wire echo of one frame (uint8, H x W): a :class:`Detection`."""
    p = _params(CROSSWIRE_PARAMS, params)
    seg = _segment(image, p, "echo")
    if isinstance(seg, Detection):
        return seg
    img, bg, snr, contrast = seg.img, seg.bg, seg.snr, seg.contrast
    comps = []
    for c in seg.components:
        if c.area < p["min_area"]:
            continue
        k = np.argmax(np.where(c.lab, c.blur, -np.inf))
        ky, kx = np.unravel_index(k, c.blur.shape)
        comps.append({"peak": float(c.blur[ky, kx]), "u": float(c.x + kx),
                      "v": float(c.y + ky), "x0": c.x, "x1": c.x + c.w, "area": c.area})
    if not comps:
        return Detection(False, "no echo: no component above the threshold")
    comps.sort(key=lambda c: -c["peak"])
    # drop comet tails: components straight below a brighter echo, within tail_px
    echoes = []
    for c in comps:
        if any(e["x0"] - 2 <= c["u"] <= e["x1"] + 2 and 0 < c["v"] - e["v"] <= p["tail_px"]
               for e in echoes + [d for d in comps if d["peak"] > c["peak"]]):
            continue
        echoes.append(c)
    best = echoes[0]
    second = (echoes[1]["peak"] - bg) / contrast if len(echoes) > 1 else 0.0
    if second >= p["ambiguity_ratio"]:
        return Detection(False, f"ambiguous: {len(echoes)} echoes, the second at "
                         f"{second:.2f} of the first's contrast",
                         extra={"echoes": [(e["u"], e["v"]) for e in echoes]})
    # the core: pixels of the raw frame above centre_fraction of the contrast, 4-connected to
    # the peak (the valley above the first reverberation cuts the tail off at this threshold;
    # in the blurred frame it is filled in)
    ui, vi = int(best["u"]), int(best["v"])
    H, W = img.shape
    r0, c0 = max(vi - 2, 0), max(ui - 2, 0)
    loc = img[r0:vi + 3, c0:ui + 3]
    kv, ku = np.unravel_index(np.argmax(loc), loc.shape)
    pu, pv = int(c0 + ku), int(r0 + kv)
    rad = int(max(12, 6 * p["blur_sigma"]))
    x0, y0 = max(pu - 3 * rad, 0), max(pv - rad, 0)
    win = img[y0:pv + rad + 1, x0:pu + 3 * rad + 1].astype(np.float32)
    thr_c = bg + p["centre_fraction"] * (float(img[pv, pu]) - bg)
    _, core_lab = cv2.connectedComponents((win > thr_c).astype(np.uint8), connectivity=4)
    if core_lab[pv - y0, pu - x0] == 0:
        return Detection(False, "no echo: the peak is not above the core threshold")
    core = core_lab == core_lab[pv - y0, pu - x0]
    wt = np.where(core, win - thr_c, 0.0).astype(np.float64)
    tot = wt.sum()
    yy, xx = np.mgrid[0:win.shape[0], 0:win.shape[1]]
    cu, cv = (wt * xx).sum() / tot, (wt * yy).sum() / tot
    cov = np.array([[(wt * (xx - cu) ** 2).sum(), (wt * (xx - cu) * (yy - cv)).sum()],
                    [(wt * (xx - cu) * (yy - cv)).sum(), (wt * (yy - cv) ** 2).sum()]]) / tot
    ev = np.linalg.eigvalsh(cov)
    elong = float(np.sqrt(ev[1] / max(ev[0], 1e-9)))
    if elong > p["max_elongation"]:
        return Detection(False, f"not a point: core {elong:.1f} times longer than wide")
    u_c, v_c = float(cu + x0), float(cv + y0)
    method = "centroid"
    if p["centre"] == "quadratic":
        # in the core's window (which holds either fit window: rad >= 12 px)
        usable = core & (win < p["saturated"])
        half = p["fit_half_width"]
        if not (core & ~usable).any():
            fit = _paraboloid_vertex(win, usable, pu - x0, pv - y0, half)
        else:  # a flat top: fit its flanks, further out
            fit = _paraboloid_vertex(win, usable, pu - x0, pv - y0, p["fit_half_width_saturated"])
        if fit is not None:
            u_c, v_c = fit[0] + x0, fit[1] + y0
            method = "quadratic"
    # quality: contrast (0 at the detection limit) x isolation (0 when a second echo is as
    # bright) x shape (0 at the elongation limit)
    q = ((1.0 - (p["min_snr"] / snr) ** 2) * (1.0 - second)
         * min(1.0, 2.0 * (p["max_elongation"] - elong) / (p["max_elongation"] - 1.0)))
    return Detection(True, None, u=u_c, v=v_c,
                     quality=float(np.clip(q, 0.0, 1.0)),
                     extra={"snr": snr, "second": second, "elongation": elong, "centre": method,
                            "echoes": len(echoes), "tails": len(comps) - len(echoes)})


def detect_crosswire(image: np.ndarray, params: dict | None = None):
    """``(u, v, quality)`` of the cross-wire echo of one uint8 frame, or None when there is
    none or it is ambiguous (see the module docstring)."""
    d = detect_crosswire_full(image, params)
    return (d.u, d.v, d.quality) if d.ok else None


# --------------------------------------------------------------------------------------------
# sphere
# --------------------------------------------------------------------------------------------


def fit_circle_kasa(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float]:
    """Algebraic circle fit (Kasa): least squares of ``x^2 + y^2 + a x + b y + c = 0``.
    Returns (xc, yc, r)."""
    A = np.column_stack([x, y, np.ones_like(x)])
    sol, *_ = np.linalg.lstsq(A, -(x ** 2 + y ** 2), rcond=None)
    xc, yc = -sol[0] / 2, -sol[1] / 2
    return float(xc), float(yc), float(np.sqrt(max(xc ** 2 + yc ** 2 - sol[2], 0.0)))


def fit_circle_geometric(x: np.ndarray, y: np.ndarray, start, f_scale: float = 1.0):
    """Geometric circle fit from ``start`` = (xc, yc, r): minimises the robust (soft-L1, scale
    ``f_scale`` px) sum ``sum f^2 rho((e_i / f)^2)``, ``rho(z) = 2 (sqrt(1 + z) - 1)``, of the
    distances ``e_i = |p_i - c| - r``. Returns ((xc, yc, r), residuals e).

    The cost ``scipy.optimize.least_squares(..., loss='soft_l1')`` minimises (tested against
    it), by Gauss-Newton with the loss's curvature (Triggs et al.'s robust correction): the
    gradient weighted by ``rho'(z) = 1 / sqrt(1 + z)``, the normal matrix by its cube, the step
    halved while it raises the cost, until it moves under 1e-9 px; its fixed point is where
    the cost's gradient vanishes. A tenth of least_squares' time on these three unknowns, most
    of which was its per-call set-up."""
    q = np.asarray(start, dtype=float).copy()
    f2 = float(f_scale) ** 2
    x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)

    def distances(q):
        dx, dy = x - q[0], y - q[1]
        d = np.sqrt(dx * dx + dy * dy)
        return dx, dy, d, d - q[2]

    def cost(e):
        return float(np.sum(np.sqrt(1.0 + e * e / f2)))  # 2 (sqrt(1 + z) - 1), less constants

    dx, dy, d, e = distances(q)
    c = cost(e)
    for _ in range(100):
        w = 1.0 / np.sqrt(1.0 + e * e / f2)
        d = np.maximum(d, 1e-12)
        cx, cy = dx / d, dy / d  # the Jacobian of e is -(cx, cy, 1)
        w3 = w * w * w  # the loss's curvature: d2/de2 of sqrt(1 + e^2 / f^2), times f^2
        vx, vy = w3 * cx, w3 * cy
        A = np.array([[vx @ cx, vx @ cy, vx.sum()], [vx @ cy, vy @ cy, vy.sum()],
                      [vx.sum(), vy.sum(), w3.sum()]])
        try:
            step = np.linalg.solve(A, [w * cx @ e, w * cy @ e, w @ e])
        except np.linalg.LinAlgError:
            break
        for _ in range(30):
            q_new = q + step
            dx_n, dy_n, d_n, e_n = distances(q_new)
            c_new = cost(e_n)
            if c_new <= c:
                break
            step *= 0.5
        else:
            break
        q, dx, dy, d, e, c = q_new, dx_n, dy_n, d_n, e_n, c_new
        if np.max(np.abs(step)) < 1e-9:
            break
    return tuple(float(v) for v in q), e


def _upper_contour(comp: _Component, shape) -> tuple[np.ndarray, np.ndarray]:
    """The topmost Canny edge pixel of each column of a binary component (frame columns and
    rows), Canny run on the component's box grown by 2 px (its Sobel and hysteresis see no
    further) within the frame."""
    H, W = shape
    y0, x0 = max(comp.y - 2, 0), max(comp.x - 2, 0)
    y1, x1 = min(comp.y + comp.h + 2, H), min(comp.x + comp.w + 2, W)
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    mask[comp.y - y0:comp.y - y0 + comp.h, comp.x - x0:comp.x - x0 + comp.w][comp.lab] = 255
    edges = cv2.Canny(mask, 50, 150)
    has = edges.any(axis=0)
    cols = np.flatnonzero(has)
    rows = np.argmax(edges[:, cols] > 0, axis=0)
    return (cols + x0).astype(float), (rows + y0).astype(float)


def detect_sphere_full(image: np.ndarray, params: dict | None = None) -> Detection:
    """The sphere section of one frame (uint8, H x W): a :class:`Detection` with the circle's
    centre (u, v) and radius r along u (px)."""
    p = _params(SPHERE_PARAMS, params)
    seg = _segment_half(image, p, "arc", min_width=int(np.ceil(p["min_width_px"] / 2.0)))
    if isinstance(seg, Detection):
        return seg
    img, bg, snr, contrast, thr = seg.img, seg.bg, seg.snr, seg.contrast, seg.thr
    comps = seg.components  # at half resolution, the ones as wide as an arc
    strength = np.array([float(np.clip(c.blur[c.lab] - thr, 0, None).sum()) for c in comps])
    order = np.argsort(-strength, kind="stable")
    if not comps or strength[order[0]] <= 0:
        return Detection(False, f"no arc: no component {p['min_width_px']} px wide")
    best = comps[int(order[0])]
    second = strength[order[1]] / strength[order[0]] if len(comps) > 1 else 0.0
    if second >= p["ambiguity_ratio"]:
        return Detection(False, f"ambiguous: a second arc at {second:.2f} of the first")
    a = float(p["aspect"])
    cu, cv_ = _upper_contour(best, seg.half_shape)
    if 2 * len(cu) < p["min_points"]:
        return Detection(False, f"arc too short: {2 * len(cu)} contour columns")
    # half-resolution pixel i covers pixels 2i and 2i + 1: its centre is at 2i + 0.5
    cu, cv_ = 2.0 * cu + 0.5, 2.0 * cv_ + 0.5
    # circle space: v scaled by 1 / aspect, where the section is a circle of radius r
    uc, wc, r0 = fit_circle_kasa(cu, cv_ / a)
    # ridge along rays from the first centre, over the upper half
    ang = np.radians(np.arange(-180.0, 0.0 + 1e-9, p["ray_step_deg"]))  # -90: straight up
    ds = np.arange(-p["ridge_search_px"], p["ridge_search_px"] + 0.25, 0.5)
    rr = r0 + ds
    map_u = (uc + np.cos(ang)[:, None] * rr[None, :]).astype(np.float32)
    map_v = ((wc + np.sin(ang)[:, None] * rr[None, :]) * a).astype(np.float32)
    H, W = img.shape
    # the blur where the rays sample it (exactly the whole frame's, 2 px around the samples)
    ry0, ry1 = max(int(np.floor(map_v.min())) - 2, 0), min(int(np.ceil(map_v.max())) + 3, H)
    rx0, rx1 = max(int(np.floor(map_u.min())) - 2, 0), min(int(np.ceil(map_u.max())) + 3, W)
    if ry0 < ry1 and rx0 < rx1:
        prof = cv2.remap(seg.blur(ry0, ry1, rx0, rx1), map_u - rx0,
                         map_v - ry0, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=float("nan"))
    else:
        prof = np.full(map_u.shape, np.nan, np.float32)
    inside = (map_u >= 0).all(1) & (map_u <= W - 1).all(1) & (map_v >= 0).all(1) & (
        map_v <= H - 1).all(1)
    k = np.nanargmax(np.where(np.isnan(prof), -np.inf, prof), axis=1)
    ok = inside & (k > 0) & (k < len(ds) - 1)
    ok &= prof[np.arange(len(ang)), k] > bg + p["ridge_fraction"] * contrast
    idx = np.flatnonzero(ok)
    if len(idx) < p["min_points"]:
        return Detection(False, f"arc too short: {len(idx)} ridge points")
    y0, y1, y2 = (prof[idx, k[idx] + j] for j in (-1, 0, 1))
    den = y0 - 2 * y1 + y2
    off = np.where(den < 0, 0.5 * (y0 - y2) / np.where(den < 0, den, -1.0), 0.0)
    rho = r0 + ds[k[idx]] + np.clip(off, -0.5, 0.5) * (ds[1] - ds[0])
    px = uc + np.cos(ang[idx]) * rho
    py = wc + np.sin(ang[idx]) * rho
    # from the ridge's own algebraic circle: the geometric fit then takes a few steps
    (uf, wf, rf), res = fit_circle_geometric(px, py, fit_circle_kasa(px, py))
    inl = np.abs(res) < 3.0
    if inl.sum() < p["min_points"]:
        return Detection(False, f"arc too short: {int(inl.sum())} inlier ridge points")
    phi = np.degrees(np.arctan2(py[inl] - wf, px[inl] - uf))
    span = float(phi.max() - phi.min())
    rms = float(np.sqrt(np.mean(res[inl] ** 2)))
    extra = {"span_deg": span, "rms_px": rms, "points": int(inl.sum()), "snr": snr,
             "second": second, "kasa": (uc, wc * a, r0)}
    if span < p["min_span_deg"]:
        return Detection(False, f"arc too short: {span:.0f} deg of {p['min_span_deg']:.0f}",
                         extra=extra)
    if rms > p["max_rms_px"]:
        return Detection(False, f"bad fit: {rms:.2f} px rms", extra=extra)
    lo, hi = p["radius_px"]
    if not lo <= rf <= hi:
        return Detection(False, f"radius {rf:.0f} px outside [{lo:.0f}, {hi:.0f}]", extra=extra)
    # quality: arc span (1 from a half circle) x fit x contrast x isolation
    q = (min(1.0, span / 180.0) * np.exp(-rms / p["max_rms_px"])
         * (1.0 - (p["min_snr"] / snr) ** 2) * (1.0 - second))
    return Detection(True, None, u=uf, v=wf * a, r=rf, quality=float(np.clip(q, 0, 1)),
                     extra=extra)


def detect_sphere(image: np.ndarray, params: dict | None = None):
    """``(u, v, r, quality)`` of the sphere section of one uint8 frame (centre and radius
    along u in px), or None when the arc is missing, too short, ambiguous or fits badly."""
    d = detect_sphere_full(image, params)
    return (d.u, d.v, d.r, d.quality) if d.ok else None


# --------------------------------------------------------------------------------------------
# folders and files
# --------------------------------------------------------------------------------------------

DETECTORS = {"crosswire": detect_crosswire_full, "sphere": detect_sphere_full}


def _frames(images_dir: Path) -> list[tuple[str, Path]]:
    """The ``<t>.png`` frames of a folder as (t text, path), in time order."""
    if not images_dir.is_dir():
        raise InputError(str(images_dir), "images", "a folder of PNGs named by timestamp",
                         Shown("not a folder"))
    out = []
    for f in images_dir.iterdir():
        if f.suffix.lower() != ".png" or not f.is_file():
            continue
        try:
            t = float(f.stem)
        except ValueError:
            t = float("nan")
        if not np.isfinite(t):
            raise InputError(str(f), "images", "PNG files named by their timestamp in seconds "
                             "(e.g. 12.345.png)", Shown(f.name))
        out.append((t, f.stem, f))
    if not out:
        raise InputError(str(images_dir), "images", "a folder of PNGs named by timestamp",
                         Shown("no PNG files"))
    out.sort()
    return [(s, f) for _, s, f in out]


def detect_folder(images_dir, kind: str, quiet: bool = False, params: dict | None = None):
    """Detect a cross-wire (``kind='crosswire'``) or a sphere (``'sphere'``) in every
    ``<t>.png`` of a folder.

    Returns ``rows`` and a summary. A row is ``(t, u, v, quality)`` or, for a sphere,
    ``(t, u, v, r, quality)``, t the file name's text (as the dataset's streams write it).
    Summary: frames, found, rejected, reasons (reason kind -> count), rejected_frames
    (t -> reason), ms_per_frame (segmentation alone) and ms_read_per_frame (PNG decoding).
    """
    from .pipeline import map_frames

    if kind not in DETECTORS:
        raise ValueError(f"kind must be one of {sorted(DETECTORS)}, got {kind!r}")
    det_fn = DETECTORS[kind]
    frames = _frames(Path(images_dir))

    def one(frame):  # (detection, seconds reading, seconds segmenting)
        t0 = time.perf_counter()
        img = png.read_grey(frame[1])
        t1 = time.perf_counter()
        if img is None:
            raise InputError(str(frame[1]), "image", "a PNG image OpenCV can read",
                             Shown("a file that is not an image"))
        return det_fn(img, params), t1 - t0, time.perf_counter() - t1

    rows, reasons, rejected = [], Counter(), {}
    t_read = t_det = 0.0
    for (t, _), (d, s_read, s_det) in zip(frames, map_frames(one, frames, f"detect {kind}",
                                                             "frame", not quiet)):
        t_read += s_read
        t_det += s_det
        if not d.ok:
            reasons[d.reason.split(":")[0]] += 1
            rejected[t] = d.reason
            continue
        rows.append((t, d.u, d.v, d.quality) if kind == "crosswire"
                    else (t, d.u, d.v, d.r, d.quality))
    n = len(frames)
    return rows, {"frames": n, "found": len(rows), "rejected": len(rejected),
                  "reasons": dict(reasons), "rejected_frames": rejected,
                  "ms_per_frame": 1e3 * t_det / n, "ms_read_per_frame": 1e3 * t_read / n}


def write_observation_csv(rows, path) -> Path:
    """Write detected rows as an observation CSV (atomically): ``t,u,v,quality`` for
    cross-wire rows, ``t,u,v,r,quality`` for sphere rows (u, v, r in px, 4 decimals)."""
    path = Path(path)
    sphere = bool(rows) and len(rows[0]) == 5
    lines = ["t,u,v,r,quality" if sphere else "t,u,v,quality"]
    for row in rows:
        t, vals = row[0], row[1:]
        lines.append(",".join([str(t), *(f"{x:.4f}" for x in vals)]))
    write_atomic(path, "\n".join(lines) + "\n")
    return path


def run(args) -> int:
    """``factorcal detect IMAGES_DIR --crosswire|--sphere --out FILE.csv``."""
    from .errors import Finding

    kind = "crosswire" if args.crosswire else "sphere"
    if args.crosswire and args.sphere:
        raise InputError("command line", "--crosswire / --sphere", "one of the two",
                         Finding("both were given"))
    if args.out is None:
        raise InputError("command line", "--out", "the observation CSV to write",
                         Finding("missing"))
    from .detect_board import sigma_px_option

    sigma_px_option(args, 0.0, applies=False)
    if args.aspect is not None and not (kind == "sphere" and np.isfinite(args.aspect)
                                        and args.aspect > 0):
        raise InputError("command line", "--aspect", "with --sphere, s_u / s_v (a number > 0)",
                         Finding(f"--aspect {args.aspect:g}" + ("" if kind == "sphere"
                                                                else " with --crosswire")))
    params = {"aspect": args.aspect} if kind == "sphere" and args.aspect else None
    rows, s = detect_folder(args.dataset, kind, quiet=args.quiet, params=params)
    if not rows:  # an empty observation is no result: refused, nothing written
        reasons = ", ".join(f"{r} {n}" for r, n in s["reasons"].items())
        raise InputError(str(args.dataset), "images",
                         f"frames in which the {kind} detector finds the target",
                         Finding(f"none of {s['frames']} frames ({reasons})"))
    write_observation_csv(rows, args.out)
    print(f"{kind} found in {s['found']} of {s['frames']} frames "
          f"({s['ms_per_frame']:.1f} ms per frame)")
    for reason, count in s["reasons"].items():
        print(f"  rejected ({reason}): {count}")
    print(f"observations: {args.out}")
    return 0


__all__ = ["detect_crosswire", "detect_crosswire_full", "detect_sphere", "detect_sphere_full",
           "detect_folder", "write_observation_csv", "fit_circle_kasa", "fit_circle_geometric",
           "CROSSWIRE_PARAMS", "SPHERE_PARAMS", "Detection", "run"]


def benchmark(n: int = 50, seed: int = 0) -> dict:
    """Segmentation time per 640 x 480 frame (ms, median over ``n`` rendered frames; wall
    clock and this process's CPU time, which a loaded machine inflates less) of each phantom:
    cross-wire and sphere (this module), Z phantom (9 wires, detect_wires with its defaults and
    with the B-mode parameters); and how often each found its fiducials."""
    from factorcal.datasets.bmode import render_frame
    from factorcal.detect_wires import detect_frame

    rng = np.random.default_rng(seed)
    aspect = 0.095 / 0.105
    zph = [(214.0 + 105.0 * k + rng.uniform(-1, 1), 190.0 + 96.0 * j) for j in range(3)
           for k in range(3)]
    cases = {
        "crosswire": (lambda: render_frame(points_px=[(rng.uniform(100, 540),
                                                       rng.uniform(80, 400))], rng=rng),
                      lambda im: detect_crosswire(im) is not None),
        "sphere": (lambda: render_frame(circles_px=[(rng.uniform(250, 390), 300.0,
                                                     rng.uniform(100, 158))], rng=rng,
                                        aspect=aspect),
                   lambda im: detect_sphere(im, {"aspect": aspect}) is not None),
        "zphantom (detect_wires defaults)": (
            lambda: render_frame(points_px=zph, rng=rng),
            lambda im: detect_frame(im, 3).ok),
        "zphantom (detect_wires, B-mode params)": (
            lambda: render_frame(points_px=zph, rng=rng),
            lambda im: detect_frame(im, 3, {"blur_sigma": 1.0, "close_radius": 1}).ok),
    }
    out = {}
    for name, (make, det) in cases.items():
        frames = [make() for _ in range(n)]
        ms, cpu, found = [], [], 0
        for im in frames:
            t0, c0 = time.perf_counter(), time.process_time()
            found += bool(det(im))
            ms.append(1e3 * (time.perf_counter() - t0))
            cpu.append(1e3 * (time.process_time() - c0))
        out[name] = {"ms_per_frame": float(np.median(ms)), "cpu_ms_per_frame":
                     float(np.median(cpu)), "found": found, "frames": n}
    return out


if __name__ == "__main__":  # python -m factorcal.detect_us [N]
    import sys

    for name, r in benchmark(int(sys.argv[1]) if len(sys.argv) > 1 else 50).items():
        print(f"{name:40s} {r['ms_per_frame']:6.1f} ms/frame (CPU {r['cpu_ms_per_frame']:5.1f})"
              f"  found {r['found']}/{r['frames']}")
