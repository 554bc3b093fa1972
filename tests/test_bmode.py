"""The synthetic B-mode renderer: its speckle is Rayleigh with the stated echogenicity, its PSF
has the stated widths and sits at the sub-pixel centre, comet tails, depth attenuation, sphere
arcs and shadows are as specified, and a simulated dataset renders to ``<t>.png`` frames that
the dataset loader accepts, with the echoes at the CSV's pixels."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from factorcal.dataset import load_dataset
from factorcal.datasets.bmode import observation_fiducials, render_frame, render_observations
from factorcal.datasets.rigs import simulate

#: A wide dynamic range so that compression clips nothing in the statistics tests.
WIDE = {"dynamic_range_db": 120.0, "noise_floor": 0.0}
#: Rayleigh: mean / std of the amplitude = sqrt(pi / (4 - pi)).
RAYLEIGH_MEAN_OVER_STD = np.sqrt(np.pi / (4 - np.pi))


def amplitude(img, style):
    """Undo the log compression: the envelope amplitude (a wire echo = 1); grey 0 (clipped, at
    or below -DR) as 0."""
    dr = style["dynamic_range_db"]
    return np.where(img > 0, 10.0 ** ((img.astype(float) * dr / 255.0 - dr) / 20.0), 0.0)


def test_speckle_is_rayleigh_with_the_stated_echogenicity():
    style = dict(WIDE, background=0.02, attenuation_db_per_px=0.0)
    a = amplitude(render_frame(rng=1, **style), style)[20:-20, 20:-20]
    # Rayleigh shape (the 0.47 dB grey step of 120 dB / 255 costs ~0.5 %)
    assert a.mean() / a.std() == pytest.approx(RAYLEIGH_MEAN_OVER_STD, rel=0.03)
    # E|A|^2 = background^2: the PSF blur keeps the scatterers' power
    assert np.mean(a ** 2) == pytest.approx(0.02 ** 2, rel=0.05)


def test_point_echo_psf_is_laterally_elongated_and_centred_sub_pixel():
    # 60 dB over 255 grey levels: 0.24 dB steps, the moments' only error (a 0.01 px centre)
    style = dict(WIDE, dynamic_range_db=60.0, background=1e-5, tail_count=0, tail_streak=0.0,
                 attenuation_db_per_px=0.0)
    u0, v0 = 301.37, 187.81
    a = amplitude(render_frame(points_px=[(u0, v0)], rng=2, **style), style)
    # a wire echo is 0 dB: the PSF's value at the nearest pixel centre (301, 188)
    peak = np.exp(-0.5 * ((301 - u0) / 2.2) ** 2 - 0.5 * ((188 - v0) / 1.0) ** 2)
    assert a[188, 301] == pytest.approx(peak, rel=0.01)
    a = a[168:208, 271:331]  # the echo, +-20 rows and +-30 columns
    u0, v0 = u0 - 271, v0 - 168
    w = a ** 2  # intensity: a Gaussian of std sigma / sqrt(2)
    yy, xx = np.mgrid[0:a.shape[0], 0:a.shape[1]]
    cu, cv = (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()
    assert abs(cu - u0) < 0.01 and abs(cv - v0) < 0.01
    su = np.sqrt((w * (xx - cu) ** 2).sum() / w.sum()) * np.sqrt(2)
    sv = np.sqrt((w * (yy - cv) ** 2).sum() / w.sum()) * np.sqrt(2)
    assert su == pytest.approx(2.2, rel=0.03)
    assert sv == pytest.approx(1.0, rel=0.03)


def test_comet_tail_reverberations_decay_below_the_echo():
    style = dict(WIDE, background=1e-5, tail_streak=0.0, attenuation_db_per_px=0.0,
                 tail_decay=0.45, tail_spacing_px=6.0, tail_count=4)
    a = amplitude(render_frame(points_px=[(320.0, 100.0)], rng=3, **style), style)
    col = a[:, 320]
    for k in range(1, 5):
        assert col[100 + 6 * k] == pytest.approx(0.45 ** k, rel=0.03)
    assert col[100 - 6] < 1e-3  # nothing above the echo


def test_depth_attenuation_in_db_per_row():
    style = dict(WIDE, background=0.02, attenuation_db_per_px=0.02)
    a = amplitude(render_frame(rng=4, **style), style)
    top, bottom = np.mean(a[20:80] ** 2), np.mean(a[400:460] ** 2)
    # 380 rows apart: 7.6 dB of amplitude, the same in power (both are 20 log10)
    assert 10 * np.log10(top / bottom) == pytest.approx(0.02 * 380, abs=0.5)


def test_sphere_upper_arc_bright_lower_faint_and_shadow_below():
    style = dict(WIDE, background=0.02, attenuation_db_per_px=0.0, aspect=0.9)
    u0, v0, r = 320.0, 250.0, 120.0
    a = amplitude(render_frame(circles_px=[(u0, v0, r)], rng=5, **style), style)
    top = a[int(round(v0 - 0.9 * r)), int(u0)]
    bottom = a[int(round(v0 + 0.9 * r)), int(u0)]
    assert top == pytest.approx(0.8, rel=0.1)  # sphere_amplitude, speckle on top
    assert bottom / top == pytest.approx(0.03, rel=0.4)  # sphere_lower
    # the ridge follows the ellipse r along u, 0.9 r along v: at 45 deg from the top
    ang = np.radians(45.0)
    cols = np.arange(int(u0 + r * np.sin(ang)) - 6, int(u0 + r * np.sin(ang)) + 7)
    row = int(round(v0 - 0.9 * r * np.cos(ang)))
    assert abs(cols[np.argmax(a[row, cols])] - (u0 + r * np.sin(ang))) <= 2
    shadow = np.mean(a[int(v0 + 0.9 * r) + 10:470, int(u0) - 40:int(u0) + 40] ** 2)
    outside = np.mean(a[300:470, 20:120] ** 2)
    assert np.sqrt(shadow / outside) == pytest.approx(0.2, rel=0.15)


def test_render_observations_writes_loadable_frames_with_echoes_at_the_csv_pixels(tmp_path):
    d = simulate("crosswire_tracked", tmp_path / "cw", seed=0, n=6)
    images = render_observations(d, quiet=True)
    ds = load_dataset(d)  # images: written, every PNG named by a timestamp
    assert ds.images == images
    fid = observation_fiducials(d)
    stream_t = [line.split(",")[0] for line in (d / "tracker_probe.csv").read_text().split()[1:]]
    assert sorted(p.stem for p in images.glob("*.png")) == sorted(stream_t) == sorted(fid)
    import cv2

    for t, fr in fid.items():
        img = cv2.imread(str(images / f"{t}.png"), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (480, 640)
        vi, ui = np.unravel_index(np.argmax(cv2.GaussianBlur(img, (0, 0), 1.0)), img.shape)
        (u, v), = fr["points"]
        assert np.hypot(ui - u, vi - v) <= 1.5


def test_render_observations_draws_circles_from_a_t_u_v_r_csv(tmp_path):
    (tmp_path / "sphere.csv").write_text("t,u,v,r\n0.500000,300.25,260.5,110.0\n")
    doc = {"format": "factorcal-dataset/1", "length_unit": "mm", "transforms": [],
           "sensors": {"us": {"kind": "ultrasound", "frame": "image",
                              "pixel_spacing": "unknown", "image_size": [640, 480]}},
           "targets": {"ball": {"kind": "point", "frame": "phantom"}},
           "observations": [{"sensor": "us", "target": "ball", "file": "sphere.csv",
                             "sigma_px": 0.5}]}
    (tmp_path / "dataset.yaml").write_text(yaml.safe_dump(doc))
    (tmp_path / "truth.yaml").write_text(yaml.safe_dump({"pixel_spacing": {"us": [0.095, 0.105]}}))
    assert observation_fiducials(tmp_path) == {"0.500000": {"points": [],
                                                            "circles": [(300.25, 260.5, 110.0)]}}
    images = render_observations(tmp_path, quiet=True, register=False)
    import cv2

    img = cv2.imread(str(images / "0.500000.png"), cv2.IMREAD_GRAYSCALE)
    # the top of the arc at v - (s_u / s_v) r, the aspect taken from truth.yaml
    col = cv2.GaussianBlur(img, (0, 0), 1.0)[:, 300].astype(float)
    assert abs(int(np.argmax(col)) - (260.5 - 0.095 / 0.105 * 110.0)) <= 1.5
