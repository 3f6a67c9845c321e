"""experiments/wall_water.py: the fluid volume along the tank and the wall strip's depth over a tau window."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from repo_scripts import load_script

from mpsjax.io import KIND_FLUID, KIND_WALL, ResultWriter

G, H, L0 = 9.81, 0.3, 0.005


def _script():
    return load_script("experiments", "wall_water")


def _result(path: Path, snapshots: list[tuple[float, np.ndarray, np.ndarray, np.ndarray | None]],
            status: str = "completed") -> str:
    """A result.h5 with the given (tau, positions, kinds, spacings or None) snapshots."""
    attrs = {"rho": 997.0, "g": G, "particle_spacing": L0, "dt": 2.5e-4, "reference_height": H}
    with ResultWriter(path, attrs=attrs, config_yaml="case: synthetic\n", probes={}, dim=2) as w:
        for tau, pos, kind, spacing in snapshots:
            extra = {} if spacing is None else {"spacing": spacing}
            w.write_snapshot(tau / np.sqrt(G / H), pos, np.zeros_like(pos), np.zeros(len(pos)), kind, **extra)
        w.set_status(status)
    return str(path / "result.h5")


def _column(x0: float, x1: float, height: float, l0: float) -> np.ndarray:
    xs = np.arange(x0 + l0 / 2, x1, l0)
    ys = np.arange(l0 / 2, height, l0)
    return np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)


def test_wall_strip_depth_and_profile_count_each_particle_at_its_own_spacing(tmp_path: Path) -> None:
    # fine water 0.30 m deep in the last 5 cm, a wall particle there that must not count, and a coarse block
    # (2 l0 spacing) 0.10 m deep upstream; a second snapshot inside the window with 0.20 m at the wall; one outside
    fine_a, fine_b = _column(1.56, 1.61, 0.30, L0), _column(1.56, 1.61, 0.20, L0)
    coarse = _column(0.0, 0.4, 0.10, 2 * L0)
    def snap(fine: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos = np.vstack([fine, coarse, [[1.6, 0.0]]])
        kind = np.r_[np.full(len(fine) + len(coarse), KIND_FLUID), KIND_WALL]
        spacing = np.r_[np.full(len(fine), L0), np.full(len(coarse), 2 * L0), L0]
        return pos, kind, spacing
    late = _column(1.56, 1.61, 0.9, L0)  # after the window: must not count
    run = _result(tmp_path / "a", [(3.5, *snap(fine_a)), (4.5, *snap(fine_b)), (6.0, *snap(late))])
    stopped = _result(tmp_path / "b", [(3.5, *snap(fine_a))], status="failed")
    single = _result(tmp_path / "c", [(4.0, fine_a, np.full(len(fine_a), KIND_FLUID), None)])  # l0 from the attrs
    out = _script().main(["--out", str(tmp_path / "out"), "--edges", "0,0.4,1.56,1.61",
                          f"multi={run},{stopped}", f"single={single}"])
    multi = out["groups"]["multi"]
    assert multi["completed"] == 1 and multi["runs"][1]["status"] == "failed"
    assert "wall_depth_m" not in multi["runs"][1]
    assert multi["wall_depth_m_mean"] == pytest.approx(0.25, rel=1e-9)  # (0.30 + 0.20) / 2: the wall particle left out
    assert multi["runs"][0]["wall_depth_over_h"] == pytest.approx(0.25 / H, rel=1e-9)
    assert multi["volume_per_metre_mean"] == pytest.approx([0.10, 0.0, 0.25], rel=1e-9)
    assert out["groups"]["single"]["wall_depth_m_mean"] == pytest.approx(0.30, rel=1e-9)
    saved = json.loads((tmp_path / "out" / "wall_water.json").read_text())
    assert saved["groups"]["multi"]["runs"][0]["snapshots"] == 2
    assert "volume_per_metre_series" not in saved["groups"]["multi"]["runs"][0]
    # --series keeps each snapshot's profile, in time order, for the run and the group's mean
    series = _script().main(["--out", str(tmp_path / "s"), "--edges", "0,0.4,1.56,1.61", "--series", f"multi={run}"])
    g = series["groups"]["multi"]
    assert g["series_tau"] == pytest.approx([3.5, 4.5])
    assert np.allclose(g["volume_per_metre_series"], [[0.10, 0.0, 0.30], [0.10, 0.0, 0.20]])
    top_a, top_b = fine_a[:, 1].max(), fine_b[:, 1].max()  # the run-up: near the top row of each column
    assert top_a - L0 < g["runup_series"][0] <= top_a and top_b - L0 < g["runup_series"][1] <= top_b
    assert (tmp_path / "out" / "wall_water.png").stat().st_size > 0


def test_bad_options_are_refused_before_any_file_is_read(tmp_path: Path) -> None:
    mod = _script()
    with pytest.raises(SystemExit):
        mod.main(["--out", str(tmp_path), "--window", "5,3", "g=missing.h5"])
    with pytest.raises(SystemExit):
        mod.main(["--out", str(tmp_path), "--edges", "1,0.5", "g=missing.h5"])
    with pytest.raises(SystemExit, match="--window"):
        mod.main(["--out", str(tmp_path), "--window", "three,five", "g=missing.h5"])
