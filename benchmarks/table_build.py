"""The neighbour-table build with the running count of `neighbors.row_counts` against `jnp.cumsum` (the code
before Performance change 28), interleaved in one process on the same positions.

    python benchmarks/table_build.py --l0 0.005 [--warm 0.3] [--rounds 15] [--out DIR]

Builds the Lobovsky dam break at `--l0` (run to `--warm` s first when given), then jits the table build
(`neighbors.build_table`) and the near rows (`neighbors.near_rows`) once with each running count, checks that
both give the same tables, and times them alternately for `--rounds` rounds (compile excluded). Prints and
writes DIR/table_build.json (median ms of each).
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mpsjax import neighbors  # noqa: E402
from mpsjax.config import load_config  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import allocate_neighbors, run  # noqa: E402


def _cumsum(keep: jnp.ndarray, block: int = 8) -> jnp.ndarray:
    return jnp.cumsum(keep, axis=1, dtype=jnp.int32)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", type=float, default=0.0, help="simulated seconds before the timing (0: the start)")
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.end={max(args.warm, 0.01)}"])
    if args.warm > 0:
        warm = run(cfg)
        model, state = warm.model, warm.state
    else:
        model, state, _ = build_model(cfg)
    nbrs = allocate_neighbors(model, state)
    s = model.search
    if s.grid is None or nbrs.near is None:
        raise SystemExit("needs the strips or cells builder with the near table (the defaults)")
    x = state.position - jnp.asarray(s.origin, state.position.dtype)
    mine = neighbors.row_counts
    fns, tables = {}, {}
    for name, count in (("cumsum", _cumsum), ("row_counts", mine)):
        neighbors.row_counts = count  # looked up when compact_rows is traced
        table = jax.jit(lambda y: neighbors.build_table(s.grid, y, s.cutoff + s.skin, nbrs.cell_capacity,
                                                         nbrs.idx.shape[1]))
        near = jax.jit(lambda y, i: neighbors.near_rows(y, i, s.near_cutoff + s.skin, nbrs.near.shape[1]))
        tables[name] = jax.block_until_ready((table(x), near(x, nbrs.idx)))
        fns[name] = (table, near)
    neighbors.row_counts = mine
    same = all(bool(jnp.array_equal(a, b)) for a, b in
               zip(jax.tree.leaves(tables["cumsum"]), jax.tree.leaves(tables["row_counts"]), strict=True))
    times = {k: {"table": [], "near": []} for k in fns}
    for _ in range(args.rounds):
        for name, (table, near) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(table(x))
            t1 = time.perf_counter()
            jax.block_until_ready(near(x, nbrs.idx))
            t2 = time.perf_counter()
            times[name]["table"].append(1e3 * (t1 - t0))
            times[name]["near"].append(1e3 * (t2 - t1))
    med = {k: {m: float(np.median(v)) for m, v in d.items()} for k, d in times.items()}
    out = {"date": date.today().isoformat(), "machine": platform.machine(), "backend": jax.default_backend(),
           "l0": args.l0, "warm_s": args.warm, "n_particles": int(x.shape[0]), "table_width": int(nbrs.idx.shape[1]),
           "near_width": int(nbrs.near.shape[1]), "same_tables": same, "median_ms": med,
           "ratio_table": med["row_counts"]["table"] / med["cumsum"]["table"],
           "ratio_near": med["row_counts"]["near"] / med["cumsum"]["near"]}
    print(json.dumps(out, indent=2))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        Path(args.out, "table_build.json").write_text(json.dumps(out, indent=2) + "\n")


if __name__ == "__main__":
    main()
