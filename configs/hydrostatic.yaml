# Still water in a tank, run to steady state: bottom pressure must approach rho g H.
case: hydrostatic              # case name (output folder default: out/hydrostatic)
particle_spacing: 0.01         # l0, m
precision: float64             # float64 | float32
reference_height: 0.5          # H: water depth, m (Cp = p/(rho g H), tau = t sqrt(g/H))
fluid:
  density: 997.0               # kg/m^3
  viscosity: 0.89e-6           # kinematic viscosity, m^2/s
  gravity: 9.81                # m/s^2, acting in -y
  blocks:                      # fluid rectangles [x0, y0, x1, y1], m
    - [0.0, 0.0, 0.5, 0.5]
tank:
  length: 0.5                  # inner length, m
  height: 0.6                  # wall height, m
  wall_layers: 1               # wall particles (pressure solved)
  dummy_layers: 2              # dummy particles behind them (PND only)
time:
  dt: 5.0e-4                   # time step, s
  end: 5.0                     # simulated time, s (tau = 22)
  output_every: 0.05           # s between snapshots
pressure:
  source: P-PND-DF             # O-PND | P-PND | O-PND-DF | P-PND-DF (report Eqs. 1-4)
  c_s: 2.0                     # propagation speed of P-PND / P-PND-DF, m/s
  gamma: 0.01                  # relaxation coefficient of O-PND / O-PND-DF
  gradient: corrected          # minimum-pressure gradient with a corrective matrix | minimum | plain
probes:
  pressure:                    # sensors: [x, y] on a wall surface
    - {name: bottom, position: [0.25, 0.0]}
    - {name: side_mid, position: [0.0, 0.25]}
  water_level:                 # gauges: top of the fluid at x
    - {name: level, x: 0.25}
