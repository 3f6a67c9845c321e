"""benchmarks/run.py: the per-size timing table other tools read (a small size, a few steps)."""

import importlib.util
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _load():
    spec = importlib.util.spec_from_file_location("bench_run", ROOT / "benchmarks" / "run.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_benchmark_writes_per_size_stage_times_and_the_limit_line(tmp_path):
    bench = _load()
    bench.main(["--out", str(tmp_path), "--sizes", "3000", "--warm", "2", "--steps", "3", "--repeat", "1"])
    result = json.loads((tmp_path / "benchmark.json").read_text())
    rows = result["sizes"]
    assert [(r["k"], r["n_particles"]) for r in rows] == [(1, 2661)]  # l0 = 10 mm is the closest to 3 000
    for r in rows:
        for key in ("step_s", "ppe_iterations_mean", "matvec_s", "neighbor_update_s", "neighbor_rebuild_s",
                    "predict_s", "prepare_s", "ppe_solve_s", "corrector_s", "io_per_step_s", "limit_s"):
            assert r[key] > 0, key
        assert abs(r["limit_s"] - (r["neighbor_rebuild_s"] + 30 * r["matvec_s"])) < 1e-12
        assert r["particle_steps_per_s"] == r["n_particles"] / r["step_s"]
    assert "| N |" in (tmp_path / "benchmark.md").read_text()
