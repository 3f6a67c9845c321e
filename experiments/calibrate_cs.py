"""Calibrate c_s (P-PND-DF) on the Lobovsky dam break against sensor 1 of Lobovsky et al. (2014), for several Δt.

    python experiments/calibrate_cs.py --l0 0.01 --dt 2.5e-4,5e-4 --window 3,5 --steps 10 --mode segments \
        --horizon 0.025 --out experiments/results/calibrate_cs_l0_10mm

For each Δt: Adam on log c_s from --init, then NRMSD over the window before and after. The gradient is the
truncated-horizon one of `--mode segments` by default (the whole-run derivative is meaningless over this
window: see the README); `--mode forward` takes the whole-run derivative. Writes DIR/dt_<dt>/calibration.json
(+ PNGs) and DIR/calibrate_cs.json. An iteration costs a run to the window plus about two over the window.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax.calibrate import CpData, calibrate, make_objective, plot_calibration, write_calibration
from mpsjax.config import CALIBRATION_HORIZON, load_config
from mpsjax.metrics import load_lobovsky_sensor1, nrmsd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--dt", default="2.5e-4,5e-4")
    ap.add_argument("--window", default="3,5")
    ap.add_argument("--init", type=float, default=2.0)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--lr", type=float, default=0.2)
    ap.add_argument("--mode", default="segments", choices=["forward", "segments"])
    ap.add_argument("--horizon", type=float, default=CALIBRATION_HORIZON, help="segment length (s) of --mode segments")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="experiments/results/calibrate_cs_l0_10mm")
    args = ap.parse_args()
    window = tuple(float(v) for v in args.window.split(","))
    tau_e, cp_e = load_lobovsky_sensor1()
    data = CpData.from_arrays(tau_e, cp_e, window)
    out = Path(args.out)
    rows = []
    for dt in (float(v) for v in args.dt.split(",")):
        cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.dt={dt}", "pressure.source=P-PND-DF",
                                 *args.set])
        scale = np.sqrt(cfg.fluid.gravity / cfg.reference_height)
        obj = make_objective(cfg, ["pressure.c_s"], data, "P1", mode=args.mode,
                             horizon=args.horizon if args.mode == "segments" else None)
        loss0, t0, cp0 = obj.value([args.init])
        cal = calibrate(obj, [args.init], steps=args.steps, learning_rate=args.lr,
                        log=lambda line, dt=dt: print(f"dt={dt:g}: {line}", flush=True))
        loss1, t1, cp1 = obj.value(cal.value)
        before = nrmsd(t0 * scale, cp0, tau_e, cp_e, window)["range"]
        after = nrmsd(t1 * scale, cp1, tau_e, cp_e, window)["range"]
        d = out / f"dt_{dt:g}"
        write_calibration(d / "calibration.json", cal, {"dt": dt, "l0": args.l0, "window": list(window),
                                                         "mode": args.mode, "horizon_s": obj.horizon,
                                                         "nrmsd_before": before, "nrmsd_after": after})
        plot_calibration(d, cal, data, {f"c_s = {args.init:g}": (t0 * scale, cp0),
                                        f"c_s = {cal.value[0]:.3g}": (t1 * scale, cp1)}, "P1")
        rows.append({"dt": dt, "dt_over_l0": dt / args.l0, "c_s": float(cal.value[0]), "loss_before": loss0,
                     "loss_after": loss1, "nrmsd_before": before, "nrmsd_after": after,
                     "iterations": len(cal.history) - 1, "wall_s": cal.wall_time})
        print(json.dumps(rows[-1]), flush=True)
    out.mkdir(parents=True, exist_ok=True)
    (out / "calibrate_cs.json").write_text(json.dumps(
        {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
         "l0": args.l0, "window": list(window), "init": args.init, "mode": args.mode,
         "horizon_s": args.horizon if args.mode == "segments" else None, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
