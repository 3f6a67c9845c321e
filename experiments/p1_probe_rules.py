"""Is the P1 bias a probe effect? Scores every scored pressure probe of one dam-break run, and the PND of the
water at the far wall's corner (issue 2, "done means" 2).

    mpsjax run experiments/results/dam_break_5mm_probe_methods_2026-12-25/case.yaml --out out/probe_rules
    python experiments/p1_probe_rules.py out/probe_rules/result.h5 --out DIR

The case file adds probes at P1's place with the other rules (`method: kernel`, the sensor's 8.37 mm
`size`), so the rules read one and the same flow. For each probe with reference data this script writes the
score of `experiments/score_result.py` (NRMSD, bias, low-pass NRMSD). For each snapshot from τ = 2.5 on it
also writes the mean n/n0 (PND within re_pnd, all particles counted) and the mean Cp of the fluid particles
with p > 0 within `--corner` m of the bottom corner of the far wall. A bias that stays when the probe rule
changes is in the flow, not in the probe. Writes DIR/p1_probe_rules.json and DIR/p1_probe_rules.png.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import yaml  # noqa: E402

from mpsjax.config import load_config  # noqa: E402
from mpsjax.geometry import FLUID  # noqa: E402
from mpsjax.io import Result, read_result, read_snapshot  # noqa: E402
from mpsjax.kernel import lattice_constants, weight  # noqa: E402
from mpsjax.metrics import load_lobovsky_sensor1  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from score_result import score  # noqa: E402


def corner_pnd(res: Result, corner: float, tau_from: float = 2.5) -> list[dict]:
    """Per snapshot from `tau_from`: mean n/n0 and Cp of the pressurised fluid within `corner` of the far corner
    (`res` from `read_result`; the snapshots are read from its file one at a time)."""
    cfg = load_config(yaml.safe_load(res.config))
    a = res.attrs
    l0, height, length = cfg.particle_spacing, cfg.reference_height, cfg.tank.length
    re = cfg.kernel.re_pnd * l0
    n0 = lattice_constants(cfg.kernel.re_pnd, l0, int(a.get("dim", 2))).n0
    scale = a["rho"] * a["g"] * height
    rows = []
    for name, t in zip(res.snapshot_names, res.snapshot_times, strict=True):
        tau = float(t * np.sqrt(a["g"] / height))
        if tau < tau_from:
            continue
        s = read_snapshot(res.path, name)
        x, p, kind = s["position"], s["pressure"], s["kind"]
        sel = np.flatnonzero((kind == FLUID) & (x[:, 0] > length - corner) & (x[:, 1] < corner) & (p > 0))
        if not len(sel):
            continue
        r = np.linalg.norm(x[sel, None, :] - x[None, :, :], axis=-1)
        w = np.asarray(weight(r, re))  # the particle itself (r = 0) and pairs beyond re give 0
        rows.append({"tau": tau, "particles": int(len(sel)), "pnd_over_n0": float(np.mean(w.sum(axis=1)) / n0),
                     "cp_mean": float(np.mean(p[sel]) / scale)})
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("result")
    ap.add_argument("--corner", type=float, default=0.1, help="side of the corner region, m")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args()
    res = read_result(args.result)
    scored = [n for n, pa in res.probe_attrs.items() if pa.get("reference")]
    if not scored:
        raise SystemExit(f"{args.result}: no pressure probe with reference data")
    out = {"result": args.result, "probes": {}, "corner_m": args.corner}
    for name in scored:
        s = score(args.result, name)
        out["probes"][name] = {"method": res.probe_attrs[name].get("method"), "size": res.probe_attrs[name].get("size"),
                               **{k: s[k] for k in ("nrmsd_range", "bias", "nrmsd_lowpass", "first_impact_tau")}}
    out["corner"] = corner_pnd(res, args.corner)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "p1_probe_rules.json").write_text(json.dumps(out, indent=2))

    a = res.attrs
    height = a["reference_height"]
    tau_e, cp_e = load_lobovsky_sensor1()
    fig, (ax, bx) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    ax.plot(tau_e, cp_e, "k", lw=1, label="Lobovský et al. (2014), sensor 1")
    for name in scored:
        t, p = res.probes[name]
        pa = out["probes"][name]
        ax.plot(t * np.sqrt(a["g"] / height), p / (a["rho"] * a["g"] * height), lw=0.7,
                label=f"{name}: {pa['method']}, size {pa['size']} m (NRMSD {pa['nrmsd_range']:.3f}, bias "
                      f"{pa['bias']:+.3f})")
    ax.axvspan(3, 5, color="0.92", zorder=0)
    ax.set(xlim=(2, 5.8), ylim=(-0.5, 4), ylabel="Cp = p/(ρgH)", title="one run, several probe rules at P1")
    ax.legend(fontsize=7)
    c = out["corner"]
    bx.plot([r["tau"] for r in c], [r["pnd_over_n0"] for r in c], "o-", ms=3)
    bx.axhline(1.0, color="0.5", lw=0.8)
    bx.set(xlabel="τ = t √(g/H)", ylabel="n/n0",
           title=f"pressurised fluid within {args.corner} m of the far bottom corner (snapshots)")
    fig.tight_layout()
    fig.savefig(args.out / "p1_probe_rules.png", dpi=120)
    print(json.dumps(out["probes"], indent=2))


if __name__ == "__main__":
    main()
