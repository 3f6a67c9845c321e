"""Wall time of a 4-member sweep run as one batched computation, in each batched form (`--forms`, default
`map,vmap`), against the same members run one by one (each `simulate.run` compiles its own step, as separate
`mpsjax run` calls would), in one process.

    python benchmarks/sweep_batching.py --out benchmarks/results
    python benchmarks/sweep_batching.py --case lobovsky --l0 0.01 --end 0.1 --out benchmarks/results
    python benchmarks/sweep_batching.py --case lobovsky_multires --l0 0.005 --end 0.5 --keys pressure.c_s

`lobovsky_multires` is configs/dam_break_lobovsky_multires.yaml (fine region at the impact wall) at fine spacing
`--l0`; its coarse lattice tiles the tank and the column only at 5 mm (2 l0 must divide 1.61, 0.6 and 0.3 m).

Writes DIR/sweep_batching_<case>.json with the wall times, the ratios batched/sequential and the largest probe
difference of each form from the runs one by one.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax.config import load_config
from mpsjax.simulate import run
from mpsjax.sweep import sweep

MINI = {"case": "mini_dam", "particle_spacing": 0.01, "reference_height": 0.24,
        "tank": {"length": 0.4, "height": 0.3}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
        "time": {"dt": 5e-4, "end": 0.25, "output_every": 0.025},
        "probes": {"pressure": [{"name": "P1", "position": [0.4, 0.01]}]}}
CASES = {"lobovsky": None, "lobovsky_multires": Path(__file__).resolve().parents[1] / "configs"
         / "dam_break_lobovsky_multires.yaml"}
SWEEPS = {"time.dt": ["2.5e-4", "4e-4", "5e-4", "1e-3"], "pressure.c_s": ["1.5", "2", "2.5", "3"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=["mini", *CASES], default="mini")
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--end", type=float, default=None)
    ap.add_argument("--keys", default=",".join(SWEEPS), help="comma-separated swept keys")
    ap.add_argument("--forms", default="map,vmap", help="batched forms to time (sweep's `vectorize`)")
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    base = MINI if args.case == "mini" else CASES[args.case]
    over = [] if args.case == "mini" else [f"particle_spacing={args.l0}"]
    if args.end is not None:
        over.append(f"time.end={args.end}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
              "cpus": os.cpu_count(), "case": args.case, "overrides": over, "sweeps": []}
    for key in args.keys.split(","):
        values = SWEEPS[key]
        batched = {}
        for form in args.forms.split(","):
            t0 = time.perf_counter()
            batched[form] = (sweep(base, key, values, overrides=over, vectorize=form), time.perf_counter() - t0)
        t0 = time.perf_counter()
        singles = [run(load_config(base, [*over, f"{key}={v}"])) for v in values]
        t_seq = time.perf_counter() - t0
        peak = max(float(np.max(np.abs(s.probes["P1"]))) for s in singles)
        row = {"key": key, "values": values, "n_particles": singles[0].model.n_particles,
               "steps": [len(s.diagnostics["time"]) for s in singles], "sequential_s": t_seq, "probe_peak_pa": peak}
        for form, (res, t_b) in batched.items():
            pairs = zip(res.members, singles, strict=True)
            row[form] = {"batched_s": t_b, "ratio": t_b / t_seq,
                         "max_probe_diff_pa": max(float(np.max(np.abs(m.probes["P1"] - s.probes["P1"])))
                                                  for m, s in pairs)}
        report["sweeps"].append(row)
        print(json.dumps(row), flush=True)
    (out / f"sweep_batching_{args.case}.json").write_text(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
