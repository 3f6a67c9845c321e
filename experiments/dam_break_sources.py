"""Lobovsky dam break with the four PPE source terms: P1 against experiment (NRMSD over tau in [3, 5]).

    python experiments/dam_break_sources.py --l0 0.01 --out experiments/results/dam_break_l0_10mm

Writes DIR/<source>/result.h5, DIR/dam_break_sources.json, DIR/dam_break_sources.md and DIR/cp_p1.png.
NRMSD: RMS of (Cp_num - Cp_exp) on the experimental samples in the window, numerical series linearly
interpolated, divided by the range of Cp_exp in the window ("range"; "max": divided by max |Cp_exp|).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax.config import SOURCE_TERMS, load_config
from mpsjax.metrics import LOBOVSKY_SENSOR1, first_impact_time, load_lobovsky_sensor1, score_pressure
from mpsjax.simulate import run

WINDOW = (3.0, 5.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.01, help="particle spacing, m")
    ap.add_argument("--dt", type=float, default=2.5e-4, help="time step, s")
    ap.add_argument("--end", type=float, default=1.0, help="simulated time, s")
    ap.add_argument("--sources", default=",".join(SOURCE_TERMS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="experiments/results/dam_break_sources")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    tau_e, cp_e = load_lobovsky_sensor1()
    impact_e = first_impact_time(tau_e, cp_e, 0.5)
    rows = []
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    ax.plot(tau_e, cp_e, color="0.6", lw=0.6, label="Lobovsky et al. (2014)")
    for source in args.sources.split(","):
        cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.dt={args.dt}", f"time.end={args.end}",
                                 f"pressure.source={source}", *args.set])
        t0 = time.perf_counter()
        res = run(cfg, out / source)
        wall = time.perf_counter() - t0
        h = cfg.reference_height
        g, rho = cfg.fluid.gravity, cfg.fluid.density
        t = res.diagnostics["time"]
        tau = t * np.sqrt(g / h)
        cp = res.probes["P1"] / (rho * g * h)
        sc = score_pressure(t, res.probes["P1"], rho=rho, g=g, height=h, reference=LOBOVSKY_SENSOR1,
                            window=WINDOW, cutoff_period=0.1)
        win = (tau >= WINDOW[0]) & (tau <= WINDOW[1])
        rows.append({
            "source": source, "l0": args.l0, "dt": args.dt, "dt_over_l0": args.dt / args.l0,
            "n_particles": res.model.n_particles, "nrmsd_range": sc["nrmsd"], "nrmsd_max": sc["nrmsd_max"],
            "first_impact_tau": sc["impact_tau"], "first_impact_tau_exp": impact_e,
            "peak_cp": sc["peak_cp"], "peak_tau": sc["peak_tau"],
            "mean_cp_window": float(cp[win].mean()),
            "oscillation": sc["oscillation"],
            "ppe_iterations_mean": float(res.diagnostics["ppe_iterations"].mean()),
            "wall_s": wall, "steps": len(t),
        })
        print(json.dumps(rows[-1]), flush=True)
        ax.plot(tau, cp, lw=0.8, label=f"{source} (NRMSD {sc['nrmsd']:.3f})")
    ax.axvspan(*WINDOW, color="0.9", zorder=-1)
    ax.set(xlabel=r"$\tau = t\sqrt{g/H}$", ylabel=r"$C_p = p/(\rho g H)$", xlim=(0, tau.max()),
           title=f"P1, l0 = {args.l0 * 1e3:g} mm, dt = {args.dt:g} s")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "cp_p1.png", dpi=130)
    meta = {"machine": platform.processor() or platform.machine(), "date": date.today().isoformat(),
            "command": "python experiments/dam_break_sources.py " + " ".join(
                f"--{k} {v}" for k, v in vars(args).items() if k != "set"), "window_tau": WINDOW}
    (out / "dam_break_sources.json").write_text(json.dumps({"meta": meta, "runs": rows}, indent=2))
    lines = ["| source | l0 (mm) | dt (s) | N | NRMSD (range) | NRMSD (max) | first impact tau (exp) | "
             "oscillation | PPE it | wall (s) |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['source']} | {r['l0'] * 1e3:g} | {r['dt']:g} | {r['n_particles']} | "
                     f"{r['nrmsd_range']:.3f} | {r['nrmsd_max']:.3f} | {r['first_impact_tau']:.3f} "
                     f"({r['first_impact_tau_exp']:.3f}) | {r['oscillation']:.3f} | "
                     f"{r['ppe_iterations_mean']:.0f} | {r['wall_s']:.0f} |")
    (out / "dam_break_sources.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
