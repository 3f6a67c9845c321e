"""What a calibration objective compiles, before/after a change, in one process: `mpsjax.calibrate` of the working
tree against the module at a git revision (--rev), on the twin experiment of `tests/test_calibrate.py` (the small
dam break, P-PND-DF, c_s, tau in [0.2, 0.6]: 189 steps).

    python benchmarks/calibration_compiles.py --rev 14476af --rounds 2

Each round, for each variant: the twin (an objective with dummy data makes the data, a second one fits it), a first
value_and_grad, four more, and then a value of the fitted objective. The session's persistent compile cache (a fresh
temporary folder) serves every program that an earlier objective compiled with the same text, so a variant whose
run does not depend on the data compiles once per case; one whose run holds the data as constants compiles again for
each data set. Prints seconds per stage, the loss and the gradient of each variant (equal to rounding when the
change keeps the arithmetic).
"""

from __future__ import annotations

import argparse
import platform
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from ab_revision import load_revision  # noqa: E402

import mpsjax.calibrate as current  # noqa: E402
from mpsjax.config import load_config  # noqa: E402

CASE = {"case": "mini_dam", "particle_spacing": 0.01, "reference_height": 0.24,
        "tank": {"length": 0.4, "height": 0.3}, "fluid": {"blocks": [[0, 0, 0.12, 0.24]]},
        "time": {"dt": 5e-4, "end": 0.25, "output_every": 0.025}, "pressure": {"tolerance": 1e-10},
        "probes": {"pressure": [{"name": "L", "position": [0.0, 0.01]}]}}
WINDOW = (0.2, 0.6)


def twin(mod, source: str = "P-PND-DF", key: str = "pressure.c_s", true: float = 2.0):
    """The objective whose data are the case's own Cp at key = true (made by an objective with dummy data)."""
    cfg = load_config(CASE, [f"pressure.source={source}"])
    dummy = mod.CpData.from_arrays(np.linspace(0, 1, 100), np.zeros(100), WINDOW)
    _, t, cp = mod.make_objective(cfg, [key], dummy, "L").value([true])
    tau = t * np.sqrt(cfg.fluid.gravity / cfg.reference_height)
    return mod.make_objective(cfg, [key], mod.CpData.from_arrays(tau, cp, WINDOW), "L")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default="HEAD", help="git revision of the 'before' mpsjax/calibrate.py")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args(argv)
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="mpsjax-cal-xla-"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
    variants = {f"before ({args.rev})": load_revision(args.rev, "calibrate"), "after (working tree)": current}
    print(f"{date.today()} {platform.node()} jax {jax.__version__}")
    for rnd in range(args.rounds):
        for name, mod in variants.items():
            t0 = time.perf_counter()
            obj = twin(mod)
            t1 = time.perf_counter()
            loss, grad = obj.value_and_grad([3.0])
            t2 = time.perf_counter()
            for k in range(4):
                obj.value_and_grad([3.0 + 0.1 * (k + 1)])
            t3 = time.perf_counter()
            obj.value([3.0])
            t4 = time.perf_counter()
            print(f"round {rnd} {name:24s} twin {t1 - t0:6.2f} s  first grad {t2 - t1:6.2f} s  four grads "
                  f"{t3 - t2:6.2f} s  value after {t4 - t3:6.2f} s  loss {loss:.15e}  grad {grad[0]:.8e}")


if __name__ == "__main__":
    main()
