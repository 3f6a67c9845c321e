"""Cost of a gradient of the Cp loss against one forward run: wall time and peak memory (max RSS of a fresh
process per mode), forward mode (jvp) and reverse mode with checkpointed scan chunks.

    python benchmarks/gradient_cost.py --steps 2000 --out benchmarks/results

Each mode runs in its own subprocess (`--mode value|forward|reverse`), so its peak resident memory is its
own; the time is that of the second evaluation (the first compiles). Writes DIR/gradient_cost.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import time
from datetime import date
from pathlib import Path

import numpy as np

# the small dam break of the tests in a taller tank (the splash of 1 s of sloshing stays inside)
CASE = {"case": "mini_dam", "particle_spacing": 0.01, "reference_height": 0.24,
        "tank": {"length": 0.4, "height": 0.6}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
        "time": {"dt": 5e-4, "end": 1.0, "output_every": 0.025},
        "probes": {"pressure": [{"name": "P1", "position": [0.4, 0.01]}]}}


def _one(mode: str, steps: int) -> dict:
    from mpsjax.calibrate import CpData, make_objective
    from mpsjax.config import load_config

    cfg = load_config(CASE)
    tau_end = (steps - 1) * cfg.time.dt * np.sqrt(cfg.fluid.gravity / cfg.reference_height)
    window = (0.5 * tau_end, tau_end)
    data = CpData.from_arrays(np.linspace(0, tau_end, 400), np.full(400, 0.5), window)
    obj = make_objective(cfg, ["pressure.c_s"], data, "P1", mode="forward" if mode == "value" else mode)
    fn = obj.value if mode == "value" else obj.value_and_grad
    fn([2.0])
    t0 = time.perf_counter()
    out = fn([2.0])
    wall = time.perf_counter() - t0
    rss_kib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {"mode": mode, "steps": obj.n_steps, "chunk_steps": obj.chunk_steps, "wall_s": wall,
            "max_rss_mib": rss_kib / 1024, "loss": out[0], "n_particles": obj.model.n_particles}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--mode", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    if args.mode is not None:
        print(json.dumps(_one(args.mode, args.steps)))
        return
    rows = []
    for mode in ("value", "forward", "reverse"):
        proc = subprocess.run([sys.executable, __file__, "--mode", mode, "--steps", str(args.steps)],
                              capture_output=True, text=True, check=True)
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(rows[-1]), flush=True)
    base = rows[0]
    for r in rows:
        r["time_ratio"] = r["wall_s"] / base["wall_s"]
        r["memory_ratio"] = r["max_rss_mib"] / base["max_rss_mib"]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
              "cpus": os.cpu_count(), "rows": rows}
    (out / "gradient_cost.json").write_text(json.dumps(report, indent=2))
    for r in rows:
        print(f"{r['mode']:8s} {r['steps']} steps: {r['wall_s']:.1f} s ({r['time_ratio']:.2f}x), "
              f"max RSS {r['max_rss_mib']:.0f} MiB ({r['memory_ratio']:.2f}x)")


if __name__ == "__main__":
    main()
