"""Still water across a resolution border for 10 s (issue 5, time-domain check): bottom pressure on both sides,
stability, fluid volume and resolution changes.

    python experiments/multires_hydrostatic.py --out DIR [--end 10] [--set KEY=VALUE ...] [--rescore]

Runs configs/hydrostatic_multires.yaml (0.6 m x 0.5 m of water, fine 1 cm for x < 0.3 m, coarse 2 cm beyond)
into DIR/run/result.h5; `--rescore` only re-reads an existing one. Bottom pressure: each wall probe averaged over
the second half of the run, over rho g H (H = reference_height); `left_5pct_at_s` / `left_10pct_at_s`: the
first time after 0.2 s that a bottom probe leaves rho g H +- 5 % / 10 %. Fluid volume: sum of (each particle's
l0)^2 over the fluid particles of every snapshot. RMS fluid speed per snapshot within 6 fine spacings of the border
(x = fine_region x1) and beyond 12. Strays (multiresolution): fine fluid particles out of the fine box in each
snapshot, those more than 6 fine spacings out, and those more than 2 out with P = 0 below the top 3 spacings
(free surface inside the water); their last and largest counts, and per snapshot those and every fluid particle
with P = 0 there (`zero_pressure_snapshots`). Where the run recorded /diagnostics/converted: the one-step jumps of a
bottom probe over 0.05 rho g H and how many fall at a step with a conversion (`jumps*`, `jump_list`). Writes
DIR/multires_hydrostatic.json and DIR/multires_hydrostatic.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import h5py
import numpy as np

from mpsjax import multires
from mpsjax.config import load_config
from mpsjax.simulate import SimulationError, run

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--end", type=float, default=10.0)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--rescore", action="store_true", help="only re-read DIR/run/result.h5 (no run)")
    args = ap.parse_args(argv)
    cfg = load_config(ROOT / "configs" / "hydrostatic_multires.yaml", [f"time.end={args.end}"] + args.set)
    error, res = None, None
    if not args.rescore:
        try:
            res = run(cfg, args.out / "run")
            d, wall = res.diagnostics, res.wall_time
        except SimulationError as exc:
            error = str(exc)
    with h5py.File(args.out / "run" / "result.h5") as f:
        if args.rescore and f.attrs.get("status") == "failed":
            error = str(f.attrs.get("message"))
        t = f["probes/bottom_fine/time"][:]
        bottom = {k: f[f"probes/{k}/value"][:] for k in ("bottom_fine", "bottom_coarse")}
        levels = {k: f[f"probes/{k}/value"][:] for k in ("level_fine", "level_coarse")}
        vol, times, rms_near, rms_far = [], [], [], []
        strays = {"fine_out": [], "fine_out_beyond_6": [], "fine_out_zero_pressure": [], "zero_pressure_inside": []}
        border = cfg.multires.fine_region[2] if cfg.multires.enabled else 0.5 * cfg.tank.length
        for name in sorted(f["snapshots"]):
            g = f["snapshots"][name]
            fluid = g["kind"][:] == 0
            spacing = g["spacing"][:] if "spacing" in g else np.full(fluid.shape, cfg.particle_spacing)
            vol.append(float(np.sum(spacing[fluid] ** 2)))
            times.append(float(g.attrs["time"]))
            dist = np.abs(g["position"][:][:, 0] - border)
            speed2 = np.sum(g["velocity"][:] ** 2, axis=1)
            near, far = fluid & (dist < 6 * cfg.particle_spacing), fluid & (dist > 12 * cfg.particle_spacing)
            rms_near.append(float(np.sqrt(speed2[near].mean())) if near.any() else 0.0)
            rms_far.append(float(np.sqrt(speed2[far].mean())) if far.any() else 0.0)
            if cfg.multires.enabled:  # fine particles out of the fine box (waiting to merge, or alone)
                x, lf = g["position"][:], cfg.particle_spacing
                box = np.asarray(cfg.multires.fine_region, float)
                out = np.asarray(multires._box_distances(x, box[:2], box[2:])[0]) / lf
                fine_out = fluid & (spacing < 1.5 * lf) & (out > 0) & (x[:, 1] < cfg.tank.height)  # not parked
                strays["fine_out"].append(int(fine_out.sum()))
                strays["fine_out_beyond_6"].append(int(np.sum(fine_out & (out > 6))))
                below = (g["pressure"][:] <= 0) & (x[:, 1] < cfg.reference_height - 3 * lf) & (x[:, 1] > 0)
                strays["fine_out_zero_pressure"].append(int(np.sum(fine_out & (out > 2) & below)))
                strays["zero_pressure_inside"].append(int(np.sum(fluid & below)))  # any fluid particle, for comparison
        ms = f["diagnostics/max_speed"][:]
        converted = f["diagnostics/converted"][:] if "diagnostics/converted" in f else None
    depth = cfg.reference_height  # H, the still-water depth
    rgh = cfg.fluid.density * cfg.fluid.gravity * depth
    late = t >= t[-1] / 2
    out = {"end": float(t[-1]), "completed": error is None, "error": error,
           **{f"{k}_over_rho_g_H": float(v[late].mean() / rgh) for k, v in bottom.items()},
           **{f"{k}_std_over_mean": float(v[late].std() / v[late].mean()) for k, v in bottom.items()},
           **{f"{k}_over_H": float(v[late].mean() / depth) for k, v in levels.items()},
           "left_5pct_at_s": _stable_until(t, bottom, rgh, 0.05),
           "left_10pct_at_s": _stable_until(t, bottom, rgh, 0.10),
           **_excursions(t, bottom, rgh),
           **({} if converted is None else _jumps_at_conversions(t, bottom, rgh, converted)),
           "max_speed": float(ms.max()), "max_speed_late": float(ms[late].max()),
           "volume_change": float(vol[-1] / vol[0] - 1), "volume_max_change": float(np.max(np.abs(
               np.array(vol) / vol[0] - 1))),
           **{f"{k}_final": v[-1] for k, v in strays.items() if v},
           **{f"{k}_max": max(v) for k, v in strays.items() if v},
           **({"zero_pressure_snapshots": {k: v for k, v in strays.items() if k.endswith("zero_pressure")
                                           or k == "zero_pressure_inside"}} if strays["fine_out"] else {}),
           "snapshot_times": times, "rms_speed_near_border": rms_near, "rms_speed_far_from_border": rms_far}
    if res is not None:
        out.update(converted=int(d["converted"].sum()), wall_s=wall, reallocations=res.reallocations,
                   n_slots=res.model.n_particles,
                   ppe_iterations_mean=float(d["ppe_iterations"].mean()))
    elif (args.out / "multires_hydrostatic.json").exists():  # --rescore keeps what only the run knew
        old = json.loads((args.out / "multires_hydrostatic.json").read_text())
        out.update({k: old[k] for k in ("converted", "wall_s", "reallocations", "n_slots", "ppe_iterations_mean")
                    if k in old})
    (args.out / "multires_hydrostatic.json").write_text(json.dumps(out, indent=2))
    plot(t, bottom, rgh, times, vol, args.out / "multires_hydrostatic.png")
    json.dump(out, sys.stdout, indent=2)
    print()
    return out


def _stable_until(t: np.ndarray, bottom: dict, rgh: float, band: float, settle: float = 0.2) -> float:
    """First time after the start-up transient (t > settle s) that a bottom probe leaves rho g H +- band; the
    end time if none does."""
    off = np.zeros(len(t), bool)
    for v in bottom.values():
        off |= np.abs(v / rgh - 1.0) > band
    off &= t > settle
    return float(t[np.argmax(off)]) if off.any() else float(t[-1])


def _excursions(t: np.ndarray, bottom: dict, rgh: float, settle: float = 0.2) -> dict:
    """Steps after the start-up transient at which either bottom probe is off rho g H by more than 2, 5 and 10 %,
    and the extremes of p / rho g H over them: the one-step dips the means hide."""
    late = t > settle
    ratio = np.stack([v[late] / rgh for v in bottom.values()])
    off = np.abs(ratio - 1.0)
    return {"steps_after_settle": int(late.sum()), "steps_beyond_2pct": int(np.sum(np.any(off > 0.02, axis=0))),
            "steps_beyond_5pct": int(np.sum(np.any(off > 0.05, axis=0))),
            "steps_beyond_10pct": int(np.sum(np.any(off > 0.10, axis=0))),
            "min_over_rho_g_H": float(ratio.min()), "max_over_rho_g_H": float(ratio.max())}


def _jumps_at_conversions(t: np.ndarray, bottom: dict, rgh: float, converted: np.ndarray, jump: float = 0.05,
                          settle: float = 0.2) -> dict:
    """One-step moves of either bottom probe by more than `jump` rho g H after the start-up transient, lined up with
    /diagnostics/converted (a conversion acts on the pressure of its own step): how many, how many at a step with a
    conversion (and upward), the share of all steps with one, and the jumps themselves."""
    n = min(len(t), len(converted))
    ratio = np.stack([v[:n] / rgh for v in bottom.values()])
    step = np.zeros(n)
    step[1:] = np.diff(ratio, axis=1)[np.argmax(np.abs(np.diff(ratio, axis=1)), axis=0), np.arange(n - 1)]
    at = np.nonzero((np.abs(step) > jump) & (t[:n] > settle))[0]
    conv = converted[:n] > 0
    return {"jumps": int(len(at)), "jumps_at_a_conversion": int(conv[at].sum()),
            "jumps_at_a_conversion_upward": int(np.sum(conv[at] & (step[at] > 0))),
            "steps_with_a_conversion": float(conv[t[:n] > settle].mean()),
            "jump_list": [{"time": float(t[i]), "change": float(step[i]), "after": float(ratio[:, i].min()),
                           "converted": int(converted[i])} for i in at]}


def plot(t, bottom, rgh, times, vol, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(2, 1, figsize=(9, 6), sharex=True, constrained_layout=True)
    for k, v in bottom.items():
        a.plot(t, v / rgh, lw=0.6, label=k.replace("_", " "))
    a.axhline(1.0, color="k", lw=0.5)
    a.set_ylim(0.8, 1.2)
    a.set_ylabel("bottom pressure / rho g H")
    a.legend(fontsize=8)
    b.plot(times, np.array(vol) / vol[0] - 1, ".-")
    b.set_ylabel("fluid volume change")
    b.set_xlabel("t (s)")
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
