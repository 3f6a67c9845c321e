"""benchmarks/particle_order.py: a tank renumbered by cell is the same tank and flows the same."""

import jax
import numpy as np
from repo_scripts import load_script

import mpsjax  # noqa: F401
from mpsjax.config import load_config
from mpsjax.model import build_model
from mpsjax.simulate import allocate_neighbors
from mpsjax.step import make_chunk

L0 = 0.02


def _case():
    data = {"case": "dam", "particle_spacing": L0, "reference_height": 0.3,
            "tank": {"length": 0.8, "height": 0.4}, "fluid": {"blocks": [[0, 0, 0.3, 0.3]]},
            "time": {"dt": 1e-3, "end": 0.02},
            "probes": {"pressure": [{"name": "wall", "position": [0.8, 0.02]}]}}
    return load_config(data)


def test_cell_order_brings_a_rows_pairs_close_in_memory_and_a_renumbered_tank_flows_the_same():
    """Sorted by cell, the keys (column, row) never decrease and a table's pairs lie on average far fewer slots
    apart than fluid first; twenty steps of the renumbered tank give the built one's pressures and positions
    particle by particle, to rounding (sums over a row run in another order)."""
    po = load_script("benchmarks", "particle_order")
    cfg = _case()
    model, state, params = build_model(cfg)
    x = np.asarray(state.position)
    side = model.search.cutoff + model.search.skin
    order = po.cell_order(x, side)
    cell = np.floor((x[order] - x.min(axis=0)) / side).astype(int)
    assert np.all(np.diff(cell[:, 0] * (cell[:, 1].max() + 1) + cell[:, 1]) >= 0)
    assert not np.array_equal(order, np.arange(len(x)))
    renumbered, moved = po.permuted(cfg, state, order)
    np.testing.assert_array_equal(np.asarray(renumbered.kind), np.asarray(model.kind)[order])
    np.testing.assert_array_equal(np.asarray(moved.position), x[order])
    tables = {}
    out = {}
    for name, (m, s) in {"built": (model, state), "sorted": (renumbered, moved)}.items():
        nbrs = allocate_neighbors(m, s)
        tables[name] = po.memory_distance(nbrs, m.n_particles)
        new, _, diag = jax.jit(make_chunk(m, 20))(s, nbrs, params)
        assert not bool(np.any(np.asarray(diag.overflow)))
        out[name] = np.asarray(new.position), np.asarray(new.pressure)
    print(f"mean |i - j| of a pair: sorted {tables['sorted']:.0f}, fluid first {tables['built']:.0f} slots")
    assert tables["sorted"] < 0.5 * tables["built"]
    (xb, pb), (xs, ps) = out["built"], out["sorted"]
    scale = float(np.max(pb))
    assert scale > 100.0  # a column of water: kPa at the bottom
    gap = float(np.max(np.abs(ps - pb[order]))) / scale
    print(f"max |dp| / p_max = {gap:.2e}, max |dx| = {np.max(np.abs(xs - xb[order])) / L0:.2e} l0")
    assert gap < 1e-6
    assert float(np.max(np.abs(xs - xb[order]))) < 1e-6 * L0
