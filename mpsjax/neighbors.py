"""Neighbour search (jax-md cell-list neighbour lists) and the per-pair geometry every operator reads."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition, space


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Pairs:
    """Geometry of the neighbour table at one set of positions: for row i and slot k, neighbour j = idx[i, k].

    Padded slots (idx == N) have valid == False and r larger than any radius, so every kernel gives 0 there.
    Pair vectors are stored component-major, (d, N, K): XLA's CPU code for (N, K, d) arrays with a tiny minor
    axis is several times slower (measured 2.8 ms against 0.4 ms for the distances of 8 904 x 57 pairs).
    """

    idx: jnp.ndarray  # (N, K) int, padded with N
    valid: jnp.ndarray  # (N, K) bool
    xij: jnp.ndarray  # (d, N, K) r_j - r_i, component-major
    r: jnp.ndarray  # (N, K) |r_j - r_i|


def pair_geometry(position: jnp.ndarray, idx: jnp.ndarray) -> Pairs:
    """Pair vectors and distances for a dense neighbour table (gather only, no scatter)."""
    n = position.shape[0]
    valid = idx < n
    xij = gather_components(position, idx) - position.T[:, :, None]
    r = jnp.sqrt(component_sum(xij * xij))
    r = jnp.where(valid, r, jnp.inf)
    return Pairs(idx=idx, valid=valid, xij=xij, r=r)


def gather(values: jnp.ndarray, idx: jnp.ndarray, fill: float = 0.0) -> jnp.ndarray:
    """values[j] for every pair slot; the padding row N reads `fill`. For (N,) values (see gather_components)."""
    pad = jnp.full((1,) + values.shape[1:], fill, values.dtype)
    return jnp.concatenate([values, pad], axis=0)[idx]


def component_sum(a: jnp.ndarray) -> jnp.ndarray:
    """Sum over the leading (component) axis as explicit adds: XLA's CPU reduce over a major axis of size d is
    several times slower than the adds (7 ms against 1 ms for the pair distances at 8 904 particles)."""
    out = a[0]
    for k in range(1, a.shape[0]):
        out = out + a[k]
    return out


def gather_components(values: jnp.ndarray, idx: jnp.ndarray) -> jnp.ndarray:
    """(N, d) values -> (d, N, K) values[j, a] for every pair slot, one scalar gather per component (pad 0)."""
    return jnp.stack([gather(values[:, a], idx) for a in range(values.shape[1])])


@dataclass(frozen=True)
class NeighborSearch:
    """Host-side factory around a jax-md neighbour list over the (shifted) tank box.

    `allocate` runs on the host and sizes the table; `update` is jittable and sets an overflow flag instead of
    dropping pairs, which the driver checks after every scan chunk.
    """

    origin: np.ndarray  # lower corner of the search box in physical coordinates
    box: np.ndarray  # box side lengths
    cutoff: float  # largest operator radius
    skin: float  # extra radius; the table stays valid while every particle moved less than skin/2
    capacity_multiplier: float
    fn: object  # jax-md NeighborListFns

    @classmethod
    def create(
        cls, lower: np.ndarray, upper: np.ndarray, cutoff: float, skin: float, capacity_multiplier: float
    ) -> NeighborSearch:
        margin = cutoff + skin
        origin = np.asarray(lower, np.float64) - margin
        box = np.asarray(upper, np.float64) - origin + margin
        displacement, _ = space.free()
        fn = partition.neighbor_list(
            displacement,
            jnp.asarray(box),
            cutoff,
            dr_threshold=skin,
            capacity_multiplier=capacity_multiplier,
            format=partition.Dense,
        )
        return cls(origin=origin, box=box, cutoff=cutoff, skin=skin, capacity_multiplier=capacity_multiplier, fn=fn)

    def allocate(self, position: jnp.ndarray, extra_capacity: int = 0) -> partition.NeighborList:
        return self.fn.allocate(position - jnp.asarray(self.origin, position.dtype), extra_capacity=extra_capacity)

    def update(self, position: jnp.ndarray, nbrs: partition.NeighborList) -> partition.NeighborList:
        return nbrs.update(position - jnp.asarray(self.origin, position.dtype))

    def rebuild(self, position: jnp.ndarray, nbrs: partition.NeighborList) -> partition.NeighborList:
        """Rebuild the table at `position` unconditionally, keeping its capacities (jittable)."""
        forced = nbrs.set(reference_position=jnp.full_like(nbrs.reference_position, jnp.inf))
        return self.update(position, forced)

    def update_batch(self, position: jnp.ndarray, nbrs: partition.NeighborList,
                     active: jnp.ndarray) -> partition.NeighborList:
        """Update a batch of tables (leading axis), each member deciding for itself as `update` does.

        A `lax.map` over members, not a `vmap`: under `vmap` jax-md's `cond` becomes a select that rebuilds
        every table at every step. Inactive members (frozen by the caller) are not rebuilt.
        """
        def one(args):
            x, nb, act = args
            return jax.lax.cond(act, lambda n: self.update(x, n), lambda n: n, nb)

        return jax.lax.map(one, (position, nbrs, active))
