"""factorcal: one GTSAM factor graph over the whole calibration cell, with marginal covariances."""

__version__ = "0.1.0"
