"""Before/after timing of XLA compiler flags, which are fixed per process: the same step from the same flowing
state, compiled and timed in child processes that alternate between two `XLA_FLAGS` strings.

    python benchmarks/ab_xla_flags.py --after=--xla_cpu_experimental_ynn_fusion_type=-reduce --l0 0.005 --rounds 6

(`--after=VALUE` with the "=": a value that starts with "--" would be read as an option otherwise; the default
"before" is no flags, XLA's own defaults).

The parent runs the case to `--warm` s once and saves the state; each round starts one child per variant (the
order alternating), which loads that state, compiles the chunk of `--steps` steps and times `--repeat` runs of it
(compile excluded). Prints ms per step of each, their ratio of medians, and the largest pressure difference
between the variants' final states (0 when the flags keep the arithmetic). Writes DIR/ab_xla_flags.json with --out.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np


def _config(args):
    from mpsjax.config import load_config

    return load_config(args.config, [f"particle_spacing={args.l0}", f"time.end={args.warm}", *args.set])


def child(args) -> None:
    """Load the saved state, compile the chunk under this process's XLA_FLAGS, time it; JSON to stdout."""
    import jax

    from mpsjax.model import build_model, make_params
    from mpsjax.simulate import allocate_neighbors
    from mpsjax.step import make_chunk

    cfg = _config(args)
    saved = np.load(args.child)
    # a multiresolution warm-up whose spare slots grew: the model with the slots the saved state has
    model, state0, _ = build_model(cfg, spare=tuple(int(k) for k in saved["spare"]) if cfg.multires.enabled else None)
    leaves, treedef = jax.tree_util.tree_flatten(state0)
    loaded = [saved[f"leaf{i}"] for i in range(len(leaves))]
    if len([k for k in saved.files if k.startswith("leaf")]) != len(leaves):
        raise SystemExit(f"saved state: {len(saved.files) - 1} leaves, the model's state {len(leaves)}")
    for i, (a, b) in enumerate(zip(leaves, loaded, strict=True)):
        if a.shape != b.shape:
            raise SystemExit(f"saved state leaf {i}: shape {b.shape}, the model's {a.shape}")
    state = jax.tree_util.tree_unflatten(treedef, [jax.numpy.asarray(x) for x in loaded])
    params = make_params(cfg, model.dtype)
    nbrs = allocate_neighbors(model, state)
    t0 = time.perf_counter()
    fn = jax.jit(make_chunk(model, args.steps)).lower(state, nbrs, params).compile()
    compile_s = time.perf_counter() - t0
    ms = []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(state, nbrs, params))
        ms.append((time.perf_counter() - t0) / args.steps * 1e3)
        if bool(np.any(np.asarray(out[2].overflow))):
            raise SystemExit(f"the neighbour table overflowed within {args.steps} steps; use fewer")
    np.save(args.child + ".pressure.npy", np.asarray(out[0].pressure))
    print(json.dumps({"ms_per_step": ms, "compile_s": compile_s,
                      "ppe_iterations": float(np.mean(np.asarray(out[2].ppe_iterations)))}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", default="", help="XLA_FLAGS of 'before' (default: none, XLA's own defaults)")
    ap.add_argument("--after", default=None, help="XLA_FLAGS of 'after' (required)")
    ap.add_argument("config", nargs="?", default=None, help="case (default: the Lobovsky dam break)")
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", type=float, default=0.3, help="simulated seconds before the timing (s)")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=2, help="timed runs of the chunk per child")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None)
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args)
        return
    if args.after is None:
        ap.error("--after=XLA_FLAGS is required")
    import jax

    from mpsjax.simulate import run

    warm = run(_config(args))
    tmp = tempfile.mkdtemp(prefix="ab_xla_flags_")
    path = os.path.join(tmp, "state.npz")
    np.savez(path, spare=np.asarray(warm.model.spare),
             **{f"leaf{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(warm.state))})
    forward = ([] if args.config is None else [args.config]) + [
        f"--l0={args.l0}", f"--warm={args.warm}", f"--steps={args.steps}", f"--repeat={args.repeat}",
        *(f"--set={s}" for s in args.set)]
    variants = {"before": args.before, "after": args.after}
    times: dict[str, list[float]] = {"before": [], "after": []}
    its, compile_s, pressures = {}, {"before": [], "after": []}, {}
    for r in range(args.rounds):
        for name in ("before", "after") if r % 2 == 0 else ("after", "before"):
            env = dict(os.environ, XLA_FLAGS=variants[name])
            proc = subprocess.run([sys.executable, __file__, *forward, "--child", path], env=env,
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise SystemExit(f"{name} (XLA_FLAGS={variants[name]!r}) failed:\n{proc.stderr[-3000:]}")
            res = json.loads(proc.stdout.strip().splitlines()[-1])
            times[name] += res["ms_per_step"]
            compile_s[name].append(res["compile_s"])
            its[name] = res["ppe_iterations"]
            pressures[name] = np.load(path + ".pressure.npy")
            print(f"round {r} {name}: {', '.join(f'{t:.1f}' for t in res['ms_per_step'])} ms/step", flush=True)
    res = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "cores": os.cpu_count(), "jax": jax.__version__, "xla_flags": variants, "l0": args.l0,
           "set": args.set, "warm_s": args.warm, "steps": args.steps, "ms_per_step": times,
           "median_ms": {k: float(np.median(v)) for k, v in times.items()},
           "after_over_before": float(np.median(times["after"]) / np.median(times["before"])),
           "compile_s": compile_s, "ppe_iterations": its,
           "pressure_max_abs_pa": float(np.max(np.abs(pressures["before"] - pressures["after"])))}
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "ab_xla_flags.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()
