"""Boundary-value problem of the multiresolution PPE (report Fig. 7, issue 5 stage 2).

A 6.0 m x 2.0 m domain full of fluid, P = 0 on the top row, walls on the sides and the bottom, and a suction
region at the bottom left (a uniform sink in <lap P> = S, so P < 0 there). Solved once with single-resolution
fine MPS (CG) and once with the left half fine and the right half coarse (border map, GMRES); the pressure of
the fine half is compared particle by particle (the fine lattices coincide). Writes DIR/multires_bvp.json and
DIR/multires_bvp.png (both fields and their difference).

    python experiments/multires_bvp.py --out DIR [--l0 0.02]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from mpsjax.config import load_config  # noqa: E402
from mpsjax.geometry import DUMMY, FLUID  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import allocate_neighbors  # noqa: E402
from mpsjax.step import assemble_pressure, make_pressure_solve, near_sweeper, row_constants  # noqa: E402

LENGTH, HEIGHT, BORDER = 6.0, 2.0, 3.0
SUCTION = (0.0, 0.0, 1.0, 0.6)  # region of the sink, m
STRENGTH = 1.0e4  # S in <lap P> = S inside the region, Pa/m^2


def case(l0: float, multires: bool, preconditioner: str = "multigrid"):
    """The model of the domain (single fine, or fine left half / coarse right half)."""
    over = [f"pressure.preconditioner={preconditioner}", f"particle_spacing={l0}", f"tank.length={LENGTH}",
            f"tank.height={HEIGHT}",
            f"fluid.blocks=[[0.0, 0.0, {LENGTH}, {HEIGHT}]]", "probes.pressure=[]", "pressure.tolerance=1e-10",
            "pressure.max_iterations=20000"]
    if multires:
        over += ["multires.enabled=true", f"multires.fine_region=[-.inf, -.inf, {BORDER}, .inf]",
                 "multires.restart=50"]
    cfg = load_config(None, over)
    return build_model(cfg)


def solve(l0: float, multires: bool, preconditioner: str = "multigrid") -> dict:
    """Assemble the PPE exactly as the time step does and solve it; returns positions, pressure and counts."""
    model, state, _ = case(l0, multires, preconditioner)
    x = state.position
    t0 = time.perf_counter()
    table = allocate_neighbors(model, state)
    rows = row_constants(model)
    live = np.ones(model.n_particles, bool) if state.active is None else np.asarray(state.active)
    kind = np.where(live, np.asarray(model.kind), DUMMY)  # spare slots of the multiresolution model: out
    spacing = model.l0 * (np.ones(len(kind)) if model.scale is None else model.scale)
    pos = np.asarray(x)
    top = (kind == FLUID) & (pos[:, 1] > HEIGHT - spacing)  # the top row: P = 0
    unknown = jnp.asarray((kind != DUMMY) & ~top)
    near_pairs = getattr(model.search, "near_pairs", None)

    @jax.jit  # op by op, the assembly runs many small programs (most of the time of a small case)
    def assemble(y, t, u):
        """K, and the V-cycle's near-table sweep operator where the time step has one."""
        system = assemble_pressure(model, rows, model.search.pairs(y, t), t, u, jnp.asarray(0.0))[0]
        near = None if near_pairs is None else near_pairs(y, t)
        carrier_near = None if near is None else near.neighbour_values(jnp.asarray(model.kind) != DUMMY, fill=False)
        return system, near_sweeper(model, rows, near, carrier_near, system)

    system, sweeper = assemble(x, table, unknown)
    x0, y0, x1, y1 = SUCTION
    inside = (kind == FLUID) & (pos[:, 0] > x0) & (pos[:, 0] < x1) & (pos[:, 1] > y0) & (pos[:, 1] < y1)
    f = -jnp.asarray(np.where(inside, STRENGTH, 0.0))  # K = -lap: f = -S
    solve_ppe = make_pressure_solve(model)  # the time step's solver: CG or GMRES, with its preconditioner
    run = jax.jit(lambda s, w, b: solve_ppe(s, b, jnp.zeros_like(b), x, sweeper=w))
    p, info = run(system, sweeper, f)
    p.block_until_ready()
    return dict(pos=pos, p=np.asarray(p), kind=kind, fine=spacing == model.l0, n=int(live.sum()),
                n_fluid=int((kind == FLUID).sum()), iterations=int(info.iterations),
                residual=float(info.residual), converged=bool(info.converged),
                seconds=time.perf_counter() - t0, overflow=bool(table.did_buffer_overflow))


def compare(single: dict, multi: dict, l0: float) -> dict:
    """Relative L2 difference of the pressure of the fluid particles of the fine half (matched by position)."""
    def keys(pos):
        return [tuple(k) for k in np.round(pos / (0.5 * l0)).astype(np.int64)]

    half_s = (single["kind"] == FLUID) & (single["pos"][:, 0] < BORDER)
    half_m = (multi["kind"] == FLUID) & multi["fine"]
    where = {k: i for i, k in enumerate(keys(single["pos"]))}
    idx_m = np.where(half_m)[0]
    idx_s = np.array([where[k] for k in keys(multi["pos"][idx_m])])
    assert half_s.sum() == len(idx_m), "the fine halves must hold the same particles"
    ps, pm = single["p"][idx_s], multi["p"][idx_m]
    return {"rel_l2_fine_half": float(np.linalg.norm(pm - ps) / np.linalg.norm(ps)),
            "max_abs_diff_fine_half_over_max_p": float(np.max(np.abs(pm - ps)) / np.max(np.abs(ps))),
            "matched": (idx_s, idx_m)}


def plot(single: dict, multi: dict, match, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(10, 10.5), constrained_layout=True)
    vmin = min(single["p"].min(), multi["p"].min())
    for ax, r, title in ((axes[0], single, "single resolution (fine everywhere, CG)"),
                         (axes[1], multi, "multiresolution: fine left half, coarse right half (GMRES)")):
        m = r["kind"] == FLUID
        sc = ax.scatter(r["pos"][m, 0], r["pos"][m, 1], c=r["p"][m], s=2 if r is single else
                        np.where(r["fine"][m], 2, 8), cmap="viridis", vmin=vmin, vmax=0, edgecolors="none")
        ax.axvline(BORDER, color="r", lw=0.8) if r is multi else None
        ax.set_title(f"{title}: {r['n_fluid']} fluid particles", fontsize=10)
        ax.set_aspect("equal")
        fig.colorbar(sc, ax=ax, shrink=0.9, label="P (Pa)")
    idx_s, idx_m = match
    diff = multi["p"][idx_m] - single["p"][idx_s]
    sc = axes[2].scatter(single["pos"][idx_s, 0], single["pos"][idx_s, 1], c=diff, s=3, cmap="coolwarm",
                         vmin=-np.abs(diff).max(), vmax=np.abs(diff).max(), edgecolors="none")
    axes[2].set_xlim(0, LENGTH)
    axes[2].set_aspect("equal")
    axes[2].set_title("difference in the fine half, multiresolution - single (Pa)", fontsize=10)
    fig.colorbar(sc, ax=axes[2], shrink=0.9, label="dP (Pa)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--l0", type=float, default=0.02, help="fine particle spacing, m")
    ap.add_argument("--preconditioner", default="multigrid", choices=("multigrid", "jacobi"))
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    single = solve(args.l0, False, args.preconditioner)
    multi = solve(args.l0, True, args.preconditioner)
    cmp = compare(single, multi, args.l0)
    out = {"rel_l2_fine_half": cmp["rel_l2_fine_half"],
           "max_abs_diff_fine_half_over_max_p": cmp["max_abs_diff_fine_half_over_max_p"],
           "n_single": single["n"], "n_multi": multi["n"],
           "n_fluid_single": single["n_fluid"], "n_fluid_multi": multi["n_fluid"],
           "min_pressure_single": float(single["p"].min()), "min_pressure_multi": float(multi["p"].min()),
           "solver": {k: {"iterations": r["iterations"], "residual": r["residual"], "converged": r["converged"],
                          "seconds_with_compile": r["seconds"], "overflow": r["overflow"]}
                      for k, r in (("single_cg", single), ("multi_gmres", multi))},
           "setup": {"l0_fine": args.l0, "preconditioner": args.preconditioner,
                     "domain": [LENGTH, HEIGHT], "border_x": BORDER, "suction": SUCTION,
                     "strength": STRENGTH}}
    (args.out / "multires_bvp.json").write_text(json.dumps(out, indent=2))
    if not args.no_plot:
        plot(single, multi, cmp["matched"], args.out / "multires_bvp.png")
    json.dump(out, sys.stdout, indent=2)
    print()
    return out


if __name__ == "__main__":
    main()
