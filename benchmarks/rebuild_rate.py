"""How often the neighbour table is rebuilt over a run (the share of steps, per 100-step block).

    python benchmarks/rebuild_rate.py [--l0 0.005] [--end 1.0] [--set KEY=VALUE ...]

Runs the case with the jitted step in scan blocks of 100 steps and counts the steps whose table was rebuilt
(reference positions changed); prints one line per block and the share over the run.
"""

from __future__ import annotations

import argparse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--end", type=float, default=1.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    import jax
    import jax.numpy as jnp

    from mpsjax.config import load_config
    from mpsjax.model import build_model
    from mpsjax.step import make_step

    cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.end={args.end}", *args.set])
    model, state, params = build_model(cfg)
    nbrs = model.search.allocate(state.position)
    step = make_step(model)

    def body(carry, _):
        s, nb = carry
        s, nb_new, d = step(s, nb, params)
        return (s, nb_new), (jnp.any(nb_new.reference_position != nb.reference_position), d.overflow)

    block = jax.jit(lambda s, nb: jax.lax.scan(body, (s, nb), None, length=100))
    total = 0
    n_blocks = max(1, round(args.end / cfg.time.dt / 100))
    for _ in range(n_blocks):
        (state, nbrs), (rebuilt, overflow) = block(state, nbrs)
        if bool(overflow.any()):
            raise RuntimeError("neighbour overflow; raise neighbors.capacity_multiplier")
        k = int(rebuilt.sum())
        total += k
        print(f"t = {float(state.time):.3f} s: {k} of 100 steps rebuilt", flush=True)
    print(f"share of steps rebuilt: {total / (100 * n_blocks):.3f} over {100 * n_blocks} steps")


if __name__ == "__main__":
    main()
