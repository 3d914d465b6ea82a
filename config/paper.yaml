# The paper's Sec. V parameters (Garg & Panagou), plus the project's own choices.
# Units: m, s, m/s. See docs/parameters.md for every key, its unit and its rule.
schema_version: 1
law:
  # --- the paper (Sec. V) ---
  d_m: 4.0           # minimum separation [m]
  eps_s: 5.0         # sensing error bound [m, m/s]
  delta_e: 15.0      # estimation error bound (eq. 28)
  d_s: 29.0          # safe distance [m] (Thm 5)
  R_c: 101.5         # sensing radius [m] = 3.5 d_s
  Delta_e: 0.8824    # final position error bound [m]
  w_av: [5.86, 2.96] # mean wind [m/s] (north, east)
  delta_w: 1.92      # max wind deviation [m/s]
  eps_i: 0.01
  k_1: 5.0           # nominal max speed [m/s]
  k_3: 0.8538        # observer gains
  k_4: 0.3149
  alpha_r: 0.9
  alpha_1: 0.9
  alpha_2: 0.8
  # --- the project's choices (docs/decisions.md) ---
  d_r: 36.0
  mu: 20.0
  lambda: 3.0
  beta_2: 0.8
  speed_law: eq39
  speed_max: 12.0
  velocity_max: 20.0
  accel_max: 12.0
  udot_tau: 0.1
  udot_max: 10.0
  control_rate_hz: 50.0
  u_ide0_max: 11.0
