"""benchmarks/run.py: the per-size timing table other tools read (a small size, a few steps)."""

import json

from repo_scripts import load_script


def _load(script: str = "run"):
    return load_script("benchmarks", script)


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


def test_step_profile_attributes_kernels_to_their_source_lines(tmp_path):
    """The trace parser finds the kernels of a small jitted program and the lines of this file behind them."""
    import jax
    import jax.numpy as jnp

    prof = _load("profile_step")

    def step(x):
        y = jnp.sort(jnp.sin(x))  # a sort is a kernel of its own: this line must show up
        return jnp.cumsum(y[::-1]) * 3.0

    f = jax.jit(step)
    x = jnp.linspace(0.0, 1.0, 200_000)
    jax.block_until_ready(f(x))
    chains = prof.source_chains(f.lower(x).compile().as_text())
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        jax.block_until_ready(f(x))
    total, count = prof.kernel_times(tmp_path)
    here = [name for name in total if any(fn == "step" and file == "test_benchmark.py" for file, fn, _ in
                                          chains.get(name, []))]
    assert here and all(total[name] > 0 and count[name] >= 1 for name in here)
    line = step.__code__.co_firstlineno + 1
    assert any(name.startswith("sort") and chains[name][-1][1:] == ("step", line) for name in here)
