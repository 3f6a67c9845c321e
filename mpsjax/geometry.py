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


def _fluid_cells(cfg: Config, l0: float, nx: int, ny: int) -> np.ndarray:
    """(ny, nx) mask of the lattice cells whose centre lies in a fluid block (edges included, to rounding)."""
    mask = np.zeros((ny, nx), bool)
    for x0, y0, x1, y1 in cfg.fluid.blocks:
        i0, i1 = int(np.ceil(x0 / l0 - 0.5 - 1e-9)), int(np.floor(x1 / l0 - 0.5 + 1e-9))
        j0, j1 = int(np.ceil(y0 / l0 - 0.5 - 1e-9)), int(np.floor(y1 / l0 - 0.5 + 1e-9))
        mask[max(j0, 0):max(j1 + 1, 0), max(i0, 0):max(i1 + 1, 0)] = True
    return mask


def build_tank(cfg: Config) -> tuple[np.ndarray, np.ndarray]:
    """Positions (N, 2) and kinds (N,) of fluid, wall and dummy particles; fluid first, then walls."""
    l0 = cfg.particle_spacing
    nx = _cells(cfg.tank.length, l0, "tank.length")
    ny = _cells(cfg.tank.height, l0, "tank.height")
    layers = cfg.tank.wall_layers + cfg.tank.dummy_layers
    fluid_ij = np.argwhere(_fluid_cells(cfg, l0, nx, ny))[:, ::-1]  # (i, j), row by row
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


def build_multires_tank(cfg: Config, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Positions, kinds and the fine count of a two-resolution tank: fine (l0) inside the box [lo, hi], coarse
    (2 l0) elsewhere; fine particles first (fluid, then walls), then coarse ones.

    The lattices are aligned: a coarse particle sits on the fine-lattice node of the upper-right cell of its 2x2
    block, (2k + 3/2) l0, so the refined coarse side continues the fine lattice up to the free surface (the top
    coarse row is level with the top fine row); at the bottom and left walls the missing fine row is the
    midpoint of the wall-fluid edges. The coarse subdomain is shifted by l0/2 (its wall surfaces lie l0/2 in
    front of the fine ones). Walls take the resolution of the
    fluid they bound; fine walls have twice the layers, so both sides are equally deep across the border.
    """
    lf = cfg.particle_spacing
    lc = 2 * lf
    t = cfg.tank
    length, height = t.length, t.height
    eps = lf / 4

    def in_fine(c):
        p = np.clip(c, eps, np.array([length, height]) - eps)
        return bool(np.all(p > lo) and np.all(p < hi))

    def in_fluid(c):
        return any(x0 < c[0] < x1 and y0 < c[1] < y1 for x0, y0, x1, y1 in cfg.fluid.blocks)

    def place(spacing, layers, at):
        nx, ny = _cells(length, spacing, "tank.length"), _cells(height, spacing, "tank.height")
        fluid, wall = [], []
        for j in range(-layers, ny):
            for i in range(-layers, nx + layers):
                centre = (np.array([i, j]) + 0.5) * spacing
                if in_fine(centre) != (spacing == lf):
                    continue
                lx = -i if i < 0 else (i - nx + 1 if i >= nx else 0)
                layer = max(lx, -j if j < 0 else 0)
                if layer == 0:
                    if in_fluid(centre):
                        fluid.append(at(i, j))
                else:
                    wall.append((at(i, j), WALL if layer <= t.wall_layers else DUMMY))
        pos = np.array(fluid + [w for w, _ in wall]).reshape(-1, 2)
        kind = np.array([FLUID] * len(fluid) + [k for _, k in wall], dtype=np.int8)
        return pos, kind

    fine_layers = 2 * (t.wall_layers + t.dummy_layers)
    pf, kf = place(lf, fine_layers, lambda i, j: (np.array([i, j]) + 0.5) * lf)
    pc, kc = place(lc, t.wall_layers + t.dummy_layers, lambda i, j: (2 * np.array([i, j]) + 1.5) * lf)
    return np.concatenate([pf, pc]), np.concatenate([kf, kc]), len(pf)


def two_resolution_block(length: float, height: float, border: float, l0: float, perturb: float = 0.0,
                         seed: int = 0) -> tuple[np.ndarray, int]:
    """Aligned fine (x < border, spacing l0) and coarse (x > border, 2 l0) lattices filling [0, length] x
    [0, height], fine first; `perturb` moves every particle by a uniform random offset of up to perturb * its l0
    per component. For standalone checks of the border map (report Fig. 6)."""
    nx, ny = _cells(border, 2 * l0, "border"), _cells(height, 2 * l0, "height")
    fine = [(i + 0.5, j + 0.5) for j in range(2 * ny) for i in range(2 * nx)]
    nc = _cells(length - border, 2 * l0, "length - border")
    coarse = [(2 * (nx + i) + 1.5, 2 * j + 1.5) for j in range(ny) for i in range(nc)]  # aligned as in the tank
    pos = np.array(fine + coarse) * l0
    if perturb > 0:
        rng = np.random.default_rng(seed)
        scale = np.where(np.arange(len(pos)) < len(fine), l0, 2 * l0)[:, None]
        pos = pos + rng.uniform(-perturb, perturb, pos.shape) * scale
    return pos, len(fine)


def estimated_count(cfg: Config) -> int:
    """About how long the particle arrays of `cfg`'s model are, from its lattice alone and without building it
    (for decisions made before a model exists, such as `mpsjax.hugepages`). Exact for one resolution: the fluid
    cells of `build_tank` plus (nx + 2L)(ny + L) - nx ny wall and dummy cells. With `multires`, fluid cells outside
    the fine box count a quarter (a coarse particle takes a 2 x 2 block of them), walls as fine ones, and the spare
    slots of both resolutions are added (`multires.spare`, as `model.initial_spare` sizes them)."""
    l0 = cfg.particle_spacing
    nx, ny = _cells(cfg.tank.length, l0, "tank.length"), _cells(cfg.tank.height, l0, "tank.height")
    layers = cfg.tank.wall_layers + cfg.tank.dummy_layers
    fluid = _fluid_cells(cfg, l0, nx, ny)
    walls = (nx + 2 * layers) * (ny + layers) - nx * ny
    if not cfg.multires.enabled:
        return int(fluid.sum()) + walls
    centre_x, centre_y = (np.arange(nx) + 0.5) * l0, (np.arange(ny) + 0.5) * l0
    x0, y0, x1, y1 = cfg.multires.fine_region
    fine = ((centre_y > y0) & (centre_y < y1))[:, None] & ((centre_x > x0) & (centre_x < x1))[None, :]
    n_fine, n_coarse = int(np.sum(fluid & fine)), 0.25 * float(np.sum(fluid & ~fine))
    spare = cfg.multires.spare * ((n_fine + 4 * n_coarse) + (n_coarse + n_fine / 4))
    return int(n_fine + n_coarse + spare) + walls
