"""The benchmark's own arithmetic: the Cramér-Rao bound is linearised at the truth, and the
tables report what the solves gave."""

from __future__ import annotations

import json

import numpy as np
import yaml

from factorcal import bench
from factorcal.datasets.rigs import simulate
from factorcal.montecarlo import variable_error
from factorcal.solve import calibrate


def _solved(tmp_path, rig="bxp", seed=3):
    d = simulate(rig, tmp_path / rig, seed=seed)
    return calibrate(d), yaml.safe_load((d / "truth.yaml").read_text())


def test_truth_values_are_the_truth(tmp_path):
    sol, truth = _solved(tmp_path)
    at_truth = bench.truth_values(sol, truth)
    moved = type(sol)(**{**sol.__dict__, "values": at_truth})
    for v in sol.problem.variables.values():
        assert np.abs(variable_error(moved, v, truth)).max() < 1e-9, v.name
        # and they are not the estimate (else the test could not fail)
        assert np.abs(variable_error(sol, v, truth)).max() > 1e-9, v.name


def test_crlb_is_the_reported_covariance_at_the_truth(tmp_path):
    """At the truth instead of the estimate the linearisation moves by a fraction of a sigma,
    so the bound and the reported covariance agree to a few per cent; a unit or a variable
    mixed up in the linearisation point would move them far apart."""
    sol, truth = _solved(tmp_path)
    bound = bench.crlb(sol, truth)
    for name, C in bound.items():
        ratio = np.sqrt(np.diag(C) / np.diag(sol.covariance[name]))
        assert np.all(np.abs(ratio - 1) < 0.05), (name, ratio)
    assert np.all(sol.problem.noise.weights >= 0)  # the robust weights are restored


def test_accuracy_table_reports_the_solves(tmp_path):
    res = bench.accuracy("bxp", range(2), tmp_path)
    u = res["unknowns"]["T_flange_image"]
    errs = []
    for seed in range(2):
        sol, truth = _solved(tmp_path / f"again{seed}", seed=seed)
        errs.append(variable_error(sol, sol.problem.variables["T_flange_image"], truth))
    e = np.asarray(errs)
    rms_t = np.sqrt(np.mean(np.sum(e[:, 3:] ** 2, 1))) * 1e3
    assert abs(u["methods"]["factorcal joint"]["rms_translation_mm"] - rms_t) < 1e-6
    assert u["crlb_translation_mm"] > 0 and u["nees_band"][0] < u["nees_band"][1]


def test_bench_command_writes_json(tmp_path):
    from factorcal.cli import main

    rc = main(["bench", "--quick", "--rigs", "handeye", "--seeds", "2", "--quiet",
               "--out", str(tmp_path)])
    assert rc == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    acc = doc["accuracy"]["handeye"]["unknowns"]["T_flange_camera"]["methods"]
    # the OpenCV baselines ran on the same two seeds as the joint solve
    assert set(acc) >= {"factorcal joint", "Tsai", "Shah"}
    assert all(m["runs"] == 2 for m in acc.values())
    names = [t["target"] for t in doc["targets"]]
    assert any("3,000-frame" in n for n in names) is False  # --quick stops at 1,000 frames
    assert any("growth" in n for n in names) is False
    assert any("10,000-frame" in n for n in names) is False
    # cold and warm apart: a new process solved the largest quick size three times, on numpy
    # first, then (its second large problem) on the compiled kernels
    cold = doc["cold_start"]
    assert cold["frames"] == 1000 and cold["import_s"] > 0 and cold["third_s"] > 0
    assert cold["kernels"] == [False, True, True]
    assert cold["kernels_compiling_first_s"] > 0 and cold["kernels_cached_first_s"] > 0
    # the whole job ran as a user runs it, on the quick recording: a report, no 3,000 target
    job = doc["whole_job"]
    assert job["frames"] == 30 and job["report"] and job["seconds"] > 0
    assert any("whole job" in n for n in names) is False
    assert any("NEES" in n for n in names)
