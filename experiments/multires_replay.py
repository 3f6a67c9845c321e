"""Replay a multiresolution run bit for bit to a step, then step by step: merges, close coarse pairs, fastest particle.

    python experiments/multires_replay.py --from-step 13200 --to-step 13377 [--config C] [--set KEY=VALUE ...]
        [--merge-clear 0] [--out DIR]

Runs the case in the scan chunks of `mpsjax run` (one per `time.output_every`, re-run on overflow as `simulate.run`
does), so its trajectory is the one of the run's result file on the same machine, to `--from-step`; then one step
per chunk to `--to-step` (a scan of one step computes what a step of a longer scan does: the max speeds match the
result file's to the last digit), printing at every step the resolution changes, the closest pair of coarse fluid
particles and, for a coarse particle made by a merge, its distance to the nearest other coarse one. At the end: the
fastest particle, its velocity and pressure before and after the last step, and its nearest neighbours.
`--merge-clear` replaces `multires.MERGE_CLEAR` (0: merges never wait, the code before 2026-12-22).
Writes DIR/multires_replay.json with --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

from mpsjax import multires  # noqa: E402
from mpsjax.config import load_config  # noqa: E402
from mpsjax.geometry import FLUID  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import ChunkRunner, _plan, _to_numpy, allocate_neighbors  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "hydrostatic_multires.yaml"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--from-step", type=int, required=True)
    ap.add_argument("--to-step", type=int, required=True)
    ap.add_argument("--merge-clear", type=float, default=None)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    if args.merge_clear is not None:
        multires.MERGE_CLEAR = args.merge_clear  # read when the step is traced, below
    cfg = load_config(args.config, args.set)
    if not cfg.multires.enabled:
        raise SystemExit("--config: multires.enabled must be true")
    n_total, per_chunk = _plan(cfg)
    if not 0 <= args.from_step < args.to_step <= n_total:
        raise SystemExit(f"--from-step / --to-step: need 0 <= from < to <= {n_total} (the run's steps)")
    model, state, params = build_model(cfg)
    nbrs = allocate_neighbors(model, state)
    nf, kind = model.search.n_fine, np.asarray(model.kind)
    runner = ChunkRunner(model)  # re-runs on overflow and grows the spare slots, as `mpsjax run` does
    done = 0

    def advance(n):
        nonlocal state, nbrs, done, nf, kind
        _, (state, nbrs, diags) = runner(state, nbrs, params, n, where=f"step {done}")
        nf, kind = runner.model.search.n_fine, np.asarray(runner.model.kind)  # the slots may have grown
        d = _to_numpy(diags, done)
        done += n
        return d

    while done + per_chunk <= args.from_step:
        advance(per_chunk)
    if done < args.from_step:
        advance(args.from_step - done)
    steps = []
    while done < args.to_step:
        was = np.asarray(state.active).copy()
        x_before, v_before, p_before = (np.asarray(a) for a in (state.position, state.velocity, state.pressure))
        d = advance(1)
        x, act, p = np.asarray(state.position), np.asarray(state.active), np.asarray(state.pressure)
        if len(was) != len(act):  # the spare slots grew at this step: its merges are not told apart
            was = act.copy()
        coarse = np.nonzero((np.arange(len(x)) >= nf) & act & (kind == FLUID))[0]
        dist, near = cKDTree(x[coarse]).query(x[coarse], k=2)
        j = int(np.argmin(dist[:, 1]))
        row = {"step": done - 1, "time": float(d["time"][0]), "converted": int(d["converted"][0]),
               "max_speed": float(d["max_speed"][0]), "closest_coarse_pair": [int(coarse[j]), int(coarse[near[j, 1]])],
               "closest_coarse_mm": float(dist[j, 1] * 1e3), "merged_into": []}
        for k in np.nonzero(act & ~was & (np.arange(len(x)) >= nf))[0]:
            gap = np.linalg.norm(x[coarse] - x[k], axis=1)
            gap[coarse == k] = np.inf
            row["merged_into"].append({"slot": int(k), "x": x[k].tolist(),
                                       "nearest_coarse": int(coarse[np.argmin(gap)]),
                                       "nearest_coarse_over_l_fine": float(gap.min() / cfg.particle_spacing)})
        steps.append(row)
        merges = "; ".join(f"merge into {m['slot']} at ({m['x'][0]:.4f}, {m['x'][1]:.4f}), "
                           f"{m['nearest_coarse_over_l_fine']:.3f} l0 from coarse {m['nearest_coarse']}"
                           for m in row["merged_into"])
        print(f"step {row['step']} t {row['time']:.4f} s: {row['converted']} converted, max speed "
              f"{row['max_speed']:.3f} m/s, closest coarse pair {row['closest_coarse_pair']} "
              f"{row['closest_coarse_mm']:.2f} mm{'; ' + merges if merges else ''}", flush=True)
    v = np.asarray(state.velocity)
    k = int(np.argmax(np.linalg.norm(v, axis=1)))
    order = np.argsort(np.linalg.norm(x - x[k], axis=1))[1:7]
    fastest = {"slot": int(k), "resolution": "fine" if k < nf else "coarse", "x_before": x_before[k].tolist(),
               "x_after": x[k].tolist(), "velocity_before": v_before[k].tolist(), "velocity_after": v[k].tolist(),
               "pressure_before": float(p_before[k]), "pressure_after": float(p[k]),
               "neighbours": [{"slot": int(i),
                               "distance_mm_before": float(np.linalg.norm(x_before[i] - x_before[k]) * 1e3),
                               "pressure_before": float(p_before[i]), "pressure_after": float(p[i])} for i in order]}
    print(f"fastest at the end: slot {k} ({fastest['resolution']}) at {x[k]}, velocity {v_before[k]} -> {v[k]} m/s, "
          f"P {p_before[k]:.0f} -> {p[k]:.0f} Pa; nearest: " + ", ".join(
              f"{nb['slot']} {nb['distance_mm_before']:.2f} mm P {nb['pressure_before']:.0f} -> "
              f"{nb['pressure_after']:.0f}" for nb in fastest["neighbours"][:3]))
    result = {"config": args.config, "set": args.set, "merge_clear": multires.MERGE_CLEAR, "steps": steps,
              "fastest_at_end": fastest}
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "multires_replay.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
