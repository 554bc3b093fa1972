"""The joint solve against OpenCV's closed forms on the same hand-eye data."""

from __future__ import annotations

import numpy as np

from factorcal.baselines import HAND_EYE_METHODS, ROBOT_WORLD_METHODS
from factorcal.montecarlo import hand_eye_errors

SEEDS = 8
#: The baselines must land near the truth too (they are real solutions, not strawmen).
BASELINE_MAX_TRANSLATION_M = 0.02
BASELINE_MAX_ROTATION_RAD = np.radians(1.0)


def _rms(e):
    return (np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, axis=1))),
            np.sqrt(np.mean(np.sum(e[:, :3] ** 2, axis=1))))


def test_joint_beats_every_opencv_hand_eye_method(tmp_path):
    errs = hand_eye_errors(range(SEEDS), tmp_path)
    assert set(errs) == {"factorcal joint", *HAND_EYE_METHODS, *ROBOT_WORLD_METHODS}
    t_joint, r_joint = _rms(errs.pop("factorcal joint"))
    for name, e in errs.items():
        t, r = _rms(e)
        assert t < BASELINE_MAX_TRANSLATION_M and r < BASELINE_MAX_ROTATION_RAD, name
        assert t_joint < t and r_joint < r, (name, t_joint, t, r_joint, r)
