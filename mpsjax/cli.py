"""Command-line interface.

    mpsjax run [CONFIG] [--set KEY=VALUE ...] [--out DIR]
    mpsjax sweep [CONFIG] --param KEY=V1,V2,... [--set KEY=VALUE ...] [--out DIR]
    mpsjax calibrate [CONFIG] --data FILE.csv --probe NAME --param KEY --init VALUE --window TAU0,TAU1 --out DIR
    mpsjax plot RESULT.h5

Compiled programs are kept on disk (jax's persistent compilation cache) in `--compile-cache DIR` (default
$MPSJAX_COMPILE_CACHE, else ~/.cache/mpsjax/xla; `none` turns it off), so a rerun of a case skips the compile.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from mpsjax.config import CALIBRATABLE_KEYS, CALIBRATION_HORIZON, CALIBRATION_MODES, ConfigError, load_config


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


def _huge_pages_for(args, cfgs, members: int = 1) -> None:
    """From the `mpsjax` command only (`entry`), never in a caller's process: restart with huge pages where the
    largest model of `cfgs`, times the `members` whose buffers live at once (a vmapped sweep), has at least
    `hugepages.AUTO_FROM` slots and MPSJAX_HUGE_PAGES is unset or auto."""
    if args.restart:
        from mpsjax.geometry import estimated_count
        from mpsjax.hugepages import restart_with_huge_pages

        restart_with_huge_pages(particles=members * max(estimated_count(c) for c in cfgs))


def _say_huge_pages() -> None:
    from mpsjax.hugepages import SWITCH, describe

    if describe()["malloc_huge_pages"]:
        print(f"mpsjax: malloc asks for huge pages for XLA's buffers ({SWITCH}=0 turns them off)")


def _cmd_run(args) -> int:
    from mpsjax.simulate import SimulationError, _plan, run

    try:
        cfg = load_config(args.config, args.set or [])
        _huge_pages_for(args, [cfg])
    except ConfigError as exc:
        print(f"mpsjax: invalid configuration: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("out") / cfg.case
    n_total, _ = _plan(cfg)
    print(f"mpsjax: case {cfg.case}, source {cfg.pressure.source}, l0 = {cfg.particle_spacing} m, "
          f"dt = {cfg.time.dt} s, {n_total} steps to t = {cfg.time.end} s, output {out}/result.h5")
    _say_huge_pages()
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
          f"max residual {d['ppe_residual'].max():.1e}, neighbour re-allocations {res.reallocations}"
          + (f"; table slots {_slots(res.capacities)}" if res.reallocations and res.capacities else "") + ")")
    if res.slot_growths:
        f, c = res.model.spare
        print(f"mpsjax: the spare slots for particles crossing the resolution border ran out and grew "
              f"{res.slot_growths} time(s), each a re-run of a chunk with a recompile; at the end {f} fine and {c} "
              f"coarse (multires.spare sets where they start)")
    removed = int(d["removed"].sum())
    if removed:
        print(f"mpsjax: removed {removed} fluid particle(s) thrown out of the top of the domain "
              f"(tank.on_escape = remove; per step in /diagnostics/removed)")
    print(f"mpsjax: wrote {out}/result.h5 and {out}/result.xmf")
    return 0


def _slots(caps: dict[str, int]) -> str:
    """'46 a row, runs of 19, 26 near' for a table's capacities."""
    names = {"row": "{} a row", "run": "runs of {}", "near": "{} near"}
    return ", ".join(names[k].format(v) for k, v in caps.items())


def _parse_param(text: str) -> tuple[str, list[str]]:
    if "=" not in text:
        raise ConfigError(f"--param {text!r} must look like KEY=V1,V2,...")
    key, values = text.split("=", 1)
    vals = [v.strip() for v in values.split(",") if v.strip()]
    if not key.strip() or not vals:
        raise ConfigError(f"--param {text!r} must look like KEY=V1,V2,... with at least one value")
    return key.strip(), vals


def _parse_window(text: str) -> tuple[float, float]:
    try:
        a, b = (float(v) for v in text.split(","))
    except ValueError:
        raise ConfigError(f"--window {text!r} must be two numbers TAU0,TAU1") from None
    if not b > a:
        raise ConfigError(f"--window {text!r}: TAU1 must be larger than TAU0")
    return a, b


def _cmd_sweep(args) -> int:
    import jax

    from mpsjax.simulate import _plan
    from mpsjax.sweep import is_batchable, member_configs, resolve_vectorize, sweep

    try:
        key, values = _parse_param(args.param)
        window = _parse_window(args.window)
        cfgs = member_configs(args.config, key, values, args.set or [])
        batchable = is_batchable(key, cfgs)
        if args.batched and not batchable:
            raise ConfigError(f"{key}: cannot be batched; only parameters that keep the particle set can")
        batched = batchable and not args.sequential
        form = resolve_vectorize(args.vectorize, jax.devices())
        # a vmapped batch holds every member's buffers at once (`auto` is vmap over several devices); `map` (the
        # single-CPU default) one member's at a time
        _huge_pages_for(args, cfgs, members=len(cfgs) if batched and form == "vmap" else 1)
    except ConfigError as exc:
        print(f"mpsjax: invalid sweep: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else Path("out") / f"{cfgs[0].case}_sweep"
    how = (f"as one batched ({form}) computation" if batched else
           "one after another (" + ("--sequential" if batchable else f"{key} changes the model") + ")")
    n_total = sum(_plan(c)[0] for c in cfgs)
    print(f"mpsjax: sweep of {key} over {', '.join(values)} ({len(values)} members, {n_total} steps in all), "
          f"run {how}; output {out}/summary.csv")
    _say_huge_pages()
    prog = _Progress(n_total, max(c.time.end for c in cfgs), enabled=not args.quiet)
    t0 = time.perf_counter()
    try:
        res = sweep(args.config, key, values, overrides=args.set or [], out_dir=out, progress=prog,
                    batched=batched, probe=args.probe, window=window, vectorize=args.vectorize)
    except ConfigError as exc:
        prog.close()
        print(f"mpsjax: invalid sweep: {exc}", file=sys.stderr)
        return 2
    finally:
        prog.close()
    form = f" ({res.vectorize})" if res.vectorize else ""
    print(f"mpsjax: done in {time.perf_counter() - t0:.1f} s ({res.mode}{form}, {res.devices} device(s))")
    for m in res.members:
        sc = m.scores
        print(f"  {key}={m.value}: {m.status}, NRMSD {sc.get('nrmsd', float('nan')):.3f} "
              f"(bias {sc.get('bias', float('nan')):+.3f}, low-pass {sc.get('nrmsd_lowpass', float('nan')):.3f}), "
              f"peak Cp {sc.get('peak_cp', float('nan')):.2f} at tau {sc.get('peak_tau', float('nan')):.2f}, "
              f"oscillation {sc.get('oscillation', float('nan')):.4f}" + (f" -- {m.message}" if m.message else ""))
    print(f"mpsjax: wrote {res.summary}")
    return 0 if all(m.status == "completed" for m in res.members) else 1


def _cmd_calibrate(args) -> int:
    from mpsjax.calibrate import (
        CalibrationError,
        CpData,
        calibrate,
        make_objective,
        plot_calibration,
        write_calibration,
    )

    try:
        window = _parse_window(args.window)
        if args.steps < 1:
            raise ConfigError(f"--steps: {args.steps} must be at least 1")
        if not args.init > 0:
            raise ConfigError(f"--init: {args.init} must be positive")
        cfg = load_config(args.config, [*(args.set or []), f"{args.param}={args.init}"])
        data = CpData.from_csv(args.data, window)
        _huge_pages_for(args, [cfg])
        obj = make_objective(cfg, [args.param], data, args.probe, mode=args.mode, horizon=args.horizon)
    except ConfigError as exc:
        print(f"mpsjax: invalid calibration: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out)
    mode = obj.mode + (f" ({obj.chunk_steps}-step segments)" if obj.horizon else "")
    print(f"mpsjax: calibrating {args.param} from {args.init} against {args.data} at {args.probe}, tau in "
          f"{window[0]}..{window[1]} ({len(data.tau)} samples), {obj.n_steps} steps per evaluation, "
          f"{mode}-mode gradient, Adam, up to {args.steps} iterations")
    try:
        loss0, t0, cp0 = obj.value([args.init])
        cal = calibrate(obj, [args.init], steps=args.steps, learning_rate=args.lr,
                        log=lambda line: print("mpsjax: " + line, flush=True))
        loss1, t1, cp1 = obj.value(cal.value)
    except CalibrationError as exc:
        print(f"mpsjax: calibration failed: {exc}", file=sys.stderr)
        return 1
    scale = (cfg.fluid.gravity / cfg.reference_height) ** 0.5
    path = write_calibration(out / "calibration.json", cal, {
        "probe": args.probe, "data": str(args.data), "window": list(window), "mode": obj.mode,
        "horizon_s": obj.horizon,
        "loss_initial": loss0, "loss_final": loss1, "evaluations": obj.evaluations})
    pngs = plot_calibration(out, cal, data, {f"initial {args.init:g}": (t0 * scale, cp0),
                                             f"fitted {cal.value[0]:.4g}": (t1 * scale, cp1)}, args.probe)
    print(f"mpsjax: {args.param} = {cal.value[0]:.6g} (from {args.init:g}), loss {loss0:.4e} -> {loss1:.4e}")
    print(f"mpsjax: wrote {path}, " + ", ".join(str(p) for p in pngs))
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


DEFAULT_COMPILE_CACHE = "~/.cache/mpsjax/xla"


def enable_compile_cache(path: str | None) -> str | None:
    """Keep the compiled programs on disk so that a rerun of a case skips their compile (about 10 of the 17 s to
    the end of a 5 mm dam break's first 40 steps); returns the folder used, None when off. JAX_COMPILATION_CACHE_DIR
    wins."""
    if os.environ.get("JAX_COMPILATION_CACHE_DIR"):
        return os.environ["JAX_COMPILATION_CACHE_DIR"]
    path = path if path is not None else os.environ.get("MPSJAX_COMPILE_CACHE", DEFAULT_COMPILE_CACHE)
    if path.strip().lower() in ("", "none", "off"):
        return None
    import jax

    folder = Path(path).expanduser()
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)  # the small setup programs too
    return str(folder)


def main(argv: list[str] | None = None, restart: bool = False) -> int:
    """The `mpsjax` command line on `argv` (default sys.argv[1:]); returns the exit status. With `restart` (only
    from `entry`) a command may replace the process by itself with huge pages for a large model."""
    from mpsjax.hugepages import AUTO_FROM, SWITCH

    parser = argparse.ArgumentParser(
        prog="mpsjax", description="MPS numerical offshore tank in JAX",
        epilog=f"On Linux, run, sweep and calibrate restart once with huge pages for XLA's buffers when the model has "
               f"at least {AUTO_FROM} particle slots (faster there, slower below); {SWITCH}=0 turns that off, "
               f"{SWITCH}=1 forces it.")
    parser.add_argument("--compile-cache", default=None, metavar="DIR",
                        help="folder of compiled programs kept between runs (default $MPSJAX_COMPILE_CACHE, else "
                        f"{DEFAULT_COMPILE_CACHE}; 'none': off)")
    sub = parser.add_subparsers(dest="command", required=True)
    p_run = sub.add_parser("run", help="run a case (default: the Lobovsky dam break)")
    p_run.add_argument("config", nargs="?", default=None, help="YAML case file (default: Lobovsky dam break)")
    p_run.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key by dotted path")
    p_run.add_argument("--out", default=None, help="output folder (default: out/<case>)")
    p_run.add_argument("--quiet", action="store_true", help="no progress display")
    p_run.set_defaults(func=_cmd_run)
    p_sw = sub.add_parser("sweep", help="run a case for several values of one parameter")
    p_sw.add_argument("config", nargs="?", default=None, help="YAML case file (default: Lobovsky dam break)")
    p_sw.add_argument("--param", required=True, metavar="KEY=V1,V2,...", help="swept key and its values")
    p_sw.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key by dotted path")
    p_sw.add_argument("--out", default=None, help="output folder (default: out/<case>_sweep)")
    mode = p_sw.add_mutually_exclusive_group()
    mode.add_argument("--sequential", action="store_true", help="run members one after another")
    mode.add_argument("--batched", action="store_true", help="fail unless the members can be batched")
    p_sw.add_argument("--probe", default=None, help="pressure probe scored in summary.csv (default: first with data)")
    p_sw.add_argument("--vectorize", default="auto", choices=("auto", "vmap", "map"),
                      help="batched form: vmap (GPU, several devices), map (one CPU device), auto (default)")
    p_sw.add_argument("--window", default="3,5", help="tau window TAU0,TAU1 of NRMSD and oscillation (default 3,5)")
    p_sw.add_argument("--quiet", action="store_true", help="no progress display")
    p_sw.set_defaults(func=_cmd_sweep)
    p_cal = sub.add_parser("calibrate", help="fit a parameter to measured Cp by gradient descent")
    p_cal.add_argument("config", nargs="?", default=None, help="YAML case file (default: Lobovsky dam break)")
    p_cal.add_argument("--data", required=True, help="csv with columns tau,cp")
    p_cal.add_argument("--probe", required=True, help="pressure probe compared with the data")
    p_cal.add_argument("--param", required=True, help="key to fit: " + ", ".join(CALIBRATABLE_KEYS))
    p_cal.add_argument("--init", required=True, type=float, help="initial value")
    p_cal.add_argument("--window", required=True, help="tau window TAU0,TAU1 of the loss")
    p_cal.add_argument("--steps", type=int, default=30, help="optimiser iterations (default 30)")
    p_cal.add_argument("--lr", type=float, default=0.2, help="Adam learning rate on log(param) (default 0.2)")
    p_cal.add_argument("--mode", choices=CALIBRATION_MODES, default=None,
                       help="gradient mode (default: forward for up to 4 parameters); segments: truncated-horizon "
                       "gradient for chaotic windows")
    p_cal.add_argument("--horizon", type=float, default=None,
                       help=f"segment length in s of --mode segments (default {CALIBRATION_HORIZON})")
    p_cal.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key by dotted path")
    p_cal.add_argument("--out", required=True, help="output folder")
    p_cal.set_defaults(func=_cmd_calibrate)
    p_plot = sub.add_parser("plot", help="write PNG figures of a result.h5")
    p_plot.add_argument("result", help="path to result.h5")
    p_plot.add_argument("--times", default=None, help="comma-separated snapshot times (s)")
    p_plot.add_argument("--out", default=None, help="folder for the PNGs (default: beside result.h5)")
    p_plot.set_defaults(func=_cmd_plot)
    args = parser.parse_args(argv)
    args.restart = restart
    enable_compile_cache(args.compile_cache)
    return args.func(args)


def entry() -> int:
    """The `mpsjax` command: restarted once with huge pages at once if MPSJAX_HUGE_PAGES=1, or by `run`, `sweep` and
    `calibrate` once the case is read if its model is large enough (`mpsjax.hugepages`); then `main`."""
    from mpsjax.hugepages import restart_with_huge_pages

    restart_with_huge_pages()
    return main(restart=True)


if __name__ == "__main__":
    sys.exit(entry())
