"""The PLUS recordings in ../shared/data (beside the checkout, in CI as here) and PLUS's own
published results on them (shared/data/README.md), for the tests that use real data."""

from pathlib import Path

import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "plus_fcal_nwire"
SEQ = {"1.2": DATA / "fCal_Test_Calibration_3NWires.igs.mha",
       "2.0": DATA / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"}
CFG = {"1.2": DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_1.2.xml",
       "2.0": DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"}
#: PLUS's own Image -> Probe results on these recordings (scale inside, mm/px)
PLUS_IMAGE_TO_PROBE = {
    "1.2": [[0.00183186, 0.0729281, -0.0100928, 11.1551],
            [-0.0777188, 0.00280788, 0.00822424, 45.9713],
            [0.008793, 0.00953226, 0.0747944, -7.35909]],
    "2.0": [[-0.000519165, 0.0744587, 0.000837223, 11.2137],
            [-0.0803067, -6.68987e-05, 0.00174527, 48.4162],
            [0.00181709, -0.000804192, 0.0773718, -0.398993]],
}
VERSIONS = ["1.2", "2.0"]
HAVE_DATA = all(p.is_file() for p in [*SEQ.values(), *CFG.values()])
needs_data = pytest.mark.skipif(not HAVE_DATA, reason="PLUS recordings not found under shared/data")
