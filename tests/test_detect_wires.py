"""N-wire segmentation: sub-pixel centres on synthetic blobs, and on PLUS's real fCal recordings
every calibration frame labelled with the config's wire order, checked against the wires' image-
plane intersections that PLUS's own Image -> Probe calibration predicts. The labels follow from
the phantom's geometry (a stated order it contradicts is refused), and the windowed segmentation
gives the whole-frame computation's echoes."""

from __future__ import annotations


import cv2
import numpy as np
import pytest
import yaml

from factorcal.cli import main
from factorcal.dataset import load_dataset
from factorcal.errors import InputError
from factorcal.detect_wires import (LABELLINGS, _blur_u8, arranged, detect_frame,
                                    detect_sequence, find_echoes, find_echoes_reference,
                                    fit_labellings, labelling_fit, labelling_fits,
                                    order_percentiles, wire_geometry, write_observations)
from factorcal.plus import import_plus, read_config, read_sequence

from plus_data import (  # noqa: E402
    CFG, HAVE_DATA, PLUS_IMAGE_TO_PROBE, SEQ, VERSIONS, needs_data,
)


# --------------------------------------------------------------------------------------------
# synthetic
# --------------------------------------------------------------------------------------------


def _synthetic(rng, centres, sigma=2.5, amp=200.0, noise=3.0, shape=(616, 820)):
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W]
    img = np.full(shape, 6.0)
    for u, v in centres:
        img += amp * np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * sigma ** 2))
    img += rng.normal(0, noise, shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _n_layout(rng):
    """9 echoes in three slightly tilted rows (wire order: right to left, rows top to bottom)."""
    pts = []
    for r, (v0, mid) in enumerate([(190.0, 0.7), (320.0, 0.25), (450.0, 0.55)]):
        slope = rng.uniform(-0.08, 0.08)
        left, right = rng.uniform(180, 240), rng.uniform(560, 620)
        for uu in (right, right - mid * (right - left), left):
            pts.append((uu + rng.uniform(-0.5, 0.5),
                        v0 + slope * (uu - 400) + rng.uniform(-0.5, 0.5)))
    return np.array(pts)


def test_synthetic_blobs_recovered_sub_pixel_and_labelled():
    rng = np.random.default_rng(7)
    for _ in range(3):
        truth = _n_layout(rng)
        det = detect_frame(_synthetic(rng, truth))
        assert det.ok, det.reason
        assert list(det.wire_ids) == list(range(9))
        err = np.hypot(*(det.points - truth).T)
        assert err.max() < 0.2, err
        assert np.all(det.residuals < 2.0)


def test_synthetic_incomplete_and_empty_frames_are_rejected():
    rng = np.random.default_rng(3)
    truth = _n_layout(rng)
    det = detect_frame(_synthetic(rng, np.delete(truth, 4, axis=0)))
    assert not det.ok and det.points is None and det.reason
    det = detect_frame(np.zeros((100, 120), np.uint8))
    assert not det.ok and det.reason.startswith("too few echoes")
    echoes, _ = find_echoes(_synthetic(rng, truth[:2]))
    assert len(echoes) == 2


def test_synthetic_ambiguous_frame_is_rejected():
    """Two equally good choices for one N (a twin echo beside an outer one): reject."""
    rng = np.random.default_rng(5)
    truth = _n_layout(rng)
    twin = truth[0] + [0.0, 0.0]
    twin[0] += 40.0  # a second candidate outer echo further along the same line
    twin[1] = truth[0, 1] + (truth[0, 1] - truth[2, 1]) / (truth[0, 0] - truth[2, 0]) * 40.0
    det = detect_frame(_synthetic(rng, np.vstack([truth, twin])))
    assert not det.ok and det.reason.startswith("ambiguous"), det.reason


# --------------------------------------------------------------------------------------------
# the real recordings
# --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def recordings():
    if not HAVE_DATA:
        pytest.skip("PLUS recordings not found under shared/data")
    out = {}
    for v in VERSIONS:
        seq, cfg = read_sequence(SEQ[v]), read_config(CFG[v])
        rows, summary = detect_sequence(seq, cfg)
        out[v] = (seq, cfg, rows, summary)
    return out


def _predicted(seq, cfg, v, k):
    """(9, 2) pixels: each wire's intersection with frame k's image plane by PLUS's calibration."""
    A = np.vstack([PLUS_IMAGE_TO_PROBE[v], [0, 0, 0, 1]])
    M = (np.linalg.inv(A) @ np.linalg.inv(seq.transforms["ProbeToTracker"][k])
         @ seq.transforms["ReferenceToTracker"][k] @ cfg.rigid_transform("Phantom", "Reference"))
    out = []
    for a, b in cfg.wires:
        pa, pb = M @ np.r_[a, 1], M @ np.r_[b, 1]
        out.append((pa + pa[2] / (pa[2] - pb[2]) * (pb - pa))[:2])
    return np.array(out)


#: All nine wires labelled in every calibration frame (README, "Real data"): PLUS's fCal 1.2
#: recording has 188 frames, fCal 2.0 190, every one with OK statuses.
FRAMES = {"1.2": 188, "2.0": 190}
#: PLUS's labelling (patterns top to bottom, wires right to left) is the one the geometry picks:
#: its labelling fit (px, median over the frames) is within this, every other one's beyond
#: the second bound (measured 1.6 / 1.8 px against 11 px and more).
PLUS_LABELLING = ("top_to_bottom", "right_to_left")
GEOMETRY_FIT_PX, OTHER_FIT_PX = 2.5, 8.0


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_all_wires_labelled_in_the_calibration_frames(recordings, v):
    seq, cfg, rows, s = recordings[v]
    assert s["frames"] == s["usable"] == len(seq) == FRAMES[v]
    assert s["found"] == FRAMES[v], s  # every frame, as the README says
    assert s["found"] + s["rejected"] == s["usable"]
    assert len(rows) == 9 * s["found"]
    assert all(isinstance(r, str) and r for r in s["rejected_frames"].values())
    assert sum(s["reasons"].values()) == s["rejected"]
    assert s["ms_per_frame"] < 100
    assert s["labelling"] == PLUS_LABELLING  # read from the phantom, not assumed


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_geometry_tells_plus_labelling_apart_from_the_other_three(recordings, v):
    """fCal phantoms are asymmetric: in every frame one labelling puts the echoes on their
    wires and the other three miss them by many pixels."""
    seq, cfg, _, _ = recordings[v]
    geometry = wire_geometry(cfg.wires)
    fits = []
    for k in range(0, len(seq), 19):  # ten frames across the recording
        det = detect_frame(seq.images[k], 3)
        fits.append(labelling_fit(det.lines, geometry))
    for lab in LABELLINGS:
        med = float(np.median([f[lab] for f in fits]))
        if lab == PLUS_LABELLING:
            assert med < GEOMETRY_FIT_PX, med
        else:
            assert med > OTHER_FIT_PX, (lab, med)


@needs_data
def test_a_stated_order_the_geometry_contradicts_is_refused(tmp_path, recordings, capsys):
    """A dataset that states the mirrored wire order of fCal 2.0: `factorcal detect` refuses it
    in one line naming the setting (exit 2) and writes no observation."""
    seq, cfg, _, _ = recordings["2.0"]
    out = import_plus(cfg, seq, tmp_path / "ds", copy_sequence=False)
    doc = yaml.safe_load((out / "dataset.yaml").read_text())
    doc["targets"]["wires"]["detect"] = {"wire_order": "left_to_right"}
    (out / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    capsys.readouterr()
    assert main(["detect", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "targets.wires.detect.wire_order" in err[0], err
    assert "contradict" in err[0] or "agrees with" in err[0]
    assert not (out / "us_wires.csv").exists()
    assert yaml.safe_load((out / "dataset.yaml").read_text())["observations"] == []


#: fCal 2.0's nine wires (PLUS's config geometry, mm): three N patterns at z = 20, 10, 0.
FCAL_2_WIRES = np.array([[[30, 0, 20], [30, 40, 20]], [[55, 0, 20], [35, 40, 20]],
                         [[60, 0, 20], [60, 40, 20]], [[30, 0, 10], [30, 40, 10]],
                         [[35, 0, 10], [55, 40, 10]], [[60, 0, 10], [60, 40, 10]],
                         [[35, 0, 0], [35, 40, 0]], [[55, 0, 0], [40, 40, 0]],
                         [[60, 0, 0], [60, 40, 0]]], float)
#: An image plane's axes in fCal's frame: image x along the phantom's x, rows down its -z
#: (pattern 0, z = 20, on top); the tests tilt it.
FCAL_IMAGE_AXES = np.column_stack([[1, 0, 0], [0, 0, -1], [0, 1, 0]]).astype(float)


def _plane_cut(wires, R, t, spacing):
    """Pixels where the image plane ``p = R [s_u u, s_v v, 0] + t`` cuts each wire."""
    pts = []
    for a, b in wires:
        a_i, b_i = R.T @ (a - t), R.T @ (b - t)
        q = a_i + a_i[2] / (a_i[2] - b_i[2]) * (b_i - a_i)
        pts.append(q[:2] / spacing)
    return np.array(pts)


def _as_detected(px):
    """Nine echoes (9, 2) as the detector gives a frame's lines: (3, 3, 2), the lines top to
    bottom, each left to right."""
    lines = np.asarray(px).reshape(3, 3, 2)
    lines = lines[np.argsort(lines[:, :, 1].mean(axis=1))]
    return np.array([ln[np.argsort(ln[:, 0])] for ln in lines])


def test_labelling_fit_finds_the_labelling_of_an_asymmetric_phantom():
    """An image plane through fCal 2.0's wires (PLUS's config geometry): the true labelling
    fits exactly, its mirror and the reversed pattern order miss by many pixels; through seed
    002's Z phantom (each N centred on one axis, the layers mirrored in depth) all four fit."""
    from factorcal.datasets.rigs import zphantom_wires_mm

    fcal = FCAL_2_WIRES
    R0 = FCAL_IMAGE_AXES
    rng = np.random.default_rng(4)
    spacing = np.array([0.078, 0.075])
    for phantom, symmetric in ((fcal, False), (zphantom_wires_mm(), True)):
        for _ in range(3):
            from scipy.spatial.transform import Rotation

            R = R0 @ Rotation.from_rotvec(rng.normal(size=3) * 0.1).as_matrix()
            centre = phantom.reshape(-1, 3).mean(axis=0)
            y = rng.uniform(-8, 8)
            t = centre + [0.0, y, 0.0] - R @ np.r_[400 * spacing[0], 300 * spacing[1], 0.0]
            if symmetric:  # rows down +z there (z into the tank)
                R = R @ np.diag([1.0, -1.0, -1.0])
                t = centre + [0.0, y, 0.0] - R @ np.r_[320 * spacing[0], 240 * spacing[1], 0.0]
            px = _plane_cut(phantom, R, t, spacing)
            lines = _as_detected(px)
            fits = labelling_fit(lines, wire_geometry(phantom))
            best = min(fits, key=fits.get)
            assert fits[best] < 1e-6
            if symmetric:
                assert all(f < 1e-6 for f in fits.values()), fits
            else:
                assert sorted(fits.values())[1] > 10.0, fits


def _labelling_fit_lstsq(lines, wires):
    """labelling_fit by its definition, as its own least squares: the affine map from the
    normalised pixels whose columns are found from the residual's response to each of its 9
    entries, solved by SVD (np.linalg.lstsq), its RMS in pixels of the fitted spacing."""
    geometry = wire_geometry(wires)
    out = []
    for lab in LABELLINGS:
        q = arranged(lines, lab)
        m, s = q.mean(axis=0), q.std()
        w = np.column_stack([(q - m) / s, np.ones(len(q))])

        def residual(C):
            return np.einsum("jkl,jl->jk", geometry.P, w @ C - geometry.a).ravel()

        A = np.column_stack([residual(np.eye(9)[k].reshape(3, 3)) - residual(np.zeros((3, 3)))
                             for k in range(9)])
        C = np.linalg.lstsq(A, -residual(np.zeros((3, 3))), rcond=None)[0].reshape(3, 3)
        rms = np.sqrt(np.sum(residual(C) ** 2) / len(q))
        out.append(rms / (np.sqrt(np.linalg.norm(C[0]) * np.linalg.norm(C[1])) / s))
    return np.array(out)


def test_labelling_fits_of_a_batch_are_each_frames_least_squares_fit():
    """The batched normal equations give each frame the fit its own least squares gives (frames
    of random image planes through fCal 2.0's wires, with 0.3 px noise so that no fit is
    exact), a degenerate frame (every echo at one pixel) gives NaN without touching its
    neighbours, and fit_labellings hands each detection its own row."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    wires, R0 = FCAL_2_WIRES, FCAL_IMAGE_AXES
    rng = np.random.default_rng(11)
    spacing = np.array([0.078, 0.075])
    frames = []
    for _ in range(7):
        R = R0 @ Rotation.from_rotvec(rng.normal(size=3) * 0.1).as_matrix()
        t = (wires.reshape(-1, 3).mean(axis=0) + [0.0, rng.uniform(-8, 8), 0.0]
             - R @ np.r_[400 * spacing[0], 300 * spacing[1], 0.0])
        frames.append(_as_detected(_plane_cut(wires, R, t, spacing) + rng.normal(0, 0.3, (9, 2))))
    frames.insert(3, np.full((3, 3, 2), 100.0))
    batch = labelling_fits(np.stack(frames), wire_geometry(wires))
    assert batch.shape == (8, 4)
    assert np.isnan(batch[3]).all()
    for i, lines in enumerate(frames):
        if i == 3:
            continue
        assert batch[i] == pytest.approx(_labelling_fit_lstsq(lines, wires), rel=1e-9)
        single = labelling_fit(lines, wire_geometry(wires))
        assert list(single.values()) == pytest.approx(batch[i], rel=1e-12)
        assert batch[i].min() > 0.05  # the noise: no fit is exact, so a swap would show
    dets = [SimpleNamespace(lines=None if i == 1 else ln, fits=None)
            for i, ln in enumerate(frames)]
    fit_labellings(dets, wire_geometry(wires))
    assert dets[1].fits is None
    rows = [d.fits for d in dets if d.lines is not None and d is not dets[3]]
    expect = [batch[i] for i in range(8) if i not in (1, 3)]
    for got, want in zip(rows, expect):
        assert list(got) == list(LABELLINGS)
        assert list(got.values()) == pytest.approx(want, rel=1e-12)


#: The windows' echoes are the whole frame's to this (px; relative for strengths and peaks):
#: OpenCV's blur of a window crop and of the whole frame round in float32 alike up to the last
#: bit, which its vector and scalar paths, chosen by the crop's width, may differ in (seen:
#: 2e-8 px at a corner).
SAME_ECHO = 1e-6


def _same_echoes(a, thr_a, b, thr_b):
    assert thr_a == pytest.approx(thr_b, rel=SAME_ECHO) and len(a) == len(b)
    for ea, eb in zip(a, b):
        assert ea.area == eb.area
        assert ea.peak == pytest.approx(eb.peak, rel=SAME_ECHO)
        assert abs(ea.u - eb.u) < SAME_ECHO and abs(ea.v - eb.v) < SAME_ECHO
        assert ea.strength == pytest.approx(eb.strength, rel=SAME_ECHO)


def test_windows_give_the_whole_frame_echoes():
    """The windowed segmentation returns the whole-frame computation's echoes: blobs in the
    frame's corners and at its edges, blobs close enough to merge in the closing, an empty
    frame, and a bright speckled frame (where the background sets the threshold and the whole
    frame decides)."""
    rng = np.random.default_rng(11)
    layouts = [
        [(2.0, 3.0), (817.5, 2.5), (1.0, 612.0), (818.0, 614.0), (410.0, 0.5), (0.0, 300.0)],
        [(300.0, 200.0), (309.0, 200.0), (300.0, 209.0), (500.0, 400.0), (515.0, 405.0)],
        [],
    ]
    for centres in layouts:
        img = _synthetic(rng, centres, sigma=2.0, amp=220.0)
        a, thr_a = find_echoes(img)
        b, thr_b = find_echoes_reference(img)
        assert len(a) > 0 or not centres
        _same_echoes(a, thr_a, b, thr_b)
    speckle = np.clip(rng.normal(90, 25, (480, 640)), 0, 255).astype(np.uint8)
    speckle[200:206, 300:306] = 255
    a, thr_a = find_echoes(speckle)
    b, thr_b = find_echoes_reference(speckle)
    assert thr_b > 90  # the background floor sets the threshold
    _same_echoes(a, thr_a, b, thr_b)


def test_order_percentiles_are_numpys():
    """The background floor's quartiles by histogram and two order statistics equal
    np.percentile bit for bit: float32 and float64, ties, quarter and odd fractions, strided
    views, a wide range (the bincount bins) and a range no bins cover (numpy itself)."""
    rng = np.random.default_rng(5)
    cases = [rng.uniform(0, 255, 76800).astype(np.float32)[::3],
             rng.integers(0, 6, 999).astype(np.float32),  # ties across the order statistics
             rng.normal(100, 30, 1001), rng.normal(0, 3000, 513), np.array([7.5]),
             np.array([1e300, -1e300, 0.0]),
             rng.uniform(0, 255, (48, 64)).astype(np.float32)[::2, ::2]]
    for v in cases:
        for qs in ([50.0, 75.0], [0.0, 12.5, 33.3, 99.0, 100.0]):
            want = np.percentile(v, qs)
            got = np.array(order_percentiles(v, qs))
            assert got.dtype == want.dtype and np.array_equal(got, want), (v[:4], qs)


def test_uint8_blur_is_the_float_blur_on_a_640_wide_frame():
    """The floor's blur (uint8 -> float32 filter) equals GaussianBlur of the frame as float32
    on a 640-wide frame, every pixel (one vector lane or another computes each)."""
    img = np.random.default_rng(2).integers(0, 256, (480, 640)).astype(np.uint8)
    for sigma in (1.0, 1.5):
        assert np.array_equal(_blur_u8(img, sigma),
                              cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma))


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_windows_give_the_whole_frame_echoes_on_plus_frames(recordings, v):
    """Eight frames across each recording (all 188 + 190 checked once by script: identical)."""
    seq = recordings[v][0]
    for k in np.linspace(0, len(seq) - 1, 8).astype(int):
        a, thr_a = find_echoes(seq.images[k])
        b, thr_b = find_echoes_reference(seq.images[k])
        _same_echoes(a, thr_a, b, thr_b)


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_labels_agree_with_plus_predictions(recordings, v):
    """Each labelled point j sits at PLUS's predicted intersection of wire j, and nearer to it
    than any other wire's prediction (the labels map onto the config's wire order). The
    predictions carry PLUS's own calibration error (its 3-D reprojection error is 1.16 mm =
    ~15 px for 1.2, 0.48 mm = ~6 px for 2.0), so the bound is a few pixels more than the
    segmentation noise: measured median 5.9 / 5.2 px, 95th percentile 14.2 / 11.4 px."""
    seq, cfg, rows, _ = recordings[v]
    tix = {t: i for i, t in enumerate(seq.timestamps)}
    by_frame: dict[int, np.ndarray] = {}
    for t, u, vv, j in rows:
        by_frame.setdefault(tix[t], np.full((9, 2), np.nan))[j] = (u, vv)
    err, margin = [], []
    for k, pts in by_frame.items():
        pred = _predicted(seq, cfg, v, k)
        D = np.hypot(pts[:, None, 0] - pred[None, :, 0], pts[:, None, 1] - pred[None, :, 1])
        err.extend(np.diag(D))
        off = D + np.diag(np.full(9, np.inf))
        margin.extend(off.min(axis=1) - np.diag(D))
    err, margin = np.array(err), np.array(margin)
    assert np.median(err) < 7.0 and np.percentile(err, 95) < 16.0, np.percentile(err, [50, 95])
    assert np.all(margin > 0), margin.min()  # every point nearest its own wire's prediction


@needs_data
@pytest.mark.parametrize("v", VERSIONS)
def test_a_frame_with_one_echo_blanked_is_rejected(recordings, v):
    seq, cfg, _, _ = recordings[v]
    for k in (0, len(seq) // 2):
        img = seq.images[k]
        det = detect_frame(img)
        assert det.ok
        for j in (1, 6):  # a middle wire and an outer wire
            e = det.echoes[det.echo_index[j]]
            blank = img.copy()
            cv2.circle(blank, (int(round(e.u)), int(round(e.v))), 14, 0, -1)
            d2 = detect_frame(blank)
            assert not d2.ok and d2.points is None and d2.reason, (k, j, d2.reason)


@needs_data
def test_write_observations_into_an_imported_dataset(tmp_path, recordings):
    seq, cfg, rows, s = recordings["2.0"]
    out = import_plus(cfg, seq, tmp_path / "ds")
    summary = write_observations(out)
    assert summary["found"] == s["found"] and summary["rows"] == len(rows)
    doc = yaml.safe_load((out / "dataset.yaml").read_text())
    # the import estimates its noise (PLUS records none): so does the detection it asks for
    assert doc["observations"] == [{"sensor": "us", "target": "wires", "file": "us_wires.csv",
                                    "sigma_px": {"estimate": 1.0}}]
    assert not list(out.glob(".*tmp*"))
    lines = (out / "us_wires.csv").read_text().splitlines()
    assert lines[0] == "t,u,v,wire" and len(lines) == 1 + len(rows)
    stream = (out / "tracker_probe.csv").read_text().splitlines()[1:]
    stream_t = [ln.split(",")[0] for ln in stream]
    wire_t = [ln.split(",")[0] for ln in lines[1:]]
    # t exactly as the stream writes it, 9 rows per frame, every frame found
    assert wire_t == [t for t in stream_t for _ in range(9)]
    ds = load_dataset(out)
    (obs,) = ds.observations
    assert obs.kind == "us_wire" and obs.sigma_px == 1.0 and obs.estimate_sigma_px.start == 1.0
    assert len(obs.wire) == len(rows) and set(obs.wire.tolist()) == set(range(9))
    # idempotent: a second run replaces the observation, not duplicates it
    write_observations(out)
    assert len(yaml.safe_load((out / "dataset.yaml").read_text())["observations"]) == 1


@needs_data
def test_no_wires_found_is_refused_and_nothing_written(tmp_path, recordings):
    """Segmentation that finds the wires in no frame (a threshold above every echo) is refused
    with the reasons, and neither us_wires.csv nor an observation is written."""
    seq, cfg, _, _ = recordings["2.0"]
    out = import_plus(cfg, seq, tmp_path / "ds", copy_sequence=False)
    with pytest.raises(InputError) as err:
        write_observations(out, params={"threshold_min": 255.0, "threshold_fraction": 1.0,
                                        "retry_threshold_fraction": None})
    assert err.value.field == "images" and "none of 190 usable frames" in str(err.value)
    assert "too few echoes 190" in str(err.value)
    assert not (out / "us_wires.csv").exists()
    assert yaml.safe_load((out / "dataset.yaml").read_text())["observations"] == []


def test_tall_least_squares_equal_svd_least_squares_and_fall_back_where_rank_deficient():
    """_tall_lstsq (the normal equations of tracking_choice's BXp systems, whose columns are
    normalised) against np.linalg.lstsq: to 1e-13 relative with columns of one scale; to
    cond(A^T A) x 1e-16 relative with columns 1e4 apart in scale (the digits the normal
    equations lose); the minimum-norm solution where a column repeats (A^T A singular) or is
    far too small."""
    from factorcal.detect_wires import _tall_lstsq

    rng = np.random.default_rng(7)
    for scale in (np.ones(9), np.logspace(-2, 2, 9)):
        A = rng.normal(size=(20000, 9)) * scale
        b = A @ rng.normal(size=9) + rng.normal(scale=0.1, size=20000)
        ref = np.linalg.lstsq(A, b, rcond=None)[0]
        tol = max(1e-13, np.linalg.cond(A.T @ A) * 1e-16)
        assert np.all(np.abs(_tall_lstsq(A, b) - ref) <= tol * np.abs(ref))
    for col in (A[:, 0], A[:, 0] * 1e-9):
        D = np.column_stack([A, col])
        ref = np.linalg.lstsq(D, b, rcond=None)[0]
        assert np.allclose(_tall_lstsq(D, b), ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
