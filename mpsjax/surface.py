"""Free-surface detection: PND threshold, optionally with the neighbour-count condition of Lee et al. (2011)."""

from __future__ import annotations

import jax.numpy as jnp


def pnd_criterion(n: jnp.ndarray, n0: float, beta: float) -> jnp.ndarray:
    """Surface where n* < beta n0 (Koshizuka & Oka 1996)."""
    return n < beta * n0


def pnd_count_criterion(n: jnp.ndarray, n0: float, beta: float, count: jnp.ndarray, count0: int,
                        beta_count: float) -> jnp.ndarray:
    """Surface only if both the PND and the neighbour count (within re_lap) fall below their thresholds.

    Interior particles with a transient PND dip keep a full neighbour count, so they stay unknowns; this removes
    many spurious zero-pressure holes (and the spikes around them) inside the fluid.
    """
    return (n < beta * n0) & (count < beta_count * count0)
