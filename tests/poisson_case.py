"""Shared test helper: the PPE matrix of a resting case, as the step assembles it (PND surface criterion)."""

import jax.numpy as jnp
import numpy as np

from mpsjax import ppe
from mpsjax.geometry import DUMMY
from mpsjax.kernel import weight
from mpsjax.neighbors import gather, pair_geometry
from mpsjax.operators import number_density


def poisson_system(model, position, shift: float):
    """K over `position` (carriers with n >= 0.97 n0 are unknowns), diagonal shift `shift`; also the unknowns."""
    nbrs = model.search.allocate(position)
    pairs = pair_geometry(position, nbrs.idx)
    carrier = jnp.asarray(model.kind != DUMMY)
    n = number_density(weight(pairs.r, model.c_pnd.re))
    unknown = carrier & (n >= 0.97 * model.c_pnd.n0)
    carrier_j = gather(carrier, pairs.idx, fill=False)
    w = jnp.where(carrier_j, weight(pairs.r, model.c_lap.re), 0.0)
    coef = 4 / (model.c_lap.lambda0 * model.c_lap.n0)
    return ppe.assemble(pairs.idx, w, coef, unknown, carrier_j, shift(coef) if callable(shift) else shift), unknown


def stencil_matrix(a, level):
    """Dense matrix of a grid stencil (level.shape + (S,)); also returns the coefficients pointing off the grid."""
    a = np.asarray(a).reshape(level.size, -1)
    dense = np.zeros((level.size, level.size))
    outside = []
    for c in range(level.size):
        ci = np.array(np.unravel_index(c, level.shape))
        for s, o in enumerate(level.offsets):
            j = ci + o
            if np.all(j >= 0) and np.all(j < level.shape):
                dense[c, np.ravel_multi_index(tuple(j), level.shape)] += a[c, s]
            else:
                outside.append((c, s))
    return dense, outside
