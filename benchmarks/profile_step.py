"""Where the time of the fused step goes: XLA's own per-kernel trace of a jitted chunk, by line of mpsjax.

    python benchmarks/profile_step.py --l0 0.005 --warm 0.3 --steps 200 --out benchmarks/results/profile_step_l0_5mm

Runs the case to `--warm` s (`simulate.run`), compiles a `--steps`-step chunk (`step.make_chunk`), times it once
unprofiled, then runs it once more under `jax.profiler.trace` (perfetto trace: one event per XLA kernel, a
"thunk", of the CPU runtime). Each kernel is attributed through the compiled module's stack frames to the
chain of mpsjax calls that produced it, and its time is summed by stage (the line of `make_step`/`project`
below the step: predict, neighbour update, prepare, solve, correct), by operation (the innermost mpsjax
function that is not a helper such as a gather) and by the innermost mpsjax line. Unlike
`benchmarks/stage_breakdown.py`, which times each stage jitted alone, this sees the step as it runs: one
program, XLA's fusions across stages, two threads. The trace costs time of its own, so the shares are the
result, and the ms per step of the profiled chunk are above the unprofiled ones. Kernels of the two threads
overlap: the summed kernel time can exceed the wall time. Prints a table and writes DIR/profile_step.json and
DIR/profile_step.md.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import platform
import re
import tempfile
import time
from datetime import date
from pathlib import Path

import jax

from mpsjax import hugepages
from mpsjax.config import load_config
from mpsjax.model import make_params
from mpsjax.simulate import allocate_neighbors, run
from mpsjax.step import make_chunk

_RUNTIME = {"ThunkExecutor::Execute", "ThunkExecutor::Execute (wait for completion)", "SlinkyThreadPool::Await"}


def kernel_times(trace_dir: Path) -> tuple[collections.Counter, collections.Counter]:
    """Summed duration (us) and call count of every XLA kernel in the perfetto trace under `trace_dir`."""
    path = next(trace_dir.rglob("perfetto_trace.json.gz"))
    events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        name = e.get("name", "")
        if e.get("ph") == "X" and not name.startswith("$") and name not in _RUNTIME:
            total[name] += e.get("dur", 0)
            count[name] += 1
    return total, count


def source_chains(hlo: str) -> dict[str, list[tuple[str, str, int]]]:
    """Instruction name -> its call chain [(file, function, line), ...], outermost first, from the stack-frame
    tables of a compiled module's text."""
    def section(a: str, b: str) -> str:
        return hlo[hlo.index(f"\n{a}\n"):hlo.index(f"\n{b}\n")]

    files = {int(m[1]): m[2].rsplit("/", 1)[-1] for m in re.finditer(r'^(\d+) "([^"]*)"',
                                                                        section("FileNames", "FunctionNames"), re.M)}
    funcs = {int(m[1]): m[2].rsplit(".", 1)[-1] for m in re.finditer(r'^(\d+) "([^"]*)"',
                                                                       section("FunctionNames", "FileLocations"), re.M)}
    locs = {int(m[1]): (files[int(m[2])], funcs[int(m[3])], int(m[4])) for m in re.finditer(
        r"^(\d+) \{file_name_id=(\d+) function_name_id=(\d+) line=(\d+)", section("FileLocations", "StackFrames"),
        re.M)}
    tail = hlo[hlo.index("\nStackFrames\n"):]
    frames = {int(m[1]): (int(m[2]), int(m[3]) - 1) for m in re.finditer(
        r"^(\d+) \{file_location_id=(\d+) parent_frame_id=(\d+)\}", tail[:tail.index("\n\n")], re.M)}

    def chain(fid: int) -> list[tuple[str, str, int]]:
        out = []
        while fid in frames:
            loc, fid = frames[fid]
            out.append(locs[loc])
        return out[::-1]

    return {m[1]: chain(int(m[2])) for m in re.finditer(r"^\s*(?:ROOT )?%?([\w.\-]+) = [^\n]*?stack_frame_id=(\d+)",
                                                        hlo, re.M)}


def below_step(chain: list[tuple[str, str, int]]) -> list[tuple[str, str, int]]:
    """The part of a call chain under `make_step.<locals>.step`."""
    k = next((i for i, (_, fn, _) in enumerate(chain) if fn == "step"), None)
    return [] if k is None else chain[k + 1:]


_STAGES = {"predict": "predict", "update": "neighbour update", "prepare": "prepare", "solve": "solve",
           "correct": "correct"}


_HELPERS = {"gather", "gather_components", "neighbour_components", "neighbour_values", "weight", "extend",
            "component_sum", "<listcomp>", "<genexpr>", "<dictcomp>", "_squared_distances", "near", "pairs",
            "near_pairs"}


def operation_of(chain: list[tuple[str, str, int]]) -> str:
    """The innermost mpsjax function of a chain that is not a helper (gathers, kernel weights, comprehensions):
    the operator a kernel belongs to, e.g. `ppe.py:matvec` for the gather and the row sum of a PPE product."""
    for file, fn, _ in reversed(below_step(chain)):
        if fn not in _HELPERS:
            return f"{file}:{fn}"
    return "other (scan, glue)"


def stage_of(chain: list[tuple[str, str, int]]) -> str:
    names = [fn for _, fn, _ in below_step(chain)]
    for fn in names[:3]:
        if fn in _STAGES:
            return _STAGES[fn]
    return "other (scan, conversions, glue)"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", type=float, default=0.3, help="simulated seconds before the profile (s)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--top", type=int, default=25, help="source lines listed")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("config", nargs="?", default=None, help="case (default: the Lobovsky dam break)")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    cfg = load_config(args.config, [f"particle_spacing={args.l0}", f"time.end={args.warm}", *args.set])
    warm = run(cfg)
    model, state = warm.model, warm.state
    params = make_params(cfg, model.dtype)
    nbrs = allocate_neighbors(model, state)
    # compiled once, and run as compiled: its text carries the stack frames the kernels are attributed by
    chunk = jax.jit(make_chunk(model, args.steps)).lower(state, nbrs, params).compile()
    hlo = chunk.as_text()
    state, nbrs, _ = jax.block_until_ready(chunk(state, nbrs, params))  # a first chunk
    t = time.perf_counter()
    state, nbrs, _ = jax.block_until_ready(chunk(state, nbrs, params))
    plain_ms = 1e3 * (time.perf_counter() - t) / args.steps
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            t = time.perf_counter()
            jax.block_until_ready(chunk(state, nbrs, params))
            traced_ms = 1e3 * (time.perf_counter() - t) / args.steps
        total, count = kernel_times(Path(tmp))
    chains = source_chains(hlo)
    steps = args.steps
    summed = sum(total.values())
    by_stage, by_line, by_op = collections.Counter(), collections.Counter(), collections.Counter()
    for name, us in total.items():
        chain = chains.get(name, [])
        by_stage[stage_of(chain)] += us
        by_op[operation_of(chain)] += us
        below = below_step(chain)
        line = " > ".join(f"{fn}:{ln}" for _, fn, ln in below[-3:]) if below else f"(runtime) {name}"
        by_line[f"{below[-1][0]}:{below[-1][2]} {line}" if below else line] += us
    ms = {k: v / 1e3 / steps for k, v in by_stage.most_common()}
    ops = [{"operation": k, "ms_per_step": v / 1e3 / steps, "share": v / summed} for k, v in
           by_op.most_common(args.top)]
    lines = [{"where": k, "ms_per_step": v / 1e3 / steps, "share": v / summed} for k, v in
             by_line.most_common(args.top)]
    out = {"date": date.today().isoformat(), "machine": platform.machine(), "memory": hugepages.describe(),
           "l0": args.l0, "warm_s": args.warm,
           "set": args.set, "n_particles": int(model.n_particles), "steps": steps,
           "chunk_ms_per_step": plain_ms, "profiled_ms_per_step": traced_ms,
           "kernel_ms_per_step": summed / 1e3 / steps, "kernels": len(total),
           "stage_ms_per_step": ms, "stage_share": {k: v * 1e3 * steps / summed for k, v in ms.items()},
           "operations": ops, "top_lines": lines}
    md = [f"Profile of the fused step, l0 = {args.l0} m, {out['n_particles']} particles, {steps} steps from "
          f"t = {args.warm} s ({out['date']}, {out['machine']}): unprofiled {plain_ms:.1f} ms per step, profiled "
          f"{traced_ms:.1f} ms, summed kernel time {out['kernel_ms_per_step']:.1f} ms.", "",
          "| stage | kernel ms per step | share |", "|---|---|---|"]
    md += [f"| {k} | {v:.2f} | {out['stage_share'][k]:.1%} |" for k, v in ms.items()]
    md += ["", "| operation (innermost mpsjax function) | kernel ms per step | share |", "|---|---|---|"]
    md += [f"| `{e['operation']}` | {e['ms_per_step']:.2f} | {e['share']:.1%} |" for e in ops]
    md += ["", "| where (file:line, innermost calls) | kernel ms per step | share |", "|---|---|---|"]
    md += [f"| `{e['where']}` | {e['ms_per_step']:.2f} | {e['share']:.1%} |" for e in lines]
    text = "\n".join(md)
    print(text)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "profile_step.json").write_text(json.dumps(out, indent=1))
        (Path(args.out) / "profile_step.md").write_text(text + "\n")


if __name__ == "__main__":
    hugepages.restart_with_huge_pages()  # with MPSJAX_HUGE_PAGES=1, as the `mpsjax` command
    main()
