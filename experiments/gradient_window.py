"""How far the gradient of the Cp loss can be trusted: AD derivative d loss/d c_s against central finite
differences at several relative steps h, for loss windows ending further and further into the dam break.

    python experiments/gradient_window.py --out experiments/results/gradient_window

Small dam break of the tests (0.12 x 0.24 m column, l0 = 10 mm, 786 particles), P-PND-DF, loss against the
case's own Cp at c_s = 2 evaluated at c_s = 3 (`--source O-PND --param pressure.gamma --true 0.01 --at 0.02`
for γ), probe at the bottom of the far wall (impact at τ ≈ 1.3) and
behind the column. Where the finite differences disagree among themselves the loss is rough on that scale
(free-surface flags switching, particle-level chaos) and no derivative, AD or FD, predicts it.
Writes DIR/gradient_window.json and a table on stdout.
"""

from __future__ import annotations

import argparse
import json
import platform
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax.calibrate import CalibrationError, CpData, make_objective
from mpsjax.config import load_config

CASE = {"case": "mini_dam", "particle_spacing": 0.01, "reference_height": 0.24,
        "tank": {"length": 0.4, "height": 0.6}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
        "time": {"dt": 5e-4, "end": 1.0, "output_every": 0.025},
        "pressure": {"source": "P-PND-DF", "tolerance": 1e-10},
        "probes": {"pressure": [{"name": "L", "position": [0.0, 0.01]}, {"name": "R", "position": [0.4, 0.01]}]}}
STEPS_H = (1e-2, 1e-3, 1e-4, 1e-5)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", default="L:0.2,0.6;L:0.2,1.2;R:1.0,1.6;R:1.0,2.5",
                    help="probe:tau0,tau1 windows separated by ';'")
    ap.add_argument("--source", default="P-PND-DF")
    ap.add_argument("--param", default="pressure.c_s")
    ap.add_argument("--true", type=float, default=2.0, help="value that makes the twin data")
    ap.add_argument("--at", type=float, default=3.0, help="value where the derivative is taken")
    ap.add_argument("--out", default="experiments/results/gradient_window")
    args = ap.parse_args()
    cfg = load_config(CASE, [f"pressure.source={args.source}"])
    key, x = args.param, args.at
    scale = np.sqrt(cfg.fluid.gravity / cfg.reference_height)
    rows = []
    for spec in args.windows.split(";"):
        probe, w = spec.split(":")
        window = tuple(float(v) for v in w.split(","))
        dummy = CpData.from_arrays(np.linspace(0, window[1] + 1, 100), np.zeros(100), window)
        _, t, cp = make_objective(cfg, [key], dummy, probe).value([args.true])
        obj = make_objective(cfg, [key], CpData.from_arrays(t * scale, cp, window), probe)
        loss, g = obj.value_and_grad([x])
        fds = {}
        for h in STEPS_H:
            e = x * h
            try:
                fds[h] = (obj.value([x + e])[0] - obj.value([x - e])[0]) / (2 * e)
            except CalibrationError as exc:  # a perturbed run that blows up is a result too
                print(f"{probe} tau {window} h={h:g}: {exc}", flush=True)
                fds[h] = float("nan")
        row = {"source": args.source, "param": key, "at": x,
               "probe": probe, "window": window, "steps": obj.n_steps, "loss": loss, "ad": float(g[0]),
               "fd": {str(h): v for h, v in fds.items()},
               "fd_rel_err": {str(h): abs(float(g[0]) - v) / abs(v) for h, v in fds.items()}}
        rows.append(row)
        print(f"{probe} tau {window}: {obj.n_steps} steps, AD {g[0]:+.4e}, FD "
              + ", ".join(f"h={h:g}: {v:+.4e}" for h, v in fds.items()), flush=True)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    name = "gradient_window.json" if key == "pressure.c_s" else f"gradient_window_{key.split('.')[-1]}.json"
    (out / name).write_text(json.dumps(
        {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
         "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
