"""Start-up cost of the multiresolution border map: the host-side allocate (two map builds that size the
capacities) for the multiresolution BVP case and the multiresolution Lobovsky dam break, from a fresh process.

    MPSJAX_COMPILE_CACHE=none python benchmarks/multires_allocate.py
"""

import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MPSJAX_COMPILE_CACHE", "none")
ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

import multires_bvp as bvp  # noqa: E402

from mpsjax.config import load_config  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import allocate_neighbors  # noqa: E402


def timed_allocate(model, state) -> float:
    """Seconds of one allocate, compile included (nothing is cached in a fresh process)."""
    t0 = time.perf_counter()
    allocate_neighbors(model, state)
    return time.perf_counter() - t0


def main() -> None:
    print(f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M')}")
    model, state, _ = bvp.case(0.1, True, "jacobi")
    print(f"multires BVP l0 = 0.1 m, {model.n_particles} slots: allocate {timed_allocate(model, state):.2f} s")
    model, state, _ = build_model(load_config(ROOT / "configs" / "dam_break_lobovsky_multires.yaml"))
    print(f"Lobovsky multires (configs/dam_break_lobovsky_multires.yaml), {model.n_particles} slots: "
          f"allocate {timed_allocate(model, state):.2f} s")


if __name__ == "__main__":
    main()
