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


def near_table_gathered(model):
    """The single-resolution neighbour search before 2026-12-25 (Performance, change 60): the table rebuilt in
    candidate order and its near rows packed from it by a second pass (`neighbors.near_rows`), the near pairs'
    geometry gathered on their own (`--before-model ab_variants:near_table_gathered`)."""
    from mpsjax import neighbors

    class Gathered(neighbors.NeighborSearch):
        def near_pairs(self, position, nbrs, full=None):
            return super().near_pairs(position, nbrs)

        def update(self, position, nbrs):
            x = position - neighbors.jnp.asarray(self.origin, position.dtype)
            radius = self.cutoff + self.skin

            def rebuild(nb):
                idx, overflow = neighbors.build_table(self.grid, x, radius, nb.cell_capacity, nb.idx.shape[1])
                near, short = neighbors.near_rows(x, idx, self.near_cutoff + self.skin, nb.near.shape[1])
                return nb.set(idx=idx, reference_position=x, near=near,
                              did_buffer_overflow=nb.did_buffer_overflow | overflow | short)

            moved = neighbors.moved_past_half_skin(x, nbrs.reference_position, self.skin)
            return neighbors.jax.lax.cond(moved, rebuild, lambda nb: nb, nbrs)

    search = model.search
    assert search.grid is not None and search.near_cutoff is not None, "a cells/strips search with a near table"
    old = Gathered(**{f.name: getattr(search, f.name) for f in dataclasses.fields(search)})
    return dataclasses.replace(model, search=old)
