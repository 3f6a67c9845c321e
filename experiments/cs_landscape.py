"""The c_s landscape of the Lobovsky P1 loss: loss and NRMSD of c_s sweeps against sensor 1, with calibrated values.

    for dt in 2.5e-4 5e-4; do
      mpsjax sweep --param pressure.c_s=1,1.5,2,3,4,6 --set particle_spacing=0.01 --set time.dt=$dt \\
          --set time.end=0.9 --out out/cs_dt_$dt
      mpsjax sweep --param pressure.c_s=0.35,0.5,0.7 --set particle_spacing=0.01 --set time.dt=$dt \\
          --set time.end=0.9 --out out/cs_low_dt_$dt
    done
    python experiments/cs_landscape.py out/cs_*dt_* \\
        --calibration experiments/results/calibrate_cs_l0_10mm/calibrate_cs.json \\
        --out experiments/results/cs_landscape_l0_10mm

Each sweep folder holds one result.h5 per member (several folders with the same Δt are merged). The loss is the
one of `mpsjax calibrate` (mean squared Cp error on the data's samples over the window); NRMSD of range as in
summary.csv; also the peak Cp and the first impact τ (Cp first reaching 0.5; experiment: peak 3.04 at
τ = 2.455, first impact 2.445). Writes DIR/cs_landscape.json and DIR/cs_landscape.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import yaml

from mpsjax.io import read_result
from mpsjax.metrics import first_impact_time, load_lobovsky_sensor1, nrmsd


def member_scores(result: Path, window: tuple[float, float]) -> dict:
    res = read_result(result)
    a = res.attrs
    t, p = res.probes["P1"]
    tau = t * np.sqrt(a["g"] / a["reference_height"])
    cp = p / (a["rho"] * a["g"] * a["reference_height"])
    tau_e, cp_e = load_lobovsky_sensor1()
    keep = (tau_e >= window[0]) & (tau_e <= window[1])
    loss = float(np.mean((np.interp(tau_e[keep], tau, cp) - cp_e[keep]) ** 2))
    c_s = float(yaml.safe_load(res.config)["pressure"]["c_s"])
    return {"c_s": c_s, "dt": float(a["dt"]), "loss": loss, "nrmsd": nrmsd(tau, cp, tau_e, cp_e, window)["range"],
            "peak_cp": float(cp.max()), "peak_tau": float(tau[np.argmax(cp)]),
            "first_impact_tau": first_impact_time(tau, cp, 0.5), "status": res.status, "result": str(result)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sweeps", nargs="+", help="sweep output folders")
    ap.add_argument("--window", default="3,5")
    ap.add_argument("--calibration", default=None, help="calibrate_cs.json of experiments/calibrate_cs.py")
    ap.add_argument("--out", default="experiments/results/cs_landscape_l0_10mm")
    args = ap.parse_args()
    window = tuple(float(v) for v in args.window.split(","))
    rows = [member_scores(r, window) for d in args.sweeps for r in sorted(Path(d).glob("*/result.h5"))]
    rows.sort(key=lambda r: (r["dt"], r["c_s"]))
    cal = json.loads(Path(args.calibration).read_text()) if args.calibration else None
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "cs_landscape.json").write_text(json.dumps({"window": list(window), "rows": rows,
                                                       "calibration": cal}, indent=2))
    for r in rows:
        print(f"dt {r['dt']:g}  c_s {r['c_s']:5g}  loss {r['loss']:.4f}  NRMSD {r['nrmsd']:.3f}  peak Cp "
              f"{r['peak_cp']:.2f} at tau {r['peak_tau']:.3f}  first impact tau {r['first_impact_tau']:.3f}  "
              f"{r['status']}")

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    for k, dt in enumerate(sorted({r["dt"] for r in rows})):
        sel = [r for r in rows if r["dt"] == dt]
        color = f"C{k}"
        a1.plot([r["c_s"] for r in sel], [r["loss"] for r in sel], "o-", color=color, label=f"sweep, Δt = {dt:g} s")
        a2.plot([r["c_s"] for r in sel], [r["nrmsd"] for r in sel], "o-", color=color, label=f"sweep, Δt = {dt:g} s")
        for c in (cal or {}).get("rows", []):
            if abs(c["dt"] - dt) < 1e-12:
                a1.plot([c["c_s"]], [c["loss_after"]], "*", ms=12, color=color, label=f"calibrated, Δt = {dt:g} s")
                a2.plot([c["c_s"]], [c["nrmsd_after"]], "*", ms=12, color=color, label=f"calibrated, Δt = {dt:g} s")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    for a, lab in ((a1, "loss: mean squared Cp error"), (a2, "NRMSD (of range)")):
        a.set_xscale("log")
        a.set_xticks(sorted({r["c_s"] for r in rows}))
        a.xaxis.set_major_formatter(ScalarFormatter())
        a.xaxis.set_minor_formatter(NullFormatter())
        a.set_xlabel("c_s (m/s)")
        a.set_ylabel(lab)
        a.grid(alpha=0.3, which="both")
    a2.legend(fontsize=8)
    fig.suptitle(f"Lobovsky P1 against sensor 1, τ in [{window[0]:g}, {window[1]:g}], P-PND-DF")
    fig.tight_layout()
    fig.savefig(out / "cs_landscape.png", dpi=120)
    print(f"wrote {out / 'cs_landscape.json'}, {out / 'cs_landscape.png'}")


if __name__ == "__main__":
    main()
