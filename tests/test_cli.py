"""CLI round trip on a tiny hydrostatic tank: `mpsjax run` writes a valid result.h5 / result.xmf, `mpsjax plot` PNGs.

One successful and one failing run are shared by module-scoped fixtures (each run compiles its step once).
"""

from __future__ import annotations

import contextlib
import io
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml

from mpsjax.cli import main
from mpsjax.config import SOURCE_TERMS, load_config
from mpsjax.io import read_result, read_snapshot

HYDROSTATIC = Path(__file__).resolve().parent.parent / "configs" / "hydrostatic.yaml"
L0 = 0.05  # 0.5 x 0.6 m tank: 10 x 12 cells, 100 fluid particles
TINY = ["particle_spacing=0.05", "time.end=0.05", "time.dt=0.001", "time.output_every=0.01"]
N_STEPS, N_SNAPSHOTS = 50, 6  # initial state plus one per 0.01 s
# dt = 0.05 s at l0 = 0.05 m: the column falls through the floor within a few steps
BLOW_UP = ["particle_spacing=0.05", "time.dt=0.05", "time.end=0.5", "time.output_every=0.05"]


def _sets(overrides: list[str]) -> list[str]:
    return [a for ov in overrides for a in ("--set", ov)]


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tiny") / "run"
    rc = main(["run", str(HYDROSTATIC), *_sets(TINY), "--out", str(out), "--quiet"])
    return rc, out


@pytest.fixture(scope="module")
def failed_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("blow_up") / "run"
    err = io.StringIO()  # capsys is function-scoped: capture stderr by hand
    with contextlib.redirect_stderr(err):
        rc = main(["run", str(HYDROSTATIC), *_sets(BLOW_UP), "--out", str(out), "--quiet"])
    return rc, out, err.getvalue()


def test_run_succeeds(tiny_run):
    rc, out = tiny_run
    assert rc == 0
    assert (out / "result.h5").is_file()
    assert (out / "result.xmf").is_file()


def test_result_root_attributes(tiny_run):
    _, out = tiny_run
    with h5py.File(out / "result.h5", "r") as f:
        attrs = dict(f.attrs)
    for key in ("rho", "g", "particle_spacing", "dt", "config", "status"):
        assert key in attrs, key
    assert float(attrs["rho"]) == 997.0
    assert float(attrs["g"]) == pytest.approx(9.81)
    assert float(attrs["particle_spacing"]) == L0
    assert float(attrs["dt"]) == 0.001
    status = attrs["status"].decode() if isinstance(attrs["status"], bytes) else str(attrs["status"])
    assert status == "completed"
    text = attrs["config"].decode() if isinstance(attrs["config"], bytes) else str(attrs["config"])
    data = yaml.safe_load(text)
    assert data["particle_spacing"] == L0
    assert data["time"]["dt"] == 0.001 and data["time"]["end"] == 0.05
    # the stored config is the resolved one: it reloads to exactly the case that ran
    assert load_config(data) == load_config(HYDROSTATIC, TINY)


def test_result_probes(tiny_run):
    _, out = tiny_run
    with h5py.File(out / "result.h5", "r") as f:
        assert set(f["probes"]) == {"bottom", "side_mid", "level"}
        for name, g in f["probes"].items():
            assert "units" in g.attrs, name
            t, v = g["time"][()], g["value"][()]
            assert t.shape == v.shape == (N_STEPS,), name
            assert np.all(np.diff(t) > 0) and t[-1] == pytest.approx(0.05)
            assert np.all(np.isfinite(v)), name
        assert f["probes"]["bottom"].attrs["units"] == "Pa"
    res = read_result(out)
    assert set(res.probes) == {"bottom", "side_mid", "level"}


def test_result_diagnostics(tiny_run):
    _, out = tiny_run
    with h5py.File(out / "result.h5", "r") as f:
        dg = f["diagnostics"]
        t, its, resid = dg["time"][()], dg["ppe_iterations"][()], dg["ppe_residual"][()]
    assert t.shape == its.shape == resid.shape == (N_STEPS,)
    np.testing.assert_allclose(t, 0.001 * np.arange(1, N_STEPS + 1), rtol=0, atol=1e-9)
    assert np.all(its >= 1) and np.all(np.isfinite(resid))


def test_result_snapshots(tiny_run):
    _, out = tiny_run
    with h5py.File(out / "result.h5", "r") as f:
        names = sorted(f["snapshots"])
        assert names == [f"{i:06d}" for i in range(N_SNAPSHOTS)]
        times = []
        for name in names:
            g = f["snapshots"][name]
            times.append(float(g.attrs["time"]))
            pos, vel, p, kind = (g[k][()] for k in ("position", "velocity", "pressure", "kind"))
            n = pos.shape[0]
            assert pos.shape == (n, 2) and vel.shape == (n, 2) and p.shape == (n,) and kind.shape == (n,)
            assert set(np.unique(kind)) <= {0, 1, 2} and set(np.unique(kind)) == {0, 1, 2}
            assert np.all(np.isfinite(pos)) and np.all(np.isfinite(p))
        assert int((kind == 0).sum()) == 100  # 0.5 x 0.5 m of water at l0 = 0.05 m
    np.testing.assert_allclose(times, np.linspace(0.0, 0.05, N_SNAPSHOTS), atol=1e-9)


def test_result_xdmf(tiny_run):
    _, out = tiny_run
    root = ET.parse(out / "result.xmf").getroot()
    grids = root.findall("./Domain/Grid/Grid")
    assert len(grids) == N_SNAPSHOTS
    refs = [d.text for d in root.iter("DataItem")]
    assert refs and all(r.startswith("result.h5:/snapshots/") for r in refs)


def test_plot_writes_pngs(tiny_run, tmp_path, capsys):
    _, out = tiny_run
    figs = tmp_path / "figs"
    assert main(["plot", str(out / "result.h5"), "--out", str(figs)]) == 0
    pngs = sorted(figs.glob("*.png"))
    assert pngs
    names = {p.name for p in pngs}
    assert "diagnostics.png" in names and any(n.startswith("particles_") for n in names)
    for p in pngs:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", p
    printed = capsys.readouterr().out.split()
    assert sorted(Path(s).name for s in printed) == sorted(names)


def test_plot_missing_file(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "none.h5")]) == 2
    assert "none.h5" in capsys.readouterr().err


def test_invalid_config_returns_2(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["run", "--set", "pressure.source=X", "--out", str(out), "--quiet"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "pressure.source" in err
    assert all(name in err for name in SOURCE_TERMS)
    assert not (out / "result.h5").exists()


def test_malformed_override_returns_2(tmp_path, capsys):
    out = tmp_path / "out"
    assert main(["run", str(HYDROSTATIC), "--set", "time.dt", "--out", str(out), "--quiet"]) == 2
    assert "KEY=VALUE" in capsys.readouterr().err
    assert not out.exists()


def test_missing_config_file_returns_2(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.yaml"), "--out", str(tmp_path / "out"), "--quiet"]) == 2
    assert "nope.yaml" in capsys.readouterr().err


def test_tank_not_multiple_of_spacing_returns_2(tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["run", str(HYDROSTATIC), *_sets(TINY), "--set", "tank.length=0.525", "--out", str(out), "--quiet"])
    assert rc == 2
    assert "tank.length" in capsys.readouterr().err
    assert not (out / "result.h5").exists()


def test_failed_run_returns_1(failed_run):
    rc, out, err = failed_run
    assert rc == 1
    assert "simulation failed" in err
    assert re.search(r"step \d+", err), err
    assert str(out / "result.h5") in err


def test_failed_run_keeps_a_readable_result(failed_run):
    _, out, err = failed_run
    step = int(re.search(r"simulation failed: step (\d+)", err).group(1))
    assert 1 <= step < 10  # 10 steps to time.end
    res = read_result(out / "result.h5")
    assert res.status == "failed"
    assert f"step {step}" in str(res.attrs["message"])
    d = res.diagnostics
    # every step up to and including the failing one is recorded, nothing after it
    assert len(d["time"]) == len(d["ppe_iterations"]) == len(d["ppe_residual"]) == step
    np.testing.assert_allclose(d["time"], 0.05 * np.arange(1, step + 1), atol=1e-9)
    for t, v in res.probes.values():
        assert len(t) == len(v) == step
    # snapshots: the initial state and one per completed output interval before the failure
    assert res.snapshot_names == [f"{i:06d}" for i in range(step)]
    assert yaml.safe_load(res.config)["time"]["dt"] == 0.05
    assert not (out / "result.xmf.tmp").exists()


@pytest.mark.parametrize("form,shown", [(None, "map"), ("vmap", "vmap")])  # auto is map on one CPU device
def test_sweep_command_writes_a_summary_row_per_member(form, shown, tmp_path, capsys):
    out = tmp_path / "sweep"
    rc = main(["sweep", str(HYDROSTATIC), "--param", "pressure.c_s=1.5,3", *_sets(TINY), "--out", str(out),
               "--quiet", *([] if form is None else ["--vectorize", form])])
    assert rc == 0
    text = capsys.readouterr().out
    assert f"as one batched ({shown}) computation" in text and f"(batched ({shown})," in text
    rows = (out / "summary.csv").read_text().splitlines()
    assert rows[0].startswith("pressure.c_s,result,nrmsd,peak_cp,peak_tau,oscillation,wall_s")
    assert len(rows) == 3 and rows[1].startswith("1.5,00_pressure.c_s=1.5/result.h5,")
    for i, v in enumerate(["1.5", "3"]):
        res = read_result(out / f"0{i}_pressure.c_s={v}" / "result.h5")
        assert res.status == "completed" and len(res.probes["bottom"][0]) == N_STEPS


@pytest.mark.parametrize("param,message", [
    ("pressure.c_s", "KEY=V1,V2"),
    ("pressure.c_s=", "at least one value"),
    ("pressure.c_s=-1,2", "pressure.c_s"),
    ("time.dtt=1e-3", "dtt"),
])
def test_sweep_command_rejects_bad_parameters(param, message, tmp_path, capsys):
    rc = main(["sweep", str(HYDROSTATIC), "--param", param, *_sets(TINY), "--out", str(tmp_path / "s"), "--quiet"])
    assert rc == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "s").exists()


def test_sweep_command_refuses_to_batch_a_model_changing_key(tmp_path, capsys):
    rc = main(["sweep", str(HYDROSTATIC), "--param", "particle_spacing=0.05,0.1", "--batched", *_sets(TINY[1:]),
               "--out", str(tmp_path / "s"), "--quiet"])
    assert rc == 2 and "cannot be batched" in capsys.readouterr().err


def test_compile_cache_is_written_and_reused(tmp_path):
    """`--compile-cache DIR` keeps the compiled step on disk; a second run reads it and gives the same pressures."""
    import os
    import subprocess
    import sys

    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    pressures = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        cmd = [sys.executable, "-m", "mpsjax.cli", "--compile-cache", str(cache), "run", str(HYDROSTATIC),
               *_sets(TINY), "--out", str(out), "--quiet"]
        subprocess.run(cmd, check=True, env=env, capture_output=True, timeout=600)
        if k == 0:
            entries = sorted(p.name for p in cache.iterdir())
            assert entries, "no compiled program was written to the cache folder"
        pressures.append(read_snapshot(out / "result.h5", -1)["pressure"])
    assert sorted(p.name for p in cache.iterdir()) == entries  # the second run compiled nothing new worth keeping
    np.testing.assert_array_equal(pressures[0], pressures[1])


def test_done_line_names_each_table_capacity_after_re_allocations():
    from mpsjax.cli import _slots

    assert _slots({"row": 46, "run": 19, "near": 26}) == "46 a row, runs of 19, 26 near"
    assert _slots({"row": 40}) == "40 a row"  # a border map or jax-md table has rows alone
