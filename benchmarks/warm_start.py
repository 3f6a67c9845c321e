"""PCG iterations of one step's PPE from three starting guesses: the last pressure P^n (the default), the linear
extrapolation 2 P^n - P^(n-1), and zero, on consecutive steps of a flowing dam break.

    python benchmarks/warm_start.py --l0 0.005 --warm 0.3 --steps 30 [--out DIR]

Runs the case to `--warm` s, then steps on; at each step the assembled PPE is also solved from each guess (the
trajectory itself uses the default). Prints the mean iterations of each; writes DIR/warm_start.json with --out.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import jax
import numpy as np

from mpsjax.config import load_config
from mpsjax.model import make_params
from mpsjax.simulate import allocate_neighbors, run
from mpsjax.step import make_pressure_solve, make_step, make_substages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", type=float, default=0.3, help="simulated seconds before the test (s)")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.end={args.warm}"])
    warm = run(cfg)
    model, state = warm.model, warm.state
    params = make_params(cfg, model.dtype)
    nbrs = allocate_neighbors(model, state)
    step = jax.jit(make_step(model))
    st = make_substages(model)
    predict, prepare, update = jax.jit(st.predict), jax.jit(st.prepare), jax.jit(model.search.update)
    solve = jax.jit(make_pressure_solve(model))
    history = [state.pressure]
    its: dict[str, list[int]] = {"P^n": [], "2P^n - P^(n-1)": [], "zero": []}
    for _ in range(args.steps + 1):
        pred = predict(state, nbrs, params)
        prob = prepare(state, pred, update(pred.r_star, nbrs), params)
        if len(history) >= 2:
            guesses = {"P^n": history[-1], "2P^n - P^(n-1)": 2 * history[-1] - history[-2],
                       "zero": 0 * history[-1]}
            for name, x0 in guesses.items():
                _, info = solve(prob.system, prob.rhs, x0, prob.r_star, prob.preconditioner)
                its[name].append(int(info.iterations))
        state, nbrs, _ = step(state, nbrs, params)
        history.append(state.pressure)
    res = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "l0": args.l0, "warm_s": args.warm, "steps": len(its["P^n"]),
           "mean_iterations": {k: float(np.mean(v)) for k, v in its.items()}, "iterations": its}
    print(json.dumps(res["mean_iterations"]))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "warm_start.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
