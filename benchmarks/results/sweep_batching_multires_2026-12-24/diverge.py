"""A 2-member `map` sweep of the multiresolution dam break against the single run at c_s = 2: where they part
(runs.md beside this file). Run from the repository root."""

import json

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)

from mpsjax.config import load_config  # noqa: E402
from mpsjax.simulate import run  # noqa: E402
from mpsjax.sweep import sweep  # noqa: E402

path = "configs/dam_break_lobovsky_multires.yaml"
over = ["time.end=0.5"]
res = sweep(path, "pressure.c_s", ["2", "2.5"], overrides=over, vectorize="map")
single = run(load_config(path, over + ["pressure.c_s=2"]))
m = res.members[0]
out = {"n_batch": m.n_particles, "n_single": single.model.n_particles, "realloc_single": single.reallocations,
       "growths_single": single.slot_growths}
for k in ("max_speed", "ppe_iterations", "converted"):
    a, b = np.asarray(m.diagnostics[k], float), np.asarray(single.diagnostics[k], float)
    n = min(len(a), len(b))
    d = np.abs(a[:n] - b[:n]) / np.maximum(np.abs(b[:n]), 1e-30)
    nz = np.nonzero(d > 0)[0]
    out[k] = {"len": [len(a), len(b)], "first_diff_step": int(nz[0]) if len(nz) else None,
              "rel_at_first": float(d[nz[0]]) if len(nz) else 0.0,
              "rel_by_100": [float(d[i:i+100].max()) for i in range(0, n, 100)]}
pa, pb = np.asarray(m.probes["P1"]), np.asarray(single.probes["P1"])
out["p1_max_diff"] = float(np.max(np.abs(pa - pb)))
out["p1_first_diff"] = int(np.nonzero(pa != pb)[0][0]) if np.any(pa != pb) else None
print(json.dumps(out, indent=1))
