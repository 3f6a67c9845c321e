"""One jitted step per call against a scanned chunk of steps (`step.make_chunk`, as `mpsjax run` runs them), on the
Fig. 8a tank of `experiments/multires_perf.py`, all fine and 75 % coarse, in one process.

    python benchmarks/step_vs_chunk.py --out benchmarks/results/step_vs_chunk_2026-12-24

Per setup: one warm-up call of each program, then `--rounds` rounds of `--steps` single-step calls (each waited
for) and one chunk of `--steps` steps; prints and writes the seconds per step of each (DIR/step_vs_chunk.json).
A single-step call costs more per step than a chunk, the more the larger the model (why is not profiled).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from datetime import date
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from multires_perf import _config  # noqa: E402

from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import allocate_neighbors  # noqa: E402
from mpsjax.step import make_chunk, make_step  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=1 / 30)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    out = {"date": date.today().isoformat(), "machine": platform.machine(), "l0": args.l0, "steps": args.steps}
    for name, fine in (("all_fine", None), ("fine_25pct", 0.25)):
        model, state, params = build_model(_config(args.l0, fine, 1e-3, []))
        nbrs = allocate_neighbors(model, state)
        step, chunk = jax.jit(make_step(model)), jax.jit(make_chunk(model, args.steps))
        s, nb, _ = step(state, nbrs, params)
        jax.block_until_ready(s.position)
        s, nb, _ = chunk(s, nb, params)
        jax.block_until_ready(s.position)
        res = {"n_particles": model.n_particles, "step": [], "chunk": []}
        for _ in range(args.rounds):
            t = time.perf_counter()
            for _ in range(args.steps):
                s, nb, _ = step(s, nb, params)
                jax.block_until_ready(s.position)
            res["step"].append((time.perf_counter() - t) / args.steps)
            t = time.perf_counter()
            s, nb, _ = chunk(s, nb, params)
            jax.block_until_ready(s.position)
            res["chunk"].append((time.perf_counter() - t) / args.steps)
        print(name, json.dumps(res), flush=True)
        out[name] = res
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "step_vs_chunk.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
