"""Twin experiment: Cp data made by mpsjax itself with c_s = 2, calibration started from 2x and 0.5x.

    python experiments/twin_calibration.py --out experiments/results/twin_calibration

The small dam break of tests/test_calibrate.py (606 particles), P-PND-DF, probe behind the column, loss
window τ in [0.2, 0.6] (189 steps, where the gradient is trustworthy:
experiments/gradient_window.py). Writes DIR/twin.json and DIR/start_<x>/ figures.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax.calibrate import CpData, calibrate, make_objective, plot_calibration, write_calibration
from mpsjax.config import load_config

CASE = {"case": "mini_dam", "particle_spacing": 0.01, "reference_height": 0.24,
        "tank": {"length": 0.4, "height": 0.3}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
        "time": {"dt": 5e-4, "end": 0.25, "output_every": 0.025},
        "pressure": {"source": "P-PND-DF", "tolerance": 1e-10},
        "probes": {"pressure": [{"name": "L", "position": [0.0, 0.01]}]}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--true", type=float, default=2.0)
    ap.add_argument("--starts", default="4,1")
    ap.add_argument("--window", default="0.2,0.6")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--out", default="experiments/results/twin_calibration")
    args = ap.parse_args()
    window = tuple(float(v) for v in args.window.split(","))
    cfg = load_config(CASE)
    scale = np.sqrt(cfg.fluid.gravity / cfg.reference_height)
    dummy = CpData.from_arrays(np.linspace(0, window[1] + 1, 100), np.zeros(100), window)
    _, t, cp = make_objective(cfg, ["pressure.c_s"], dummy, "L").value([args.true])
    data = CpData.from_arrays(t * scale, cp, window)
    out = Path(args.out)
    rows = []
    for start in (float(v) for v in args.starts.split(",")):
        obj = make_objective(cfg, ["pressure.c_s"], data, "L")
        cal = calibrate(obj, [start], steps=args.steps, loss_tol=1e-7)
        first_within = next((h["iteration"] for h in cal.history
                             if abs(h["value"] - args.true) <= 0.02 * args.true), None)
        d = out / f"start_{start:g}"
        write_calibration(d / "calibration.json", cal)
        _, t1, cp1 = obj.value(cal.value)
        plot_calibration(d, cal, data, {f"fitted {cal.value[0]:.4g}": (t1 * scale, cp1)}, "L")
        rows.append({"start": start, "fitted": float(cal.value[0]),
                     "rel_error": abs(float(cal.value[0]) - args.true) / args.true,
                     "iterations": len(cal.history) - 1, "first_iteration_within_2pct": first_within,
                     "wall_s": cal.wall_time})
        print(json.dumps(rows[-1]), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "twin.json").write_text(json.dumps(
        {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
         "true": args.true, "window": list(window), "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
