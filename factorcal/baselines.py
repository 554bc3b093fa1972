"""Baselines the joint solve is compared with: OpenCV's closed-form hand-eye and robot-world
methods on the same data (seed 003 / 004's recipe: intrinsics and per-view board poses first
with calibrateCamera, then AX = XB or AX = ZB).

Each function takes a loaded eye-in-hand dataset (one ``base -> flange`` stream, one camera
observing a checkerboard) and returns ``T_flange_camera`` per method as (R, t), SI.
"""

from __future__ import annotations

import cv2
import numpy as np

from .lie import inverse

HAND_EYE_METHODS = {
    "Tsai": cv2.CALIB_HAND_EYE_TSAI,
    "Park": cv2.CALIB_HAND_EYE_PARK,
    "Horaud": cv2.CALIB_HAND_EYE_HORAUD,
    "Andreff": cv2.CALIB_HAND_EYE_ANDREFF,
    "Daniilidis": cv2.CALIB_HAND_EYE_DANIILIDIS,
}
ROBOT_WORLD_METHODS = {
    "Shah": cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
    "Li": cv2.CALIB_ROBOT_WORLD_HAND_EYE_LI,
}


def _views(ds):
    """Per view: robot pose T_base_flange and, from calibrateCamera, T_camera_board."""
    obs = ds.observations[0]
    sensor, target = ds.sensors[obs.sensor], ds.targets[obs.target]
    robot = next(e for e in ds.edges if e.kind == "stream").stream
    board = target.board_points().astype(np.float32)
    times = np.unique(obs.t)
    obj = [board[obs.corner[obs.t == t]] for t in times]
    img = [obs.uv[obs.t == t].astype(np.float32).reshape(-1, 1, 2) for t in times]
    if sensor.intrinsics is None:
        size = tuple(int(x) for x in sensor.image_size)
        _, _, _, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None)
    else:
        K = sensor.intrinsics
        Kmat = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1.0]])
        rvecs, tvecs = zip(*[cv2.solvePnP(o, i, Kmat, K[4:])[1:] for o, i in zip(obj, img)])
    idx = np.searchsorted(robot.t, times)
    R_bf, t_bf = robot.R[idx], robot.p[idx]
    R_cb = np.stack([cv2.Rodrigues(r)[0] for r in rvecs])
    t_cb = np.stack([np.asarray(t, float).reshape(3) for t in tvecs])
    return R_bf, t_bf, R_cb, t_cb


def hand_eye_baselines(ds) -> dict:
    """T_flange_camera by OpenCV's five AX = XB and two AX = ZB methods."""
    R_bf, t_bf, R_cb, t_cb = _views(ds)
    out = {}
    for name, method in HAND_EYE_METHODS.items():
        R, t = cv2.calibrateHandEye(list(R_bf), list(t_bf[..., None]), list(R_cb),
                                    list(t_cb[..., None]), method=method)
        out[name] = (np.asarray(R), np.asarray(t).reshape(3))
    # robot-world: A = T_camera_board ("world2cam"), B = T_flange_base ("base2gripper")
    R_fb, t_fb = inverse(R_bf, t_bf)
    for name, method in ROBOT_WORLD_METHODS.items():
        _, _, R_cf, t_cf = cv2.calibrateRobotWorldHandEye(
            list(R_cb), list(t_cb[..., None]), list(R_fb), list(t_fb[..., None]), method=method)
        out[name] = inverse(np.asarray(R_cf), np.asarray(t_cf).reshape(3))
    return out
