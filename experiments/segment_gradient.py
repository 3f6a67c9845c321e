"""Which derivative of the P1 Cp loss is usable over the report's window τ in [3, 5] of the Lobovsky dam break:
the whole-run derivative against finite differences, and the truncated-horizon ("segments") gradient against
the finite differences of its own segments and against the loss landscape.

    python experiments/segment_gradient.py --l0 0.01 --dt 2.5e-4 --out experiments/results/segment_gradient_l0_10mm

Loss: mean squared Cp error at P1 against Lobovsky et al. (2014) sensor 1 over the window (issue 4).
1. At --at (c_s): the whole-run forward-mode derivative and central differences of the loss at relative
   steps --fd-steps (each FD pair is two full runs).
2. At --at, for each horizon in --horizons: the segments gradient, and for the first horizon the central
   differences (relative step 1e-4) of every segment's share from its own start state.
3. For each c_s in --cs: loss, NRMSD and the segments gradient at the first horizon: does it point down the
   landscape the values trace?
Writes DIR/segment_gradient.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax.calibrate import CpData, make_objective
from mpsjax.config import load_config
from mpsjax.metrics import load_lobovsky_sensor1, nrmsd


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.01)
    ap.add_argument("--dt", type=float, default=2.5e-4)
    ap.add_argument("--window", default="3,5")
    ap.add_argument("--at", type=float, default=2.0)
    ap.add_argument("--fd-steps", default="1e-3,1e-4")
    ap.add_argument("--horizons", default="0.025,0.0125,0.1")
    ap.add_argument("--cs", default="1,4")
    ap.add_argument("--out", default="experiments/results/segment_gradient_l0_10mm")
    args = ap.parse_args()
    window = tuple(float(v) for v in args.window.split(","))
    tau_e, cp_e = load_lobovsky_sensor1()
    data = CpData.from_arrays(tau_e, cp_e, window)
    cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.dt={args.dt}", "pressure.source=P-PND-DF"])
    scale = np.sqrt(cfg.fluid.gravity / cfg.reference_height)
    horizons = [float(v) for v in args.horizons.split(",")]
    res: dict = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
                 "l0": args.l0, "dt": args.dt, "window": list(window), "at": args.at}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def save() -> None:
        (out / "segment_gradient.json").write_text(json.dumps(res, indent=2))

    t0 = time.perf_counter()
    fwd = make_objective(cfg, ["pressure.c_s"], data, "P1", mode="forward")
    loss, grad = fwd.value_and_grad([args.at])
    fd = {}
    for h in (float(v) for v in args.fd_steps.split(",")):
        lp, lm = fwd.value([args.at * (1 + h)])[0], fwd.value([args.at * (1 - h)])[0]
        fd[f"{h:g}"] = (lp - lm) / (2 * h * args.at)
    res["whole_run"] = {"loss": loss, "ad": float(grad[0]), "fd": fd, "steps": fwd.n_steps}
    print(f"whole run ({fwd.n_steps} steps): loss {loss:.5g}, AD {grad[0]:+.4g}, FD "
          + ", ".join(f"h={k}: {v:+.4g}" for k, v in fd.items()), flush=True)
    save()

    res["horizons"] = []
    for j, hz in enumerate(horizons):
        seg = make_objective(cfg, ["pressure.c_s"], data, "P1", mode="segments", horizon=hz)
        seg.keep_segment_states = j == 0
        loss, grad = seg.value_and_grad([args.at])
        row = {"horizon_s": hz, "steps_per_segment": seg.chunk_steps, "segments": len(seg.last_segments),
               "loss": loss, "grad": float(grad[0])}
        if j == 0:
            ad = np.array([s["grad"][0] for s in seg.last_segments])
            sfd = seg.segment_finite_differences(1e-4)[:, 0]
            row |= {"segment_ad": ad.tolist(), "segment_fd": sfd.tolist(), "segment_fd_sum": float(sfd.sum()),
                    "segment_max_rel_diff": float(np.max(np.abs(ad - sfd)) / np.max(np.abs(sfd))),
                    "segments_within_1pct": int(np.sum(np.abs(ad - sfd) <= 0.01 * np.abs(sfd)))}
        res["horizons"].append(row)
        print(f"horizon {hz:g} s ({seg.chunk_steps} steps, {row['segments']} segments): loss {loss:.5g}, "
              f"gradient {grad[0]:+.4g}" + (f", sum of segment FDs {row['segment_fd_sum']:+.4g} (largest "
                                             f"segment difference {row['segment_max_rel_diff']:.2%} of the largest)"
                                             if j == 0 else ""), flush=True)
        save()

    res["landscape"] = []
    seg = make_objective(cfg, ["pressure.c_s"], data, "P1", mode="segments", horizon=horizons[0])
    for c in sorted({args.at, *(float(v) for v in args.cs.split(",") if v)}):
        loss, grad = seg.value_and_grad([c])
        t, cp = seg.last_cp
        score = nrmsd(t * scale, cp, tau_e, cp_e, window)["range"]
        res["landscape"].append({"c_s": c, "loss": loss, "grad": float(grad[0]), "nrmsd": score})
        print(f"c_s = {c:g}: loss {loss:.5g}, NRMSD {score:.3f}, segments gradient {grad[0]:+.4g}", flush=True)
        save()
    res["wall_s"] = time.perf_counter() - t0
    save()
    print(f"wrote {out / 'segment_gradient.json'} ({res['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
