"""P1 of the Lobovsky dam break over an ensemble of runs (issue 5, bar 3): NRMSD per run, per group and between.

    python experiments/ensemble_p1.py --out DIR GROUP=RESULT.h5[,RESULT.h5...] [GROUP=...]

A group is one setting (e.g. multires, fine) and its runs are trajectories of the same chaotic band, such as the
members of `mpsjax sweep --param fluid.density=996.999,997.0,997.001`. Each completed run is scored by
`experiments/score_result.py` (P1 NRMSD of range over tau in [3, 5]), with its two parts: `bias`, the constant
offset of the run from the experiment, and `nrmsd_lowpass`, the NRMSD of its 0.1-tau moving average (the
oscillation averaged out). A run that stopped early is listed with its status and left out of the statistics.
Writes DIR/ensemble_p1.json (per run and per group: mean, min, max of the NRMSD, the means of both parts, and each
group's mean NRMSD against the first group's) and DIR/ensemble_p1.png (Cp against tau, every run and the
experiment).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mpsjax.io import read_result
from mpsjax.metrics import load_lobovsky_sensor1, moving_average, pressure_coefficient, tau

sys.path.insert(0, str(Path(__file__).resolve().parent))
from score_result import CUTOFF_TAU, score  # noqa: E402  (the one P1 score of a run: window, filter, reference)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--probe", default="P1")
    ap.add_argument("groups", nargs="+", help="GROUP=RESULT.h5[,RESULT.h5...]")
    args = ap.parse_args(argv)
    groups: dict[str, list[str]] = {}
    for g in args.groups:
        name, _, paths = g.partition("=")
        if not name or not paths:
            ap.error(f"groups: {g!r} is not GROUP=RESULT.h5[,RESULT.h5...]")
        groups[name] = paths.split(",")
    out = {"probe": args.probe, "window_tau": [3.0, 5.0], "groups": {}}
    series = {}
    for name, paths in groups.items():
        runs = []
        for path in paths:
            res = read_result(path)
            a = res.attrs
            t, p = res.probes[args.probe]
            run = {"result": path, "status": res.status, "end_s": float(t[-1]) if len(t) else 0.0}
            if res.status == "completed":
                s = score(path, args.probe)
                run.update(nrmsd=float(s["nrmsd_range"]), bias=float(s["bias"]),
                           nrmsd_lowpass=float(s["nrmsd_lowpass"]), impact_tau=float(s["first_impact_tau"]))
            runs.append(run)
            series.setdefault(name, []).append((tau(t, a["g"], a["reference_height"]),
                                                pressure_coefficient(p, a["rho"], a["g"], a["reference_height"])))
        done = [r for r in runs if "nrmsd" in r]
        scores = [r["nrmsd"] for r in done]
        out["groups"][name] = {"runs": runs, "completed": len(scores),
                               **({"nrmsd_mean": float(np.mean(scores)), "nrmsd_min": float(min(scores)),
                                   "nrmsd_max": float(max(scores)),
                                   "bias_mean": float(np.mean([r["bias"] for r in done])),
                                   "nrmsd_lowpass_mean": float(np.mean([r["nrmsd_lowpass"] for r in done]))}
                                  if scores else {})}
    first = next(iter(out["groups"].values()))
    for g in out["groups"].values():
        if "nrmsd_mean" in g and "nrmsd_mean" in first:
            g["mean_over_first_group_mean"] = g["nrmsd_mean"] / first["nrmsd_mean"]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "ensemble_p1.json").write_text(json.dumps(out, indent=2))
    plot(series, out, args.out / "ensemble_p1.png")
    json.dump(out, sys.stdout, indent=2)
    print()
    return out


def plot(series: dict, out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, lo) = plt.subplots(2, 1, figsize=(9, 8), constrained_layout=True)
    tau_e, cp_e = load_lobovsky_sensor1()
    for a in (ax, lo):
        a.plot(tau_e, cp_e, color="k", lw=1.2, label="experiment (Lobovsky et al. 2014)")
        a.axvspan(3.0, 5.0, color="0.9", zorder=0)
        a.set_xlabel("tau = t sqrt(g/H)")
        a.set_ylabel("Cp = p / (rho g H)")
    for (name, runs), colour in zip(series.items(), ("tab:blue", "tab:orange", "tab:green", "tab:red"), strict=False):
        g = out["groups"][name]
        done = "nrmsd_mean" in g
        label = f"{name}: NRMSD {g['nrmsd_mean']:.3f} mean of {g['completed']}" if done else name
        low_label = (f"{name}: bias {g['bias_mean']:+.3f} of range, low-pass NRMSD {g['nrmsd_lowpass_mean']:.3f}"
                     if done else name)
        for k, (t, cp) in enumerate(runs):
            ax.plot(t, cp, color=colour, lw=0.6, alpha=0.7, label=label if k == 0 else None)
            try:
                tl, low = moving_average(t, cp, CUTOFF_TAU)
            except ValueError:  # a run that stopped within one cutoff of its start has no average to draw
                continue
            lo.plot(tl, low, color=colour, lw=1.0, alpha=0.8, label=low_label if k == 0 else None)
    ax.set_xlim(0, 8)
    ax.set_title("P1, every run")
    lo.set_xlim(2.5, 6.0)
    lo.set_ylim(0.0, 2.0)
    lo.set_title(f"the same, averaged over {CUTOFF_TAU} tau (what is left once the oscillation is averaged out)")
    ax.legend(fontsize=8)
    lo.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
