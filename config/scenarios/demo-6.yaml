# The live demo (`make demo` = fts-swarm): six class-A vehicles leave a 60 m circle and fly to a
# 205 m circle a quarter turn further on (213 m each), past two class-B bodies crossing the
# field at 4 m/s, in a constant wind of 2.2 m/s. Goals are 205 m apart >= 2 R_c = 203 m
# (Assumption 3); starts 60 m apart > d_s = 29 m; no assumption violated (fts-scenario check).
# Batch run (fts-scenario run): all reach their goals within 71 s, closest approach 60 m > d_m.
# Altitude bands 2 m apart (each service holds its own band).
schema_version: 1
name: demo-6
description: 6 vehicles fan out past 2 crossing obstacles in a constant wind (live demo)
duration_s: 170
seed: 6
hold_s: 3.0
agents:
  - {id: a0, start: [58.0, 15.5], goal: [-53.1, 198.0], altitude_m: 20.0}
  - {id: a1, start: [15.5, 58.0], goal: [-198.0, 53.1], altitude_m: 22.0}
  - {id: a2, start: [-42.4, 42.4], goal: [-144.9, -144.9], altitude_m: 24.0}
  - {id: a3, start: [-58.0, -15.5], goal: [53.1, -198.0], altitude_m: 26.0}
  - {id: a4, start: [-15.5, -58.0], goal: [198.0, -53.1], altitude_m: 28.0}
  - {id: a5, start: [42.4, -42.4], goal: [144.9, 144.9], altitude_m: 30.0}
obstacles:
  - {id: b0, motion: constant, start: [60.0, -160.0], velocity: [0.0, 4.0]}
  - {id: b1, motion: constant, start: [-60.0, 160.0], velocity: [0.0, -4.0]}
wind: {kind: constant}
sensing: {model: uniform}
law: {w_av: [2.0, 1.0], delta_w: 0.6}
