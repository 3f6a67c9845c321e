"""Compare two dam-break results (e.g. two solver settings): particle drift and probe Cp before chaos takes over.

    python experiments/compare_runs.py A/result.h5 B/result.h5 [--probe P1] [--until-tau 2.6] [--plot FILE.png]

Every fifth snapshot: the median, 95th percentile and largest distance between the same fluid particle in A and B,
in l0, and the median pressure difference; a solver or table change that is exact up to its tolerance shows
drifts near that tolerance until the particle-level chaos amplifies them.

Two runs that differ only in rounding stay together until the impact, then separate (run-to-run chaos; two runs
whose densities differ by 1e-10 already differ by up to 18 % in P1 NRMSD), so a solver change is judged on the
record before `--until-tau`: the largest |Cp_A - Cp_B| there (both series on A's time base), next to each run's
score over tau in [3, 5].
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from mpsjax.io import read_result, read_snapshot
from mpsjax.metrics import pressure_coefficient, tau

try:
    from score_result import score
except ImportError:  # run from the repository root as a module path
    from experiments.score_result import score


def compare(a_path: str, b_path: str, probe: str = "P1", until_tau: float = 2.6) -> dict:
    a, b = read_result(a_path), read_result(b_path)
    at = a.attrs
    ta, pa = a.probes[probe]
    tb, pb = b.probes[probe]
    g, h, rho = at["g"], at["reference_height"], at["rho"]
    taua = tau(ta, g, h)
    cpa = pressure_coefficient(pa, rho, g, h)
    cpb = np.interp(ta, tb, pressure_coefficient(pb, rho, g, h))
    early = taua <= until_tau
    peak = float(np.max(np.abs(cpa[early])))
    diff = float(np.max(np.abs(cpa[early] - cpb[early])))
    drift = []
    for i in range(0, min(len(a.snapshot_names), len(b.snapshot_names)), 5):
        sa, sb = read_snapshot(a_path, i), read_snapshot(b_path, i)
        fluid = sa["kind"] == 0
        dr = np.linalg.norm(sa["position"][fluid] - sb["position"][fluid], axis=1) / at["particle_spacing"]
        drift.append({"time": float(sa["time"]), "median_dr_l0": float(np.median(dr)),
                      "p95_dr_l0": float(np.percentile(dr, 95)), "max_dr_l0": float(dr.max()),
                      "median_dp_pa": float(np.median(np.abs(sa["pressure"][fluid] - sb["pressure"][fluid])))})
    return {"probe": probe, "until_tau": until_tau, "drift": drift, "max_abs_dcp_before": diff, "peak_cp_before": peak,
            "relative": diff / peak if peak > 0 else float("nan"), "a": score(a_path, probe), "b": score(b_path, probe)}


def plot(a_path: str, b_path: str, out: str, probe: str = "P1", labels: tuple[str, str] = ("A", "B")) -> None:
    """Cp(tau) of both runs at `probe` with the Lobovsky sensor-1 data, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mpsjax.metrics import load_lobovsky_sensor1

    fig, ax = plt.subplots(figsize=(8, 3.5))
    tau_e, cp_e = load_lobovsky_sensor1()
    ax.plot(tau_e, cp_e, color="0.6", lw=2, label="Lobovsky et al. (2014)")
    for path, label, color in ((a_path, labels[0], "C0"), (b_path, labels[1], "C3")):
        res = read_result(path)
        at = res.attrs
        t, p = res.probes[probe]
        ax.plot(tau(t, at["g"], at["reference_height"]),
                pressure_coefficient(p, at["rho"], at["g"], at["reference_height"]), color=color, lw=0.8,
                label=label)
    ax.set_xlim(2, 6)
    ax.set_xlabel("tau = t sqrt(g/H)")
    ax.set_ylabel(f"Cp at {probe}")
    ax.legend(loc="upper right")
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a")
    ap.add_argument("b")
    ap.add_argument("--probe", default="P1")
    ap.add_argument("--until-tau", type=float, default=2.6)
    ap.add_argument("--plot", help="write Cp(tau) of both runs with the experiment to this PNG")
    ap.add_argument("--labels", default="A,B", help="legend labels of the two runs, comma separated")
    args = ap.parse_args()
    print(json.dumps(compare(args.a, args.b, args.probe, args.until_tau), indent=2))
    if args.plot:
        plot(args.a, args.b, args.plot, args.probe, tuple(args.labels.split(",", 1)))


if __name__ == "__main__":
    main()
