"""How tight must the PPE be? Pressure and velocity error of the PCG stopped at each tolerance, on real states.

    python benchmarks/ppe_tolerance.py RESULT.h5 --times 0.2,0.4,0.6 [--tols 1e-3,1e-4,1e-5,1e-6] \
        [--set KEY=VALUE ...] --out DIR

For each snapshot of a dam-break run (position, velocity and the last pressure as the warm start, exactly what
the step sees), one step's PPE is assembled with the current code and solved at each tolerance and at a
reference tolerance (1e-11). Reported per tolerance: PCG iterations, solve time (median of 3), the largest
pressure error over the unknowns and at the probes as a fraction of rho g H, and the largest change of the
corrected fluid velocity as a fraction of sqrt(g H). Writes DIR/ppe_tolerance.json and DIR/ppe_tolerance.md.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import numpy as np
from run import _timeit  # benchmarks/run.py: median wall time of a compiled call (this script's directory)

REFERENCE_TOL = 1e-11


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result", help="result.h5 of a run of the case (its snapshots are the states)")
    ap.add_argument("--times", default="0.2,0.4,0.6", help="snapshot times, s (nearest snapshot)")
    ap.add_argument("--tols", default="1e-3,3e-4,1e-4,3e-5,1e-5,1e-6")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()

    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from mpsjax.config import load_config
    from mpsjax.io import read_result, read_snapshot
    from mpsjax.model import ParticleState, build_model
    from mpsjax.step import make_substages

    res = read_result(args.result)
    l0 = float(res.attrs["particle_spacing"])
    dt = float(res.attrs["dt"])
    tols = [float(v) for v in args.tols.split(",")]
    base = [f"particle_spacing={l0!r}", f"time.dt={dt!r}", *args.set]
    stages = {}
    for tol in [REFERENCE_TOL, *tols]:
        cfg = load_config(None, [*base, f"pressure.tolerance={tol!r}", "pressure.max_iterations=5000"])
        model, _, params = build_model(cfg)
        st = make_substages(model)
        stages[tol] = (model, params, st, jax.jit(st.solve))
    model, params, st, _ = stages[REFERENCE_TOL]
    rho, g = float(params.density), float(params.gravity)
    height = float(model.cfg.reference_height)
    p_scale, u_scale = rho * g * height, float(np.sqrt(g * height))
    predict, prepare, correct = jax.jit(st.predict), jax.jit(st.prepare), jax.jit(st.correct)

    rows = []
    for t_req in [float(v) for v in args.times.split(",")]:
        k = int(np.argmin(np.abs(res.snapshot_times - t_req)))
        snap = read_snapshot(args.result, res.snapshot_names[k])
        state = ParticleState(position=jnp.asarray(snap["position"]), velocity=jnp.asarray(snap["velocity"]),
                              pressure=jnp.asarray(snap["pressure"]), time=jnp.asarray(snap["time"]),
                              step=jnp.asarray(0))
        nbrs0 = model.search.allocate(state.position)
        pred = predict(state, nbrs0, params)
        nbrs = model.search.allocate(pred.r_star)
        prob = prepare(state, pred, nbrs, params)
        p_ref, info_ref = stages[REFERENCE_TOL][3](state, prob)
        new_ref, diag_ref = correct(state, prob, p_ref, info_ref, nbrs, params)
        fluid = np.asarray(model.kind) == 0
        unknown = np.asarray(prob.unknown)
        for tol in tols:
            solve = stages[tol][3]
            p, info = solve(state, prob)
            new, diag = correct(state, prob, p, info, nbrs, params)
            dp = np.abs(np.asarray(p) - np.asarray(p_ref))[unknown]
            du = np.linalg.norm(np.asarray(new.velocity) - np.asarray(new_ref.velocity), axis=1)[fluid]
            pairs = zip(model.probes.names, diag.probes, diag_ref.probes, strict=True)
            probe_err = [abs(float(a) - float(b)) / p_scale for name, a, b in pairs if name.startswith("P")]
            rows.append({
                "time": float(snap["time"]), "tol": tol, "iterations": int(info.iterations),
                "residual": float(info.residual), "reference_iterations": int(info_ref.iterations),
                "solve_s": _timeit(solve, state, prob, repeat=3),
                "max_dp_over_rho_g_H": float(dp.max()) / p_scale,
                "rms_dp_over_rho_g_H": float(np.sqrt(np.mean(dp**2))) / p_scale,
                "max_probe_dp_over_rho_g_H": max(probe_err, default=float("nan")),
                "max_du_over_sqrt_gH": float(du.max()) / u_scale,
            })
            print(json.dumps(rows[-1]), flush=True)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    meta = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
            "result": str(args.result), "l0": l0, "dt": dt, "set": args.set, "reference_tol": REFERENCE_TOL,
            "n_particles": model.n_particles}
    (out / "ppe_tolerance.json").write_text(json.dumps({**meta, "rows": rows}, indent=2))
    cols = ["time", "tol", "iterations", "reference_iterations", "solve_s", "max_dp_over_rho_g_H",
            "rms_dp_over_rho_g_H", "max_probe_dp_over_rho_g_H", "max_du_over_sqrt_gH"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(f"{r[c]:.3g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    (out / "ppe_tolerance.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
