"""Multiresolution near table (issue 5 / 6): the border map's short-range rows, and runs with and without them.

A file of its own so that the test runner's workers (one file each) run it beside `test_multires.py`.
"""

import numpy as np

from mpsjax.config import load_config


def test_the_near_table_of_the_border_map_holds_its_close_pairs_and_a_run_with_it_equals_one_without():
    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors, run

    sets = ["particle_spacing=0.01", "tank.length=0.4", "tank.height=0.24", "fluid.blocks=[[0.0, 0.0, 0.16, 0.12]]",
            "reference_height=0.12", "time.dt=5e-4", "time.end=0.2", "time.output_every=0.05", "probes.pressure=[]",
            "multires.enabled=true", "multires.fine_region=[0.2, -.inf, .inf, .inf]", "multires.spare=1.0",
            "multigrid.sweep_table=full"]  # the V-cycle's near-table sweeps need the near table: the same cycle both
    with_near = run(load_config(None, sets))
    without = run(load_config(None, [*sets, "neighbors.near_table=false"]))
    assert with_near.diagnostics["converted"].sum() > 0  # the front crossed the border: both resolutions flow
    p_a, p_b = np.asarray(with_near.state.pressure), np.asarray(without.state.pressure)
    assert np.max(np.abs(p_a - p_b)) <= 1e-9 * np.max(np.abs(p_b))
    np.testing.assert_allclose(np.asarray(with_near.state.position), np.asarray(without.state.position), rtol=0,
                               atol=1e-9 * 0.01)
    # the near rows: exactly the entries of the full rows within the near radius (+ skin) of their row, in order
    model = with_near.model
    search = model.search
    table = allocate_neighbors(model, with_near.state)
    assert table.near is not None and table.near.shape[1] < table.idx.shape[1]
    assert build_model(load_config(None, [*sets, "neighbors.near_table=false"]))[0].search.radius_near is None
    x = np.asarray(table.reference_position)
    par = np.asarray(table.parents)
    points = np.concatenate([x, 0.5 * (x[par[:, 0]] + x[par[:, 1]])])
    m = len(points)
    idx, near = np.asarray(table.idx), np.asarray(table.near)
    radius = np.where(np.arange(len(x)) < search.n_fine, search.radius_near, 2 * search.radius_near)
    rows = np.flatnonzero(np.asarray(table.reference_active))
    for i in rows:
        full = idx[i][idx[i] < m]
        close = full[np.sum((points[full] - x[i]) ** 2, axis=1) < radius[i] ** 2]
        np.testing.assert_array_equal(near[i][near[i] < m], close)
