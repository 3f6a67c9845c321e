"""Martin & Moyce (1952) surge front: collapse of a column a wide and 2a high, Z = x/a against T = t sqrt(2g/a).

    python experiments/martin_moyce.py --out experiments/results/martin_moyce

Runs configs/martin_moyce.yaml (a = 0.1 m, l0 = 5 mm) and compares the front with every digitised series
(relative error |Z_num - Z_exp| / Z_exp at the experimental points inside the run). Writes
DIR/martin_moyce.json and DIR/probe_front.png.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mpsjax.config import load_config
from mpsjax.metrics import load_martin_moyce, surge_front_errors
from mpsjax.plot import plot_result
from mpsjax.simulate import run


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/martin_moyce.yaml")
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--out", default="experiments/results/martin_moyce")
    args = ap.parse_args()
    cfg = load_config(args.config, args.set)
    out = Path(args.out)
    res = run(cfg, out)
    a, g = cfg.column_width, cfg.fluid.gravity
    t = res.diagnostics["time"]
    T, Z = t * np.sqrt(2 * g / a), res.probes["front"] / a
    rows = {name: surge_front_errors(T, Z, te, ze) for name, (te, ze) in load_martin_moyce().items()}
    summary = {"l0": cfg.particle_spacing, "a": a, "dt": cfg.time.dt, "source": cfg.pressure.source,
               "series": rows, "max_error_all": max(r["max"] for r in rows.values()),
               "mean_error_all": float(np.mean([r["mean"] for r in rows.values()]))}
    (out / "martin_moyce.json").write_text(json.dumps(summary, indent=2))
    plot_result(res.path, out, times=[0.0, 0.1, 0.2, 0.3])
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
