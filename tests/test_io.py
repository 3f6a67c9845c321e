"""Round trip, failure handling and XDMF index of mpsjax.io."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import numpy as np
import pytest

from mpsjax.io import ResultWriter, read_result, read_snapshot

ATTRS = {
    "rho": 1000.0,
    "g": 9.81,
    "particle_spacing": 0.01,
    "dt": 1.0e-4,
    "reference_height": 0.3,
    "column_width": 0.6,
    "n_particles": 40,
    "scheme": "mps-ecs",
    "gravity": [0.0, -9.81],
}
CONFIG = "case: dam_break\nparticle_spacing: 0.01\nsolver:\n  tol: 1.0e-8\n"
PROBES = {
    "P1": {
        "units": "Pa",
        "kind": "pressure",
        "reference": "lobovsky2014_H300_sensor1.csv",
        "position": [1.61, 0.003],
    },
    "front": {"units": "m", "kind": "surge_front"},
}


def _writer(path: Path, dim: int = 2) -> ResultWriter:
    return ResultWriter(path, attrs=ATTRS, config_yaml=CONFIG, probes=PROBES, dim=dim)


def _particles(rng: np.random.Generator, n: int = 40, dim: int = 2) -> dict[str, np.ndarray]:
    return {
        "position": rng.random((n, dim)),
        "velocity": rng.standard_normal((n, dim)),
        "pressure": rng.random(n) * 3000.0,
        "kind": rng.integers(0, 3, n),
    }


def test_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    t1, t2 = np.linspace(0.0, 0.1, 11), np.linspace(0.11, 0.2, 10)
    p1, p2 = rng.random(11), rng.random(10)
    f1, f2 = rng.random(11), rng.random(10)
    snaps = []
    with _writer(tmp_path) as w:
        assert w.path == tmp_path / "result.h5"
        w.append_probes(t1, {"P1": p1, "front": f1})
        w.append_probes(t2, {"P1": p2, "front": f2})
        w.append_diagnostics(
            np.array([0.0, 0.1]), ppe_iterations=np.array([12, 15]), ppe_residual=[1e-9, 2e-9]
        )
        # a series first seen later is back-filled; a missing core series gets the fill value
        w.append_diagnostics(np.array([0.2]), ppe_iterations=np.array([9]), dt_used=np.array([5e-5]))
        for k, t in enumerate((0.0, 0.05, 0.1)):
            s = _particles(rng)
            s["free_surface"] = rng.random(40) > 0.5
            s["pnd"] = rng.random(40)
            snaps.append((t, s))
            name = w.write_snapshot(t, **s)
            assert name == f"{k:06d}"
        w.set_status("completed", "done")

    res = read_result(tmp_path)  # a directory resolves to result.h5
    for key, value in ATTRS.items():
        np.testing.assert_equal(res.attrs[key], value)
    assert res.attrs["status"] == "completed" and res.attrs["message"] == "done"
    assert res.status == "completed"
    assert res.attrs["dim"] == 2
    assert res.config == CONFIG
    np.testing.assert_array_equal(res.probes["P1"][0], np.concatenate([t1, t2]))
    np.testing.assert_array_equal(res.probes["P1"][1], np.concatenate([p1, p2]))
    np.testing.assert_array_equal(res.probes["front"][1], np.concatenate([f1, f2]))
    assert res.probe_attrs["P1"]["units"] == "Pa"
    assert res.probe_attrs["P1"]["kind"] == "pressure"
    assert res.probe_attrs["P1"]["reference"] == "lobovsky2014_H300_sensor1.csv"
    np.testing.assert_array_equal(res.probe_attrs["P1"]["position"], [1.61, 0.003])
    assert res.probe_attrs["front"]["kind"] == "surge_front"
    d = res.diagnostics
    np.testing.assert_array_equal(d["time"], [0.0, 0.1, 0.2])
    np.testing.assert_array_equal(d["ppe_iterations"], [12, 15, 9])
    assert d["ppe_iterations"].dtype.kind == "i"
    np.testing.assert_array_equal(d["ppe_residual"], [1e-9, 2e-9, np.nan])
    np.testing.assert_array_equal(d["dt_used"], [np.nan, np.nan, 5e-5])
    np.testing.assert_array_equal(res.snapshot_times, [0.0, 0.05, 0.1])
    assert res.snapshot_names == ["000000", "000001", "000002"]

    for key in (1, "000001", "/snapshots/000001"):
        snap = read_snapshot(tmp_path / "result.h5", key)
        t, s = snaps[1]
        assert snap["time"] == t
        for field, value in s.items():
            np.testing.assert_array_equal(snap[field], value)
        assert snap["kind"].dtype == np.int8
        assert snap["free_surface"].dtype == bool
        assert "velocity3" not in snap
    np.testing.assert_array_equal(read_snapshot(tmp_path, -1)["pressure"], snaps[2][1]["pressure"])
    with pytest.raises(KeyError):
        read_snapshot(tmp_path, "000009")

    with h5py.File(tmp_path / "result.h5", "r") as f:
        ds = f["probes/P1/value"]
        assert ds.maxshape == (None,) and ds.chunks is not None and ds.dtype == np.float64
        assert f["snapshots/000000/kind"].dtype == np.int8
        assert f["snapshots/000000/free_surface"].dtype == np.int8
        np.testing.assert_array_equal(f["snapshots/000000/velocity3"][:, 2], 0.0)


def test_exception_marks_failed_and_keeps_data(tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    with pytest.raises(RuntimeError, match="diverged"), _writer(tmp_path / "run") as w:
        assert read_result(tmp_path / "run").status == "running"
        w.append_probes(np.arange(5.0), {"P1": np.arange(5.0) * 10})
        w.append_diagnostics(np.arange(5.0), ppe_iterations=np.arange(5), ppe_residual=np.ones(5))
        w.write_snapshot(0.0, **_particles(rng))
        raise RuntimeError("pressure diverged")
    assert w.closed
    res = read_result(tmp_path / "run" / "result.h5")
    assert res.status == "failed"
    assert "RuntimeError" in res.attrs["message"] and "diverged" in res.attrs["message"]
    np.testing.assert_array_equal(res.probes["P1"][1], np.arange(5.0) * 10)
    assert res.probes["front"][0].size == 0
    np.testing.assert_array_equal(res.diagnostics["ppe_iterations"], np.arange(5))
    assert res.snapshot_names == ["000000"]


def test_clean_exit_completes_and_readable_while_open(tmp_path: Path) -> None:
    with _writer(tmp_path) as w:
        w.append_probes([0.0, 1.0], {"front": [0.6, 0.7]})
        mid = read_result(tmp_path)  # readable mid-run (no HDF5 file lock held)
        np.testing.assert_array_equal(mid.probes["front"][1], [0.6, 0.7])
    assert read_result(tmp_path).status == "completed"
    w.close()  # idempotent


def test_validation(tmp_path: Path) -> None:
    bad = {k: v for k, v in ATTRS.items() if k != "dt"}
    with pytest.raises(ValueError, match="dt"):
        ResultWriter(tmp_path / "a", attrs=bad, config_yaml="", probes={}, dim=2)
    with pytest.raises(ValueError, match="reserved"):
        ResultWriter(tmp_path / "b", attrs={**ATTRS, "status": "x"}, config_yaml="", probes={}, dim=2)
    with _writer(tmp_path / "c") as w:
        with pytest.raises(KeyError):
            w.append_probes([0.0], {"nope": [1.0]})
        with pytest.raises(ValueError):
            w.append_probes([0.0, 1.0], {"P1": [1.0]})
        with pytest.raises(ValueError):
            w.write_snapshot(0.0, np.zeros((4, 3)), np.zeros((4, 2)), np.zeros(4), np.zeros(4))
        with pytest.raises(ValueError):
            w.write_snapshot(0.0, np.zeros((4, 2)), np.zeros((4, 2)), np.zeros(3), np.zeros(4))
        with pytest.raises(ValueError):
            w.set_status("exploded")
        # nothing half-written by the rejected calls
        assert w.file["probes/P1/time"].shape == (0,)
        assert len(w.file["snapshots"]) == 0


def _check_xdmf(xmf: Path, h5: Path, n_snapshots: int, dim: int) -> ET.Element:
    root = ET.parse(xmf).getroot()
    assert root.tag == "Xdmf"
    coll = root.find("Domain/Grid")
    assert coll is not None
    assert coll.get("GridType") == "Collection" and coll.get("CollectionType") == "Temporal"
    grids = coll.findall("Grid")
    assert len(grids) == n_snapshots
    with h5py.File(h5, "r", locking=False) as f:  # the writer may still hold the file open
        for grid in grids:
            time = float(grid.find("Time").get("Value"))
            assert f[f"snapshots/{grid.get('Name')}"].attrs["time"] == time
            assert grid.find("Topology").get("TopologyType") == "Polyvertex"
            assert grid.find("Geometry").get("GeometryType") == ("XY" if dim == 2 else "XYZ")
            items = grid.findall(".//DataItem")
            assert items
            for item in items:
                fname, dset = item.text.strip().split(":", 1)
                assert fname == h5.name  # relative reference, next to the xmf
                assert dset in f, dset
                dims = tuple(int(x) for x in item.get("Dimensions").split())
                assert dims == f[dset].shape
                assert int(item.get("Precision")) == f[dset].dtype.itemsize
            names = {a.get("Name"): a for a in grid.findall("Attribute")}
            assert {"pressure", "kind", "velocity"} <= set(names)
            vel = names["velocity"]
            assert vel.get("AttributeType") == "Vector"
            assert vel.find("DataItem").get("Dimensions").endswith(" 3")  # ParaView wants 3-vectors
    return root


@pytest.mark.parametrize("dim", [2, 3])
def test_xdmf_index(tmp_path: Path, dim: int) -> None:
    rng = np.random.default_rng(2)
    with _writer(tmp_path, dim=dim) as w:
        for t in (0.0, 0.02):
            s = _particles(rng, n=30, dim=dim)
            s["position"] = s["position"].astype(np.float32)
            w.write_snapshot(t, free_surface=rng.random(30) > 0.5, **s)
            _check_xdmf(tmp_path / "result.xmf", tmp_path / "result.h5", 1 if t == 0.0 else 2, dim)
    root = _check_xdmf(tmp_path / "result.xmf", tmp_path / "result.h5", 2, dim)
    first = root.find("Domain/Grid/Grid")
    assert "free_surface" in {a.get("Name") for a in first.findall("Attribute")}
    assert not list(tmp_path.glob("*.tmp"))
