"""Stand-ins for `benchmarks/ab_revision.py --before-attr MODULE.NAME=ab_variants:NAME`: the 'before' side of a
change that lives in one function the step looks up at trace time.

    python benchmarks/ab_revision.py <case> --before-attr step._block=ab_variants:no_border_block
"""

from __future__ import annotations


def no_border_block(system) -> None:
    """`mpsjax.step._block` before 2026-12-20: the multigrid hierarchy of a multiresolution K built from the
    neighbour table alone, without the second parents' block."""
    return None
