"""Factors of the factorcal graph: pure residual functions with analytic Jacobians.

One module per factor kind, each with its residual formula (numpy, the reference), its row
dimension, the parameters (variables) it touches, its noise terms and a ``gtsam_factor`` for use in
a user's own graph. ``REGISTRY`` maps an observation kind to its module; the engine takes every
kind-specific piece from there, so a new phantom is a new module here and a dataset spec.

Point factors (``TARGET_POINTS`` / ``POINT_PARAMETERS``) measure a function of target points moved
into the sensor frame (``factors._geometry``); the pose loop measures a whole cycle.

A factor may also give a compiled kernel of its rows (``factors._kernels``: numba, used for groups
of at least ``MIN_RESIDUALS`` residuals): ``measure_chain`` for a point factor without point
parameters (us_wire, camera_corner: the chain's pose per time, the residual and the left
Jacobian in one pass), ``measure_pose_compiled`` for the pose loop. The numpy formulas stay the
reference they are tested against (tests/test_kernels.py). The point-parameter factors have
none: their groups hold one row a frame (a 3,000-frame cross-wire sweep: 9,000 residuals).
"""

from factorcal.factors import camera_corner, point_pair, pose_loop, us_point, us_sphere, us_wire

#: observation kind -> factor module
REGISTRY = {m.KIND: m for m in (us_point, us_wire, us_sphere, camera_corner, point_pair,
                                pose_loop)}
#: Residual dimension per row of each kind.
ROW_DIM = {kind: m.RESIDUAL_DIM for kind, m in REGISTRY.items()}
