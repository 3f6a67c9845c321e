"""Stand-ins for `benchmarks/ab_revision.py --before-attr MODULE.NAME=ab_variants:NAME`: the 'before' side of a
change that lives in one function the step looks up at trace time.

    python benchmarks/ab_revision.py <case> --before-attr step._block=ab_variants:no_border_block
"""

from __future__ import annotations

import dataclasses


def no_border_block(system) -> None:
    """`mpsjax.step._block` before 2026-12-20: the multigrid hierarchy of a multiresolution K built from the
    neighbour table alone, without the second parents' block."""
    return None


def multigrid_over_the_domain(model):
    """The model as `build_model` made it before 2026-12-22 (second session): the V-cycle's grid over the whole
    search box, the headroom above the walls included (`--before-model ab_variants:multigrid_over_the_domain`)."""
    from mpsjax.model import multigrid_layout

    grid = multigrid_layout(model.cfg, model.search.origin, model.search.box, model.l0, model.c_lap.re)
    return dataclasses.replace(model, multigrid=grid)


def two_largest_moves(x, reference, skin):
    """A rebuild criterion tried on 2026-12-22 and not kept (Performance, change 41): rebuild when the two largest
    displacements add up to skin or more (exact: two particles farther apart than cutoff + skin come within the
    cutoff only by moving d_i + d_j > skin between them), not when one reaches skin/2. The fastest particles of a
    dam break move together, so d_2 is about d_1 and the rebuilds hardly fall."""
    import jax.numpy as jnp

    d = jnp.sqrt(jnp.sum((x - reference) ** 2, axis=1))
    first = jnp.argmax(d)
    return ~((d[first] + jnp.max(d.at[first].set(0.0)) < skin) & jnp.all(jnp.isfinite(d)))
