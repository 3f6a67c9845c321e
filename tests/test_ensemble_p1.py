"""experiments/ensemble_p1.py: per-run and per-group P1 scores of an ensemble, failed runs listed but not scored."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from repo_scripts import load_script

from mpsjax.io import ResultWriter
from mpsjax.metrics import load_lobovsky_sensor1

RHO, G, H = 997.0, 9.81, 0.3


def _script():
    return load_script("experiments", "ensemble_p1")


def _result(path: Path, cp_offset: float, status: str = "completed", end_tau: float = 6.0) -> str:
    """A result.h5 whose P1 is the experiment's Cp plus `cp_offset`, up to `end_tau`."""
    tau_e, cp_e = load_lobovsky_sensor1()
    keep = tau_e <= end_tau
    t = tau_e[keep] / np.sqrt(G / H)
    attrs = {"rho": RHO, "g": G, "particle_spacing": 0.005, "dt": 2.5e-4, "reference_height": H}
    with ResultWriter(path, attrs=attrs, config_yaml="case: synthetic\n", probes={"P1": {"units": "Pa"}},
                      dim=2) as w:
        w.append_probes(t, {"P1": (cp_e[keep] + cp_offset) * RHO * G * H})
        w.append_diagnostics(t, ppe_iterations=np.full(len(t), 8), ppe_residual=np.full(len(t), 1e-5))
        w.set_status(status)
    return str(path / "result.h5")


def test_ensemble_scores_each_completed_run_and_compares_the_group_means(tmp_path: Path) -> None:
    exact = _result(tmp_path / "a", 0.0)
    off = _result(tmp_path / "b", 0.1)
    failed = _result(tmp_path / "c", 0.0, status="failed", end_tau=4.0)
    out = _script().main(["--out", str(tmp_path / "out"), f"ref={exact},{failed}", f"shifted={off}"])
    ref, shifted = out["groups"]["ref"], out["groups"]["shifted"]
    assert ref["completed"] == 1 and [r["status"] for r in ref["runs"]] == ["completed", "failed"]
    assert "nrmsd" not in ref["runs"][1]
    assert ref["nrmsd_mean"] < 1e-9  # the experiment against itself
    tau_e, cp_e = load_lobovsky_sensor1()
    window = (tau_e >= 3.0) & (tau_e <= 5.0)
    expected = 0.1 / np.ptp(cp_e[window])  # NRMSD of range of a constant offset
    assert abs(shifted["nrmsd_mean"] - expected) < 1e-6 * expected
    # a constant offset is all bias, and averaging the series over 0.1 tau leaves it (the experiment's own
    # wiggles, smoothed, move the low-pass score by a little)
    assert abs(shifted["bias_mean"] - expected) < 1e-6 * expected
    assert abs(shifted["nrmsd_lowpass_mean"] - expected) < 0.1 * expected
    assert abs(ref["bias_mean"]) < 1e-9
    assert shifted["mean_over_first_group_mean"] > 1e6
    assert json.loads((tmp_path / "out" / "ensemble_p1.json").read_text())["groups"]["shifted"]["completed"] == 1
    assert (tmp_path / "out" / "ensemble_p1.png").stat().st_size > 0
