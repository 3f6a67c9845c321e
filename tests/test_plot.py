"""plot_result writes readable PNGs for a small synthetic result."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mpsjax.io import KIND_DUMMY, KIND_FLUID, KIND_WALL, ResultWriter
from mpsjax.metrics import load_lobovsky_sensor1, load_martin_moyce
from mpsjax.plot import plot_result

RHO, G, H, A, DX = 1000.0, 9.81, 0.3, 0.6, 0.05


def _particles() -> tuple[np.ndarray, np.ndarray]:
    """A 6 x 6 fluid block on a one-layer floor and left wall, plus a dummy layer below (~60 particles)."""
    fluid = [(DX * (i + 1), DX * (j + 1)) for i in range(6) for j in range(6)]
    wall = [(DX * i, 0.0) for i in range(10)] + [(0.0, DX * j) for j in range(1, 7)]
    dummy = [(DX * i, -DX) for i in range(-1, 10)]
    pos = np.array(fluid + wall + dummy)
    kind = np.array([KIND_FLUID] * len(fluid) + [KIND_WALL] * len(wall) + [KIND_DUMMY] * len(dummy))
    return pos, kind


def _write_result(path: Path) -> None:
    attrs = {"rho": RHO, "g": G, "particle_spacing": DX, "dt": 1e-3, "reference_height": H, "column_width": A}
    probes = {
        "P1": {
            "units": "Pa",
            "kind": "pressure",
            "reference": "lobovsky2014_H300_sensor1.csv",
            "position": [1.6, 0.003],
        },
        "front": {"units": "m", "kind": "surge_front"},
        "H1": {"units": "m", "kind": "water_level", "x": 0.3},
    }
    pos0, kind = _particles()
    rng = np.random.default_rng(0)
    with ResultWriter(path, attrs=attrs, config_yaml="case: synthetic\n", probes=probes, dim=2) as w:
        for k, t in enumerate(np.linspace(0.0, 1.2, 8)):
            pos = pos0.copy()
            fluid = kind == KIND_FLUID
            pos[fluid, 0] += 0.02 * k * pos[fluid, 1] / DX  # fluid leans to the right
            pressure = RHO * G * np.clip(0.35 - pos[:, 1], 0.0, None) * (kind != KIND_DUMMY)
            vel = np.zeros_like(pos)
            vel[fluid, 0] = 0.1 * k
            w.write_snapshot(t, pos, vel, pressure, kind, free_surface=pos[:, 1] > 0.28)
        # pressure probe: the experiment plus noise, in dimensional form
        tau_exp, cp_exp = load_lobovsky_sensor1()
        t = np.arange(0.0, 1.2, 1e-3)
        tau = t * np.sqrt(G / H)
        cp = np.interp(tau, tau_exp, cp_exp) + 0.05 * rng.standard_normal(t.size)
        z = A * np.interp(
            t * np.sqrt(2 * G / A), *load_martin_moyce("MM1952_n2eq2_a2.25in")["MM1952_n2eq2_a2.25in"]
        )
        for chunk in np.array_split(np.arange(t.size), 4):
            w.append_probes(
                t[chunk], {"P1": cp[chunk] * RHO * G * H, "front": z[chunk], "H1": 0.3 - 0.1 * t[chunk]}
            )
        td = np.arange(0.0, 1.2, 0.01)
        w.append_diagnostics(
            td, ppe_iterations=rng.integers(20, 60, td.size), ppe_residual=10 ** rng.uniform(-9, -7, td.size)
        )


def test_plot_result(tmp_path: Path) -> None:
    _write_result(tmp_path / "run")
    paths = plot_result(tmp_path / "run" / "result.h5", tmp_path / "fig", times=[0.0, 0.55, 1.19])
    names = sorted(p.name for p in paths)
    assert names == sorted(
        [
            "particles_t0.0000.png",
            "particles_t0.5143.png",
            "particles_t1.2000.png",
            "probe_P1.png",
            "probe_front.png",
            "probe_H1.png",
            "diagnostics.png",
        ]
    )
    for p in paths:
        assert p.parent == tmp_path / "fig"
        assert p.is_file() and p.stat().st_size > 5_000, p
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_result_defaults(tmp_path: Path) -> None:
    _write_result(tmp_path)
    paths = plot_result(tmp_path)  # a run directory; figures next to result.h5
    particles = [p for p in paths if p.name.startswith("particles_t")]
    assert len(particles) == 6  # ~6 evenly spaced snapshots out of 8
    assert all(p.parent == tmp_path for p in paths)


def test_plot_without_column_width(tmp_path: Path) -> None:
    attrs = {"rho": RHO, "g": G, "particle_spacing": DX, "dt": 1e-3, "reference_height": H}
    probes = {"front": {"units": "m", "kind": "surge_front"}, "P1": {"units": "Pa", "kind": "pressure"}}
    with ResultWriter(tmp_path, attrs=attrs, config_yaml="", probes=probes, dim=2) as w:
        w.append_probes(np.linspace(0, 0.1, 20), {"front": np.linspace(0.6, 0.8, 20), "P1": np.ones(20)})
    names = sorted(p.name for p in plot_result(tmp_path))
    assert names == ["probe_P1.png", "probe_front.png"]  # no snapshots, no diagnostics rows
