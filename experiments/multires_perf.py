"""Time per step of multiresolution models against single-resolution ones (report Fig. 8, issue 5 stage 4).

A tank 120 m long and 10 m high filled to 8 m, at rest. Setups: all coarse (2 l0), all fine (l0), and fine on the
left 25 / 50 / 75 % of the tank (coarse elsewhere, border map + GMRES). Mean wall time per step over `--steps`
steps after a warm-up call (compilation), from rest as in the report, the steps scanned in chunks as `mpsjax run`
runs them (`--timing step`: one jitted step per call, the way of this script before 2026-12-24). Then all fine
(CG) against 75 % coarse for several sizes. Same solver settings for all (multigrid preconditioner, the default
tolerance 1e-4); the multiresolution models carry 2 % spare slots (`multires.spare`), since nothing crosses the
border here. Writes DIR/multires_perf.json and DIR/multires_perf.png.

    python experiments/multires_perf.py --out DIR [--l0 0.0333333] [--sizes 0.1,0.0666667] [--steps 20]
        [--setups all_fine,fine_25pct] [--rounds 4] [--set KEY=VALUE ...]

With --rounds R the Fig. 8a setups are all compiled first and then timed in turn, steps/R steps each per round,
so that the ratio of two setups is measured over the same minutes of the machine (`speedup_75pct_coarse_by_round`).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from datetime import date
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from mpsjax import hugepages  # noqa: E402
from mpsjax.config import load_config  # noqa: E402
from mpsjax.model import build_model  # noqa: E402
from mpsjax.simulate import allocate_neighbors  # noqa: E402
from mpsjax.step import make_chunk, make_step  # noqa: E402

LENGTH, HEIGHT, DEPTH = 120.0, 10.0, 8.0


def _config(l0: float, fine_fraction: float | None, dt: float, extra: list[str] | tuple[str, ...] = ()):
    """fine_fraction None: single resolution at l0; otherwise fine where x < fraction * LENGTH; `extra` are
    KEY=VALUE overrides for every setup (e.g. multigrid.cell=8)."""
    over = [f"particle_spacing={l0}", f"tank.length={LENGTH}", f"tank.height={HEIGHT}",
            f"fluid.blocks=[[0.0, 0.0, {LENGTH}, {DEPTH}]]", "probes.pressure=[]", f"time.dt={dt}",
            "time.end=1.0", f"reference_height={DEPTH}"]
    if fine_fraction is not None:
        # still water: nothing crosses the border in 20 steps, so few spare slots (they cost like particles)
        over += ["multires.enabled=true", f"multires.fine_region=[-.inf, -.inf, {fine_fraction * LENGTH}, .inf]",
                 "multires.spare=0.02"]
    return load_config(None, over + list(extra))


def _snap(l0: float) -> float:
    """The nearest spacing whose double divides the tank (the lattices must tile it at both resolutions)."""
    k = round(LENGTH / (2 * l0))
    while (HEIGHT * k / LENGTH) != round(HEIGHT * k / LENGTH) or (DEPTH * k / LENGTH) != round(DEPTH * k / LENGTH):
        k += 1
    return LENGTH / (2 * k)


def prepare(cfg, chunk: int | None = None):
    """A setup ready to time: built, its table or map allocated, its step compiled by one warm-up call. Returns
    (advance, info): advance(k) runs k more steps from where the last call stopped and returns the seconds per step
    of each timed call and the PPE iterations of every step; info holds the sizes, the warm-up seconds and a
    callable that says whether the table overflowed.

    With `chunk` the steps run as `mpsjax run` runs them, `chunk` at a time in one scanned program
    (`step.make_chunk`; advance(k) takes k a multiple of it, one time per chunk); without it one jitted step per
    call, each waited for. A single-step call costs more than a step of a chunk, the more the larger the model
    (not profiled; the run's high system time points at buffers set up anew at every call): 6.3-7.0 s against
    3.2-4.3 s per step all fine, 3.2-3.6 s against 2.0-2.5 s for 75 % coarse (2026-12-24, 2 cores)."""
    model, state, params = build_model(cfg)
    t0 = time.perf_counter()
    nbrs = allocate_neighbors(model, state)
    run = jax.jit(make_step(model) if chunk is None else make_chunk(model, chunk))
    state, nbrs, _ = run(state, nbrs, params)
    jax.block_until_ready(state.position)
    carry = {"state": state, "nbrs": nbrs}
    per_call = 1 if chunk is None else chunk

    def advance(k: int) -> tuple[list[float], list[int]]:
        if k % per_call:
            raise SystemExit(f"{k} steps do not split into chunks of {per_call}")
        times, its = [], []
        for _ in range(k // per_call):
            t = time.perf_counter()
            carry["state"], carry["nbrs"], d = run(carry["state"], carry["nbrs"], params)
            jax.block_until_ready(carry["state"].position)
            times.append((time.perf_counter() - t) / per_call)
            its.extend(np.atleast_1d(np.asarray(d.ppe_iterations)).astype(int).tolist())
        return times, its

    info = {"n_particles": model.n_particles, "n_fluid": model.n_fluid, "warmup_s": time.perf_counter() - t0,
            "overflow": lambda: bool(carry["nbrs"].did_buffer_overflow)}
    return advance, info


def _summary(info: dict, times: list[float], its: list[int]) -> dict:
    return {"n_particles": info["n_particles"], "n_fluid": info["n_fluid"], "step_s": float(np.mean(times)),
            "step_s_min": float(np.min(times)), "step_s_median": float(np.median(times)),
            "step_s_each": [float(t) for t in times], "ppe_iterations": float(np.mean(its)),
            "overflow": info["overflow"](), "warmup_s": info["warmup_s"]}


def time_steps(cfg, steps: int, chunk: int | None = None) -> dict:
    """Mean seconds per step over `steps` steps after one warm-up (compile) call (and the median, the fastest and
    every timed call's: the work of a step is deterministic, so their spread is the machine's noise); `chunk` as
    in `prepare`."""
    advance, info = prepare(cfg, chunk)
    return _summary(info, *advance(steps))


def time_interleaved(cfgs: dict, steps: int, rounds: int, chunked: bool = True) -> tuple[dict, list[dict]]:
    """`time_steps` for several setups at once, all compiled first, then steps / rounds steps of each in turn for
    `rounds` rounds (one chunk of steps / rounds each where `chunked`): the machine's slow minutes then fall on
    every setup alike. Also returns each round's mean seconds per step by setup."""
    if rounds < 1 or steps % rounds:
        raise SystemExit(f"--rounds must be >= 1 and divide --steps ({steps}); got {rounds}")
    ready = {name: prepare(cfg, steps // rounds if chunked else None) for name, cfg in cfgs.items()}
    pooled = {name: ([], []) for name in cfgs}
    per_round = []
    for _ in range(rounds):
        this = {}
        for name, (advance, _) in ready.items():
            t, i = advance(steps // rounds)
            pooled[name][0].extend(t)
            pooled[name][1].extend(i)
            this[name] = float(np.mean(t))
        per_round.append(this)
    return {name: _summary(ready[name][1], *pooled[name]) for name in cfgs}, per_round


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--l0", type=float, default=1 / 30, help="fine spacing of the Fig. 8a setups, m")
    ap.add_argument("--sizes", default="0.1,0.0666667",
                    help="fine spacings of the size sweep (the Fig. 8a pair is added), m")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--dt", type=float, default=1e-3)
    ap.add_argument("--setups", default="", help="comma-separated subset of the Fig. 8a setups (default all)")
    ap.add_argument("--rounds", type=int, default=1,
                    help="time the Fig. 8a setups in turn, steps/rounds steps each per round (all compiled first)")
    ap.add_argument("--timing", choices=("chunk", "step"), default="chunk",
                    help="chunk: the steps of a call scanned in one program, as `mpsjax run` runs them (default); "
                         "step: one jitted step per call (the timing of this script before 2026-12-24)")
    ap.add_argument("--replot", action="store_true", help="only redraw DIR/multires_perf.png from its JSON")
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE override applied to every setup")
    args = ap.parse_args(argv)
    if args.replot:
        result = json.loads((args.out / "multires_perf.json").read_text())
        plot(result, args.out / "multires_perf.png")
        return result
    args.out.mkdir(parents=True, exist_ok=True)
    l0 = _snap(args.l0)
    chunk = args.steps if args.timing == "chunk" else None
    setups = {"all_coarse": (2 * l0, None), "all_fine": (l0, None), "fine_25pct": (l0, 0.25),
              "fine_50pct": (l0, 0.5), "fine_75pct": (l0, 0.75)}
    if args.setups:
        setups = {k: v for k, v in setups.items() if k in args.setups.split(",")}
    result = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "cpu_count": __import__("os").cpu_count(), "date": date.today().isoformat(),
              "memory": hugepages.describe(),
              "backend": jax.default_backend(), "steps": args.steps, "dt": args.dt, "l0_fine": l0,
              "overrides": args.set, "rounds": args.rounds, "timing": args.timing, "setups": {}}
    if args.rounds == 1:
        for name, (spacing, frac) in setups.items():
            r = time_steps(_config(spacing, frac, args.dt, args.set), args.steps, chunk)
            result["setups"][name] = r
            print(name, json.dumps(r), flush=True)
            (args.out / "multires_perf.json").write_text(json.dumps(result, indent=2))  # kept if stopped early
    else:
        result["setups"], rounds = time_interleaved(
            {name: _config(spacing, frac, args.dt, args.set) for name, (spacing, frac) in setups.items()},
            args.steps, args.rounds, args.timing == "chunk")
        result["step_s_by_round"] = rounds
        if "all_fine" in setups and "fine_25pct" in setups:
            result["speedup_75pct_coarse_by_round"] = [r["all_fine"] / r["fine_25pct"] for r in rounds]
        for name, r in result["setups"].items():
            print(name, json.dumps(r), flush=True)
    sweep = []
    for s in [_snap(float(v)) for v in args.sizes.split(",") if v]:
        fine = time_steps(_config(s, None, args.dt, args.set), args.steps, chunk)
        multi = time_steps(_config(s, 0.25, args.dt, args.set), args.steps, chunk)
        sweep.append({"l0": s, "all_fine": fine, "coarse_75pct": multi, "speedup": fine["step_s"] / multi["step_s"]})
        print("size", s, json.dumps(sweep[-1]), flush=True)
    result["size_sweep"] = sweep
    su = result["setups"]
    if "all_fine" in su and "fine_25pct" in su:
        result["n_fine_equivalent"] = su["all_fine"]["n_particles"]
        result["speedup_75pct_coarse"] = su["all_fine"]["step_s"] / su["fine_25pct"]["step_s"]
        result["speedup_75pct_coarse_median"] = su["all_fine"]["step_s_median"] / su["fine_25pct"]["step_s_median"]
    (args.out / "multires_perf.json").write_text(json.dumps(result, indent=2))
    plot(result, args.out / "multires_perf.png")
    json.dump({k: v for k, v in result.items() if k not in ("setups", "size_sweep")}, sys.stdout, indent=2)
    print()
    return result


def plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    su = result["setups"]
    names = [n for n in ("all_coarse", "fine_25pct", "fine_50pct", "fine_75pct", "all_fine") if n in su]
    labels = {"all_coarse": "coarse", "fine_25pct": "25% fine", "fine_50pct": "50% fine", "fine_75pct": "75% fine",
              "all_fine": "fine"}
    a.bar(range(len(names)), [su[n]["step_s"] for n in names], color="C0")
    a.set_xticks(range(len(names)), [labels[n] for n in names])
    for i, n in enumerate(names):
        a.text(i, su[n]["step_s"], f"{su[n]['n_particles'] / 1e3:.0f}k", ha="center", va="bottom", fontsize=8)
    a.set_ylabel("wall time per step (s)")
    a.set_title(f"120 m x 10 m tank, fine l0 = {result['l0_fine']:.4f} m ({result['date']})", fontsize=9)
    sw = list(result["size_sweep"])
    if "all_fine" in su and "fine_25pct" in su:  # the Fig. 8a pair is the largest size
        sw.append({"all_fine": su["all_fine"], "coarse_75pct": su["fine_25pct"]})
    sw.sort(key=lambda s: s["all_fine"]["n_particles"])
    if sw:
        n = [s["all_fine"]["n_particles"] for s in sw]
        b.loglog(n, [s["all_fine"]["step_s"] for s in sw], "o-", label="all fine, single resolution (CG)")
        b.loglog(n, [s["coarse_75pct"]["step_s"] for s in sw], "s-", label="75% coarse, multiresolution (GMRES)")
        ys = [s[k]["step_s"] for s in sw for k in ("all_fine", "coarse_75pct")]
        b.set_ylim(0.5 * min(ys), 2 * max(ys))
        b.set_xlabel("particles of the all-fine model")
        b.set_ylabel("wall time per step (s)")
        b.legend(fontsize=8)
    else:  # a run of some setups only (--sizes ""): say so instead of an empty frame
        b.set_axis_off()
        b.text(0.5, 0.5, "no size sweep in this run\n(all fine against 75 % coarse needs both setups or --sizes)",
               ha="center", va="center", fontsize=9, transform=b.transAxes)
    fig.savefig(path, dpi=130)
    plt.close(fig)


if __name__ == "__main__":
    hugepages.restart_with_huge_pages()  # with MPSJAX_HUGE_PAGES=1, as the `mpsjax` command
    main()
