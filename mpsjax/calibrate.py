"""Gradient-based calibration of simulation parameters (c_s, γ, ν, α) against a measured probe series.

The loss is the mean squared error of Cp = p/(ρ g H) over a τ window, on the data's time base (the simulated
series linearly interpolated to the data's τ). Its gradient runs through the whole time loop:

- the PPE solve is differentiated implicitly (`ppe.solve` wraps PCG in `lax.custom_linear_solve`: one more
  solve per step, no unrolled iterations);
- the neighbour tables and the free-surface / Dirichlet flags are constants of the derivative (integer indices
  and comparisons carry no tangent). The derivative is that of the flow with the current particle topology:
  exact between rebuilds and surface-flag switches, blind to the jump when a particle enters or leaves the
  surface set. For the short windows used here that is what finite differences see too (tests check it).

Modes: "forward" (`jax.jvp`, one tangent per parameter, memory independent of the rollout length: the
default for up to 4 parameters) and "reverse" (`jax.value_and_grad` over a scan of `jax.checkpoint`-ed chunks:
memory grows with the number of chunks, not of steps; the default for more parameters).

"segments" is for windows where particle motion is chaotic and the whole-run derivative is useless (its
tangent grows without bound): the run is cut into segments of `horizon` seconds, and each segment's tangent
starts from zero at the segment's simulated state. The gradient is then the sum over segments of the
derivative of that segment's share of the loss with its start state held fixed: the effect of the parameter on
the pressure within one horizon, without its chaotic long-range effect on the particle arrangement (the same
truncation as truncated back-propagation through time). It is exact for each segment (tests check it against
finite differences from the same start state) and biased for the whole window, by design.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mpsjax.config import CALIBRATABLE_KEYS, CALIBRATION_HORIZON, CALIBRATION_MODES, PARAM_KEYS, Config, ConfigError
from mpsjax.metrics import load_reference
from mpsjax.model import Model, Params, ParticleState, build_model
from mpsjax.neighbors import Spare
from mpsjax.simulate import allocate_neighbors, grown_capacity, overflow_mask
from mpsjax.step import make_chunk

CALIBRATABLE = {k: PARAM_KEYS[k] for k in CALIBRATABLE_KEYS}  # config key -> Params field (all positive)
FORWARD_MODE_MAX_PARAMS = 4


class CalibrationError(RuntimeError):
    """A loss evaluation went wrong (non-finite values, PPE not converging); says which and where."""


@dataclass(frozen=True)
class CpData:
    """Measured Cp samples inside the window, as τ and Cp (the case's reference height defines both)."""

    tau: np.ndarray
    cp: np.ndarray
    window: tuple[float, float]

    @classmethod
    def from_arrays(cls, tau: np.ndarray, cp: np.ndarray, window: tuple[float, float]) -> CpData:
        tau, cp = np.asarray(tau, np.float64), np.asarray(cp, np.float64)
        keep = (tau >= window[0]) & (tau <= window[1]) & np.isfinite(tau) & np.isfinite(cp)
        if keep.sum() < 2:
            raise ConfigError(f"window: {window} holds {int(keep.sum())} data samples; need at least 2")
        return cls(tau=tau[keep], cp=cp[keep], window=(float(window[0]), float(window[1])))

    @classmethod
    def from_csv(cls, path: str | Path, window: tuple[float, float]) -> CpData:
        """A csv with a header naming columns `tau` and `cp` (any order, extra columns ignored)."""
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"data: no such file {path}")
        with open(path) as fh:
            header = [h.strip().lower() for h in fh.readline().split(",")]
        if "tau" not in header or "cp" not in header:
            raise ConfigError(f"data: {path} needs columns 'tau' and 'cp' in its header, found {header}")
        tau, cp = load_reference(str(path)) if header[:2] == ["tau", "cp"] else _columns(path, header)
        return cls.from_arrays(tau, cp, window)


def _columns(path: Path, header: list[str]) -> tuple[np.ndarray, np.ndarray]:
    raw = np.genfromtxt(path, delimiter=",", skip_header=1)
    return raw[:, header.index("tau")], raw[:, header.index("cp")]


@dataclass
class Objective:
    """loss(values) and its gradient for a case, probe, data and parameter keys; jitted once, re-jitted only
    when the neighbour table has to grow."""

    model: Model
    keys: tuple[str, ...]
    data: CpData
    probe: str
    mode: str
    n_steps: int
    chunk_steps: int
    state0: ParticleState
    params0: Params
    nbrs0: object  # jax-md NeighborList at state0, grown when an evaluation overflows it
    _fns: dict = dataclasses.field(default_factory=dict)
    _extra: int | Spare = 0
    evaluations: int = 0
    last_segments: list = dataclasses.field(default_factory=list)  # per segment of the last "segments" gradient
    last_cp: tuple | None = None  # (t, Cp) of the last "segments" gradient's run
    _last_run: tuple | None = None  # (values, probe series) of the last "segments" gradient
    keep_segment_states: bool = False  # keep each segment's start state (for segment_finite_differences)

    @property
    def dt(self) -> float:
        return float(self.params0.dt)

    @property
    def probe_index(self) -> int:
        """Column of the fitted probe in the run's probe series."""
        return self.model.probes.names.index(self.probe)

    @property
    def horizon(self) -> float | None:
        """Segment length (s) of the "segments" gradient; None in the other modes."""
        return self.chunk_steps * self.dt if self.mode == "segments" else None

    def params(self, values: Sequence[float]) -> Params:
        return dataclasses.replace(self.params0, **{CALIBRATABLE[k]: jnp.asarray(v, self.model.dtype)
                                                    for k, v in zip(self.keys, values, strict=True)})

    def _rollout(self, params: Params):
        """Probe series (n_chunks*chunk_steps, P) and health flags of one run from the initial state."""
        chunk = make_chunk(self.model, self.chunk_steps)

        def body(carry, _):
            st, nb = carry
            st, nb, d = chunk(st, nb, params)
            flags = (jnp.bitwise_or.reduce(d.overflow), jnp.all(d.finite), jnp.sum(~d.ppe_converged),
                     jnp.sum(d.escaped))
            return (st, nb), (d.probes, flags)

        if self.mode == "reverse":
            body = jax.checkpoint(body)
        n_chunks = math.ceil(self.n_steps / self.chunk_steps)
        _, (probes, flags) = jax.lax.scan(body, (self.state0, self.nbrs0), None, length=n_chunks)
        overflow, finite, unconverged, escaped = flags
        health = {"overflow": jnp.bitwise_or.reduce(overflow), "finite": jnp.all(finite),
                  "unconverged": jnp.sum(unconverged), "escaped": jnp.sum(escaped)}
        return probes.reshape(-1, probes.shape[-1]), health

    def _loss_of_series(self, series: jnp.ndarray, params: Params, tau: jnp.ndarray, cp_data: jnp.ndarray):
        """Loss of one probe's pressure series (one value per step from step 1) against data (tau, cp_data), and
        (t, Cp) of the series."""
        cfg = self.model.cfg
        scale = 1.0 / (params.density * params.gravity * cfg.reference_height)
        t = params.dt * jnp.arange(1, series.shape[0] + 1)
        t_data = tau / jnp.sqrt(params.gravity / cfg.reference_height)
        cp = jnp.interp(t_data, t, series * scale)
        return jnp.mean((cp - cp_data) ** 2), (t, series * scale)

    def _data(self) -> tuple[jnp.ndarray, jnp.ndarray]:
        return jnp.asarray(self.data.tau), jnp.asarray(self.data.cp)

    def _compiled(self, kind: str) -> Callable:
        """The jitted rollout: "value" gives the probe series, the forward-mode "grad" also their tangents. Neither
        sees the data (the loss is a small program of its own), so one compile serves every data set and probe of
        the case over the same number of steps (a twin experiment, a second sensor). Reverse mode needs the
        loss inside: it takes the data as arguments."""
        if kind not in self._fns:
            def rollout(values):
                return self._rollout(self.params(values))

            if kind == "value":
                fn = rollout
            elif self.mode == "forward":
                def fn(values):
                    basis = jnp.eye(values.shape[0], dtype=values.dtype)
                    # the primal outputs do not depend on the tangent, but the batched PCG loop marks them batched
                    probes, tangent, health = jax.vmap(lambda e: jax.jvp(rollout, (values,), (e,), has_aux=True))(
                        basis)
                    return probes[0], jax.tree_util.tree_map(lambda a: a[0], health), tangent
            else:
                def fn(values, tau, cp_data):
                    def loss(v):
                        probes, health = rollout(v)
                        val, (t, cp) = self._loss_of_series(probes[:, self.probe_index], self.params(v), tau, cp_data)
                        return val, (health, t, cp)

                    return jax.value_and_grad(loss, has_aux=True)(values)
            self._fns[kind] = jax.jit(fn)
        return self._fns[kind]

    def _loss_fns(self) -> tuple[Callable, Callable]:
        """Jitted loss of a probe series, and (loss, its derivative along each (series tangent, parameter
        direction))."""
        if "loss" not in self._fns:
            def loss(series, values, tau, cp_data):
                return self._loss_of_series(series, self.params(values), tau, cp_data)

            def grad(series, tangent, values, tau, cp_data):
                basis = jnp.eye(values.shape[0], dtype=values.dtype)

                def along(ts, e):  # total derivative: through the series and through the parameters themselves
                    return jax.jvp(lambda s, v: loss(s, v, tau, cp_data)[0], (series, values), (ts, e))

                val, grads = jax.vmap(along)(tangent, basis)
                return val[0], grads

            self._fns["loss"] = (jax.jit(loss), jax.jit(grad))
        return self._fns["loss"]

    def _call(self, kind: str, values: Sequence[float]):
        v = jnp.asarray(values, self.model.dtype)
        # reverse mode returns ((loss, (health, t, cp)), grad) and takes the data; the others (probes, health, ...)
        reverse = kind == "grad" and self.mode == "reverse"
        args = self._data() if reverse else ()
        while True:
            out = self._compiled(kind)(v, *args)
            health = out[0][1][0] if reverse else out[1]
            ran_out = int(health["overflow"])
            if not ran_out:
                break
            # grow the capacities that ran out and redo the evaluation
            self._extra = grown_capacity(self._extra, self.nbrs0, ran_out)
            self.nbrs0 = self.model.search.allocate(self.state0.position, extra_capacity=self._extra)
            self._fns.clear()
        self.evaluations += 1
        if not bool(health["finite"]) or int(health["escaped"]) > 0:
            raise CalibrationError(f"{dict(zip(self.keys, values, strict=True))}: the run blew up "
                                   f"(non-finite values or {int(health['escaped'])} escaped particle-steps) "
                                   f"within the first {self.n_steps} steps")
        return out

    def value(self, values: Sequence[float]) -> tuple[float, np.ndarray, np.ndarray]:
        """Loss and the simulated (t, Cp) series at `values`."""
        probes, _ = self._call("value", values)
        i = self.probe_index
        loss, (t, cp) = self._loss_fns()[0](probes[:, i], jnp.asarray(values, self.model.dtype), *self._data())
        return float(loss), np.asarray(t), np.asarray(cp)

    def value_and_grad(self, values: Sequence[float]) -> tuple[float, np.ndarray]:
        """Loss and d loss / d values (forward, reverse or truncated-horizon "segments" mode, as `mode`)."""
        if self.mode == "segments":
            return self._segments_value_and_grad(values)
        if self.mode == "reverse":
            (loss, _), grad = self._call("grad", values)
            return float(loss), np.asarray(grad)
        probes, _, tangent = self._call("grad", values)
        i = self.probe_index
        loss, grad = self._loss_fns()[1](probes[:, i], tangent[:, :, i], jnp.asarray(values, self.model.dtype),
                                         *self._data())
        return float(loss), np.asarray(grad)

    def _segment_fns(self) -> tuple[Callable, Callable, Callable]:
        """Jitted (value chunk, chunk with its tangent from a fixed start state, d loss / d series)."""
        if "segments" not in self._fns:
            chunk = make_chunk(self.model, self.chunk_steps)
            i = self.probe_index

            def value(st, nb, values):
                return chunk(st, nb, self.params(values))

            def tangent(st, nb, values):
                def f(vals):
                    out = chunk(st, nb, self.params(vals))
                    return out[2].probes[:, i], out

                basis = jnp.eye(values.shape[0], dtype=values.dtype)
                # the primal outputs do not depend on the tangent, but the batched PCG loop marks them
                # batched: keep axis 0 and take member 0
                _, tan, out = jax.vmap(lambda e: jax.jvp(f, (values,), (e,), has_aux=True))(basis)
                return jax.tree_util.tree_map(lambda a: a[0], out), tan

            def dloss(series, values, tau, cp_data):
                return jax.grad(lambda s_: self._loss_of_series(s_, self.params(values), tau, cp_data)[0])(series)

            self._fns["segments"] = (jax.jit(value), jax.jit(tangent), jax.jit(dloss))
        return self._fns["segments"]

    def _segments_value_and_grad(self, values: Sequence[float]) -> tuple[float, np.ndarray]:
        """Truncated-horizon gradient (module docstring): a value run up to the window, then segments of
        `chunk_steps` steps, each with its tangent started from zero; overflow re-runs the segment."""
        value_fn, tangent_fn, dloss_fn = self._segment_fns()
        v = jnp.asarray(values, self.model.dtype)
        params = self.params(values)
        cfg = self.model.cfg
        t_window0 = self.data.window[0] / math.sqrt(cfg.fluid.gravity / cfg.reference_height)
        s_len = self.chunk_steps
        n_chunks = math.ceil(self.n_steps / s_len)
        i = self.probe_index
        st, nb = self.state0, self.nbrs0
        series, tangents, starts = [], [], []
        for k in range(n_chunks):
            needed = (k + 1) * s_len * self.dt >= t_window0 - self.dt  # the chunk reaches into the window
            extra, grown = 0, 0
            while True:
                if needed:
                    (st1, nb1, d), tan = tangent_fn(st, nb, v)
                else:
                    st1, nb1, d = value_fn(st, nb, v)
                ran_out = overflow_mask(d)
                if not ran_out:
                    break
                extra, grown = grown_capacity(extra, nb, ran_out), grown + 1
                if grown > 20:
                    raise CalibrationError(f"steps {k * s_len + 1}..{(k + 1) * s_len}: the neighbour table keeps "
                                           f"overflowing ({nb.idx.shape[1]} slots per row)")
                nb = allocate_neighbors(self.model, st, extra, previous=nb)
            if not bool(jnp.all(d.finite)) or int(jnp.sum(d.escaped)) > 0:
                raise CalibrationError(f"{dict(zip(self.keys, values, strict=True))}: the run blew up "
                                       f"(non-finite values or {int(jnp.sum(d.escaped))} escaped particle-steps) "
                                       f"in steps {k * s_len + 1}..{(k + 1) * s_len}")
            series.append(np.asarray(d.probes[:, i]))
            tangents.append(np.asarray(tan) if needed else np.zeros((len(values), s_len)))
            starts.append((k, (st, nb) if self.keep_segment_states else None) if needed else None)
            st, nb = st1, nb1
        full = jnp.asarray(np.concatenate(series))
        loss, (t, cp) = self._loss_of_series(full, params, *self._data())
        loss = float(loss)
        self.last_cp = (np.asarray(t), np.asarray(cp))
        self._last_run = (np.asarray(values, np.float64), full)
        w = np.asarray(dloss_fn(full, v, *self._data())).reshape(n_chunks, s_len)
        per_segment = np.einsum("kps,ks->kp", np.stack(tangents), w)
        self.last_segments = [{"first_step": s0[0] * s_len + 1, "steps": s_len, "grad": g.tolist(), "_start": s0[1]}
                              for s0, g in zip(starts, per_segment, strict=True) if s0 is not None]
        self.evaluations += 1
        return loss, per_segment.sum(axis=0)

    def segment_finite_differences(self, rel_step: float) -> np.ndarray:
        """Central differences (n_segments, n_params) of each segment's share of the loss, from the start states
        of the last "segments" gradient and with the other segments' series held: what its gradient sums."""
        if not self.last_segments or self.last_segments[0]["_start"] is None:
            raise RuntimeError("segment_finite_differences needs a 'segments' value_and_grad evaluation first, "
                               "with keep_segment_states = True")
        value_fn = self._segment_fns()[0]
        i = self.probe_index
        x, base = self._last_run
        out = np.zeros((len(self.last_segments), len(x)))
        for k, seg in enumerate(self.last_segments):
            st, nb = seg["_start"]
            lo = seg["first_step"] - 1
            for j in range(len(x)):
                h = rel_step * x[j]
                losses = []
                for sign in (1, -1):
                    xs = x.copy()
                    xs[j] += sign * h
                    _, _, d = value_fn(st, nb, jnp.asarray(xs, self.model.dtype))
                    if bool(jnp.any(d.overflow)):
                        raise CalibrationError(f"segment from step {lo + 1}: neighbour table overflowed at "
                                               f"{xs.tolist()}")
                    series = base.at[lo:lo + seg["steps"]].set(d.probes[:, i])
                    losses.append(float(self._loss_of_series(series, self.params(xs), *self._data())[0]))
                out[k, j] = (losses[0] - losses[1]) / (2 * h)
        return out


def make_objective(cfg: Config, keys: Sequence[str], data: CpData, probe: str, mode: str | None = None,
                   chunk_steps: int | None = None, horizon: float | None = None) -> Objective:
    """Objective over the steps that reach the end of the data window (not `time.end`); mode "segments" cuts
    the gradient into segments of `horizon` seconds (default 0.025 s)."""
    keys = tuple(keys)
    for k in keys:
        if k not in CALIBRATABLE:
            raise ConfigError(f"param: {k!r} cannot be calibrated; allowed: {', '.join(CALIBRATABLE)}")
    if mode is None:
        mode = "forward" if len(keys) <= FORWARD_MODE_MAX_PARAMS else "reverse"
    if mode not in CALIBRATION_MODES:
        raise ConfigError(f"mode: {mode!r} must be one of {', '.join(CALIBRATION_MODES)}")
    if horizon is not None and mode != "segments":
        raise ConfigError(f"horizon: only the 'segments' mode takes a horizon (mode is {mode!r})")
    names = [p.name for p in cfg.probes.pressure]
    if probe not in names:
        raise ConfigError(f"probe: no pressure probe {probe!r} in the case (have: {', '.join(names)})")
    model, state, params = build_model(cfg)
    t_end = data.window[1] / math.sqrt(cfg.fluid.gravity / cfg.reference_height)
    n_steps = int(math.ceil(t_end / cfg.time.dt)) + 1
    if mode == "segments":
        horizon = CALIBRATION_HORIZON if horizon is None else horizon
        if not (cfg.time.dt <= horizon <= n_steps * cfg.time.dt):
            raise ConfigError(f"horizon: {horizon} s must lie between time.dt = {cfg.time.dt} s and the run to "
                              f"the end of the window, {n_steps * cfg.time.dt:.4g} s")
        chunk_steps = int(round(horizon / cfg.time.dt))
    elif chunk_steps is None:  # about sqrt(n) steps per chunk: balances stored carries against recomputation
        chunk_steps = max(1, int(round(math.sqrt(n_steps))))
    return Objective(model=model, keys=keys, data=data, probe=probe, mode=mode, n_steps=n_steps,
                     chunk_steps=chunk_steps, state0=state, params0=params,
                     nbrs0=model.search.allocate(state.position))


@dataclass
class Calibration:
    keys: tuple[str, ...]
    initial: np.ndarray
    value: np.ndarray
    history: list[dict]
    wall_time: float


def calibrate(objective: Objective, initial: Sequence[float], steps: int = 30, learning_rate: float = 0.2,
              rtol: float = 1e-3, loss_tol: float = 0.0, log: Callable | None = print) -> Calibration:
    """Adam (optax, b1 = 0.5 to damp the overshoot of a one-parameter valley) on log(parameter), so parameters
    stay positive and steps are relative; the learning rate halves every 10 iterations.

    Stops after `steps` iterations, when the loss is at most `loss_tol`, or once the relative parameter change
    of an iteration is below `rtol` for 3 iterations in a row. The fitted value is the one of lowest loss seen.
    `history` lists {iteration, value, loss, grad} of every evaluation.
    """
    import optax

    x0 = np.asarray(initial, np.float64)
    if np.any(x0 <= 0):
        raise ConfigError(f"init: {x0.tolist()} must be positive")
    opt = optax.adam(optax.exponential_decay(learning_rate, transition_steps=10, decay_rate=0.5), b1=0.5)
    z = jnp.log(jnp.asarray(x0))
    state = opt.init(z)
    history: list[dict] = []
    quiet = 0
    t0 = _time.perf_counter()
    for it in range(steps + 1):
        x = np.exp(np.asarray(z))
        loss, g = objective.value_and_grad(x)
        history.append({"iteration": it, "value": x.tolist() if len(x) > 1 else float(x[0]), "loss": loss,
                        "grad": g.tolist() if len(g) > 1 else float(g[0])})
        if log is not None:
            log(f"iteration {it:3d}: " + ", ".join(f"{k} = {v:.6g}" for k, v in zip(objective.keys, x, strict=True))
                + f", loss = {loss:.6e}, d loss/d param = {np.array2string(g, precision=4)}")
        if it == steps or quiet >= 3 or loss <= loss_tol:
            break
        updates, state = opt.update(jnp.asarray(g * x), state)  # chain rule: d loss / d log x = x d loss / d x
        z_new = optax.apply_updates(z, updates)
        quiet = quiet + 1 if float(jnp.max(jnp.abs(z_new - z))) < rtol else 0
        z = z_new
    best = min(history, key=lambda h: h["loss"])
    value = np.atleast_1d(np.asarray(best["value"], np.float64))
    return Calibration(keys=objective.keys, initial=x0, value=value, history=history,
                       wall_time=_time.perf_counter() - t0)


def write_calibration(path: str | Path, cal: Calibration, extra: dict | None = None) -> Path:
    """DIR/calibration.json: param, initial, value (the fitted one: lowest loss seen), history."""
    one = len(cal.keys) == 1
    out = {"param": cal.keys[0] if one else list(cal.keys),
           "initial": float(cal.initial[0]) if one else cal.initial.tolist(),
           "value": float(cal.value[0]) if one else cal.value.tolist(),
           "history": cal.history, "wall_s": cal.wall_time, **(extra or {})}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    return path


def plot_calibration(out_dir: str | Path, cal: Calibration, data: CpData, fits: dict[str, tuple], probe: str,
                     ) -> list[Path]:
    """PNGs: loss and parameter against iteration; Cp(τ) of `fits` ({label: (tau, cp)}) against the data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    it = [h["iteration"] for h in cal.history]
    vals = np.array([np.atleast_1d(h["value"]) for h in cal.history])
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.8))
    a1.semilogy(it, [h["loss"] for h in cal.history], marker="o", ms=3)
    a1.set_xlabel("iteration")
    a1.set_ylabel("loss: mean squared Cp error")
    for j, k in enumerate(cal.keys):
        a2.plot(it, vals[:, j], marker="o", ms=3, label=k)
    a2.set_xlabel("iteration")
    a2.set_ylabel("parameter")
    a2.legend()
    for a in (a1, a2):
        a.grid(alpha=0.3)
    fig.tight_layout()
    p1 = out / "calibration_history.png"
    fig.savefig(p1, dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(data.tau, data.cp, color="0.5", lw=1.2, label="data")
    for label, (tau, cp) in fits.items():
        keep = (tau >= data.window[0] - 0.5) & (tau <= data.window[1] + 0.1)
        ax.plot(tau[keep], cp[keep], lw=0.9, label=label)
    ax.axvspan(*data.window, color="0.9", zorder=0)
    ax.set_xlabel("τ = t √(g/H)")
    ax.set_ylabel(f"Cp at {probe}")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    p2 = out / "calibration_fit.png"
    fig.savefig(p2, dpi=120)
    plt.close(fig)
    return [p1, p2]
