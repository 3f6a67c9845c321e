"""mpsjax: the Moving Particle Semi-implicit method in JAX, with the stable PPE source terms of Cheng (2018)."""

import jax

jax.config.update("jax_enable_x64", True)  # float64 must be available before any array is made

__version__ = "0.1.0"
