"""A phantom registration refined jointly with a prior (``prior:`` on an unknown edge)."""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from factorcal.datasets.rigs import simulate
from factorcal.errors import InputError
from factorcal.dataset import load_dataset
from factorcal.montecarlo import nees, nees_band, run_rig
from factorcal.solve import calibrate

SEEDS = 16


def test_refined_registration_and_probe_are_consistent(tmp_path):
    """The prior is drawn around the truth with its stated noise: the joint estimates of the
    registration and of the probe calibration are consistent (mean NEES in the 99 % band), and
    the probe's sigma includes the registration's uncertainty (larger than with it fixed)."""
    runs = run_rig("zphantom_tracked", range(SEEDS), tmp_path, registration_prior=(0.4, 0.2))
    lo, hi = nees_band(6, SEEDS)
    for name in ("T_phantom_marker_wires", "T_probe_marker_image"):
        v = runs[0][0].problem.variables[name]
        assert lo <= np.mean([nees(s, v, t) for s, t, _ in runs]) <= hi, name
    fixed = calibrate(simulate("zphantom_tracked", tmp_path / "fixed", seed=0))
    sd_prior = np.sqrt(np.diag(runs[0][0].covariance["T_probe_marker_image"]))
    sd_fixed = np.sqrt(np.diag(fixed.covariance["T_probe_marker_image"]))
    assert np.all(sd_prior[3:] > 1.5 * sd_fixed[3:])
    assert "prior/T_phantom_marker_wires" in runs[0][0].residuals


def test_a_tight_prior_is_the_fixed_registration(tmp_path):
    d = simulate("zphantom_tracked", tmp_path / "fixed", seed=1)
    fixed = calibrate(d)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    edge = next(e for e in doc["transforms"] if e.get("child") == "wires")
    edge["prior"] = {"value": edge.pop("value"), "sigma": {"translation": 1e-4,
                                                           "rotation_deg": 1e-5}}
    edge["unknown"] = True
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    tight = calibrate(d)
    name = "T_probe_marker_image"
    sd = np.sqrt(np.diag(fixed.covariance[name]))
    for a, b in zip(tight.values[name], fixed.values[name]):
        assert np.allclose(a, b, atol=1e-3 * sd.min())
    assert np.allclose(np.sqrt(np.diag(tight.covariance[name])), sd, rtol=0.01)


@pytest.mark.parametrize("prior,needle", [
    ({"value": {"translation": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]}}, "prior"),
    ({"value": {"translation": [0, 0, 0], "quaternion_wxyz": [1, 0, 0, 0]},
      "sigma": {"translation": 0, "rotation_deg": 1}}, "sigma.translation"),
])
def test_bad_priors_are_refused(tmp_path, prior, needle):
    d = simulate("zphantom_tracked", tmp_path / "d", seed=0)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    edge = next(e for e in doc["transforms"] if e.get("child") == "wires")
    edge.pop("value")
    edge["unknown"] = True
    edge["prior"] = prior
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(InputError) as err:
        load_dataset(d)
    assert "transforms[2].prior" in str(err.value) and needle in str(err.value)


def test_a_prior_needs_an_unknown_edge(tmp_path):
    d = simulate("zphantom_tracked", tmp_path / "d", seed=0)
    doc = yaml.safe_load((d / "dataset.yaml").read_text())
    edge = next(e for e in doc["transforms"] if e.get("child") == "wires")
    edge["prior"] = {"value": edge["value"], "sigma": {"translation": 1, "rotation_deg": 1}}
    (d / "dataset.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    with pytest.raises(InputError) as err:
        load_dataset(d)
    assert "unknown: true" in str(err.value)
