"""Command-line interface: `mpsjax run [CONFIG] [--set KEY=VALUE ...] [--out DIR]`, `mpsjax plot RESULT.h5`."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from mpsjax.config import ConfigError, load_config


class _Progress:
    """Rich progress display: step, simulated time, PPE iterations, particle-steps per second, time left."""

    def __init__(self, n_total: int, end: float, enabled: bool):
        self.enabled = enabled
        self.end = end
        if not enabled:
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

        self.bar = Progress(
            TextColumn("step {task.completed}/{task.total}"), BarColumn(),
            TextColumn("t = {task.fields[t]:.3f}/{task.fields[end]:.3f} s"),
            TextColumn("PPE it {task.fields[it]:.1f}"), TextColumn("{task.fields[rate]:.3g} particle-steps/s"),
            TextColumn("left"), TimeRemainingColumn(), refresh_per_second=4,
        )
        self.task = self.bar.add_task("run", total=n_total, t=0.0, end=end, it=0.0, rate=0.0)
        self.bar.start()

    def __call__(self, step, n_total, t, its, rate):
        if self.enabled:
            self.bar.update(self.task, completed=step, t=t, it=its, rate=rate)

    def close(self):
        if self.enabled:
            self.bar.stop()


def _cmd_run(args) -> int:
    from mpsjax.simulate import SimulationError, _plan, run

    try:
        cfg = load_config(args.config, args.set or [])
    except ConfigError as exc:
        print(f"mpsjax: invalid configuration: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("out") / cfg.case
    n_total, _ = _plan(cfg)
    print(f"mpsjax: case {cfg.case}, source {cfg.pressure.source}, l0 = {cfg.particle_spacing} m, "
          f"dt = {cfg.time.dt} s, {n_total} steps to t = {cfg.time.end} s, output {out}/result.h5")
    prog = _Progress(n_total, cfg.time.end, enabled=not args.quiet)
    t0 = time.perf_counter()
    try:
        res = run(cfg, out, progress=prog)
    except SimulationError as exc:
        prog.close()
        print(f"mpsjax: simulation failed: {exc}\nmpsjax: results up to that step are in {out}/result.h5",
              file=sys.stderr)
        return 1
    finally:
        prog.close()
    d = res.diagnostics
    print(f"mpsjax: done in {time.perf_counter() - t0:.1f} s ({res.model.n_particles} particles, "
          f"{len(d['time'])} steps, mean PPE iterations {d['ppe_iterations'].mean():.1f}, "
          f"max residual {d['ppe_residual'].max():.1e}, neighbour re-allocations {res.reallocations})")
    print(f"mpsjax: wrote {out}/result.h5 and {out}/result.xmf")
    return 0


def _cmd_plot(args) -> int:
    from mpsjax.plot import plot_result

    path = Path(args.result)
    if not path.is_file():
        print(f"mpsjax: no such result file: {path}", file=sys.stderr)
        return 2
    times = [float(t) for t in args.times.split(",")] if args.times else None
    for p in plot_result(path, args.out, times=times):
        print(p)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mpsjax", description="MPS numerical offshore tank in JAX")
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run", help="run a case (default: the Lobovsky dam break)")
    p_run.add_argument("config", nargs="?", default=None, help="YAML case file (default: Lobovsky dam break)")
    p_run.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key by dotted path")
    p_run.add_argument("--out", default=None, help="output folder (default: out/<case>)")
    p_run.add_argument("--quiet", action="store_true", help="no progress display")
    p_run.set_defaults(func=_cmd_run)
    p_plot = sub.add_parser("plot", help="write PNG figures of a result.h5")
    p_plot.add_argument("result", help="path to result.h5")
    p_plot.add_argument("--times", default=None, help="comma-separated snapshot times (s)")
    p_plot.add_argument("--out", default=None, help="folder for the PNGs (default: beside result.h5)")
    p_plot.set_defaults(func=_cmd_plot)
    args = parser.parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
