"""Where the water stands while P1 is scored: fluid volume along the tank and the depth at the impact wall.

    python experiments/wall_water.py --out DIR GROUP=RESULT.h5[,RESULT.h5...] [GROUP=...] [--window 3,5]

The P1 plateau of the Lobovsky dam break (tau in [3, 5]) is close to hydrostatic, so a model whose plateau sits
higher should hold more water at the wall. For every snapshot in the tau window this sums the fluid particles'
volume, spacing^2 per unit depth (a multiresolution coarse particle counts (2 l0)^2), in bins along x. It reports
the mean over the window of the volume per metre of tank in each bin, and the depth of the last `--strip` metres
before the wall at `--wall`. Depth / H is the hydrostatic Cp that water would give at the floor. Runs that
stopped before the window ends are left out. Writes DIR/wall_water.json (per run and per group) and
DIR/wall_water.png (the profile of each group, every run). With `--series`, each run and group also keeps the
profile of every snapshot in the window (`series_tau`, `volume_per_metre_series`), to see when two models part,
and the run-up at the wall (`runup_series`: the 99th percentile of the fluid's height in the wall strip, 0 where
the strip is dry).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from mpsjax.io import KIND_FLUID, read_result, read_snapshot


def _floats(text: str, name: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",")]
    except ValueError:
        raise SystemExit(f"wall_water: --{name} must be numbers separated by commas, got {text!r}") from None


def run_profile(path: str, edges: np.ndarray, window: tuple[float, float], wall: float, strip: float) -> dict:
    """Mean fluid volume per metre of tank in each x bin, and the wall strip's depth, over the tau window."""
    res = read_result(path)
    g, h = float(res.attrs["g"]), float(res.attrs["reference_height"])
    l0 = float(res.attrs["particle_spacing"])
    taus = res.snapshot_times * np.sqrt(g / h)
    keep = [(n, float(t)) for n, t in zip(res.snapshot_names, taus, strict=True) if window[0] <= t <= window[1]]
    pick = [n for n, _ in keep]
    out = {"result": path, "status": res.status, "snapshots": len(pick)}
    if res.status != "completed" or not pick:
        return out
    per_bin, depth, runup = [], [], []
    for name in pick:
        s = read_snapshot(path, name)
        fluid = s["kind"] == KIND_FLUID
        x = s["position"][fluid, 0]
        vol = (s["spacing"][fluid] if "spacing" in s else np.full(x.shape, l0)) ** 2
        counts, _ = np.histogram(x, edges, weights=vol)
        per_bin.append(counts / np.diff(edges))
        at_wall = (x > wall - strip) & (x <= wall)
        depth.append(float(np.sum(vol[at_wall])) / strip)
        runup.append(float(np.percentile(s["position"][fluid, 1][at_wall], 99)) if at_wall.any() else 0.0)
    out.update(volume_per_metre=np.mean(per_bin, axis=0).tolist(), wall_depth_m=float(np.mean(depth)),
               wall_depth_over_h=float(np.mean(depth)) / h,
               series_tau=[t for _, t in keep],
               volume_per_metre_series=np.asarray(per_bin).tolist(), runup_series=runup)
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--window", default="3,5", help="tau window, as in the P1 score")
    ap.add_argument("--wall", type=float, default=1.61, help="x of the impact wall (m)")
    ap.add_argument("--strip", type=float, default=0.05, help="width of the strip at the wall (m)")
    ap.add_argument("--edges", default="0,0.4,0.8,1.0,1.2,1.3,1.4,1.5,1.56,1.61", help="x bins (m)")
    ap.add_argument("--series", action="store_true", help="keep every snapshot's profile in the JSON")
    ap.add_argument("groups", nargs="+", help="GROUP=RESULT.h5[,RESULT.h5...]")
    args = ap.parse_args(argv)
    window = tuple(_floats(args.window, "window"))
    edges = np.array(_floats(args.edges, "edges"))
    if len(window) != 2 or not window[1] > window[0]:
        ap.error(f"--window: two increasing tau values, got {args.window!r}")
    if edges.size < 2 or np.any(np.diff(edges) <= 0):
        ap.error(f"--edges: at least two increasing x values, got {args.edges!r}")
    if not 0 < args.strip <= args.wall:
        ap.error(f"--strip: in (0, wall = {args.wall}], got {args.strip}")
    out = {"window_tau": list(window), "wall": args.wall, "strip": args.strip, "edges": edges.tolist(), "groups": {}}
    for spec in args.groups:
        name, _, paths = spec.partition("=")
        if not name or not paths:
            ap.error(f"groups: {spec!r} is not GROUP=RESULT.h5[,RESULT.h5...]")
        runs = [run_profile(p, edges, window, args.wall, args.strip) for p in paths.split(",")]
        done = [r for r in runs if "wall_depth_m" in r]
        group = {"runs": runs, "completed": len(done)}
        if done:
            group.update(wall_depth_m_mean=float(np.mean([r["wall_depth_m"] for r in done])),
                         volume_per_metre_mean=np.mean([r["volume_per_metre"] for r in done], axis=0).tolist())
            if args.series and all(r["series_tau"] == done[0]["series_tau"] for r in done):
                group.update(series_tau=done[0]["series_tau"],
                             volume_per_metre_series=np.mean([r["volume_per_metre_series"] for r in done],
                                                             axis=0).tolist(),
                             runup_series=np.mean([r["runup_series"] for r in done], axis=0).tolist())
        if not args.series:
            for r in runs:
                r.pop("series_tau", None)
                r.pop("volume_per_metre_series", None)
                r.pop("runup_series", None)
        out["groups"][name] = group
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "wall_water.json").write_text(json.dumps(out, indent=2))
    plot(out, args.out / "wall_water.png")
    json.dump({g: {k: v for k, v in d.items() if k not in ("runs", "volume_per_metre_series", "runup_series")}
               for g, d in out["groups"].items()}, sys.stdout, indent=2)
    print()
    return out


def plot(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.array(out["edges"])
    fig, ax = plt.subplots(figsize=(9, 4.5), constrained_layout=True)
    for (name, g), colour in zip(out["groups"].items(), ("tab:blue", "tab:orange", "tab:green", "tab:red"),
                                 strict=False):
        for k, r in enumerate(x for x in g["runs"] if "volume_per_metre" in x):
            label = f"{name}: wall strip {g['wall_depth_m_mean']:.3f} m deep" if k == 0 else None
            ax.stairs(r["volume_per_metre"], edges, color=colour, lw=1.0, alpha=0.8, label=label)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("fluid volume per metre of tank (m)")
    ax.set_title(f"mean over tau in [{out['window_tau'][0]}, {out['window_tau'][1]}]")
    ax.legend(fontsize=8)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
