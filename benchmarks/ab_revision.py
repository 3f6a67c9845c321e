"""Before/after timing of a change, in one process: the step of the working tree against the same step with one
module taken from a git revision (--rev, --module), with one function replaced (--before-attr), with config
overrides (--after-set), with a model variant (--before-model) or compiled with XLA options (--after-option),
interleaved, from the same flowing state.

    python benchmarks/ab_revision.py --rev HEAD --module multigrid --l0 0.005 --warm 0.3 --steps 80 --rounds 4
    python benchmarks/ab_revision.py --after-set multigrid.precision=float32 --l0 0.005
    python benchmarks/ab_revision.py --before-attr neighbors.row_counts=table_build:_cumsum --l0 0.005
    python benchmarks/ab_revision.py --before-model ab_variants:multigrid_over_the_domain --l0 0.005
    python benchmarks/ab_revision.py --after-option xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED

The module at REV (`git show REV:mpsjax/MODULE.py`) is loaded under its own name and swapped into every mpsjax
module that refers to it, or to a function imported from it, while variant "before" is traced, and the methods of
its classes are swapped on the classes themselves; the module-level functions and the methods the step calls at
trace time then come from REV. Both variants run `--steps` steps from the state at
`--warm` s (run with the working tree), alternating for `--rounds` rounds, compile excluded; prints ms per step of
each, their ratio, and the largest pressure and position difference between the variants after the first round (0
when the change keeps the arithmetic). A multigrid hierarchy kept in the state is replaced, for each variant, by
an empty one of its own layout (rebuilt at the first step of every chunk). Writes DIR/ab_revision.json with --out.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import inspect
import json
import os
import platform
import subprocess
import sys
import time
from contextlib import contextmanager, nullcontext
from datetime import date
from pathlib import Path

import jax
import numpy as np

import mpsjax
from mpsjax import hugepages, multigrid
from mpsjax.config import load_config
from mpsjax.model import build_model, make_params
from mpsjax.simulate import allocate_neighbors, run
from mpsjax.step import make_chunk


def load_revision(rev: str, module: str):
    """mpsjax.MODULE as it was at git revision REV, as a separate module object."""
    root = Path(mpsjax.__file__).resolve().parent.parent
    src = subprocess.run(["git", "show", f"{rev}:mpsjax/{module}.py"], cwd=root, check=True, capture_output=True,
                         text=True).stdout
    spec = importlib.util.spec_from_loader(f"mpsjax_{module}_at_{rev}", loader=None)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    exec(compile(src, f"{rev}:mpsjax/{module}.py", "exec"), mod.__dict__)
    return mod


_MISSING = object()


def swapped(module: str, replacement):
    """Context: every loaded mpsjax module's attribute `module` (the imported module) set to `replacement`, every
    name imported from it (`from mpsjax.MODULE import f`) set to the replacement's `f`, and the methods of every
    class of the module set to those of the replacement's class of that name (the model's objects keep their
    class, so its methods must change in place)."""
    current = sys.modules[f"mpsjax.{module}"]

    class _Swap:
        def __enter__(self):
            self.patched = []
            for name, m in list(sys.modules.items()):
                if not name.startswith("mpsjax.") or m is current:
                    continue
                for attr, value in list(vars(m).items()):
                    if value is current:
                        self.patched.append((m, attr, value, replacement))
                    elif (inspect.isfunction(value) and value.__module__ == current.__name__
                          and hasattr(replacement, attr)):  # functions only: classes stay those the model holds
                        self.patched.append((m, attr, value, getattr(replacement, attr)))
            if not self.patched:
                raise SystemExit(f"no mpsjax module imports mpsjax.{module} or a name from it; nothing to swap")
            # the model holds instances of the current classes: their methods are swapped on the class itself
            self.methods = []
            for attr, cls in list(vars(current).items()):
                old_cls = getattr(replacement, attr, None)
                if not (inspect.isclass(cls) and cls.__module__ == current.__name__ and inspect.isclass(old_cls)):
                    continue
                for name, value in list(vars(old_cls).items()):
                    if inspect.isfunction(value) or isinstance(value, (staticmethod, classmethod, property)):
                        self.methods.append((cls, name, cls.__dict__.get(name, _MISSING), value))
            for m, attr, _, new in self.patched:
                setattr(m, attr, new)
            for cls, name, _, new in self.methods:
                setattr(cls, name, new)

        def __exit__(self, *exc):
            for m, attr, old, _ in self.patched:
                setattr(m, attr, old)
            for cls, name, old, _ in self.methods:
                if old is _MISSING:
                    delattr(cls, name)
                else:
                    setattr(cls, name, old)

    return _Swap()


def bench_attr(source: str):
    """NAME of benchmarks/SCRIPT.py, for a source 'SCRIPT:NAME'."""
    script, attr = source.split(":")
    spec = importlib.util.spec_from_file_location(f"bench_{script}", Path(__file__).parent / f"{script}.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    return getattr(bench, attr)


@contextmanager
def replaced(spec: str):
    """Context: mpsjax.MODULE.NAME set to NAME of benchmarks/SCRIPT.py (spec 'MODULE.NAME=SCRIPT:NAME'), for the
    functions that the step looks up in their module when it is traced."""
    target, source = spec.split("=")
    module, name = target.rsplit(".", 1)
    mod = importlib.import_module(f"mpsjax.{module}")
    current = getattr(mod, name)
    setattr(mod, name, bench_attr(source))
    try:
        yield
    finally:
        setattr(mod, name, current)


def _option(text: str) -> tuple[str, bool | int | str]:
    """'KEY=VALUE' of --after-option: true/false as bools, integers as ints, anything else as the string."""
    key, _, value = text.partition("=")
    if value.lower() in ("true", "false"):
        return key, value.lower() == "true"
    try:
        return key, int(value)
    except ValueError:
        return key, value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rev", default=None, help="git revision of the 'before' module")
    ap.add_argument("--module", default=None, help="module name inside mpsjax, e.g. multigrid")
    ap.add_argument("--after-set", action="append", default=[], metavar="KEY=VALUE",
                    help="config overrides of the 'after' variant only")
    ap.add_argument("--before-attr", default=None, metavar="MODULE.NAME=SCRIPT:NAME",
                    help="trace 'before' with mpsjax.MODULE.NAME replaced by NAME of benchmarks/SCRIPT.py, e.g. "
                         "neighbors.row_counts=table_build:_cumsum")
    ap.add_argument("--before-model", default=None, metavar="SCRIPT:NAME",
                    help="trace 'before' with the model that NAME of benchmarks/SCRIPT.py makes of the working tree's "
                         "(a model-build change), e.g. ab_variants:multigrid_over_the_domain")
    ap.add_argument("--after-option", action="append", default=[], metavar="XLA_OPTION=VALUE",
                    help="compile 'after' with this XLA debug option (jit's compiler_options, per executable), e.g. "
                         "xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_CONCURRENCY_OPTIMIZED")
    ap.add_argument("config", nargs="?", default=None, help="case (default: the Lobovsky dam break)")
    ap.add_argument("--l0", type=float, default=0.005)
    ap.add_argument("--warm", type=float, default=0.3, help="simulated seconds before the timing (s)")
    ap.add_argument("--steps", type=int, default=80)
    ap.add_argument("--rounds", type=int, default=4)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    if (args.rev is None) != (args.module is None) or (args.rev is None and not args.after_set
                                                        and args.before_attr is None and args.before_model is None
                                                        and not args.after_option):
        raise SystemExit("give --rev and --module (a module at a revision), --after-set (a config variant), "
                         "--before-attr (a function replaced), --before-model (a model variant) or --after-option "
                         "(XLA options)")
    options = dict(_option(o) for o in args.after_option)
    if options:  # an option XLA does not know fails here, before the warm-up run
        try:
            jax.jit(lambda x: x).lower(0.0).compile(compiler_options=options)
        except Exception as e:  # jax raises its runtime error type, which differs between versions
            raise SystemExit(f"--after-option: {e}") from None
    cfg = load_config(args.config, [f"particle_spacing={args.l0}", f"time.end={args.warm}", *args.set])
    warm = run(cfg)
    model, state = warm.model, warm.state
    params = make_params(cfg, model.dtype)
    nbrs = allocate_neighbors(model, state)
    model_after, nbrs_after = model, nbrs
    if args.after_set:
        cfg_after = load_config(args.config, [f"particle_spacing={args.l0}", f"time.end={args.warm}", *args.set,
                                              *args.after_set])
        model_after = build_model(cfg_after)[0]
        assert model_after.n_particles == model.n_particles, "--after-set must keep the particle set"
        nbrs_after = allocate_neighbors(model_after, state)  # its own table: a key may change the table's form
    if args.before_model:
        model = bench_attr(args.before_model)(model)
        nbrs = allocate_neighbors(model, state)
    states = {"before": state, "after": state}
    revision = None if args.rev is None else load_revision(args.rev, args.module)
    if state.preconditioner is not None:
        # each variant starts from an empty hierarchy of its own layout (rebuilt at its first step), so that a
        # multigrid module that stores the hierarchy differently can be compared
        n = model.n_particles
        states["after"] = dataclasses.replace(state, preconditioner=multigrid.placeholder(model_after.multigrid, n,
                                                                                          model.dtype))
        mg = revision if args.module == "multigrid" else multigrid
        states["before"] = dataclasses.replace(state, preconditioner=mg.placeholder(model.multigrid, n, model.dtype))
    after = jax.jit(make_chunk(model_after, args.steps)).lower(states["after"], nbrs_after, params).compile(
        compiler_options=options or None)
    old = nullcontext() if revision is None else swapped(args.module, revision)
    with old, (nullcontext() if args.before_attr is None else replaced(args.before_attr)):
        before = jax.jit(make_chunk(model, args.steps)).lower(states["before"], nbrs, params).compile()
    times: dict[str, list[float]] = {"before": [], "after": []}
    diff = {}
    for r in range(args.rounds):
        outs = {}
        order = (("before", before, nbrs), ("after", after, nbrs_after))
        for name, fn, nb in order if r % 2 == 0 else order[::-1]:
            t0 = time.perf_counter()
            out = jax.block_until_ready(fn(states[name], nb, params))
            times[name].append((time.perf_counter() - t0) / args.steps * 1e3)
            outs[name] = out
            if bool(np.any(np.asarray(out[2].overflow))):
                raise SystemExit(f"{name}: the neighbour table overflowed within {args.steps} steps; use fewer")
        if r == 0:
            (sb, _, db), (sa, _, da) = outs["before"], outs["after"]
            diff = {"pressure_max_abs_pa": float(np.max(np.abs(np.asarray(sb.pressure) - np.asarray(sa.pressure)))),
                    "position_max_abs_l0": float(np.max(np.abs(np.asarray(sb.position) - np.asarray(sa.position))))
                    / args.l0,
                    "ppe_iterations_before": float(np.mean(np.asarray(db.ppe_iterations))),
                    "ppe_iterations_after": float(np.mean(np.asarray(da.ppe_iterations)))}
    res = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "devices": jax.local_device_count(), "cores": os.cpu_count(), "memory": hugepages.describe(),
           "rev": args.rev, "module": args.module, "after_set": args.after_set, "before_attr": args.before_attr,
           "before_model": args.before_model, "after_options": options,
           "l0": args.l0,
           "n_particles": model.n_particles, "warm_s": args.warm, "steps": args.steps,
           "ms_per_step": {k: v for k, v in times.items()},
           "median_ms": {k: float(np.median(v)) for k, v in times.items()},
           "after_over_before": float(np.median(times["after"]) / np.median(times["before"])), **diff}
    print(json.dumps(res, indent=2))
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "ab_revision.json").write_text(json.dumps(res, indent=2))


if __name__ == "__main__":
    hugepages.restart_with_huge_pages()  # with MPSJAX_HUGE_PAGES=1, as the `mpsjax` command
    main()
