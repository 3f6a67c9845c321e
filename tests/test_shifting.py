"""Particle shifting (mpsjax.shifting), the border band and the PND term left out within it (issue 5, stage 3)."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpsjax.config import ConfigError, load_config
from mpsjax.kernel import lattice_constants, weight
from mpsjax.multires import BorderMapping
from mpsjax.neighbors import pair_geometry
from mpsjax.operators import pnd_gradient
from mpsjax.shifting import displacement

ROOT = Path(__file__).resolve().parents[1]
L0 = 0.01
RE = 2.1 * L0


def _lattice(n=9, perturb=0.0, seed=0):
    g = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2) * L0
    rng = np.random.default_rng(seed)
    return g + perturb * L0 * rng.uniform(-1, 1, g.shape)


def _pairs(x):
    n = len(x)
    idx = np.array([[j for j in range(n) if j != i] for i in range(n)], np.int32)
    return pair_geometry(jnp.asarray(x), jnp.asarray(idx))


def test_pnd_gradient_is_the_derivative_of_a_particles_pnd_with_respect_to_its_own_position():
    x = _lattice(6, perturb=0.2, seed=3)
    pairs = _pairs(x)
    g = np.asarray(pnd_gradient(pairs, RE))
    for i in (7, 14, 21):
        def n_i(ri, i=i):
            d = jnp.sqrt(jnp.sum((jnp.asarray(np.delete(x, i, 0)) - ri) ** 2, axis=1))
            return jnp.sum(weight(d, RE))

        np.testing.assert_allclose(g[i], np.asarray(jax.grad(n_i)(jnp.asarray(x[i]))), rtol=1e-10)


def test_shifting_leaves_a_full_lattice_alone_and_moves_a_displaced_particle_back_toward_its_site():
    x = _lattice(9)
    centre = 40  # (4, 4), interior: no surface particle within re
    n0 = lattice_constants(2.1, L0).n0
    none = jnp.zeros(len(x), bool)
    every = jnp.ones(len(x), bool)
    kw = dict(re=RE, l0=L0, n0=n0, coefficient=0.2, speed=2.0, dt=1e-3, limit=0.05)
    interior = np.all((x > RE - 1e-9) & (x < 8 * L0 - RE + 1e-9), axis=1)  # a full lattice within re
    assert np.abs(np.asarray(displacement(_pairs(x), none, every, **kw))[interior]).max() < 1e-15
    x[centre] += np.array([0.2, -0.1]) * L0
    dr = np.asarray(displacement(_pairs(x), none, every, **kw))
    offset = x[centre] - _lattice(9)[centre]
    assert np.dot(dr[centre], offset) < 0  # back toward its site
    assert 0 < np.linalg.norm(dr[centre]) < np.linalg.norm(offset)
    # twice the step, twice the shift (per unit time it is Δt-independent) until the limit caps it
    dr2 = np.asarray(displacement(_pairs(x), none, every, **{**kw, "dt": 2e-3}))
    np.testing.assert_allclose(dr2[centre], 2 * dr[centre], rtol=1e-12)
    capped = np.asarray(displacement(_pairs(x), none, every, **{**kw, "dt": 1.0}))
    np.testing.assert_allclose(np.linalg.norm(capped[centre]), 0.05 * L0, rtol=1e-12)


def test_shifting_does_not_move_free_surface_particles_or_their_neighbours():
    x = _lattice(9, perturb=0.1, seed=1)
    n0 = lattice_constants(2.1, L0).n0
    surface = jnp.asarray(x[:, 1] > 7.5 * L0)  # the top row
    dr = np.asarray(displacement(_pairs(x), surface, jnp.ones(len(x), bool), re=RE, l0=L0, n0=n0, coefficient=0.2,
                                 speed=2.0, dt=1e-3, limit=0.05))
    d = np.linalg.norm(x[:, None] - x[None, np.asarray(surface)], axis=2)
    near = np.asarray(surface) | np.any(d < RE, axis=1)  # a surface particle within re
    assert np.abs(dr[near]).max() == 0.0
    assert np.abs(dr[~near]).max() > 0.0


def test_the_border_band_is_one_at_the_border_and_fades_to_zero_one_coarse_spacing_beyond_its_width():
    mapping = BorderMapping.create(np.array([0.0, 0.0]), np.array([1.0, 0.5]), lo=np.array([-np.inf, -np.inf]),
                                   hi=np.array([0.5, np.inf]), l_fine=L0, n_fine=1, n_particles=2, re_max=3.1,
                                   skin=0.0, capacity_multiplier=1.3)
    xs = 0.5 + np.array([-0.2, -0.07, -0.05, 0.0, 0.03, 0.06, 0.07, 0.09])
    b = np.asarray(mapping.band(jnp.asarray(np.stack([xs, np.full_like(xs, 0.2)], 1)), 3.0))
    np.testing.assert_allclose(b, [0.0, 0.5, 1.0, 1.0, 1.0, 1.0, 0.5, 0.0], atol=1e-12)  # 3 coarse spacings = 0.06 m


def test_border_shifting_without_a_border_is_refused_before_any_compute():
    with pytest.raises(ConfigError, match="shifting.region"):
        load_config(ROOT / "configs" / "hydrostatic.yaml", ["shifting.enabled=true", "shifting.region=border"])


@pytest.mark.parametrize("border_pnd", [0.0, 1.0])
def test_the_pnd_term_is_left_out_within_the_border_band_and_kept_beyond_it(border_pnd):
    import dataclasses

    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors
    from mpsjax.step import make_substages

    cfg = load_config(ROOT / "configs" / "hydrostatic_multires.yaml", [
        "particle_spacing=0.02", "tank.length=0.64", "fluid.blocks=[[0, 0, 0.64, 0.32]]", "reference_height=0.32",
        "multires.fine_region=[-.inf, -.inf, 0.32, .inf]", "time.dt=1e-3", "pressure.source=P-PND-DF",
        f"multires.border_pnd={border_pnd}", "multires.border_band=2", "probes.pressure=[]",
        "probes.water_level=[]"])
    model, state, params = build_model(cfg)
    st = make_substages(model)
    nbrs = allocate_neighbors(model, state)
    pred = jax.jit(st.predict)(state, nbrs, params)
    prepare = jax.jit(st.prepare)  # one compile for both calls (op by op, each took half a minute)
    a = prepare(state, pred, nbrs, params)
    b = prepare(state, dataclasses.replace(pred, n_t=pred.n_t * 1.05), nbrs, params)  # 5 % denser at t
    band = np.asarray(model.search.band(pred.r_star, 2.0))
    rows = np.asarray(a.unknown)
    change = np.abs(np.asarray(a.rhs) - np.asarray(b.rhs))
    inside, beyond = rows & (band == 1.0), rows & (band == 0.0)
    assert inside.sum() > 50 and beyond.sum() > 50
    assert np.all(change[beyond] > 0)  # beyond the band the PND term acts as in single resolution
    if border_pnd == 0.0:
        np.testing.assert_array_equal(change[inside], 0.0)  # the source does not see n there
    else:
        assert np.all(change[inside] > 0)
