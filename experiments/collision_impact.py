"""Does the collision model make the first impact depend on Δt? Lobovský dam break to τ ≈ 3, P-PND-DF.

    python experiments/collision_impact.py --out experiments/results/collision_impact_l0_10mm
    python experiments/collision_impact.py --out ... --plot-only   # redo the table and the figure

Runs l0 = 10 mm at Δt = 5e-5 and 5e-4 s with the collision model at 0.85 l0 (the default), 0.5 l0, and off,
each as `mpsjax run --set particle_spacing=0.01 --set time.dt=DT --set time.end=0.55 [--set collision...]`,
scores each (first impact τ at P1 against the experiment's 2.445) and writes DIR/collision_impact.{json,md} and
DIR/cp_p1_impact.png (P1 Cp around the impact, one panel per Δt).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from mpsjax.io import read_result
from mpsjax.metrics import load_lobovsky_sensor1, pressure_coefficient, tau

CASES = {"distance_0.85": ["collision.distance=0.85"], "distance_0.5": ["collision.distance=0.5"],
         "off": ["collision.enabled=false"]}
DTS = ("5e-5", "5e-4")


def _run(out: Path, end: float) -> None:
    for dt in DTS:
        for name, sets in CASES.items():
            d = out / f"dt_{dt}_{name}"
            sets = ["particle_spacing=0.01", f"time.dt={dt}", f"time.end={end}", *sets]
            cmd = [sys.executable, "-m", "mpsjax.cli", "run", *sum((["--set", s] for s in sets), []), "--out", str(d)]
            subprocess.run(cmd, check=True)
            score = subprocess.run([sys.executable, str(Path(__file__).with_name("score_result.py")),
                                    str(d / "result.h5")], check=True, capture_output=True, text=True).stdout
            (out / f"score_dt_{dt}_{name}.json").write_text(score)


def _report(out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = []
    fig, axes = plt.subplots(1, len(DTS), figsize=(11, 3.8), sharey=True)
    tau_e, cp_e = load_lobovsky_sensor1()
    for ax, dt in zip(axes, DTS, strict=True):
        ax.plot(tau_e, cp_e, color="0.55", lw=0.8, label="Lobovský et al. (2014)")
        for name in CASES:
            s = json.loads((out / f"score_dt_{dt}_{name}.json").read_text())
            rows.append({"dt": float(dt), "collision": name, "first_impact_tau": s["first_impact_tau"],
                         "ppe_iterations_mean": s["ppe_iterations_mean"], "status": s["status"]})
            h5 = out / f"dt_{dt}_{name}" / "result.h5"
            if h5.is_file():
                res = read_result(h5)
                a = res.attrs
                t, p = res.probes["P1"]
                ax.plot(tau(t, a["g"], a["reference_height"]),
                        pressure_coefficient(p, a["rho"], a["g"], a["reference_height"]), lw=0.9,
                        label=f"collision {name.replace('_', ' ')} (impact τ {s['first_impact_tau']:.3f})")
        ax.set(xlim=(2.2, 3.2), xlabel="τ = t √(g/H)", title=f"Δt = {dt} s, l0 = 10 mm")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[0].set_ylabel("Cp at P1")
    fig.tight_layout()
    fig.savefig(out / "cp_p1_impact.png", dpi=130)
    (out / "collision_impact.json").write_text(json.dumps(rows, indent=2))
    lines = ["| Δt (s) | collision | first impact τ (exp 2.445) | PPE it | status |", "|---|---|---|---|---|"]
    lines += [f"| {r['dt']:g} | {r['collision']} | {r['first_impact_tau']:.3f} | {r['ppe_iterations_mean']:.1f} | "
              f"{r['status']} |" for r in rows]
    (out / "collision_impact.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--end", type=float, default=0.55, help="simulated time, s (τ = 3.1)")
    ap.add_argument("--out", default="experiments/results/collision_impact_l0_10mm")
    ap.add_argument("--plot-only", action="store_true")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if not args.plot_only:
        _run(out, args.end)
    _report(out)


if __name__ == "__main__":
    main()
