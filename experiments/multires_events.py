"""Step-by-step events of a multiresolution run (issue 5 diagnosis): where a wall probe jumps, and why.

    python experiments/multires_events.py [--config configs/hydrostatic_multires.yaml] [--set KEY=VALUE ...]
        [--end 1.0] [--jump 0.03] [--out DIR]

Runs the case one jitted step at a time (not in scan chunks, so its rounding and hence the exact times of the
events differ slightly from `mpsjax run`) and reports every step at which the first pressure probe changes by more
than `--jump` x rho g H (reference_height) in one step: whether the border map was rebuilt at that step, how many
particles changed resolution, and the submerged fluid particle with the lowest n/n0 (more than 2 l0 from every
wall and 10 % of H under the surface level), with its PND split into real fine, real coarse and fictitious
neighbours, whether it is a simplified (block representative) particle, and its pressure; and the particle with the
largest PND jump still being blended in (`pnd_offset`), how far out of the fine box and with how many fictitious
neighbours. A step whose map overflowed is re-run with a re-allocated one. Writes DIR/multires_events.json with --out.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mpsjax import multires  # noqa: E402
from mpsjax.config import load_config  # noqa: E402
from mpsjax.geometry import FLUID  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import ChunkRunner, allocate_neighbors  # noqa: E402
from mpsjax.step import make_step, row_constants  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "hydrostatic_multires.yaml"))
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--end", type=float, default=1.0)
    ap.add_argument("--jump", type=float, default=0.03, help="probe change per step that counts, in rho g H")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args(argv)
    cfg = load_config(args.config, args.set + [f"time.end={args.end}"])
    if not cfg.multires.enabled:
        raise SystemExit("--config: multires.enabled must be true")
    if not cfg.probes.pressure:
        raise SystemExit("--config: needs a pressure probe (the first one is watched)")
    model, state, params = build_model(cfg)
    nbrs = allocate_neighbors(model, state)
    n0 = model.c_pnd.n0
    scale = cfg.fluid.density * cfg.fluid.gravity * cfg.reference_height
    margin, depth = 2 * 2 * cfg.particle_spacing, 0.1 * cfg.reference_height

    def views(mdl):  # fine slots, fluid slots and the PND weights of a model (a new one when its slots grew)
        re_pnd = row_constants(mdl).re_pnd
        return (mdl.search.n_fine, np.asarray(mdl.kind) == FLUID,
                jax.jit(lambda position, table: mdl.search.pairs(position, table).weight(re_pnd)))

    nf, fluid, weights = views(model)
    # an overflowed map is re-allocated and the step re-run, and the spare slots grow, as `mpsjax run` does
    runner = ChunkRunner(model, make=lambda mdl, _: make_step(mdl))
    events, last = [], None
    for _ in range(int(round(cfg.time.end / cfg.time.dt))):
        old, (state, nbrs, d) = runner(state, nbrs, params, 1)
        if runner.model is not model:
            model = runner.model
            nf, fluid, weights = views(model)
        probe = float(d.probes[0]) / scale
        jumped = last is not None and abs(probe - last) > args.jump
        last = probe
        if not jumped:
            continue
        x, act, p = np.asarray(state.position), np.asarray(state.active), np.asarray(state.pressure)
        w = np.asarray(weights(state.position, nbrs)) / n0
        nd = w.sum(axis=1)
        live = fluid & act
        level = x[live, 1].max()
        sub = (live & (x[:, 0] > model.lower[0] + margin) & (x[:, 0] < model.upper[0] - margin)
               & (x[:, 1] > margin) & (x[:, 1] < level - depth))
        i = int(np.nonzero(sub)[0][np.argmin(nd[sub])])
        j = np.asarray(nbrs.idx)[i]
        n = len(x)
        parts = multires.slot_kinds(j, nf, n, nbrs.parents.shape[0])
        ev = {"time": float(d.time), "probe": probe, "map_rebuilt": bool(jnp.any(nbrs.reference_position
                                                                                != old.reference_position)),
              "converted": int(d.converted), "lowest": {
                  "particle": i, "x": float(x[i, 0]), "y": float(x[i, 1]), "resolution": "fine" if i < nf else "coarse",
                  "simplified": bool(np.asarray(nbrs.simplified)[i]), "pnd": float(nd[i]), "pressure": float(p[i]),
                  **{k: float(w[i][v].sum()) for k, v in parts.items()}}}
        off = np.where(live, np.abs(np.asarray(nbrs.pnd_offset)), 0.0) / n0
        k = int(np.argmax(off))
        row_k = np.asarray(nbrs.idx)[k]
        out = float(multires._box_distances(jnp.asarray(x[k:k + 1]), jnp.asarray(model.search.lo),
                                            jnp.asarray(model.search.hi))[0][0])
        ev["largest_offset"] = {"particle": k, "x": float(x[k, 0]), "y": float(x[k, 1]),
                                "resolution": "fine" if k < nf else "coarse",
                                "offset": float(np.asarray(nbrs.pnd_offset)[k] / n0), "pnd": float(nd[k]),
                                "pressure": float(p[k]), "out_of_box_fine_spacings": float(out / cfg.particle_spacing),
                                "fictitious_neighbours": int(np.sum(multires.slot_kinds(
                                    row_k, nf, n, nbrs.parents.shape[0])["fictitious"]))}
        events.append(ev)
        lo, lg = ev["lowest"], ev["largest_offset"]
        print(f"t {ev['time']:.4f} s: probe {probe:.3f} rho g H, map {'rebuilt' if ev['map_rebuilt'] else 'kept'}, "
              f"{ev['converted']} converted; lowest n/n0 {lo['pnd']:.3f} ({lo['resolution']}"
              f"{', simplified' if lo['simplified'] else ''}) at ({lo['x']:.4f}, {lo['y']:.4f}) = fine {lo['fine']:.3f}"
              f" + coarse {lo['coarse']:.3f} + fictitious {lo['fictitious']:.3f}, P {lo['pressure']:.0f} Pa; largest "
              f"blended PND jump {lg['offset']:+.3f} n0 ({lg['resolution']}, {lg['out_of_box_fine_spacings']:.1f} fine "
              f"spacings out of the box, {lg['fictitious_neighbours']} fictitious neighbours, n/n0 {lg['pnd']:.3f}, "
              f"P {lg['pressure']:.0f} Pa)", flush=True)
    result = {"config": args.config, "set": args.set, "end": args.end, "jump": args.jump,
              "reallocations": runner.reallocations, "slot_growths": runner.growths, "events": events}
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "multires_events.json").write_text(json.dumps(result, indent=2))
    return result


if __name__ == "__main__":
    main()
