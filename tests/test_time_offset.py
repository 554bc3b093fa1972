"""Temporal offset: PLUS's water-tank check (factorcal.temporal) and dt in the joint graph."""

from __future__ import annotations

import numpy as np
import pytest

from factorcal import temporal
from plus_data import DATA

TANK_TRACKER = DATA / "WaterTankBottomTranslationTrackerBuffer.igs.mha"
TANK_VIDEO = DATA / "WaterTankBottomTranslationVideoBuffer.igs.mha"
needs_tank = pytest.mark.skipif(not (TANK_TRACKER.is_file() and TANK_VIDEO.is_file()),
                                reason="PLUS water-tank buffers not found under shared/data")
#: PLUS's TrackerLagSec on these buffers (shared/data/README.md) and its own regression
#: tolerance on it (PlusLib TemporalCalibration.cxx, MAX_ALLOWED_TIME_LAG_DIFF_SEC).
PLUS_TRACKER_LAG_S = -0.0648
PLUS_LAG_TOLERANCE_S = 0.005
SIGMA_BOUND = 3.0


# --- PLUS water tank ------------------------------------------------------------------------------


def test_line_position_of_a_drawn_line():
    """A bright line drawn with a known slope (a Gaussian profile across it, 2 px sigma): its
    row at the middle column to a tenth of a pixel."""
    img = np.zeros((300, 400))
    rows = np.arange(300.0)[:, None]
    x = np.arange(60, 340)
    centre = 120.3 + 0.23 * (x - 60)
    img[:, x] = 200.0 * np.exp(-0.5 * ((rows - centre) / 2.0) ** 2)
    want = 120.3 + 0.23 * (0.5 * 399 - 60)
    assert abs(temporal.line_position(img.astype(np.uint8)) - want) < 0.1


def test_estimate_lag_recovers_a_synthetic_lag():
    """Irregular video times, a 45 Hz tracker, noise: L within 3 sigma, and the sigma honest
    against the scatter over seeds."""
    L_true = -0.0421
    errs, sig = [], []
    for seed in range(12):
        rng = np.random.default_rng(seed)
        t_tr = np.arange(0.0, 20.0, 1 / 45.0) + rng.normal(size=900) * 1e-4
        h = 10.0 * np.sin(2 * np.pi * 1.05 * t_tr) + 2.0 * np.sin(2 * np.pi * 0.31 * t_tr)
        tv = np.sort(rng.uniform(1.0, 19.0, 200))
        truth = np.interp(tv + L_true, t_tr, h)
        y = 300.0 - 10.0 * truth + rng.normal(size=tv.size) * 3.0
        e = temporal.estimate_lag(tv, y, t_tr, h)
        errs.append(e.lag_s - L_true)
        sig.append(e.std_s)
    z = np.array(errs) / np.array(sig)
    assert np.all(np.abs(z) < SIGMA_BOUND), z
    assert 0.5 < np.sqrt(np.mean(z**2)) < 1.6, z  # sigma neither far too small nor too large


@needs_tank
def test_water_tank_lag_matches_plus():
    """The check PLUS runs on its water-tank buffers. Tolerance: 3 sigma of our own estimate
    (sigma ~7 ms from a 200-frame, ~12 Hz video whose residuals are correlated), and PLUS's own
    5 ms regression tolerance on its result."""
    e = temporal.water_tank_lag(TANK_TRACKER, TANK_VIDEO)
    print(f"water tank: tracker lag {e.lag_s * 1e3:.1f} +- {e.std_s * 1e3:.1f} ms "
          f"(formal {e.std_formal_s * 1e3:.1f} ms, rho {e.rho:.2f}), rms {e.rms_px:.1f} px, "
          f"{e.n_frames} frames; PLUS {PLUS_TRACKER_LAG_S * 1e3:.1f} ms")
    assert abs(e.lag_s - PLUS_TRACKER_LAG_S) < SIGMA_BOUND * e.std_s
    assert abs(e.lag_s - PLUS_TRACKER_LAG_S) < PLUS_LAG_TOLERANCE_S
    assert e.std_s < 0.015  # the recording determines the lag to better than one video frame / 5


@needs_tank
def test_water_tank_lag_follows_a_shift_of_the_video_clock(monkeypatch):
    """Shifting every video timestamp by +s must move the lag by exactly -s (to 1 ms): the
    estimate follows the data, not a built-in number."""
    from factorcal import plus

    base = temporal.water_tank_lag(TANK_TRACKER, TANK_VIDEO)
    real = plus.read_sequence

    def shifted(path, **kw):
        seq = real(path, **kw)
        if "Video" in str(path):
            seq.timestamps = seq.timestamps + 0.2
        return seq

    monkeypatch.setattr(temporal, "read_sequence", shifted)
    moved = temporal.water_tank_lag(TANK_TRACKER, TANK_VIDEO)
    assert abs((moved.lag_s - base.lag_s) + 0.2) < 1e-3
