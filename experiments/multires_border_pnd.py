"""Border PND check of the multiresolution map (report Fig. 6, issue 5 stage 1).

A fine lattice (x < border) next to a coarse one (2 l0), regular and randomly perturbed. The PND of the particles
whose kernel reaches across the border, computed with the border map (coarse rows: coarse + simplified fine;
fine rows: fine + coarse + fictitious), is compared with n0 of a full lattice (6.54 for re = 2.1 l0). For contrast
the same PND without the map (every real particle within the row's radius) and the interior error of the same
perturbation. Writes DIR/multires_border_pnd.json and DIR/multires_border_pnd.png.

    python experiments/multires_border_pnd.py --out DIR [--perturb 0.05]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mpsjax.geometry import two_resolution_block  # noqa: E402
from mpsjax.kernel import lattice_constants, weight  # noqa: E402
from mpsjax.multires import BorderMapping  # noqa: E402
from mpsjax.operators import number_density  # noqa: E402

L0, LENGTH, HEIGHT, BORDER, RE = 0.01, 0.8, 0.4, 0.4, 2.1


def border_pnd(perturb: float, seed: int = 0) -> dict:
    """PND / n0 of every particle with the border map and without it, and the masks of the regions."""
    pos, nf = two_resolution_block(LENGTH, HEIGHT, BORDER, L0, perturb=perturb, seed=seed)
    n = len(pos)
    mapping = BorderMapping.create(pos.min(0) - L0, pos.max(0) + L0, lo=np.array([-np.inf, -np.inf]),
                                   hi=np.array([BORDER, np.inf]), l_fine=L0, n_fine=nf, n_particles=n,
                                   re_max=3.1, skin=0.0, capacity_multiplier=1.3)
    x = jnp.asarray(pos)
    table = mapping.allocate(x)
    pairs = mapping.pairs(x, table)
    spacing = L0 * mapping.scale
    n0 = lattice_constants(RE, 1.0).n0
    mapped = np.asarray(number_density(pairs.weight(jnp.asarray(RE * spacing)[:, None]))) / n0
    d = np.sqrt(((pos[:, None, :] - pos[None, :, :]) ** 2).sum(-1))  # without the map: every real particle
    plain = np.asarray(weight(jnp.asarray(d), jnp.asarray(RE * spacing)[:, None])).sum(1) / n0
    fine = np.arange(n) < nf
    margin = RE * 2 * L0 + 2 * L0
    inner = ((pos[:, 0] > margin) & (pos[:, 0] < LENGTH - margin) & (pos[:, 1] > margin)
             & (pos[:, 1] < HEIGHT - margin))
    reach = np.abs(pos[:, 0] - BORDER) < RE * spacing + 0.5 * spacing  # kernel crosses the border
    fpos = np.asarray(0.5 * (x[table.parents[:, 0]] + x[table.parents[:, 1]]))[np.asarray(table.fictitious)]
    return dict(pos=pos, fine=fine, inner=inner, near=inner & reach, far=inner & ~reach, mapped=mapped,
                plain=plain, simplified=np.asarray(table.simplified), fictitious=fpos,
                overflow=bool(table.did_buffer_overflow))


def summary(r: dict) -> dict:
    def err(values, mask):
        return float(np.max(np.abs(values[mask] - 1.0))) if mask.any() else float("nan")

    nf, nc = r["near"] & r["fine"], r["near"] & ~r["fine"]
    return {
        "max_rel_error_fine": err(r["mapped"], nf), "max_rel_error_coarse": err(r["mapped"], nc),
        "mean_rel_error_fine": float(np.mean(np.abs(r["mapped"][nf] - 1))),
        "mean_rel_error_coarse": float(np.mean(np.abs(r["mapped"][nc] - 1))),
        "interior_max_rel_error_fine": err(r["mapped"], r["far"] & r["fine"]),
        "interior_max_rel_error_coarse": err(r["mapped"], r["far"] & ~r["fine"]),
        "without_map_pnd_range_fine": [float(r["plain"][nf].min()), float(r["plain"][nf].max())],
        "without_map_pnd_range_coarse": [float(r["plain"][nc].min()), float(r["plain"][nc].max())],
        "n_near_fine": int(nf.sum()), "n_near_coarse": int(nc.sum()),
        "n_simplified": int(r["simplified"].sum()), "n_fictitious": int(len(r["fictitious"])),
        "overflow": r["overflow"],
    }


def plot(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(11, 8.5), constrained_layout=True)
    window = (BORDER - 0.1, BORDER + 0.1, 0.1, 0.3)
    for row, (name, r) in enumerate(results.items()):
        pos, fine = r["pos"], r["fine"]
        for col, side in enumerate(("coarse", "fine")):
            ax = axes[row, col]
            rows = ~fine if side == "coarse" else fine
            seen = (~fine | r["simplified"]) if side == "coarse" else np.ones(len(pos), bool)
            sc = ax.scatter(pos[rows, 0], pos[rows, 1], c=r["mapped"][rows], cmap="viridis", vmin=0.9, vmax=1.1,
                            s=28 if side == "coarse" else 10, edgecolors="none")
            if side == "coarse":  # simplified fine particles in white, the rest faint
                ax.scatter(pos[fine & ~seen, 0], pos[fine & ~seen, 1], s=4, c="0.85")
                ax.scatter(pos[r["simplified"], 0], pos[r["simplified"], 1], s=10, c="white", edgecolors="k",
                           linewidths=0.4)
            else:  # coarse reference particles in pink, fictitious particles in white
                ax.scatter(pos[~fine, 0], pos[~fine, 1], s=28, c="hotpink", edgecolors="none")
                fp = r["fictitious"]
                ax.scatter(fp[:, 0], fp[:, 1], s=10, c="white", edgecolors="k", linewidths=0.4)
            ax.axvline(BORDER, color="r", lw=0.8)
            ax.set_xlim(window[0], window[1])
            ax.set_ylim(window[2], window[3])
            ax.set_aspect("equal")
            seen_by = "coarse + simplified (white)" if side == "coarse" else "fine + coarse (pink) + fictitious (white)"
            ax.set_title(f"{name}: PND/n0 of {side} rows, seeing {seen_by}", fontsize=9)
            fig.colorbar(sc, ax=ax, shrink=0.8, label="n / n0")
    fig.savefig(path, dpi=130)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--perturb", type=float, default=0.05, help="random offset amplitude, in each particle's l0")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    raw = {"regular": border_pnd(0.0), "perturbed": border_pnd(args.perturb, args.seed)}
    out = {k: summary(v) for k, v in raw.items()}
    out["perturbed"]["perturb"] = args.perturb
    out["setup"] = {"l0_fine": L0, "l0_coarse": 2 * L0, "re_pnd": RE, "n0": lattice_constants(RE, 1.0).n0,
                    "block": [LENGTH, HEIGHT], "border_x": BORDER}
    (args.out / "multires_border_pnd.json").write_text(json.dumps(out, indent=2))
    plot(raw, args.out / "multires_border_pnd.png")
    json.dump(out, sys.stdout, indent=2)
    print()
    return out


if __name__ == "__main__":
    main()
