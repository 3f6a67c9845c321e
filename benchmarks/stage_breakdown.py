"""Where one step's time goes inside its stages, on a flowing state of the Lobovsky dam break.

    python benchmarks/stage_breakdown.py --l0 0.005 --warm 0.3 --out benchmarks/results/stage_breakdown_l0_5mm

Runs the case to `--warm` s (`simulate.run`), then times, each jitted alone on that state (median of
`--repeat` calls, compile excluded): the four stages of `step.make_substages` and, inside them, the pair
geometry at r*, PND, neighbour count, divergence, collision (PND, divergence and collision on the near sub-table
where the model has one, as the step reads them; `prepare/near geometry` its pair geometry), a forced neighbour
rebuild (and apart, the cell table and the near sub-table), the multigrid hierarchy build, one V-cycle, one PPE
matrix-vector product and one bare gather over the neighbour table, and the V-cycle with a `Coupling` (one fine
product fewer) and the coupling's own cost. `benchmarks/run.py` gives the stage table per size; this script
splits the stages of one size. Prints and writes DIR/stage_breakdown.json.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import jax
import jax.numpy as jnp
from run import _timeit  # benchmarks/run.py: median wall time of a compiled call (this script's directory)

from mpsjax import multigrid
from mpsjax.collision import collide
from mpsjax.config import load_config
from mpsjax.geometry import FLUID
from mpsjax.model import make_params
from mpsjax.neighbors import build_table, gather, near_rows
from mpsjax.operators import divergence, neighbour_count, number_density
from mpsjax.simulate import allocate_neighbors, run
from mpsjax.step import make_substages


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", type=float, default=0.3, help="simulated seconds before the timing (s)")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.end={args.warm}", *args.set])
    warm = run(cfg)
    model, state = warm.model, warm.state
    params = make_params(cfg, model.dtype)
    nbrs = allocate_neighbors(model, state)
    st = make_substages(model)
    predict, prepare, solve, correct = (jax.jit(f) for f in st)
    pred = predict(state, nbrs, params)
    nb = jax.jit(model.search.update)(pred.r_star, nbrs)
    prob = prepare(state, pred, nb, params)
    p, info = solve(state, prob)
    ps = prob.pairs
    fluid = jnp.asarray(model.kind) == FLUID
    col = cfg.collision
    k = prob.system
    layout = model.multigrid
    ms = {}

    def t(name, fn, *a):
        ms[name] = 1e3 * _timeit(jax.jit(fn), *a, repeat=args.repeat)

    t("predict", lambda s, n: st.predict(s, n, params), state, nbrs)
    t("prepare", lambda s, pr, n: st.prepare(s, pr, n, params), state, pred, nb)
    t("solve", st.solve, state, prob)
    t("correct", lambda s, pb, p, i, n: st.correct(s, pb, p, i, n, params), state, prob, p, info, nb)
    t("prepare/pair geometry", model.search.pairs, pred.r_star, nb)
    pn = ps if prob.near is None else prob.near  # the short-range operators read the near sub-table
    if prob.near is not None:
        t("prepare/near geometry", model.search.near_pairs, pred.r_star, nb)
    t("prepare/PND", lambda q: number_density(q.weight(model.c_pnd.re)), pn)
    t("prepare/neighbour count", lambda q: neighbour_count(q, model.c_lap.re), ps)
    t("prepare/divergence", lambda u, q: divergence(u, q, q.weight(model.c_grad.re), model.c_grad.n0),
      pred.u_star, pn)
    t("prepare/collision", lambda u, q: collide(u, q, fluid, col.distance * model.l0, col.restitution, 1.0),
      pred.u_star, pn)
    search = model.search
    t("neighbour rebuild", search.rebuild, pred.r_star, nbrs)
    if search.grid is not None:  # the cells builder: the table itself, then the near sub-table from it
        x = pred.r_star - jnp.asarray(search.origin, pred.r_star.dtype)
        t("neighbour rebuild/cell table", lambda y: build_table(search.grid, y, search.cutoff + search.skin,
                                                                nbrs.cell_capacity, nbrs.idx.shape[1]), x)
        if nbrs.near is not None:
            t("neighbour rebuild/near rows", lambda y, i: near_rows(y, i, search.near_cutoff + search.skin,
                                                                    nbrs.near.shape[1]), x, nbrs.idx)
    t("PPE/matvec", lambda s, x: s.matvec(x), k, prob.rhs)
    t("bare gather (N, K)", lambda x, i: jnp.sum(gather(x, i), axis=1), prob.rhs, k.idx)
    if layout is not None:
        def build(s, x):
            return multigrid.build(layout, x, s.idx, s.offdiag, s.diag, s.unknown)

        hier = jax.jit(build)(k, prob.r_star)
        t("PPE/hierarchy build", build, k, prob.r_star)
        t("PPE/V-cycle", lambda h, s, r: multigrid.make_preconditioner(layout, h, s.matvec, s.diag, s.unknown)(r),
          hier, k, prob.rhs)

        def coupling(h, s):
            return multigrid.coupling(layout, h, s.idx, s.offdiag, s.diag, s.unknown)

        cpl = jax.jit(coupling)(hier, k)
        t("PPE/coupling K P", coupling, hier, k)
        t("PPE/V-cycle, coupled", lambda h, c, s, r: multigrid.make_preconditioner(layout, h, s.matvec, s.diag,
                                                                                    s.unknown, c)(r),
          hier, cpl, k, prob.rhs)
    res = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "l0": args.l0, "warm_s": args.warm, "set": args.set, "n_particles": model.n_particles,
           "table_slots": int(nbrs.idx.shape[1]), "ppe_iterations": int(info.iterations),
           "ms": {name: round(v, 3) for name, v in ms.items()}}
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "stage_breakdown.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
