# Martin & Moyce (1952) collapse of a column a wide and 2a high: surge front Z = x/a against T = t sqrt(2g/a).
case: martin_moyce             # case name
particle_spacing: 0.005        # l0, m (a = 20 l0)
precision: float64             # float64 | float32
reference_height: 0.2          # H = 2a, m (Cp and tau)
column_width: 0.1              # a, m (surge front nondimensionalisation)
fluid:
  density: 1000.0              # kg/m^3
  viscosity: 1.0e-6            # kinematic viscosity, m^2/s
  gravity: 9.81                # m/s^2, acting in -y
  blocks:                      # the column [x0, y0, x1, y1], m
    - [0.0, 0.0, 0.1, 0.2]
tank:
  length: 1.0                  # inner length, m (the front stays clear of the far wall, Z < 10)
  height: 0.3                  # wall height, m
  wall_layers: 1               # wall particles (pressure solved)
  dummy_layers: 2              # dummy particles behind them (PND only)
time:
  dt: 2.5e-4                   # time step, s
  end: 0.35                    # simulated time, s (T = 4.9)
  output_every: 0.01           # s between snapshots
pressure:
  source: P-PND-DF             # O-PND | P-PND | O-PND-DF | P-PND-DF (report Eqs. 1-4)
  c_s: 2.0                     # propagation speed of P-PND / P-PND-DF, m/s
  gamma: 0.01                  # relaxation coefficient of O-PND / O-PND-DF
  gradient: corrected          # minimum-pressure gradient with a corrective matrix | minimum | plain
probes:
  pressure: []                 # no pressure sensors in this case
  surge_front: true            # record the leading-edge x of the fluid
