"""Initial particle arrangement of a rectangular tank: fluid blocks plus wall and dummy layers.

Convention: particle centres sit on a cell-centred lattice, (i + 1/2) l0 from the wall surfaces, so the wall
surface lies l0/2 in front of the first wall layer and every fluid particle is one l0 from its wall neighbour.
"""

from __future__ import annotations

import numpy as np

from mpsjax.config import Config, ConfigError

FLUID, WALL, DUMMY = 0, 1, 2


def _cells(length: float, l0: float, key: str) -> int:
    n = int(round(length / l0))
    if abs(n * l0 - length) > 1e-6 * l0:
        raise ConfigError(f"{key}: {length} m must be a whole multiple of particle_spacing ({l0} m)")
    return n


def build_tank(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) and kinds (N,) of fluid, wall and dummy particles; fluid first, then walls."""
    l0 = cfg.particle_spacing
    nx = _cells(cfg.tank.length, l0, "tank.length")
    ny = _cells(cfg.tank.height, l0, "tank.height")
    layers = cfg.tank.wall_layers + cfg.tank.dummy_layers
    fluid = set()
    for x0, y0, x1, y1 in cfg.fluid.blocks:
        i0, i1 = int(np.ceil(x0 / l0 - 0.5 - 1e-9)), int(np.floor(x1 / l0 - 0.5 + 1e-9))
        j0, j1 = int(np.ceil(y0 / l0 - 0.5 - 1e-9)), int(np.floor(y1 / l0 - 0.5 + 1e-9))
        fluid.update((i, j) for i in range(max(i0, 0), min(i1, nx - 1) + 1)
                     for j in range(max(j0, 0), min(j1, ny - 1) + 1))
    fluid_ij = np.array(sorted(fluid, key=lambda ij: (ij[1], ij[0])), dtype=np.int64).reshape(-1, 2)
    wall_ij, wall_layer = [], []
    for j in range(-layers, ny):
        for i in range(-layers, nx + layers):
            lx = -i if i < 0 else (i - nx + 1 if i >= nx else 0)
            ly = -j if j < 0 else 0
            layer = max(lx, ly)
            if layer > 0:
                wall_ij.append((i, j))
                wall_layer.append(layer)
    wall_ij = np.array(wall_ij, dtype=np.int64)
    wall_kind = np.where(np.array(wall_layer) <= cfg.tank.wall_layers, WALL, DUMMY)
    ij = np.concatenate([fluid_ij, wall_ij], axis=0)
    position = (ij + 0.5) * l0
    kind = np.concatenate([np.full(len(fluid_ij), FLUID), wall_kind]).astype(np.int8)
    return position, kind
