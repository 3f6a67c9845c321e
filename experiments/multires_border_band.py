"""What the PPE sees near the resolution border of a multiresolution run, at one snapshot (issue 5 diagnosis).

    python experiments/multires_border_band.py RUN/result.h5 --config configs/dam_break_lobovsky_multires.yaml
        --time 0.6 [--depth 0.03] [--out DIR]

Rebuilds the run's model from its config, puts the snapshot's particles into the model's slots (fine fluid into
fine fluid slots, coarse into coarse; walls are the model's own), allocates the border map there and prints,
per 2 cm strip across the border and below `--depth`: the median n/n0 and neighbour count/count0 (the PPE's
free-surface inputs, at the snapshot positions), the fraction flagged free surface, the fraction with zero
pressure in the snapshot (surface or clamped negative) and the median pressure. Then, for the fine rows within
3 cm of the border with the lowest n/n0, where their PND comes from: real fine, real coarse and fictitious
neighbours (and the fictitious ones before their fade; `--fade` changes the fade window).
Writes DIR/multires_border_band.json with --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import h5py  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mpsjax import multires  # noqa: E402
from mpsjax.config import load_config  # noqa: E402
from mpsjax.geometry import FLUID  # noqa: E402
from mpsjax.kernel import weight  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.operators import neighbour_count, number_density  # noqa: E402
from mpsjax.simulate import allocate_neighbors  # noqa: E402
from mpsjax.step import row_constants  # noqa: E402


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result")
    ap.add_argument("--config", required=True)
    ap.add_argument("--time", type=float, default=0.6)
    ap.add_argument("--depth", type=float, default=0.03, help="only particles below this height, m")
    ap.add_argument("--strip", type=float, default=0.02, help="strip width, m")
    ap.add_argument("--worst", type=int, default=8)
    ap.add_argument("--fade", default=None, help="LO,HI: the fictitious fade window in fine spacings (default "
                    "multires.FADE), e.g. 0,0.01 for almost no fade")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--window", default=None, help="X0,X1,Y0,Y1: with --out, also draw this close-up (m) as "
                    "DIR/multires_border_closeup.png: fine and coarse particles coloured by n/n0, fictitious "
                    "ones as crosses sized by their fade factor")
    args = ap.parse_args(argv)
    if args.fade:
        multires.FADE = tuple(float(v) for v in args.fade.split(","))
    cfg = load_config(args.config, [])
    if not cfg.multires.enabled:
        raise SystemExit("--config: multires.enabled must be true")
    model, state, _ = build_model(cfg)
    with h5py.File(args.result) as f:
        names = sorted(f["snapshots"])
        times = np.array([f["snapshots"][n].attrs["time"] for n in names])
        g = f["snapshots"][names[int(np.argmin(np.abs(times - args.time)))]]
        t = float(g.attrs["time"])
        x, kind_h5, spacing, p_h5 = (g[k][:] for k in ("position", "kind", "spacing", "pressure"))
    nf, n = model.search.n_fine, len(model.kind)
    fine_slot = np.arange(n) < nf
    fluid_slot = model.kind == FLUID
    pos, act, pres = np.array(state.position), np.array(state.active), np.zeros(n)
    l_fine = cfg.particle_spacing
    for fine in (True, False):
        src = (kind_h5 == FLUID) & ((spacing < 1.5 * l_fine) == fine)
        slots = np.nonzero(fluid_slot & (fine_slot == fine))[0]
        if src.sum() > len(slots):
            raise SystemExit(f"{int(src.sum())} {'fine' if fine else 'coarse'} fluid particles, {len(slots)} slots")
        act[slots] = False
        use = slots[: src.sum()]
        pos[use], act[use], pres[use] = x[src], True, p_h5[src]
    st = dataclasses.replace(state, position=jnp.asarray(pos), active=jnp.asarray(act))
    table = allocate_neighbors(model, st)
    pairs = model.search.pairs(st.position, table)
    rows = row_constants(model)
    n0, count0 = model.c_pnd.n0, model.c_lap.count
    nd = np.asarray(number_density(pairs.weight(rows.re_pnd))) / n0
    cnt = np.asarray(neighbour_count(pairs, rows.re_lap)) / count0
    surf = np.asarray(model.is_surface(jnp.asarray(nd * n0), jnp.asarray(cnt * count0)))
    border = float(model.search.lo[0]) if np.isfinite(model.search.lo[0]) else float(model.search.hi[0])
    fluid = fluid_slot & act & (pos[:, 1] < args.depth)
    strips = []
    for x0 in np.arange(border - 6 * args.strip, border + 6 * args.strip - 1e-9, args.strip):
        m = fluid & (pos[:, 0] >= x0) & (pos[:, 0] < x0 + args.strip)
        if not m.any():
            continue
        strips.append({"x0": round(float(x0), 4), "n": int(m.sum()), "fine": float(np.mean(fine_slot[m])),
                       "pnd_median": float(np.median(nd[m])), "pnd_min": float(nd[m].min()),
                       "count_median": float(np.median(cnt[m])), "surface": float(np.mean(surf[m])),
                       "zero_pressure": float(np.mean(pres[m] == 0)), "pressure_median": float(np.median(pres[m]))})
        s = strips[-1]
        print(f"x {s['x0']:.3f}: {s['n']:3d} ({s['fine']:.0%} fine)  n/n0 {s['pnd_median']:.3f} (min "
              f"{s['pnd_min']:.3f})  count {s['count_median']:.3f}  surface {s['surface']:.2f}  P = 0 "
              f"{s['zero_pressure']:.2f}  P {s['pressure_median']:.0f} Pa")
    idx, w = np.asarray(pairs.idx), np.asarray(pairs.weight(rows.re_pnd))
    w_raw = np.asarray(weight(pairs.r, rows.re_pnd))  # before the fade
    n_fict = table.parents.shape[0]
    near = fluid & fine_slot & (np.abs(pos[:, 0] - border) < 1.5 * args.strip)
    worst = []
    for i in np.nonzero(near)[0][np.argsort(nd[near])][: args.worst]:
        j = idx[i]
        parts = multires.slot_kinds(j, nf, n, n_fict)
        row = {"x": float(pos[i, 0]), "y": float(pos[i, 1]), "pnd": float(nd[i]),
               **{k: float(w[i][v].sum() / n0) for k, v in parts.items()},
               "fictitious_unfaded": float(w_raw[i][parts["fictitious"]].sum() / n0)}
        worst.append(row)
        print(f"fine row at ({row['x']:.4f}, {row['y']:.4f}): n/n0 {row['pnd']:.3f} = fine {row['fine']:.3f} + coarse "
              f"{row['coarse']:.3f} + fictitious {row['fictitious']:.3f} (unfaded {row['fictitious_unfaded']:.3f})")
    result = {"result": args.result, "time": t, "fade": list(multires.FADE), "border_x": border, "depth": args.depth,
              "strips": strips, "lowest_fine_rows": worst}
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "multires_border_band.json").write_text(json.dumps(result, indent=2))
        if args.window:
            _closeup(args.out / "multires_border_closeup.png", [float(v) for v in args.window.split(",")], pos,
                     act & fluid_slot, fine_slot, nd, table, np.asarray(pairs.slot_factor()), idx, n, border, t)
    return result


def _closeup(path: Path, window: list[float], pos, fluid, fine_slot, nd, table, factor, idx, n, border, t) -> None:
    """Close-up of the border: fluid particles coloured by n/n0 (fine small, coarse large), fictitious crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    x0, x1, y0, y1 = window
    inside = (pos[:, 0] > x0) & (pos[:, 0] < x1) & (pos[:, 1] > y0) & (pos[:, 1] < y1)
    fig, ax = plt.subplots(figsize=(10, 10 * (y1 - y0) / (x1 - x0) + 1.2))
    for fine, size, mark in ((True, 40, "o"), (False, 160, "s")):
        m = fluid & inside & (fine_slot == fine)
        sc = ax.scatter(pos[m, 0], pos[m, 1], c=nd[m], s=size, marker=mark, cmap="coolwarm_r", vmin=0.7, vmax=1.1,
                        edgecolors="k", linewidths=0.5, label="fine" if fine else "coarse")
    used = np.asarray(table.fictitious)
    par = np.asarray(table.parents)
    fpos = 0.5 * (pos[par[:, 0]] + pos[par[:, 1]])
    fade = np.ones(len(used))  # a fictitious particle's fade factor, as its fine rows see it
    for f in np.nonzero(used)[0]:
        seen = idx == n + f
        if seen.any():
            fade[f] = factor[seen].max()
    m = used & (fpos[:, 0] > x0) & (fpos[:, 0] < x1) & (fpos[:, 1] > y0) & (fpos[:, 1] < y1)
    ax.scatter(fpos[m, 0], fpos[m, 1], marker="x", s=10 + 50 * fade[m], c="k", linewidths=1, label="fictitious")
    ax.axvline(border, color="g", lw=1, ls="--", label="border")
    ax.set(xlim=(x0, x1), ylim=(y0, y1), aspect="equal", xlabel="x [m]", ylabel="y [m]",
           title=f"t = {t:.3f} s: n/n0 at the border (crosses: fictitious, size = fade factor)")
    fig.colorbar(sc, ax=ax, label="n/n0", shrink=0.8)
    ax.legend(loc="upper right", fontsize=8)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)


if __name__ == "__main__":
    main()
