"""Throughput of the Lobovsky dam break: particle-steps per second and mean PPE iterations per l0.

    python benchmarks/dam_break_throughput.py --l0 0.01,0.005,0.0025 --end 0.2

Each size runs the jitted scan chunks of the default case (P-PND-DF, dt = 2.5e-4 s, PCG tolerance 1e-6) from
t = 0 to --end; one chunk is run first to compile, then the timed run starts again from t = 0.
Prints a Markdown table and writes benchmarks/results/throughput.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from datetime import date
from pathlib import Path

from mpsjax.config import load_config
from mpsjax.model import build_model
from mpsjax.simulate import _plan
from mpsjax.step import make_chunk


def measure(l0: float, end: float, dt: float) -> dict:
    import jax

    cfg = load_config(None, [f"particle_spacing={l0}", f"time.end={end}", f"time.dt={dt}"])
    model, state, params = build_model(cfg)
    n_total, per = _plan(cfg)
    chunk = jax.jit(make_chunk(model, per))
    nbrs = model.search.allocate(state.position)
    s, nb, d = chunk(state, nbrs, params)  # compile
    jax.block_until_ready(s.position)
    its, steps = [], 0
    t0 = time.perf_counter()
    while steps < n_total:
        state, nbrs, d = chunk(state, nbrs, params)
        jax.block_until_ready(state.position)
        if bool(d.overflow.any()):
            raise RuntimeError("neighbour overflow during the benchmark; raise neighbors.capacity_multiplier")
        its.extend(d.ppe_iterations.tolist())
        steps += per
    wall = time.perf_counter() - t0
    return {"l0": l0, "n_particles": model.n_particles, "steps": steps, "wall_s": wall,
            "step_ms": 1e3 * wall / steps, "particle_steps_per_s": model.n_particles * steps / wall,
            "ppe_iterations_mean": sum(its) / len(its)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", default="0.01,0.005,0.0025")
    ap.add_argument("--end", type=float, default=0.2)
    ap.add_argument("--dt", type=float, default=2.5e-4)
    ap.add_argument("--out", default="benchmarks/results")
    args = ap.parse_args()
    rows = [measure(float(v), args.end, args.dt) for v in args.l0.split(",")]
    meta = {"date": date.today().isoformat(), "machine": f"{platform.machine()}, {os.cpu_count()} cores",
            "end_s": args.end, "dt_s": args.dt}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "throughput.json").write_text(json.dumps({"meta": meta, "sizes": rows}, indent=2))
    print("| l0 (mm) | particles | ms/step | particle-steps/s | mean PPE iterations |")
    print("|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['l0'] * 1e3:g} | {r['n_particles']} | {r['step_ms']:.1f} | {r['particle_steps_per_s']:.3g} | "
              f"{r['ppe_iterations_mean']:.1f} |")


if __name__ == "__main__":
    main()
