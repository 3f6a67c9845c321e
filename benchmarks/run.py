"""Where the time of an MPS step goes, per problem size: the Lobovsky dam break at several l0.

    python benchmarks/run.py --out DIR [--sizes 10000,50000,200000,1000000] [--set KEY=VALUE ...]

The tank and column stay those of Lobovsky et al. (2014); the size is set by l0 = 0.01 m / k (lengths must be
whole multiples of l0), k chosen so the particle count is closest to each requested size. For each size the case
is started from rest, run `--warm` steps (compile and a warm pressure), then:
- the jitted scan chunk is timed over `--steps` steps (`step_s`, neighbour rebuilds included as they occur);
- every stage of one step is timed alone on the same state (jitted separately, median of repeats):
  predict (viscosity, predictor, n^t), neighbour update (a check that keeps the table) and rebuild (forced),
  prepare (geometry at r*, collision, n*, free surface, source, PPE assembly), PPE solve (with its
  iterations), one PPE matrix-vector product, corrector, and I/O (one HDF5 snapshot, per step of an output
  interval);
- the "limit" = one neighbour rebuild + 30 matrix-vector products, and step_s as a multiple of it.
Growth exponents are least-squares slopes of log(quantity) against log(N). Writes DIR/benchmark.json and
DIR/benchmark.md (a Markdown table).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax import hugepages


def _timeit(fn, *args, repeat: int = 5) -> float:
    """Median wall seconds of fn(*args) (already compiled by a first call)."""
    import jax

    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def _count(k: int, overrides: list[str]) -> int:
    from mpsjax.config import load_config
    from mpsjax.geometry import build_tank

    cfg = load_config(None, [f"particle_spacing={0.01 / k!r}", *overrides])
    return len(build_tank(cfg)[1])


def choose_k(target: int, overrides: list[str]) -> int:
    """k (l0 = 0.01 m / k) whose particle count is closest to `target` (count grows like k^2)."""
    n1 = _count(2, overrides) / 4.0
    k0 = max(1, round(math.sqrt(target / n1)))
    return min((k for k in (k0 - 1, k0, k0 + 1) if k >= 1), key=lambda k: abs(_count(k, overrides) - target))


def measure(k: int, overrides: list[str], warm: int, steps: int, repeat: int) -> dict:
    import jax
    import jax.numpy as jnp

    from mpsjax.config import load_config
    from mpsjax.model import build_model
    from mpsjax.simulate import _snapshot, open_writer
    from mpsjax.step import make_chunk, make_step, make_substages

    l0 = 0.01 / k
    cfg = load_config(None, [f"particle_spacing={l0!r}", "time.end=1.0", *overrides])
    model, state, params = build_model(cfg)
    n = model.n_particles
    search = model.search
    t0 = time.perf_counter()
    nbrs = search.allocate(state.position)
    allocate_s = time.perf_counter() - t0
    warm_chunk = jax.jit(make_chunk(model, warm))
    t0 = time.perf_counter()
    state, nbrs, d = warm_chunk(state, nbrs, params)
    jax.block_until_ready(state.position)
    warm_s = time.perf_counter() - t0
    if bool(d.overflow.any()):
        raise RuntimeError("neighbour overflow while warming up; raise neighbors.capacity_multiplier")
    step = make_step(model)

    def body(carry, _):
        s, nb = carry
        s, nb_new, dg = step(s, nb, params)
        rebuilt = jnp.any(nb_new.reference_position != nb.reference_position)
        return (s, nb_new), (dg.ppe_iterations, dg.overflow, rebuilt)

    chunk = jax.jit(lambda s, nb: jax.lax.scan(body, (s, nb), None, length=steps))
    t0 = time.perf_counter()
    out = chunk(state, nbrs)
    jax.block_until_ready(out[0][0].position)
    compile_s = time.perf_counter() - t0
    # timed trajectory from the warm state (the same steps each repeat)
    t0 = time.perf_counter()
    (s2, _), (its, overflow, rebuilt) = chunk(state, nbrs)
    jax.block_until_ready(s2.position)
    step_s = (time.perf_counter() - t0) / steps
    if bool(overflow.any()):
        raise RuntimeError("neighbour overflow in the timed chunk; raise neighbors.capacity_multiplier")
    its_chunk = float(np.mean(np.asarray(its)))

    st = make_substages(model)
    predict = jax.jit(lambda s, nb: st.predict(s, nb, params))
    update = jax.jit(search.update)
    rebuild = jax.jit(search.rebuild)
    prepare = jax.jit(lambda s, p, nb: st.prepare(s, p, nb, params))
    solve = jax.jit(st.solve)
    matvec = jax.jit(lambda system, x: system.matvec(x))
    correct = jax.jit(lambda s, prob, p, info, nb: st.correct(s, prob, p, info, nb, params))
    pred = predict(state, nbrs)
    nb_star = update(pred.r_star, nbrs)
    prob = prepare(state, pred, nb_star)
    p, info = solve(state, prob)
    timing = {
        "predict_s": _timeit(predict, state, nbrs, repeat=repeat),
        "neighbor_update_s": _timeit(update, pred.r_star, nbrs, repeat=repeat),
        "neighbor_rebuild_s": _timeit(rebuild, pred.r_star, nbrs, repeat=repeat),
        "prepare_s": _timeit(prepare, state, pred, nb_star, repeat=repeat),
        "ppe_solve_s": _timeit(solve, state, prob, repeat=repeat),
        "matvec_s": _timeit(matvec, prob.system, jnp.asarray(prob.rhs), repeat=max(repeat, 20)),
        "corrector_s": _timeit(correct, state, prob, p, info, nb_star, repeat=repeat),
    }
    with tempfile.TemporaryDirectory() as tmp:
        writer, _ = open_writer(model, state, tmp)
        t0 = time.perf_counter()
        for _ in range(3):
            _snapshot(writer, model, s2)
            writer.flush()
        snap_s = (time.perf_counter() - t0) / 3
        writer.close()
    per_output = max(1, round(cfg.time.output_every / cfg.time.dt))
    limit = timing["neighbor_rebuild_s"] + 30 * timing["matvec_s"]
    row = {
        "k": k, "l0": l0, "n_particles": n, "n_fluid": model.n_fluid, "table_slots": int(nbrs.idx.shape[1]),
        "preconditioner": cfg.pressure.preconditioner, "steps": steps, "warm_steps": warm,
        "step_s": step_s, "particle_steps_per_s": n / step_s,
        "ppe_iterations_mean": its_chunk, "ppe_iterations_stage": int(info.iterations),
        **timing,
        "io_snapshot_s": snap_s, "io_per_step_s": snap_s / per_output,
        "ppe_s_per_iteration": timing["ppe_solve_s"] / max(1, int(info.iterations)),
        "limit_s": limit, "step_over_limit": step_s / limit,
        "allocate_s": allocate_s, "warm_s": warm_s, "compile_s": compile_s,
        "rebuild_fraction": float(np.mean(np.asarray(rebuilt))),
    }
    return row


def _fit(rows: list[dict], key: str) -> float:
    n = np.log([r["n_particles"] for r in rows])
    y = np.log([max(r[key], 1e-30) for r in rows])
    return float(np.polyfit(n, y, 1)[0]) if len(rows) > 1 else float("nan")


COLUMNS = [("n_particles", "N", "{:d}"), ("l0", "l0 (mm)", "{:.3g}"), ("step_s", "step (s)", "{:.4g}"),
           ("particle_steps_per_s", "particle-steps/s", "{:.3g}"), ("ppe_iterations_mean", "PPE it", "{:.1f}"),
           ("predict_s", "predict (s)", "{:.3g}"), ("neighbor_update_s", "nbr check (s)", "{:.3g}"),
           ("neighbor_rebuild_s", "nbr rebuild (s)", "{:.3g}"), ("prepare_s", "prepare (s)", "{:.3g}"),
           ("rebuild_fraction", "rebuilt steps", "{:.2f}"), ("ppe_solve_s", "PPE solve (s)", "{:.3g}"),
           ("matvec_s", "matvec (s)", "{:.3g}"),
           ("corrector_s", "corrector (s)", "{:.3g}"), ("io_per_step_s", "I/O per step (s)", "{:.2g}"),
           ("limit_s", "limit (s)", "{:.3g}"), ("step_over_limit", "step/limit", "{:.2f}")]
FITTED = ["step_s", "ppe_iterations_mean", "matvec_s", "neighbor_rebuild_s", "predict_s", "prepare_s",
          "ppe_solve_s", "corrector_s"]


def markdown(result: dict) -> str:
    rows = result["sizes"]
    lines = ["| " + " | ".join(c[1] for c in COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        lines.append("| " + " | ".join(fmt.format(r[k]) for k, _, fmt in COLUMNS) + " |")
    if len(rows) > 1:
        lines += ["", "Growth exponents (quantity ~ N^p): " + ", ".join(
            f"{k} {result['exponents'][k]:.2f}" for k in FITTED)]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, help="output folder for benchmark.json and benchmark.md")
    ap.add_argument("--sizes", default="10000,50000,200000,1000000", help="target particle counts")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    ap.add_argument("--warm", type=int, default=10, help="steps before timing")
    ap.add_argument("--steps", type=int, default=0, help="timed steps (default: 40, fewer for large N)")
    ap.add_argument("--repeat", type=int, default=5, help="repeats of each stage timing (median)")
    args = ap.parse_args(argv)
    import mpsjax  # noqa: F401  (float64)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for target in (int(float(s)) for s in args.sizes.split(",")):
        k = choose_k(target, args.set)
        steps = args.steps or max(5, min(40, int(4e6 / target)))
        row = measure(k, args.set, args.warm, steps, args.repeat if target < 500_000 else 3)
        row["target"] = target
        rows.append(row)
        print(f"N = {row['n_particles']}: {row['step_s']:.4g} s/step, {row['ppe_iterations_mean']:.1f} PPE it, "
              f"limit {row['limit_s']:.3g} s, step/limit {row['step_over_limit']:.2f}", flush=True)
        result = {"meta": {"date": date.today().isoformat(), "machine": f"{platform.machine()}, "
                           f"{os.cpu_count()} cores, {platform.processor() or 'cpu'}",
                           "memory": hugepages.describe(),
                           "overrides": args.set, "command": "python benchmarks/run.py " + " ".join(argv or [])},
                  "sizes": rows, "exponents": {k: _fit(rows, k) for k in FITTED}}
        (out / "benchmark.json").write_text(json.dumps(result, indent=2))  # after every size: partial results kept
        (out / "benchmark.md").write_text(markdown(result))
    print(markdown(result))
    return result


if __name__ == "__main__":
    import sys

    hugepages.restart_with_huge_pages()  # with MPSJAX_HUGE_PAGES=1, as the `mpsjax` command
    main(sys.argv[1:])
