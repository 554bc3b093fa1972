"""The PLUS recordings in ../shared/data (beside the checkout, in CI as here) and PLUS's own
published results on them (shared/data/README.md), for the tests that use real data."""

from pathlib import Path

import pytest

from factorcal.plus import PLUS_IMAGE_TO_PROBE  # noqa: F401  (PLUS's published results)

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus_fcal_nwire"
SEQ = {"1.2": DATA / "fCal_Test_Calibration_3NWires.igs.mha",
       "2.0": DATA / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"}
CFG = {"1.2": DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml",
       "2.0": DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"}
VERSIONS = ["1.2", "2.0"]
HAVE_DATA = all(p.is_file() for p in [*SEQ.values(), *CFG.values()])
needs_data = pytest.mark.skipif(not HAVE_DATA, reason="PLUS recordings not found under shared/data")
