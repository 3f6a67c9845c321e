"""How often the neighbour table is rebuilt over a run (the share of steps, per 100-step block).

    python benchmarks/rebuild_rate.py [--config FILE] [--l0 0.005] [--end 1.0] [--set KEY=VALUE ...]
    python benchmarks/rebuild_rate.py --config configs/dam_break_lobovsky_multires.yaml
    python benchmarks/rebuild_rate.py --l0 0.01 --replace neighbors.moved_past_half_skin=ab_variants:two_largest_moves

Runs the case (the default dam break unless `--config`) with the jitted step in scan blocks of 100 steps and
counts the steps whose table (multiresolution: border map) was rebuilt, reference positions changed, and, in a
multiresolution model, the steps with a resolution change; prints one line per block and the shares over the
run. `--replace MODULE.NAME=SCRIPT:NAME` counts with a function of benchmarks/SCRIPT.py in place of mpsjax's (as
`benchmarks/ab_revision.py --before-attr`), e.g. another rebuild criterion.
"""

from __future__ import annotations

import argparse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None, help="case file (default: the built-in dam break)")
    ap.add_argument("--l0", type=float, default=None, help="particle spacing, m (default: the case's)")
    ap.add_argument("--end", type=float, default=1.0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--replace", default=None, metavar="MODULE.NAME=SCRIPT:NAME",
                    help="count with mpsjax.MODULE.NAME replaced by NAME of benchmarks/SCRIPT.py")
    args = ap.parse_args()
    import sys
    from contextlib import nullcontext
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from ab_revision import replaced

    with replaced(args.replace) if args.replace else nullcontext():
        count(args)


def count(args) -> None:
    import jax
    import jax.numpy as jnp

    from mpsjax.config import load_config
    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors, any_bits, grown_capacity
    from mpsjax.step import make_step

    spacing = [] if args.l0 is None else [f"particle_spacing={args.l0}"]
    cfg = load_config(args.config, [*spacing, f"time.end={args.end}", *args.set])
    model, state, params = build_model(cfg)
    nbrs = allocate_neighbors(model, state)
    step = make_step(model)

    def body(carry, _):
        s, nb = carry
        s, nb_new, d = step(s, nb, params)
        return (s, nb_new), (jnp.any(nb_new.reference_position != nb.reference_position), d.overflow, d.converted)

    block = jax.jit(lambda s, nb: jax.lax.scan(body, (s, nb), None, length=100))  # retraced per table shape
    total = total_conv = 0
    n_blocks = max(1, round(args.end / cfg.time.dt / 100))
    for _ in range(n_blocks):
        (new_state, new_nbrs), (rebuilt, overflow, converted) = block(state, nbrs)
        extra = 0
        while ran_out := any_bits(overflow):  # re-run the block with a larger table, as `simulate.run` does
            extra = grown_capacity(extra, nbrs, ran_out)
            nbrs = allocate_neighbors(model, state, extra, previous=nbrs)
            (new_state, new_nbrs), (rebuilt, overflow, converted) = block(state, nbrs)
        state, nbrs = new_state, new_nbrs
        k, kc = int(rebuilt.sum()), int((converted > 0).sum())
        total += k
        total_conv += kc
        conv = f", {kc} with a resolution change" if model.multires else ""
        print(f"t = {float(state.time):.3f} s: {k} of 100 steps rebuilt{conv}", flush=True)
    conv = f", with a resolution change: {total_conv / (100 * n_blocks):.3f}" if model.multires else ""
    print(f"share of steps rebuilt: {total / (100 * n_blocks):.3f}{conv} over {100 * n_blocks} steps")


if __name__ == "__main__":
    main()
