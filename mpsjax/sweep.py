"""Parameter sweeps: one case for several values of one config key.

Keys that only change `Params` (Δt, ρ, ν, g, c_s, γ, compressibility) keep the particle set, so the members
run as ONE batched computation, each member with its own state, neighbour table and parameters, in one of two
forms (`vectorize`):
- `vmap`: one compiled `vmap`-ed step (`step.make_batched_chunk`), the batch axis sharded over the available
  devices. Members advance in lock-step by steps, not by time: a member with a smaller Δt takes more steps and
  the batch shrinks (is re-compiled smaller) when members finish. The form for GPUs and several devices.
- `map`: the same chunk as a `lax.map` over the members (`step.make_mapped_chunk`): one compile, but each member
  runs its own PCG iterations and frozen members cost nothing. The cheaper form on one CPU device.
`auto` (default) takes `map` on a single CPU device and `vmap` otherwise. Any other key (l0, source term,
geometry) changes the model, and those members run one after another through `simulate.run`.

Output: DIR/<member>/result.h5 in the layout of `mpsjax run`, and DIR/summary.csv with one row per member.
"""

from __future__ import annotations

import csv
import math
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import yaml

from mpsjax.config import PARAM_KEYS, Config, ConfigError, load_config, to_yaml
from mpsjax.metrics import score_pressure
from mpsjax.model import Model, Params, build_model, make_params
from mpsjax.neighbors import Spare
from mpsjax.simulate import (
    MAX_REALLOCATIONS,
    SimulationError,
    _append,
    _first_failure,
    _plan,
    _snapshot,
    allocate_neighbors,
    grown_capacity,
    more_slots,
    open_writer,
    overflow_mask,
    run,
    slots_short,
)
from mpsjax.step import make_batched_chunk, make_mapped_chunk

BATCHED_KEYS = PARAM_KEYS  # config keys that only change Params: one batched computation
VECTORIZE = ("auto", "vmap", "map")  # forms of the batched computation (module docstring)
SUMMARY_COLUMNS = ["result", "nrmsd", "peak_cp", "peak_tau", "oscillation", "wall_s", "status", "mode",
                   "dt_over_l0", "n_particles", "steps", "ppe_iterations_mean", "nrmsd_max", "impact_tau",
                   "bias", "nrmsd_lowpass", "message"]


@dataclass
class SweepMember:
    """One member of a sweep: its value and config, where its result went and how it ended."""

    value: object
    cfg: Config
    path: Path | None = None
    status: str = "pending"  # completed | failed
    message: str = ""
    wall_time: float = float("nan")  # s from the start of its (batched or own) computation to its end
    diagnostics: dict[str, np.ndarray] = field(default_factory=dict)
    probes: dict[str, np.ndarray] = field(default_factory=dict)
    scores: dict[str, float] = field(default_factory=dict)
    n_particles: int = 0


@dataclass
class SweepResult:
    key: str
    mode: str  # "batched" or "sequential"
    members: list[SweepMember]
    wall_time: float
    summary: Path | None
    devices: int
    reallocations: int = 0  # neighbour-table re-allocations (each re-runs a chunk)
    vectorize: str = ""  # "vmap" or "map" for a batched sweep


def member_configs(base: Config | str | Path | dict | None, key: str, values: Sequence,
                   overrides: Sequence[str] = ()) -> list[Config]:
    """Validated config of every member: the base case, `overrides`, then `key=value` (errors name the member)."""
    if not values:
        raise ConfigError(f"{key}: the sweep needs at least one value")
    if isinstance(base, Config):
        base = yaml.safe_load(to_yaml(base))
    cfgs = []
    for v in values:
        try:
            cfgs.append(load_config(base, [*overrides, f"{key}={v}"]))
        except ConfigError as exc:
            raise ConfigError(f"sweep member {key}={v}: {exc}") from exc
    return cfgs


def is_batchable(key: str, cfgs: Sequence[Config]) -> bool:
    """True when `key` maps to Params and the members' configs agree on everything else."""
    if key not in BATCHED_KEYS:
        return False
    section, name = key.split(".")
    ref = _without(cfgs[0], section, name)
    return all(_without(c, section, name) == ref for c in cfgs[1:])


def _without(cfg: Config, section: str, name: str) -> dict:
    data = yaml.safe_load(to_yaml(cfg))
    data[section].pop(name, None)
    return data


def sweep(base: Config | str | Path | dict | None, key: str, values: Sequence, *,
          overrides: Sequence[str] = (), out_dir: str | Path | None = None, progress: Callable | None = None,
          batched: bool | None = None, probe: str | None = None, window: tuple[float, float] = (3.0, 5.0),
          devices: Sequence | None = None, extra_capacity: int = 0, vectorize: str = "auto") -> SweepResult:
    """Run the case `base` (+ `overrides`) for every value of `key`; see the module docstring.

    batched: None = batched whenever the key allows it; False forces one-after-another runs.
    probe: the pressure probe scored in the summary (default: the first with reference data, else the first).
    progress(step, n_total, time, ppe_iterations, particle_steps_per_s) is called after every chunk.
    extra_capacity: slots added to (negative: removed from) the first neighbour table, as in `simulate.run`.
    vectorize: "vmap", "map" or "auto" (see the module docstring).
    A failing member is recorded (status 'failed', its message, its result.h5 kept up to the failure) and the
    others go on; SweepResult lists them all.
    """
    cfgs = member_configs(base, key, values, overrides)
    if batched and not is_batchable(key, cfgs):
        raise ConfigError(f"{key}: cannot be batched (batched keys: {', '.join(BATCHED_KEYS)})")
    mode = "batched" if (batched is None or batched) and is_batchable(key, cfgs) else "sequential"
    out = Path(out_dir) if out_dir is not None else None
    members = [SweepMember(value=v, cfg=c) for v, c in zip(values, cfgs, strict=True)]
    dirs = [None if out is None else out / f"{i:02d}_{key}={v}" for i, v in enumerate(values)]
    devices = list(jax.devices() if devices is None else devices)
    form = resolve_vectorize(vectorize, devices)
    t0 = _time.perf_counter()
    if mode == "batched":
        reallocations = _run_batched(members, key, dirs, progress, devices, extra_capacity, form)
    else:
        reallocations = _run_sequential(members, dirs, progress, extra_capacity)
    wall = _time.perf_counter() - t0
    probe_cfg = _summary_probe(cfgs[0], probe)
    for m in members:
        m.scores = _scores(m, probe_cfg, window)
    summary = None
    if out is not None:
        summary = out / "summary.csv"
        _write_summary(summary, key, members, mode, out)
    return SweepResult(key=key, mode=mode, members=members, wall_time=wall, summary=summary,
                       devices=len(devices) if mode == "batched" else 1, reallocations=reallocations,
                       vectorize=form if mode == "batched" else "")


def resolve_vectorize(vectorize: str, devices: Sequence) -> str:
    """The batched form for `devices`: `auto` is `map` on a single CPU device, else `vmap`; `map` needs one device.
    A multiresolution model takes either form, as a single-resolution one does."""
    if vectorize not in VECTORIZE:
        raise ConfigError(f"vectorize: must be one of {', '.join(VECTORIZE)}, got {vectorize!r}")
    if vectorize == "auto":
        return "map" if len(devices) == 1 and devices[0].platform == "cpu" else "vmap"
    if vectorize == "map" and len(devices) > 1:
        raise ConfigError(f"vectorize: 'map' runs the members on one device, but {len(devices)} were given; "
                          "use 'vmap' to shard the batch")
    return vectorize


def _run_sequential(members: list[SweepMember], dirs: list, progress: Callable | None,
                    extra_capacity: int) -> int:
    totals = [_plan(m.cfg)[0] for m in members]
    reallocations = 0
    for i, (m, d) in enumerate(zip(members, dirs, strict=True)):
        t0 = _time.perf_counter()
        member_progress = None if progress is None else partial(_offset_progress, progress, sum(totals[:i]),
                                                                sum(totals))
        try:
            res = run(m.cfg, d, progress=member_progress, extra_capacity=extra_capacity)
            reallocations += res.reallocations
            m.status, m.diagnostics, m.probes, m.path = "completed", res.diagnostics, res.probes, res.path
            m.n_particles = res.model.n_particles
        except SimulationError as exc:
            m.status, m.message = "failed", str(exc)
            m.path = None if d is None else d / "result.h5"
            if m.path is not None and m.path.is_file():
                from mpsjax.io import read_result

                r = read_result(m.path)
                m.probes = {k: v[1] for k, v in r.probes.items()}
                m.diagnostics = {"time": next(iter(r.probes.values()))[0] if r.probes else np.zeros(0),
                                 **r.diagnostics}
        m.wall_time = _time.perf_counter() - t0
    return reallocations


def _offset_progress(progress: Callable, offset: int, total: int, step, _n, t, its, rate) -> None:
    """Progress of one sequential member counted over the whole sweep, as in the batched mode."""
    progress(offset + step, total, t, its, rate)


def _stack(trees: Sequence):
    return jax.tree.map(lambda *xs: jnp.stack(xs), *trees)


def _take(tree, rows: Sequence[int]):
    idx = np.asarray(rows)
    return jax.tree.map(lambda x: x[idx], tree)


def _row(tree, r: int):
    """Member `r` of a stacked pytree."""
    return jax.tree.map(lambda x: x[r], tree)


def _member_numpy(diags: dict[str, np.ndarray], b: int, n: int, step0: int) -> dict[str, np.ndarray]:
    out = {k: v[:n, b] for k, v in diags.items()}
    out["step"] = step0 + 1 + np.arange(n)
    return out


class _Batch:
    """The device-side batch: which member sits in each slot, stacked state/table/params, sharding."""

    def __init__(self, model: Model, state, nbrs, params: list[Params], devices: list):
        self.model = model
        self.params_all = params
        self.devices = devices
        self.mesh = None
        if len(devices) > 1:
            self.mesh = jax.sharding.Mesh(np.asarray(devices), ("batch",),
                                          axis_types=(jax.sharding.AxisType.Auto,))
        self.slots: list[int] = []
        self.states = self.nbrs = self.params = None
        self._init = (state, nbrs)
        self.extra = Spare()
        self.reallocations = 0
        self._rebuild = jax.jit(jax.vmap(model.search.rebuild))  # multiresolution: (x, map, active)

    def width(self, n_live: int) -> int:
        k = len(self.devices)
        return int(math.ceil(n_live / k)) * k

    def place(self, tree):
        if self.mesh is None:
            return tree
        sharding = jax.sharding.NamedSharding(self.mesh, jax.sharding.PartitionSpec("batch"))
        return jax.tree.map(lambda x: jax.device_put(x, sharding), tree)

    def start(self, members: list[int]) -> None:
        state, nbrs = self._init
        slots = members + [members[0]] * (self.width(len(members)) - len(members))
        self.slots = slots
        self.states = self.place(_stack([state] * len(slots)))
        self.nbrs = self.place(_stack([nbrs] * len(slots)))
        self.params = self.place(_stack([self.params_all[m] for m in slots]))

    def run(self, chunk_for: Callable, n_active: list[int], k_steps: int):
        """One batched chunk (`chunk_for(model)` compiles it); when any active member's table overflows, every
        table grows (the shapes stay shared) and the chunk is re-run from its start, and so it is when a member's
        conversions ran out of spare slots, with more slots for all (`simulate.more_slots`)."""
        act = self.place(jnp.asarray(n_active))
        live = np.arange(k_steps)[:, None] < np.asarray(n_active)[None]
        in_a_row = 0
        while True:
            out = chunk_for(self.model)(self.states, self.nbrs, self.params, act)
            ran_out = overflow_mask(out[2], live)
            short = slots_short(self.model, out[2], live)
            if not ran_out and not (short and in_a_row < MAX_REALLOCATIONS):
                return out
            if not ran_out:
                self.model, states, nbrs = more_slots(self.model, self.states, self.nbrs, short, batch_axes=1)
                self.states, self.nbrs = self.place(states), self.place(nbrs)
                self._rebuild = jax.jit(jax.vmap(self.model.search.rebuild))
                in_a_row += 1
                continue
            width = self.nbrs.idx.shape[-1]
            self.extra = grown_capacity(self.extra, self.nbrs, ran_out)
            self.reallocations += 1
            if self.extra.most() > 50 * width:
                raise SimulationError("neighbour list keeps overflowing in the batched sweep")
            row = int(np.argmax(((np.asarray(out[2].overflow) != 0) & live).any(axis=0)))  # a member that ran out
            template = allocate_neighbors(self.model, _row(self.states, row), self.extra,
                                          previous=_row(self.nbrs, row) if self.model.multires else None)
            tables = self.place(_stack([template] * len(self.slots)))
            extra = (self.states.active,) if self.model.multires else ()
            self.nbrs = self._rebuild(self.states.position, tables, *extra)

    def shrink(self, live: list[int]) -> None:
        """Drop finished members once at most half the slots are live (each new width is one compile);
        the width stays a multiple of the device count."""
        width = self.width(len(live))
        if width > len(self.slots) // 2:
            return
        rows = [self.slots.index(m) for m in live]
        spare = [r for r in range(len(self.slots)) if r not in rows]
        rows = rows + spare[: width - len(rows)]
        self.slots = [self.slots[r] for r in rows]
        self.states, self.nbrs, self.params = (self.place(_take(t, rows))
                                               for t in (self.states, self.nbrs, self.params))


def _steps_per_slot(slots: list[int], live: list[int], done: list[int], n_total: list[int], per: list[int],
                    k_steps: int) -> list[int]:
    """Steps each batch slot takes in the next chunk: up to the member's next output boundary, 0 for finished
    members and for the padding copies of a member (it advances in its first slot only)."""
    first = {m: slots.index(m) for m in set(slots)}
    out = []
    for b, m in enumerate(slots):
        if m in live and done[m] < n_total[m] and first[m] == b:
            boundary = min(n_total[m], (done[m] // per[m] + 1) * per[m])
            out.append(min(k_steps, boundary - done[m]))
        else:
            out.append(0)
    return out


def _run_batched(members: list[SweepMember], key: str, dirs: list, progress: Callable | None,
                 devices: list, extra_capacity: int, vectorize: str = "vmap") -> int:
    model, state, _ = build_model(members[0].cfg)
    for m in members:
        m.n_particles = model.n_particles
    params = [make_params(m.cfg, model.dtype) for m in members]
    plans = [_plan(m.cfg) for m in members]
    n_total = [p[0] for p in plans]
    per = [p[1] for p in plans]
    nbrs = allocate_neighbors(model, state, extra_capacity)  # a multiresolution model's spare slots left out
    batch = _Batch(model, state, nbrs, params, devices)
    n_members = len(members)
    writers = [None] * n_members
    for i, d in enumerate(dirs):
        if d is not None:
            writers[i], members[i].path = open_writer(model, state, d, cfg=members[i].cfg)
    done = [0] * n_members
    fail_run = [0] * n_members
    diags_all: list[list[dict]] = [[] for _ in range(n_members)]
    live = list(range(n_members))
    batch.start(live)
    chunks: dict[tuple, Callable] = {}
    k_steps = _chunk_length(per, n_total)
    t_start = _time.perf_counter()
    total_steps = sum(n_total)
    try:
        make = make_mapped_chunk if vectorize == "map" else make_batched_chunk

        def chunk_for(mdl: Model) -> Callable:  # one compile per batch width and model (its slots may grow)
            sig = (len(batch.slots), k_steps, mdl.n_particles)
            if sig not in chunks:
                chunks[sig] = jax.jit(make(mdl, k_steps))
            return chunks[sig]

        while live:
            if vectorize == "vmap":  # a frozen member costs nothing under `map`: no re-compile
                batch.shrink(live)
            n_active = _steps_per_slot(batch.slots, live, done, n_total, per, k_steps)
            new_states, new_nbrs, diags = batch.run(chunk_for, n_active, k_steps)
            if batch.model is not model:  # more spare slots: a member's conversions ran out
                model = batch.model
                for w in writers:
                    if w is not None:
                        w.update_attrs(n_particles=model.n_particles, n_fluid=model.n_fluid)
            elapsed = _time.perf_counter() - t_start
            host = jax.device_get(vars(diags))
            snap_states = None
            finished = []
            for b, m in enumerate(batch.slots):
                n = n_active[b]
                if n == 0:
                    continue
                d = _member_numpy(host, b, n, done[m])
                k, msg, fail_run[m] = _first_failure(d, model, fail_run[m], members[m].cfg.pressure.max_failed_steps)
                if k is not None:
                    d = {key_: v[: k + 1] for key_, v in d.items()}
                diags_all[m].append(d)
                if writers[m] is not None:
                    _append(writers[m], model, d)
                if k is not None:
                    members[m].status, members[m].message = "failed", msg
                    finished.append(m)
                    continue
                done[m] += n
                if writers[m] is not None and (done[m] % per[m] == 0 or done[m] == n_total[m]):
                    if snap_states is None:
                        snap_states = jax.device_get(new_states)
                    _snapshot(writers[m], model, jax.tree.map(lambda x, b=b: x[b], snap_states))
                if done[m] >= n_total[m]:
                    members[m].status = "completed"
                    finished.append(m)
            for m in finished:
                members[m].wall_time = elapsed
                if writers[m] is not None:
                    if members[m].status == "failed":
                        writers[m].set_status("failed", members[m].message)
                    else:
                        writers[m].set_status("completed")
                    writers[m].close()
                    writers[m] = None
            batch.states, batch.nbrs = new_states, new_nbrs
            live = [m for m in live if m not in finished]
            if progress is not None:
                # the slowest live member's time; once all are done, the latest end (not 0)
                times = ([done[m] * members[m].cfg.time.dt for m in live]
                         or [max(done[m] * members[m].cfg.time.dt for m in range(n_members))])
                its = float(np.mean(host["ppe_iterations"]))
                progress(sum(done), total_steps, min(times), its,
                         model.n_particles * sum(done) / max(elapsed, 1e-9))
    except BaseException as exc:
        for m, w in enumerate(writers):
            if w is not None:
                members[m].status, members[m].message = "failed", f"sweep interrupted: {exc}"
                w.set_status("failed", members[m].message)
                w.close()
        raise
    for m in range(n_members):
        members[m].n_particles = batch.model.n_particles  # slots at the end (a multiresolution model may grow)
        if diags_all[m]:
            d = {k: np.concatenate([x[k] for x in diags_all[m]]) for k in diags_all[m][0]}
            members[m].diagnostics = d
            members[m].probes = {name: d["probes"][:, i] for i, name in enumerate(model.probes.names)}
    return batch.reallocations


def _chunk_length(per: list[int], n_total: list[int]) -> int:
    """Steps per batched chunk: the gcd of every member's output interval and length (then no member idles
    inside a chunk) unless it is under 10 steps; then the shortest output interval, members idling at their
    output boundaries."""
    g = math.gcd(*per, *n_total)
    return g if g >= min(10, min(per)) else min(per)


def _summary_probe(cfg: Config, name: str | None):
    probes = cfg.probes.pressure
    if name is not None:
        for p in probes:
            if p.name == name:
                return p
        raise ConfigError(f"probe: no pressure probe named {name!r} (have: {', '.join(p.name for p in probes)})")
    with_ref = [p for p in probes if p.reference is not None]
    return (with_ref or probes or [None])[0]


def _scores(m: SweepMember, probe, window) -> dict:
    cfg = m.cfg
    out = {"dt_over_l0": cfg.time.dt / cfg.particle_spacing,
           "steps": int(len(m.diagnostics.get("time", ()))),
           "ppe_iterations_mean": float(np.mean(m.diagnostics["ppe_iterations"]))
           if len(m.diagnostics.get("ppe_iterations", ())) else float("nan")}
    if probe is not None and probe.name in m.probes and len(m.probes[probe.name]):
        out.update(score_pressure(m.diagnostics["time"], m.probes[probe.name], rho=cfg.fluid.density,
                                  g=cfg.fluid.gravity, height=cfg.reference_height, reference=probe.reference,
                                  window=window))
    return out


def _write_summary(path: Path, key: str, members: list[SweepMember], mode: str, out: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=[key, *SUMMARY_COLUMNS])
        w.writeheader()
        for m in members:
            row = {key: m.value, "result": "" if m.path is None else str(m.path.relative_to(out)),
                   "wall_s": f"{m.wall_time:.3f}", "status": m.status, "mode": mode, "message": m.message,
                   "n_particles": m.n_particles or ""}
            for k, v in m.scores.items():
                row[k] = f"{v:.6g}" if isinstance(v, float) else v
            w.writerow(row)
