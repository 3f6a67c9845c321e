# Still water across a resolution border: fine (1 cm) on the left, coarse (2 cm) on the right.
# Bottom pressure on both sides must approach rho g H and stay there (issue 5, time-domain check).
case: hydrostatic_multires
particle_spacing: 0.01         # l0 of the fine subdomain, m (coarse: 2 l0)
precision: float64
reference_height: 0.5          # H: water depth, m
fluid:
  blocks:                      # fluid rectangles [x0, y0, x1, y1], m
    - [0.0, 0.0, 0.6, 0.5]
tank:
  length: 0.6                  # inner length, m (a multiple of the coarse spacing)
  height: 0.6                  # wall height, m
time:
  dt: 5.0e-4                   # time step, s
  end: 10.0                    # simulated time, s
  output_every: 0.1            # s between snapshots
pressure:
  source: P-PND-DF             # O-PND | P-PND | O-PND-DF | P-PND-DF (report Eqs. 1-4)
  c_s: 2.0                     # propagation speed of P-PND / P-PND-DF, m/s
multigrid:
  overcorrection: 1.0          # unscaled: 1.5 (the single-resolution default) took 8.8 instead of 8.0 GMRES steps per step in the multiresolution dam break
  sweep_table: near            # the V-cycle's fine-level sweeps over the near table (cheaper; GMRES's own product is K) | full
  sweep_precision: float32     # the sweeps' near-table entries and sums (half the bytes; the preconditioner only) | float64
neighbors:
  skin: 0.6                    # l0; the single-resolution default is 0.45, the border-map results used 0.6
shifting:
  enabled: true                # particle shifting down the PND gradient (mpsjax.shifting)
  region: border               # all | border: only within multires.border_band
  coefficient: 0.2             # fraction of the PND gradient removed per time l0/c_s
  limit: 0.05                  # largest shift per step, l0
multires:
  enabled: true
  fine_region: [-.inf, -.inf, 0.3, .inf]   # fine where x < 0.3 m (a half-plane), coarse elsewhere
  restart: 30                  # GMRES restart length
  gmres: fgmres                # fgmres: right-preconditioned, stops at the step that meets the tolerance | jax: jax.scipy.sparse.linalg.gmres cycles
  keep_map: true               # keep the border map while particles moved < skin/2 (false: rebuild every step)
  blend: 1.0                   # a map rebuild's PND jump enters the source over blend x 2 l0/c_s (0: at once)
  cover_strays: false          # true: fictitious neighbours around every fine particle out of the box, not only in the band
  split: clear                 # a coarse particle entering the fine box: its 4 children in the 2x2 pattern clearest of the fine ones there (lattice: at +-l0/2)
  border_pnd: 0.0              # factor on the PND term of the source within border_band (1: as elsewhere; 0: the map's PND is not corrected)
  border_band: 3.0             # half-width of the border band, coarse spacings (fades out over one more)
probes:
  pressure:                    # sensors: [x, y] on a wall surface
    - {name: bottom_fine, position: [0.15, 0.0]}
    - {name: bottom_coarse, position: [0.45, 0.0]}
  water_level:
    - {name: level_fine, x: 0.155}
    - {name: level_coarse, x: 0.455}
