"""Hydrostatic tank for the four source terms: time-mean bottom pressure, its oscillation, profile error.

    python experiments/hydrostatic.py --l0 0.02 --end 1.5 --out experiments/results/hydrostatic

Tank 0.4 m long, water 0.3 m deep, dt = l0/20 s. Bottom pressure: the wall-particle probe at (0.2, 0) averaged
over the second half of the run, relative to rho g H; oscillation = std/mean of it over the same half; profile:
fluid particles in the middle 0.2 m, every snapshot of the second half, against rho g (H - l0/2 - y)
(the Dirichlet layer is l0/2 below H). See mpsjax.metrics.hydrostatic_errors.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from mpsjax.config import SOURCE_TERMS as SOURCES
from mpsjax.config import load_config
from mpsjax.metrics import hydrostatic_errors
from mpsjax.simulate import run

DEPTH = 0.3


def case(source: str, l0: float, end: float, extra: list[str]):
    return load_config({"case": "hydrostatic", "particle_spacing": l0, "reference_height": DEPTH,
                        "tank": {"length": 0.4, "height": 0.4}, "fluid": {"blocks": [[0, 0, 0.4, DEPTH]]},
                        "time": {"dt": l0 / 20, "end": end, "output_every": 0.05},
                        "pressure": {"source": source, "tolerance": 1e-8},
                        "probes": {"pressure": [{"name": "bottom", "position": [0.2, 0.0]}],
                                   "water_level": [{"name": "level", "x": 0.2}]}}, extra)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.02)
    ap.add_argument("--end", type=float, default=1.5)
    ap.add_argument("--sources", default=",".join(SOURCES), help="comma-separated source terms (default: all four)")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default="experiments/results/hydrostatic")
    args = ap.parse_args()
    out = Path(args.out)
    rows = []
    for source in args.sources.split(","):
        res = run(case(source, args.l0, args.end, args.set), out / source)
        e = hydrostatic_errors(res.path, DEPTH, (0.1, 0.3))
        late = res.diagnostics["time"] > res.diagnostics["time"][-1] / 2
        rows.append({"source": source, "l0": args.l0, "bottom_over_rho_g_H": e["bottom"],
                     "bottom_std_over_mean": e["bottom_std"], "profile_mean_error": e["profile_mean"],
                     "profile_max_error": e["profile_max"],
                     "level_over_H": float(res.probes["level"][late].mean() / DEPTH),
                     "max_speed": float(res.diagnostics["max_speed"].max()),
                     "escaped": int(res.diagnostics["escaped"].max()),
                     "ppe_iterations_mean": float(res.diagnostics["ppe_iterations"].mean())})
        print(json.dumps(rows[-1]), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "hydrostatic.json").write_text(json.dumps(rows, indent=2))
    print("| source | bottom / rho g H | std/mean (bottom) | profile mean err | profile max err | level / H "
          "| max speed (m/s) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['source']} | {r['bottom_over_rho_g_H']:.4f} | {r['bottom_std_over_mean']:.4f} | "
              f"{r['profile_mean_error']:+.4f} | {r['profile_max_error']:.4f} | {r['level_over_H']:.4f} | "
              f"{r['max_speed']:.3f} |")


if __name__ == "__main__":
    main()
