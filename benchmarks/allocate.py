"""Start-up cost of the first neighbour table (or border map): seconds of `allocate_neighbors` in a fresh process.

    python benchmarks/allocate.py [CONFIG ...]   (default: the single- and multiresolution Lobovsky configs)

The allocate runs on the host and sizes every capacity; what it costs is mostly XLA compiles (nothing is cached:
the CLI's compilation cache is off here). For a before/after, run it alternately with the two versions first on
PYTHONPATH, as `benchmarks/startup.py`. Prints one line per config.
"""

from __future__ import annotations

import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("MPSJAX_COMPILE_CACHE", "none")
ROOT = Path(__file__).resolve().parents[1]
DEFAULT = [ROOT / "configs" / "dam_break_lobovsky.yaml", ROOT / "configs" / "dam_break_lobovsky_multires.yaml"]


def main() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)
    import mpsjax
    from mpsjax.config import load_config
    from mpsjax.model import build_model
    from mpsjax.simulate import allocate_neighbors

    print(f"{platform.machine()}, {os.cpu_count()} cores, {time.strftime('%Y-%m-%d %H:%M')}, "
          f"mpsjax from {Path(mpsjax.__file__).parent}")
    for path in sys.argv[1:] or DEFAULT:
        model, state, _ = build_model(load_config(path))
        t0 = time.perf_counter()
        table = allocate_neighbors(model, state)
        jax.block_until_ready(table.idx)
        print(f"{Path(path).name}: {model.n_particles} slots, allocate {time.perf_counter() - t0:.2f} s")


if __name__ == "__main__":
    main()
