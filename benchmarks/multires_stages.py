"""Where a multiresolution step's time goes, against the all-fine step of the same tank (issue 5, stage 4).

    python benchmarks/multires_stages.py --l0 0.1 --out benchmarks/results/multires_stages_l0_0.1
    python benchmarks/multires_stages.py --case dam_break --warm-time 0.5 --out benchmarks/results/stages_dam

`--case tank` (default): the 120 m x 10 m still-water tank of `experiments/multires_perf.py` (fine where
x < 30 m, 75 % coarse), after `--warm` steps from rest. `--case dam_break`: the 5 mm Lobovsky dam break,
`configs/dam_break_lobovsky.yaml` against `configs/dam_break_lobovsky_multires.yaml`, each run to
`--warm-time` s first. Then the whole step and, each jitted alone on that state (median of `--repeat` calls,
compile excluded), the predictor, the resolution changes (`multires.convert`), the border map update when it
is kept and when it is rebuilt, one pair geometry, the prepare stage, the PPE solve and the corrector; the same
for the all-fine model (CG). `--set KEY=VALUE` overrides both setups (e.g. neighbors.backend=cells). Prints and
writes DIR/multires_stages.json.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from datetime import date
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from multires_perf import _config, _snap  # noqa: E402
from run import _timeit  # noqa: E402 -- benchmarks/run.py: median wall time of a compiled call

from mpsjax.config import load_config  # noqa: E402
from mpsjax.model import build_model, make_params  # noqa: E402
from mpsjax.simulate import allocate_neighbors, run  # noqa: E402
from mpsjax.step import _convert, make_step, make_substages  # noqa: E402


def _timed(fn, *args, repeat: int):
    """Median wall time (ms) of a compiled call, and its result."""
    out = fn(*args)
    return 1e3 * _timeit(fn, *args, repeat=repeat), out


def tank_state(l0: float, fine_fraction: float | None, warm: int, extra: list[str] = ()):
    """The still-water tank after `warm` steps from rest: model, state, table, params."""
    model, state, params = build_model(_config(l0, fine_fraction, 1e-3, extra))
    nbrs = allocate_neighbors(model, state)
    step = jax.jit(make_step(model))
    for _ in range(warm):
        state, nbrs, _ = step(state, nbrs, params)
    return model, state, nbrs, params


def case_state(config: str, warm_time: float, extra: list[str] = ()):
    """A case file run to `warm_time` s (`simulate.run`): model, state, a fresh table, params."""
    cfg = load_config(config, [f"time.end={warm_time}", *extra])
    warm = run(cfg)
    return warm.model, warm.state, allocate_neighbors(warm.model, warm.state), make_params(cfg, warm.model.dtype)


def stages(model, state, nbrs, params, repeat: int) -> dict:
    step = jax.jit(make_step(model))
    st = make_substages(model)
    ms = {"n_particles": model.n_particles}
    ms["step"], _ = _timed(step, state, nbrs, params, repeat=repeat)
    ms["predict"], pred = _timed(jax.jit(st.predict), state, nbrs, params, repeat=repeat)
    if model.multires:
        ms["convert"], _ = _timed(jax.jit(lambda p, s: _convert(model, p, s)), pred, state, repeat=repeat)
        ms["map_kept"], nb = _timed(jax.jit(model.search.update), pred.r_star, nbrs, state.active, repeat=repeat)
        ms["map_rebuilt"], _ = _timed(jax.jit(model.search.rebuild), pred.r_star, nbrs, state.active,
                                       repeat=repeat)
    else:
        ms["table_kept"], nb = _timed(jax.jit(model.search.update), pred.r_star, nbrs, repeat=repeat)
        ms["table_rebuilt"], _ = _timed(jax.jit(model.search.rebuild), pred.r_star, nbrs, repeat=repeat)
    ms["pairs"], _ = _timed(jax.jit(model.search.pairs), pred.r_star, nb, repeat=repeat)
    ms["prepare"], prob = _timed(jax.jit(st.prepare), state, pred, nb, params, repeat=repeat)
    ms["solve"], (p, info) = _timed(jax.jit(st.solve), state, prob, repeat=repeat)
    ms["ppe_iterations"] = int(info.iterations)
    ms["correct"], _ = _timed(jax.jit(st.correct), state, prob, p, info, nb, params, repeat=repeat)
    return ms


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=("tank", "dam_break"), default="tank")
    ap.add_argument("--l0", type=float, default=0.1, help="fine spacing of the tank case, m")
    ap.add_argument("--warm", type=int, default=3, help="tank case: steps from rest before the timing")
    ap.add_argument("--warm-time", type=float, default=0.5, help="dam break: simulated seconds before the timing")
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--out", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override for both setups")
    args = ap.parse_args()
    result = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(), "date": date.today().isoformat(),
              "backend": jax.default_backend(), "case": args.case, "unit": "ms", "set": args.set}
    if args.case == "tank":
        l0 = result["l0_fine"] = _snap(args.l0)
        setups = {"all_fine": lambda: tank_state(l0, None, args.warm, args.set),
                  "coarse_75pct": lambda: tank_state(l0, 0.25, args.warm, args.set)}
    else:
        root = Path(__file__).resolve().parents[1] / "configs"
        result["warm_time"] = args.warm_time
        setups = {name: (lambda f=f: case_state(str(root / f), args.warm_time, args.set)) for name, f in
                  (("all_fine", "dam_break_lobovsky.yaml"), ("multires", "dam_break_lobovsky_multires.yaml"))}
    for name, setup in setups.items():
        result[name] = stages(*setup(), args.repeat)
        print(name, json.dumps(result[name]), flush=True)
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "multires_stages.json").write_text(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
