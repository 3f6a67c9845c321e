"""Sweeps: a batched Δt sweep (vmap and map forms) equals the members run one by one; sharded equals unsharded;
l0 runs in sequence."""

import csv
import json
import os
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest

import mpsjax  # noqa: F401
from mpsjax.config import ConfigError, load_config
from mpsjax.io import read_result
from mpsjax.simulate import run
from mpsjax.sweep import SUMMARY_COLUMNS, resolve_vectorize, sweep

# a small dam break: 0.12 x 0.24 m column in a 0.4 m tank, the far-wall sensor is hit at t ~ 0.2 s
BASE = {"case": "mini_dam", "particle_spacing": 0.01, "reference_height": 0.24,
        "tank": {"length": 0.4, "height": 0.3}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
        "time": {"dt": 5e-4, "end": 0.25, "output_every": 0.025},
        "pressure": {"tolerance": 1e-8},
        # float64 sweeps: the iteration counts below are compared to float64 rounding. The float32 sweeps (the
        # default) round differently under vmap and moved 16 % of the steps' counts by one (CI at d99ea42)
        "multigrid": {"sweep_precision": "float64"},
        "probes": {"pressure": [{"name": "P", "position": [0.4, 0.01]}]}}
DTS = [4e-4, 5e-4, 1e-3]  # 4e-4: an output every 62 steps, 625 steps in all (a 5-step last chunk)


@pytest.fixture(scope="module", params=["map", "vmap"])
def dt_sweep(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"sweep_{request.param}")
    return out, sweep(BASE, "time.dt", DTS, out_dir=out, vectorize=request.param)


@pytest.fixture(scope="module")
def singles(tmp_path_factory):
    out = tmp_path_factory.mktemp("singles")
    return [run(load_config(BASE, [f"time.dt={dt}"]), out / f"{dt}") for dt in DTS]


def test_batched_dt_sweep_matches_runs_one_by_one(dt_sweep, singles):
    out, res = dt_sweep
    assert res.mode == "batched" and res.vectorize in ("map", "vmap")
    assert [m.status for m in res.members] == ["completed"] * len(DTS)
    for m, dt, single in zip(res.members, DTS, singles, strict=True):
        n = len(single.diagnostics["time"])
        assert n == int(round(0.25 / dt)) and len(m.diagnostics["time"]) == n  # smaller dt, more steps
        np.testing.assert_allclose(m.diagnostics["time"], single.diagnostics["time"], rtol=1e-12)
        p_b, p_s = m.probes["P"], single.probes["P"]
        assert np.max(p_s) > 1000.0  # the impact is inside the run, so the comparison means something
        assert np.max(np.abs(p_b - p_s)) <= 1e-6 * np.max(np.abs(p_s))  # the PPE tolerance is 1e-8
        # same file layout as `mpsjax run`: status, probes, diagnostics and snapshots at the same times
        rb, rs = read_result(m.path), read_result(single.path)
        assert rb.status == "completed"
        assert set(rb.probes) == set(rs.probes) and set(rb.diagnostics) == set(rs.diagnostics)
        np.testing.assert_allclose(rb.snapshot_times, rs.snapshot_times, rtol=1e-12)
        assert rb.attrs["dt"] == dt
        # each member reports its own PCG iterations, step by step, in both forms (not the batch's largest);
        # under vmap the last bits differ, so a step may end one iteration apart
        d_it = np.abs(m.diagnostics["ppe_iterations"] - single.diagnostics["ppe_iterations"])
        assert d_it.max() <= 1 and np.mean(d_it > 0) <= 0.01


def test_the_batched_form_is_map_on_one_cpu_device_and_vmap_otherwise():
    cpu, gpu = SimpleNamespace(platform="cpu"), SimpleNamespace(platform="gpu")
    assert resolve_vectorize("auto", [cpu]) == "map"
    assert resolve_vectorize("auto", [gpu]) == "vmap" and resolve_vectorize("auto", [cpu, cpu]) == "vmap"
    assert resolve_vectorize("vmap", [cpu]) == "vmap"
    with pytest.raises(ConfigError, match="'map' runs the members on one device"):
        resolve_vectorize("map", [cpu, cpu])
    with pytest.raises(ConfigError, match="vectorize: must be one of auto, vmap, map"):
        resolve_vectorize("pmap", [cpu])


def test_summary_has_one_row_per_member_with_scores(dt_sweep):
    out, res = dt_sweep
    fluid = load_config(BASE).fluid
    with open(out / "summary.csv") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        assert reader.fieldnames[:7] == ["time.dt", "result", "nrmsd", "peak_cp", "peak_tau", "oscillation",
                                         "wall_s"]
        assert set(SUMMARY_COLUMNS) <= set(reader.fieldnames)
    assert [float(r["time.dt"]) for r in rows] == DTS
    for r, m in zip(rows, res.members, strict=True):
        assert (out / r["result"]).is_file() and r["mode"] == "batched"
        peak = float(r["peak_cp"])
        assert peak == pytest.approx(np.max(m.probes["P"]) / (fluid.density * fluid.gravity * 0.24), rel=1e-5)
        assert 0.15 < float(r["peak_tau"]) * np.sqrt(0.24 / fluid.gravity) < 0.25
        assert float(r["dt_over_l0"]) == pytest.approx(float(r["time.dt"]) / 0.01)
        assert r["nrmsd"] == "nan"  # the mini case has no reference data
        assert float(r["wall_s"]) > 0


def test_particle_spacing_sweep_runs_one_after_another(tmp_path):
    base = dict(BASE, time={"dt": 1e-3, "end": 0.01, "output_every": 0.005})
    res = sweep(base, "particle_spacing", [0.02, 0.01], out_dir=tmp_path)
    assert res.mode == "sequential"
    assert [m.status for m in res.members] == ["completed", "completed"]
    assert res.members[0].n_particles < res.members[1].n_particles
    with open(tmp_path / "summary.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["mode"] for r in rows] == ["sequential"] * 2 and [int(r["steps"]) for r in rows] == [10, 10]


def test_a_failing_member_is_recorded_and_the_others_finish(tmp_path):
    # PPE limited to 3 iterations: the nearly incompressible member cannot converge and stops with a message;
    # the strongly compressible one is diagonally dominant and converges
    base = dict(BASE, time={"dt": 5e-4, "end": 0.02, "output_every": 0.005},
                pressure={"tolerance": 1e-6, "max_iterations": 3, "max_failed_steps": 2})
    res = sweep(base, "pressure.compressibility", [1e-2, 0.45e-9], out_dir=tmp_path)
    ok, bad = res.members
    assert ok.status == "completed" and bad.status == "failed"
    assert "PPE did not converge" in bad.message and "step 2" in bad.message
    assert read_result(bad.path).status == "failed" and read_result(ok.path).status == "completed"
    assert len(read_result(bad.path).probes["P"][0]) == 2  # everything up to the failing step is kept


def test_batched_neighbour_overflow_is_re_run_not_ignored():
    # a table 20 slots short (37 < 44 needed by the first positions) overflows at once; the batch grows every table
    # and re-runs the chunk, so the answers equal those of a roomy table
    # the roomy sweep starts with the table the tight one grows into, so that both run the same compiled chunk
    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors, grown_capacity

    base = dict(BASE, time={"dt": 5e-4, "end": 0.05, "output_every": 0.025})
    model, state, _ = build_model(load_config(base))
    first = allocate_neighbors(model, state, -20)
    grown = grown_capacity(0, first, int(first.did_buffer_overflow))  # what ran out grows
    tight = sweep(base, "pressure.c_s", [1.5, 3.0], extra_capacity=-20)
    roomy = sweep(base, "pressure.c_s", [1.5, 3.0], extra_capacity=grown)
    assert tight.reallocations >= 1 and roomy.reallocations == 0
    for a, b in zip(tight.members, roomy.members, strict=True):
        assert a.status == "completed"
        assert b.diagnostics["max_speed"][-1] > 0.5  # the column is collapsing: a non-trivial comparison
        np.testing.assert_allclose(a.diagnostics["max_speed"], b.diagnostics["max_speed"], rtol=1e-9)
        np.testing.assert_array_equal(a.diagnostics["n_surface"], b.diagnostics["n_surface"])


@pytest.mark.parametrize("key,values,match", [
    ("time.dt", [], "at least one value"),
    ("time.dt", [-1e-4], "time.dt"),
    ("time.dtt", [1e-4], "dtt"),
    ("pressure.source", ["X-PND"], "source"),
])
def test_bad_sweeps_are_rejected_before_any_compute(key, values, match, tmp_path):
    with pytest.raises(ConfigError, match=match):
        sweep(BASE, key, values, out_dir=tmp_path)
    assert not (tmp_path / "summary.csv").exists()


def test_a_model_changing_key_cannot_be_forced_batched(tmp_path):
    with pytest.raises(ConfigError, match="cannot be batched"):
        sweep(BASE, "particle_spacing", [0.02, 0.01], batched=True, out_dir=tmp_path)


SHARDED = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    import mpsjax
    from mpsjax.sweep import sweep
    base = json.loads(sys.argv[1])
    assert len(jax.devices()) == 2, jax.devices()
    vals = [1.5, 2.0, 3.0]  # 3 members on 2 devices: the batch is padded to 4
    sharded = sweep(base, "pressure.c_s", vals)
    plain = sweep(base, "pressure.c_s", vals, devices=jax.devices()[:1], vectorize="vmap")
    assert sharded.vectorize == "vmap", sharded.vectorize
    print(json.dumps({"devices": [sharded.devices, plain.devices],
                      "diff": [float(np.max(np.abs(a.probes["P"] - b.probes["P"])))
                               for a, b in zip(sharded.members, plain.members)],
                      "peak": [float(np.max(np.abs(b.probes["P"]))) for b in plain.members],
                      "spread": float(np.max(np.abs(plain.members[0].probes["P"] - plain.members[2].probes["P"]))),
                      "steps": [len(a.probes["P"]) for a in sharded.members]}))
""")


def test_sharded_batch_on_two_cpu_devices_equals_unsharded():
    # 0.08 s of the collapse, probed at the foot of the column (not the far wall, which the front reaches at 0.2 s):
    # the members' pressures differ there from the first steps, so equal answers are no accident
    base = dict(BASE, time={"dt": 5e-4, "end": 0.08, "output_every": 0.02},
                probes={"pressure": [{"name": "P", "position": [0.0, 0.01]}]})
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2")
    proc = subprocess.run([sys.executable, "-c", SHARDED, json.dumps(base)], env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["devices"] == [2, 1]
    assert out["steps"] == [160] * 3
    assert min(out["peak"]) > 1000.0
    assert out["spread"] > 100 * max(out["diff"])  # c_s moves the pressure far more than sharding does
    for diff, peak in zip(out["diff"], out["peak"], strict=True):
        assert diff <= 1e-6 * peak


def test_a_multires_sweep_sizes_its_border_map_without_the_spare_slots_and_matches_single_runs(tmp_path, monkeypatch):
    # before 2026-12-20 the batched sweep sized the border map with the parked spare slots counted as particles
    # (a 5 mm multiresolution dam-break sweep ran 8x slower than now); every member must equal its own run
    from pathlib import Path

    import mpsjax.sweep as sweep_module
    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors

    path = str(Path(__file__).resolve().parents[1] / "configs" / "hydrostatic_multires.yaml")
    over = ["particle_spacing=0.02", "tank.length=0.64", "fluid.blocks=[[0, 0, 0.64, 0.48]]",
            "multires.fine_region=[-.inf, -.inf, 0.32, .inf]", "time.dt=1e-3", "reference_height=0.48",
            "time.end=0.02", "time.output_every=0.01"]
    base = load_config(path, over)
    seen = []
    init = sweep_module._Batch.__init__

    def spy(self, model, state, nbrs, *rest):
        seen.append(nbrs)
        init(self, model, state, nbrs, *rest)

    monkeypatch.setattr(sweep_module._Batch, "__init__", spy)
    densities = [1000.0, 1000.0 * (1 + 1e-10)]
    res = sweep(base, "fluid.density", densities, out_dir=tmp_path / "sweep")
    assert res.mode == "batched" and [m.status for m in res.members] == ["completed"] * 2
    model, state, _ = build_model(base)
    assert not bool(np.all(np.asarray(state.active)))  # the model has parked spare slots
    assert seen[0].caps == allocate_neighbors(model, state).caps
    assert seen[0].caps != model.search.allocate(state.position).caps  # what counting the spare slots gives
    single = run(load_config(path, over + ["fluid.density=1000.0"]), tmp_path / "one")  # the members are 1e-10 apart
    for m in res.members:
        np.testing.assert_allclose(m.diagnostics["max_speed"], single.diagnostics["max_speed"], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(m.diagnostics["n_surface"], single.diagnostics["n_surface"])
