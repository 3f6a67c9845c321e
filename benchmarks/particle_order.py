"""Does the order of the particles in memory matter? The step timed on one flowing state in three orders.

    python benchmarks/particle_order.py --l0 0.005 --warm 1.0 --steps 80 --rounds 6 --out DIR

Runs the Lobovský dam break to `--warm` s in the order the tank is built (fluid block, then walls and dummies,
each row by row), then times `--steps`-step chunks (`step.make_chunk`, compile excluded) of the same state with
the particles in that order, sorted by neighbour-search cell (column, then cell row, then height: the slots of
one table row lie close in memory) and shuffled at random, rounds alternating in a rotating order. A permuted
model is the same case built with its particles in the permuted order (kind, probes, everything per particle),
and its state the warm state permuted; the multigrid hierarchy is rebuilt at its first step. The gathers over
the neighbour table read memory in table order, so a bad order costs cache misses: the random order bounds what
an order can cost, and the sorted one what numbering the particles by cell (at the start or as they mix) could
gain. Also reports the mean distance in memory (|i - j| in slots) of a table's pairs for each order. Writes
DIR/particle_order.json with --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import time
from datetime import date
from pathlib import Path
from unittest import mock

import jax
import numpy as np

from mpsjax import hugepages, multigrid
from mpsjax import model as model_module
from mpsjax.config import load_config
from mpsjax.model import build_model, make_params
from mpsjax.simulate import allocate_neighbors, run
from mpsjax.step import make_chunk


def cell_order(position: np.ndarray, side: float) -> np.ndarray:
    """Permutation numbering particles by cell of side `side`: column, then row, then height (lexicographic)."""
    x = np.asarray(position, np.float64)
    cell = np.floor((x - x.min(axis=0)) / side).astype(np.int64)
    return np.lexsort((x[:, -1], cell[:, -1], cell[:, 0]))


def permuted(cfg, state, perm: np.ndarray):
    """The case built with its particles in order `perm` (old slot perm[i] becomes slot i), and `state` so permuted."""
    built = model_module.build_tank

    def build_tank(c):
        position, kind = built(c)
        return position[perm], kind[perm]

    with mock.patch.object(model_module, "build_tank", build_tank):
        model = build_model(cfg)[0]
    p = jax.numpy.asarray(perm)
    moved = dataclasses.replace(state, position=state.position[p], velocity=state.velocity[p],
                                pressure=state.pressure[p])
    if state.preconditioner is not None:
        moved = dataclasses.replace(moved, preconditioner=multigrid.placeholder(model.multigrid, model.n_particles,
                                                                                model.dtype))
    return model, moved


def memory_distance(nbrs, n: int) -> float:
    """Mean |i - j| over a table's pairs, in slots."""
    idx = np.asarray(nbrs.idx)
    rows = np.broadcast_to(np.arange(n)[:, None], idx.shape)
    held = idx < n
    return float(np.mean(np.abs(idx[held] - rows[held])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", type=float, default=1.0, help="simulated seconds before the timing (s)")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.end={args.warm}", *args.set])
    if cfg.multires.enabled:
        raise SystemExit("particle_order: single resolution only (the border map keeps its own slot ranges)")
    warm = run(cfg)
    model, state = warm.model, warm.state
    params = make_params(cfg, model.dtype)
    n = model.n_particles
    x = np.asarray(state.position)
    side = float(model.search.cutoff + model.search.skin)
    orders = {"as built": np.arange(n), "sorted by cell": cell_order(x, side),
              "random": np.random.default_rng(args.seed).permutation(n)}
    variants, spread = {}, {}
    for name, perm in orders.items():  # "as built" too: the identity, so every variant starts the same way
        m, s = permuted(cfg, state, perm)
        nb = allocate_neighbors(m, s)
        fn = jax.jit(make_chunk(m, args.steps)).lower(s, nb, params).compile()
        variants[name], spread[name] = (fn, s, nb), memory_distance(nb, n)
        print(f"{name}: table width {nb.idx.shape[1]}, mean pair distance in memory {spread[name]:.0f} slots",
              flush=True)
    times: dict[str, list[float]] = {k: [] for k in variants}
    pressure: dict[str, float] = {}
    names = list(variants)
    for r in range(args.rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            fn, s, nb = variants[name]
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(s, nb, params))
            times[name].append((time.perf_counter() - t0) / args.steps * 1e3)
            if bool(np.any(np.asarray(out[2].overflow))):
                raise SystemExit(f"{name}: the neighbour table overflowed within {args.steps} steps; use fewer")
            if r == 0:  # the largest pressure after the chunk (order-free): the same flow
                pressure[name] = float(np.max(np.asarray(out[0].pressure)))
    base = float(np.median(times["as built"]))
    res = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "cores": os.cpu_count(), "memory": hugepages.describe(), "l0": args.l0, "n_particles": n,
           "warm_s": args.warm, "steps": args.steps, "rounds": args.rounds,
           "ms_per_step": times, "median_ms": {k: float(np.median(v)) for k, v in times.items()},
           "over_as_built": {k: float(np.median(v)) / base for k, v in times.items()},
           "mean_pair_distance_slots": spread,
           "max_pressure_after_first_chunk_pa": pressure}
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "particle_order.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    hugepages.restart_with_huge_pages()  # with MPSJAX_HUGE_PAGES=1, as the `mpsjax` command
    main()
