"""Start-up cost of a run: seconds from process start to the end of the first scan chunk, and of the second.

    python benchmarks/startup.py [--l0 0.005] [--cache DIR] [--out DIR]

Runs the Lobovsky case for two chunks (`time.end` = 2 x 40 steps) in this fresh process, timing the import of
mpsjax, then the end of each chunk as the progress callback sees it. With --cache, jax's persistent compilation
cache is kept in DIR (as `mpsjax --compile-cache DIR`): run twice to see a warm start. For a before/after, run it
alternately with the two versions on PYTHONPATH. Prints one JSON line; writes DIR/startup.json with --out.
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
from datetime import date  # noqa: E402
from pathlib import Path  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--cache", default=None, help="persistent compilation cache folder (default: none)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    import jax

    if args.cache:
        jax.config.update("jax_compilation_cache_dir", args.cache)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    import mpsjax
    from mpsjax.config import load_config
    from mpsjax.simulate import run

    t_import = time.perf_counter() - T0
    cfg = load_config(None, [f"particle_spacing={args.l0}"])
    cfg = load_config(None, [f"particle_spacing={args.l0}", f"time.end={80 * cfg.time.dt}",
                             f"time.output_every={40 * cfg.time.dt}"])
    ends: list[float] = []
    run(cfg, progress=lambda *a: ends.append(time.perf_counter() - T0))
    res = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "mpsjax": str(Path(mpsjax.__file__).parent), "l0": args.l0, "cache": args.cache,
           "import_s": round(t_import, 2), "first_chunk_done_s": round(ends[0], 2),
           "second_chunk_done_s": round(ends[1], 2)}
    print(json.dumps(res))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "startup.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
