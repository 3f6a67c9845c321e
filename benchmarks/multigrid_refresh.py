"""PCG iterations with a multigrid hierarchy rebuilt only every R steps, on consecutive steps of a flowing state.

    python benchmarks/multigrid_refresh.py --l0 0.005 --warm 0.3,0.7 --steps 81 --every 1,5,10,20,40 \
        --out benchmarks/results/multigrid_refresh_l0_5mm

For each warm time the dam break is run to that time (`simulate.run`), then advanced `--steps` steps with a
fresh hierarchy every step. At every step the same PPE is also solved with the hierarchy built at the last
multiple of R steps (R in `--every`), from the same warm start and to the same tolerance. Reports the mean
and largest iteration counts per R: the evidence behind the default `multigrid.refresh`. Writes
DIR/multigrid_refresh.json.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import jax
import numpy as np

from mpsjax import multigrid, ppe
from mpsjax.config import load_config
from mpsjax.model import make_params
from mpsjax.simulate import allocate_neighbors, run
from mpsjax.step import make_substages


def iterations(l0: float, warm: float, steps: int, every: list[int], overrides: list[str]) -> dict:
    cfg = load_config(None, [f"particle_spacing={l0}", f"time.end={warm}", "multigrid.refresh=1", *overrides])
    res = run(cfg)
    model, state = res.model, res.state
    params = make_params(cfg, model.dtype)
    nbrs = allocate_neighbors(model, state)
    layout, pc = model.multigrid, cfg.pressure
    predict, prepare, solve, correct = (jax.jit(f) for f in make_substages(model))
    update = jax.jit(model.search.update)
    build = jax.jit(lambda k, x: multigrid.build(layout, x, k.idx, k.offdiag, k.diag, k.unknown))

    @jax.jit
    def solve_with(hier, k, f, x0):
        pre = multigrid.make_preconditioner(layout, hier, k.matvec, k.diag, k.unknown)
        return ppe.solve(k, f, x0, pc.tolerance, pc.max_iterations, pre)[1].iterations

    built = {}
    counts = {r: [] for r in every}
    for n in range(steps):
        pred = predict(state, nbrs, params)
        nbrs = update(pred.r_star, nbrs)
        prob = prepare(state, pred, nbrs, params)
        built[n] = build(prob.system, prob.r_star)
        for r in every:
            counts[r].append(int(solve_with(built[(n // r) * r], prob.system, prob.rhs, state.pressure)))
        p, info = solve(state, prob)
        state, _ = correct(state, prob, p, info, nbrs, params)
    return {"warm_s": warm, "steps": steps,
            "every": {str(r): {"mean": float(np.mean(c)), "max": int(np.max(c))} for r, c in counts.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", default="0.3,0.7", help="comma-separated simulated times to start from (s)")
    ap.add_argument("--steps", type=int, default=81)
    ap.add_argument("--every", default="1,5,10,20,40", help="comma-separated rebuild intervals R (steps)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    every = [int(v) for v in args.every.split(",")]
    rows = [iterations(args.l0, float(w), args.steps, every, args.set) for w in args.warm.split(",")]
    res = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "l0": args.l0, "set": args.set, "states": rows}
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "multigrid_refresh.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
