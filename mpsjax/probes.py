"""Probes evaluated inside the jitted loop every step: wall pressure sensors, surge front, water-level gauges.

Pressure sensor, method 'wall' (default): the mean PPE pressure of the first-layer wall particles whose centres
lie in the sensor footprint (tangential half-width max(size, l0)/2 around the sensor centre, the nearest wall
particle if none), i.e. what the wall itself feels. Method 'kernel': an MPS-kernel weighted mean (radius re_grad)
of fluid and wall pressures around the sensor point, each shifted hydrostatically to the sensor height.
Surge front: leading fluid particle x + l0/2. Water level at x_g: top fluid particle within l0 of x_g, + l0/2.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

from mpsjax.config import Config
from mpsjax.geometry import DUMMY, FLUID, WALL
from mpsjax.kernel import weight


@dataclass(frozen=True)
class Probes:
    """Probe definitions resolved against the initial particles (host side)."""

    names: tuple[str, ...]
    units: tuple[str, ...]
    kinds: tuple[str, ...]
    attrs: tuple[dict, ...]
    wall_weights: np.ndarray  # (P_wall, N)
    wall_slots: tuple[int, ...]  # output slot of each wall probe
    kernel_points: np.ndarray  # (P_kernel, d)
    kernel_slots: tuple[int, ...]
    gauge_x: np.ndarray  # (G,)
    gauge_slots: tuple[int, ...]
    front_slot: int | None
    l0: float
    re: float

    @property
    def count(self) -> int:
        return len(self.names)

    def evaluate(self, position: jnp.ndarray, pressure: jnp.ndarray, kind: jnp.ndarray, g: jnp.ndarray,
                 rho: jnp.ndarray) -> jnp.ndarray:
        """All probe values at one instant, in the order of `names`."""
        out = jnp.zeros(self.count, position.dtype)
        if self.wall_slots:
            out = out.at[jnp.array(self.wall_slots)].set(jnp.asarray(self.wall_weights, position.dtype) @ pressure)
        fluid = kind == FLUID
        if self.kernel_slots:
            pts = jnp.asarray(self.kernel_points, position.dtype)
            d = position[None, :, :] - pts[:, None, :]
            w = weight(jnp.sqrt(jnp.sum(d * d, axis=-1)), self.re) * (kind != DUMMY)[None, :]
            shifted = pressure[None, :] + rho * g * d[..., -1]  # hydrostatic shift to the sensor height
            val = jnp.sum(w * shifted, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1e-30)
            out = out.at[jnp.array(self.kernel_slots)].set(val)
        if self.gauge_slots:
            near = fluid[None, :] & (jnp.abs(position[None, :, 0] - jnp.asarray(self.gauge_x)[:, None]) < self.l0)
            top = jnp.max(jnp.where(near, position[None, :, -1], -jnp.inf), axis=1)
            out = out.at[jnp.array(self.gauge_slots)].set(jnp.where(jnp.isfinite(top), top + self.l0 / 2, 0.0))
        if self.front_slot is not None:
            front = jnp.max(jnp.where(fluid, position[:, 0], -jnp.inf)) + self.l0 / 2
            out = out.at[self.front_slot].set(front)
        return out


def build_probes(cfg: Config, position: np.ndarray, kind: np.ndarray, spacing: np.ndarray | None = None) -> Probes:
    """Resolve the configured probes against the initial particles; `spacing` (N,) is each particle's l0 where
    resolutions differ (multiresolution), so the first wall layer and the footprint follow the local lattice."""
    l0 = cfg.particle_spacing
    sp = np.full(len(position), l0) if spacing is None else np.asarray(spacing, np.float64)
    length = cfg.tank.length
    names, units, kinds, attrs = [], [], [], []
    wall_rows, wall_slots, kpts, kslots = [], [], [], []
    wall = kind == WALL
    for p in cfg.probes.pressure:
        x, y = p.position
        slot = len(names)
        names.append(p.name)
        units.append("Pa")
        kinds.append("pressure")
        a = {"position": [float(x), float(y)], "method": p.method, "size": float(p.size)}
        if p.reference:
            a["reference"] = p.reference
        side = abs(x - length) < 1e-9 or abs(x) < 1e-9  # side wall (tangential = y) or bottom (tangential = x)
        if p.method == "wall":
            if side:  # depth behind the wall surface
                behind = (position[:, 0] - x) if x > 0 else (x - position[:, 0])
                tang = np.abs(position[:, 1] - y)
            else:  # bottom
                behind = -position[:, 1]
                tang = np.abs(position[:, 0] - x)
            first = wall & (behind > 0) & (behind < sp)  # the first layer of the local lattice
            half = np.maximum(p.size, sp) / 2 + 1e-9 * l0
            sel = first & (tang <= half)
            if not sel.any():
                cand = np.where(first)[0]
                sel = np.zeros_like(first)
                sel[cand[np.argmin(tang[cand])]] = True
            row = sel / sel.sum()
            wall_rows.append(row)
            wall_slots.append(slot)
            chosen = np.where(sel)[0]
            a["particles"] = [int(i) for i in chosen]
            a["particle_y" if side else "particle_x"] = [float(position[i, 1 if side else 0]) for i in chosen]
        else:
            kpts.append([x, y])
            kslots.append(slot)
        attrs.append(a)
    gx, gslots = [], []
    for gauge in cfg.probes.water_level:
        gslots.append(len(names))
        names.append(gauge.name)
        units.append("m")
        kinds.append("water_level")
        attrs.append({"x": float(gauge.x)})
        gx.append(gauge.x)
    front = None
    if cfg.probes.surge_front:
        front = len(names)
        names.append("front")
        units.append("m")
        kinds.append("surge_front")
        attrs.append({"column_width": float(cfg.column_width)})
    n = len(position)
    return Probes(
        names=tuple(names), units=tuple(units), kinds=tuple(kinds), attrs=tuple(attrs),
        wall_weights=np.array(wall_rows).reshape(-1, n), wall_slots=tuple(wall_slots),
        kernel_points=np.array(kpts, dtype=np.float64).reshape(-1, position.shape[1]), kernel_slots=tuple(kslots),
        gauge_x=np.array(gx, dtype=np.float64), gauge_slots=tuple(gslots), front_slot=front,
        l0=l0, re=cfg.kernel.re_grad * l0,
    )
