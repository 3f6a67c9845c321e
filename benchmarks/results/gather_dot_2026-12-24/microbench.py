"""The micro-benchmark behind Performance, change 55 (not kept): a K matvec alone, gather-then-row-sum against
the slots unrolled as column gathers, on a synthetic 411 345 x K table (a tenth of each row padding).

    python benchmarks/results/gather_dot_2026-12-24/microbench.py 46          # float64 entries, K's width
    python benchmarks/results/gather_dot_2026-12-24/microbench.py 26 f32      # the near-table sweep
"""

import sys
import time

import jax

jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

n, k = 411345, int(sys.argv[1]) if len(sys.argv) > 1 else 46
dt = jnp.float32 if len(sys.argv) > 2 else jnp.float64
rng = np.random.default_rng(0)
row = np.arange(n)[:, None]
idx_np = np.clip(row + rng.integers(-2700, 2700, (n, k)), 0, n).astype(np.int32)
idx_np[:, int(k * 0.78):] = n
off_np = rng.uniform(0, 1, (n, k))
off_np[:, int(k * 0.78):] = 0
x = jnp.asarray(rng.uniform(size=n))
idx, off, diag = jnp.asarray(idx_np), jnp.asarray(off_np, dt), jnp.asarray(rng.uniform(size=n) + 40)


def gather(v, i):
    return jnp.concatenate([v, jnp.zeros(1, v.dtype)])[i]


@jax.jit
def row_sum(x, idx, off, diag):
    return diag * x - jnp.sum(off * gather(x.astype(off.dtype), idx), axis=1).astype(x.dtype)


@jax.jit
def unrolled(x, idx, off, diag):
    xp = jnp.concatenate([x, jnp.zeros(1, x.dtype)]).astype(off.dtype)
    s = off[:, 0] * xp[idx[:, 0]]
    for c in range(1, idx.shape[1]):
        s = s + off[:, c] * xp[idx[:, c]]
    return diag * x - s.astype(x.dtype)


for f in (row_sum, unrolled, row_sum, unrolled):
    y = f(x, idx, off, diag).block_until_ready()
    t = time.perf_counter()
    for _ in range(20):
        y = f(y * 1e-2, idx, off, diag).block_until_ready()
    print(f.__name__, k, dt.__name__, f"{(time.perf_counter() - t) / 20 * 1e3:.1f} ms")
print("max difference", float(jnp.max(jnp.abs(row_sum(x, idx, off, diag) - unrolled(x, idx, off, diag)))))
