"""Run a case: jitted scan chunks (one per output interval), overflow re-allocation, failure checks, HDF5 output."""

from __future__ import annotations

import math
import time as _time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from mpsjax.config import Config, to_yaml
from mpsjax.model import Model, Params, ParticleState, build_model, grow_slots
from mpsjax.multires import grow_table
from mpsjax.neighbors import ALL_CAPACITIES, Spare, capacities
from mpsjax.step import StepDiagnostics, make_run_chunk


class SimulationError(RuntimeError):
    """A run went wrong (NaN, escaped particles, PPE not converging); the message says what, where and when."""


@dataclass
class RunResult:
    """What a finished run returns: final state, per-step diagnostics and probe series (numpy)."""

    model: Model
    state: ParticleState
    diagnostics: dict[str, np.ndarray]
    probes: dict[str, np.ndarray]
    wall_time: float
    reallocations: int
    path: Path | None = None
    slot_growths: int = 0  # times a multiresolution model got more spare slots (`more_slots`)
    capacities: dict[str, int] | None = None  # the last table's capacities (`neighbors.capacities`)


def _plan(cfg: Config) -> tuple[int, int]:
    """Total steps and steps per chunk (one chunk per output interval)."""
    n_total = int(math.ceil(cfg.time.end / cfg.time.dt - 1e-9))
    per = max(1, int(round(cfg.time.output_every / cfg.time.dt)))
    return n_total, min(per, n_total)


def _first_failure(d: dict, model: Model, fail_run: int, max_failed: int) -> tuple[int | None, str, int]:
    """Index of the first failed step in a chunk and its message; also the running count of unconverged solves."""
    n = len(d["time"])
    for k in range(n):
        t, step = float(d["time"][k]), int(d["step"][k])
        where = f"step {step} (t = {t:.5f} s)"
        if not d["finite"][k]:
            i, x = int(d["worst"][k]), d["worst_position"][k]
            return k, f"{where}: non-finite position or pressure, first at particle {i} near {np.round(x, 4)}", fail_run
        if d["escaped"][k] > 0:
            i, x = int(d["worst"][k]), d["worst_position"][k]
            return k, (f"{where}: {int(d['escaped'][k])} fluid particle(s) left the domain "
                       f"{np.round(model.lower, 4)}..{np.round(model.upper, 4)}; first: particle {i} at "
                       f"{np.round(x, 4)} m"), fail_run
        if d["out_of_slots"][k]:
            return k, (f"{where}: fluid particles crossed the resolution border but no spare slot was left after "
                       f"{MAX_REALLOCATIONS} growths in a row (now {model.spare[0]} fine and {model.spare[1]} "
                       f"coarse spare slots); raise multires.spare (now {model.cfg.multires.spare}, allowed 0..4)"
                       ), fail_run
        fail_run = 0 if d["ppe_converged"][k] else fail_run + 1
        if fail_run >= max_failed:
            return k, (f"{where}: PPE did not converge for {fail_run} consecutive steps (last: "
                       f"{int(d['ppe_iterations'][k])} iterations, relative residual "
                       f"{float(d['ppe_residual'][k]):.2e}, "
                       f"tolerance {model.cfg.pressure.tolerance:.1e}, max_iterations "
                       f"{model.cfg.pressure.max_iterations})"), fail_run
    return None, "", fail_run


def _to_numpy(diags: StepDiagnostics, step0: int) -> dict[str, np.ndarray]:
    out = {k: np.asarray(v) for k, v in vars(diags).items()}
    out["step"] = step0 + 1 + np.arange(len(out["time"]))
    return out


def run(cfg: Config, out_dir: str | Path | None = None, progress: Callable | None = None,
        params: Params | None = None, extra_capacity: int = 0) -> RunResult:
    """Run a validated case to `time.end`; writes DIR/result.h5 (+ result.xmf) when `out_dir` is given.

    `progress(step, n_total, time, ppe_iterations, particle_steps_per_s)` is called after every output interval.
    `extra_capacity` adds slots to (negative: removes them from) the first neighbour table, e.g. to exercise
    the overflow re-run.
    On failure the HDF5 file keeps everything up to the failing step and SimulationError is raised.
    """
    model, state, default_params = build_model(cfg)
    params = default_params if params is None else params
    n_total, per_chunk = _plan(cfg)
    nbrs = allocate_neighbors(model, state, extra_capacity)
    writer, path = open_writer(model, state, out_dir) if out_dir is not None else (None, None)
    all_diags: list[dict] = []
    runner = ChunkRunner(model)
    fail_run = 0
    done = 0
    t_start = _time.perf_counter()
    try:
        while done < n_total:
            n = min(per_chunk, n_total - done)
            nbrs, (new_state, new_nbrs, diags) = runner(state, nbrs, params, n, where=f"step {done}")
            if runner.model is not model:  # more spare slots: its conversions ran out
                model = runner.model
                if writer is not None:
                    writer.update_attrs(n_particles=model.n_particles, n_fluid=model.n_fluid)
            d = _to_numpy(diags, done)
            k, msg, fail_run = _first_failure(d, model, fail_run, cfg.pressure.max_failed_steps)
            if k is not None:
                d = {key: v[: k + 1] for key, v in d.items()}
            all_diags.append(d)
            if writer is not None:
                _append(writer, model, d)
            if k is not None:
                raise SimulationError(msg)
            state, nbrs = new_state, new_nbrs
            done += n
            if writer is not None:
                _snapshot(writer, model, state)
            if progress is not None:
                el = _time.perf_counter() - t_start
                progress(done, n_total, float(state.time), float(np.mean(d["ppe_iterations"])),
                         model.n_particles * done / max(el, 1e-9))
        if writer is not None:
            writer.set_status("completed")
    except BaseException as exc:
        if writer is not None:
            writer.set_status("failed", str(exc))
        raise
    finally:
        if writer is not None:
            writer.close()
    wall = _time.perf_counter() - t_start
    diag = {k: np.concatenate([d[k] for d in all_diags]) for k in all_diags[0]} if all_diags else {}
    probes_out = {name: diag["probes"][:, i] for i, name in enumerate(model.probes.names)} if diag else {}
    return RunResult(model=model, state=state, diagnostics=diag, probes=probes_out, wall_time=wall,
                     reallocations=runner.reallocations, path=path, slot_growths=runner.growths,
                     capacities=capacities(nbrs))


CHUNK_STEPS = 64  # steps one compiled chunk of `mpsjax run` holds (`step.make_run_chunk`): the same program for
#                   every output interval and end time of a model; longer intervals take several calls


class ChunkRunner:
    """Runs `n` steps from a state, re-running a chunk from its start with a larger neighbour table while a step
    overflowed (`run_growing`) and, for a multiresolution model, with more spare slots while its conversions ran
    out (`more_slots`): the one re-run loop of `mpsjax run` and the step-by-step tools. By default the steps go in
    chunks of at most CHUNK_STEPS (`step.make_run_chunk`, compiled once per model whatever `n`); a `make(model, n)`
    given instead (an n-step function of (state, nbrs, params)) is compiled once per model and n. `model` is the
    (possibly grown) model the outputs belong to."""

    def __init__(self, model: Model, make: Callable[[Model, int], Callable] | None = None):
        self.model, self.make = model, make
        self.compiled: dict[tuple[int, int], Callable] = {}
        self.reallocations = self.growths = 0

    def __call__(self, state: ParticleState, nbrs, params: Params, n: int, where: str = "") -> tuple[object, tuple]:
        """(the table the first chunk ran with, the outputs of the n steps from `state`)."""
        if self.make is not None:
            return self._chunk(state, nbrs, params, n, where)
        first, parts = None, []
        for start in range(0, n, CHUNK_STEPS):
            ran, (state, nbrs, diags) = self._chunk(state, nbrs, params, min(CHUNK_STEPS, n - start), where)
            first = ran if first is None else first
            parts.append(diags)
            if not _healthy(diags):  # the caller stops the run at that step (`_first_failure`): no more chunks
                break
        diags = parts[0] if len(parts) == 1 else jax.tree.map(lambda *xs: np.concatenate(xs), *parts)
        return first, (state, nbrs, diags)

    def _program(self, n: int) -> Callable:
        if self.make is not None:
            key = (self.model.n_particles, n)
            if key not in self.compiled:
                self.compiled[key] = jax.jit(self.make(self.model, n))
            return self.compiled[key]
        key = (self.model.n_particles, CHUNK_STEPS)
        if key not in self.compiled:
            self.compiled[key] = jax.jit(make_run_chunk(self.model, CHUNK_STEPS))
        fn = self.compiled[key]

        def first_n(state, nbrs, params):  # the rows of the n steps taken, on the host
            state, nbrs, diags = fn(state, nbrs, params, np.int32(n))
            return state, nbrs, jax.tree.map(lambda x: np.asarray(x)[:n], diags)

        return first_n

    def _chunk(self, state: ParticleState, nbrs, params: Params, n: int, where: str) -> tuple[object, tuple]:
        for in_a_row in range(MAX_REALLOCATIONS + 1):
            nbrs, out, grown = run_growing(self._program(n), self.model, state, nbrs, params, where=where)
            self.reallocations += grown
            short = slots_short(self.model, out[2])
            if not short or in_a_row == MAX_REALLOCATIONS:  # then the out-of-slots step stops the run
                break
            self.model, state, nbrs = more_slots(self.model, state, nbrs, short)
            self.compiled.clear()  # the old model's programs are not called again
            self.growths += 1
        return nbrs, out


def _healthy(diags: StepDiagnostics) -> bool:
    """No step of a chunk went wrong in a way that always stops a run (non-finite values, escaped particles)."""
    return bool(np.all(np.asarray(diags.finite))) and not bool(np.any(np.asarray(diags.escaped)))


def slots_short(model: Model, diags: StepDiagnostics, steps: np.ndarray | None = None) -> int:
    """Which spare slots a multiresolution chunk ran out of (`multires.SHORT_FINE` | `SHORT_COARSE`), 0 for none;
    `steps` masks the steps that count (a batched chunk's idle ones do not)."""
    return any_bits(diags.out_of_slots, steps) if model.multires else 0


def any_bits(values: np.ndarray, steps: np.ndarray | None = None) -> int:
    """Bitwise OR of per-step flag bits on the host, over the steps `steps` marks (default all)."""
    bits = np.asarray(values).astype(np.int64)
    if steps is not None:
        bits = np.where(steps, bits, 0)
    return int(np.bitwise_or.reduce(bits.ravel(), initial=0))


def more_slots(model: Model, state: ParticleState, nbrs, short: int, batch_axes: int = 0):
    """(model, state, border map) with more spare slots on the side(s) in `short` (`model.grow_slots`), the map
    renumbered to match, for a re-run of the chunk that ran out: a recompile, instead of stopping the run."""
    new, grown, ins = grow_slots(model, state, short, batch_axes)
    return new, grown, grow_table(nbrs, ins, model.park, model.search.origin, batch_axes)


MAX_REALLOCATIONS = 10  # growths of one table in a row before a run stops: each adds a quarter of a capacity


def run_growing(fn: Callable, model: Model, state: ParticleState, nbrs, params: Params,
                where: str = "") -> tuple[object, tuple, int]:
    """`fn(state, nbrs, params)` (a jitted chunk or step), re-run from its start with a larger table at `state`
    while any of its steps overflowed, so that nothing is ever silently wrong; only the capacities that ran out
    grow (`grown_capacity`).

    Returns the table it ran with, `fn`'s outputs and the re-allocations it took; the one re-run loop of
    `mpsjax run` and the step-by-step tools."""
    extra = Spare()
    for grown in range(MAX_REALLOCATIONS + 1):
        out = fn(state, nbrs, params)
        ran_out = overflow_mask(out[2])
        if not ran_out:
            return nbrs, out, grown
        extra = grown_capacity(extra, nbrs, ran_out)
        nbrs = allocate_neighbors(model, state, extra, previous=nbrs)
    raise SimulationError(f"{where or 'a chunk'}: the neighbour table keeps overflowing after {MAX_REALLOCATIONS} "
                          f"re-allocations in a row ({nbrs.idx.shape[1]} slots per row)")


def overflow_mask(diags: StepDiagnostics, steps: np.ndarray | None = None) -> int:
    """Bits of the table capacities that ran out in any step of a chunk (`neighbors.ROW` | RUN | NEAR), 0 for
    none; `steps` masks the steps that count (a batched chunk's idle ones do not)."""
    return any_bits(diags.overflow, steps)


def grown_capacity(extra: int | Spare, table, overflow: int = ALL_CAPACITIES) -> Spare:
    """Spare slots after `table` ran out of the capacities in `overflow` (bits; default all): each of those grows by
    a quarter of its size, at least 4, the others keep theirs (the one growth rule of every re-run on overflow:
    runs, sweeps, calibration, the tools). A border map says no more than that it overflowed: all grow."""
    return Spare.of(extra).grown(overflow, table)


def allocate_neighbors(model: Model, state: ParticleState, extra_capacity: int | Spare = 0,
                       previous: object | None = None):
    """The first neighbour table (or border map) of a state, on the host; spare slots of a multiresolution
    model are left out, and a border map re-allocated from `previous` (the table at `state`) sticks to it."""
    if model.multires:
        return model.search.allocate(state.position, extra_capacity=extra_capacity, active=state.active,
                                     previous=previous)
    return model.search.allocate(state.position, extra_capacity=extra_capacity)


def open_writer(model: Model, state: ParticleState, out_dir: str | Path, cfg: Config | None = None):
    """Create DIR/result.h5 (+ .xmf) with the case attributes, config and initial snapshot; `cfg` defaults to
    the model's (a batched sweep member passes its own, which differs only in a parameter)."""
    from mpsjax.io import ResultWriter

    cfg = model.cfg if cfg is None else cfg
    path = Path(out_dir) / "result.h5"
    path.parent.mkdir(parents=True, exist_ok=True)
    probes = {name: {"units": u, "kind": k, **a} for name, u, k, a in
              zip(model.probes.names, model.probes.units, model.probes.kinds, model.probes.attrs, strict=True)}
    attrs = {"rho": cfg.fluid.density, "g": cfg.fluid.gravity, "particle_spacing": cfg.particle_spacing,
             "dt": cfg.time.dt, "reference_height": cfg.reference_height, "case": cfg.case,
             "n_particles": model.n_particles, "n_fluid": model.n_fluid, "source": cfg.pressure.source}
    if cfg.column_width is not None:
        attrs["column_width"] = cfg.column_width
    writer = ResultWriter(path, attrs=attrs, config_yaml=to_yaml(cfg), probes=probes, dim=model.dim)
    _snapshot(writer, model, state)
    return writer, path


def _append(writer, model: Model, d: dict) -> None:
    writer.append_probes(d["time"], {name: d["probes"][:, i] for i, name in enumerate(model.probes.names)})
    extra = {"removed": d["removed"]} if model.cfg.tank.on_escape == "remove" else {}
    if model.multires:  # resolution changes per step: what a pressure event of a multiresolution run lines up with
        extra["converted"] = d["converted"]
    writer.append_diagnostics(d["time"], ppe_iterations=d["ppe_iterations"], ppe_residual=d["ppe_residual"],
                              ppe_converged=d["ppe_converged"].astype(np.int8), n_surface=d["n_surface"],
                              max_speed=d["max_speed"], **extra)
    writer.flush()


def _snapshot(writer, model: Model, state: ParticleState) -> None:
    """Write the particles in use (a multiresolution model leaves out its parked spare slots)."""
    keep = np.ones(model.n_particles, bool) if state.active is None else np.asarray(state.active)
    extra = {} if model.scale is None else {"spacing": (model.scale * model.l0)[keep]}  # each particle's l0
    writer.write_snapshot(float(state.time), np.asarray(state.position)[keep], np.asarray(state.velocity)[keep],
                          np.asarray(state.pressure)[keep], model.kind[keep], **extra)
