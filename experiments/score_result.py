"""Score a dam-break result.h5: P1 NRMSD over tau in [3, 5] against Lobovsky et al. (2014), impact time, cost.

    python experiments/score_result.py out/dam_break_lobovsky/result.h5
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from mpsjax.io import read_result
from mpsjax.metrics import LOBOVSKY_SENSOR1, first_impact_time, load_lobovsky_sensor1, score_pressure

CUTOFF_TAU = 0.1  # the moving average of the oscillation measure and of the low-pass NRMSD, in tau


def score(path: str, probe: str = "P1") -> dict:
    res = read_result(path)
    a = res.attrs
    t, p = res.probes[probe]
    s = score_pressure(t, p, rho=a["rho"], g=a["g"], height=a["reference_height"], reference=LOBOVSKY_SENSOR1,
                       window=(3.0, 5.0), cutoff_period=CUTOFF_TAU)
    tau_e, cp_e = load_lobovsky_sensor1()
    d = res.diagnostics
    return {"result": path, "status": res.status, "n_particles": int(a.get("n_particles", -1)),
            "particle_spacing": a["particle_spacing"], "dt": a["dt"], "source": a.get("source"),
            "nrmsd_range": s["nrmsd"], "nrmsd_max": s["nrmsd_max"],
            "bias": s["bias"], "nrmsd_lowpass": s["nrmsd_lowpass"],
            "first_impact_tau": s["impact_tau"],
            "first_impact_tau_exp": first_impact_time(tau_e, cp_e, 0.5),
            "oscillation": s["oscillation"],
            "ppe_iterations_mean": float(np.mean(d["ppe_iterations"])),
            "ppe_residual_max": float(np.max(d["ppe_residual"]))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result")
    ap.add_argument("--probe", default="P1")
    args = ap.parse_args()
    print(json.dumps(score(args.result, args.probe), indent=2))


if __name__ == "__main__":
    main()
