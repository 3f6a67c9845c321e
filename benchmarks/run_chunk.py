"""The chunk of `mpsjax run` (`step.make_run_chunk`: a while loop of up to CHUNK_STEPS steps, its length an
argument) against the scanned chunk of a fixed length (`step.make_chunk`), on the same state in one process.

    python benchmarks/run_chunk.py [--set KEY=VALUE ...] [--steps 40] [--rounds 6] [--out DIR]

Compiles both (timed), checks that they end in the same state, then times `--rounds` alternating calls of
`--steps` steps each from the same state (the default case: the Lobovsky dam break at l0 = 5 mm, 40 steps = one
output interval). Prints the per-step times, their ratio and the compile times; writes DIR/run_chunk.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from datetime import date
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from mpsjax.config import load_config  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import CHUNK_STEPS, allocate_neighbors  # noqa: E402
from mpsjax.step import make_chunk, make_run_chunk  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE config override")
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    if not 1 <= args.steps <= CHUNK_STEPS:
        raise SystemExit(f"--steps must be in 1..{CHUNK_STEPS} (one run chunk)")
    model, state, params = build_model(load_config(None, args.set))
    nbrs = allocate_neighbors(model, state)
    t0 = time.perf_counter()
    scan = jax.jit(make_chunk(model, args.steps)).lower(state, nbrs, params).compile()
    t1 = time.perf_counter()
    loop = jax.jit(make_run_chunk(model, CHUNK_STEPS)).lower(state, nbrs, params, np.int32(args.steps)).compile()
    t2 = time.perf_counter()
    n = np.int32(args.steps)
    calls = {"scan": lambda: scan(state, nbrs, params), "while": lambda: loop(state, nbrs, params, n)}
    ends = {k: jax.block_until_ready(f()) for k, f in calls.items()}
    gap = float(np.max(np.abs(np.asarray(ends["scan"][0].position) - np.asarray(ends["while"][0].position))))
    if bool(np.any(np.asarray(ends["scan"][2].overflow))):
        raise SystemExit("the neighbour table overflowed: time a state whose table holds")
    times = {k: [] for k in calls}
    for _ in range(args.rounds):
        for k, f in calls.items():
            a = time.perf_counter()
            jax.block_until_ready(f())
            times[k].append((time.perf_counter() - a) / args.steps)
    mean = {k: float(np.mean(v)) for k, v in times.items()}
    res = {"date": str(date.today()), "machine": platform.machine(), "cores": os.cpu_count(), "overrides": args.set,
           "n_particles": model.n_particles, "steps": args.steps, "rounds": args.rounds, "capacity": CHUNK_STEPS,
           "compile_s": {"scan": t1 - t0, "while": t2 - t1}, "step_s": times, "mean_step_s": mean,
           "ratio_while_over_scan": mean["while"] / mean["scan"], "max_position_difference_m": gap}
    print(f"{model.n_particles} particles, {args.steps} steps per call, {args.rounds} alternating rounds")
    for k in calls:
        print(f"  {k:5s}: compile {res['compile_s'][k]:.1f} s, step {1e3 * mean[k]:.2f} ms "
              f"(rounds {', '.join(f'{1e3 * x:.1f}' for x in times[k])})")
    print(f"  while / scan: {res['ratio_while_over_scan']:.3f}; end states differ by {gap:.1e} m")
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "run_chunk.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
