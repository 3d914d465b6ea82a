# The live load test (issue 14): 24 class-A vehicles leave a 165 m circle and fly to an 800 m
# circle a quarter turn further on, in a constant wind, so that every fts-guidance has many
# neighbours in range early on. Goals are 208.8 m apart >= 2 R_c = 203 m (Assumption 3); starts
# 43.1 m apart > eps_s + D_f + stopping distance = 38.7 m (Product S3); fts-scenario check:
# no assumption violated. Altitude bands 2 m apart, six bands (each service holds its own).
# fts-swarm config/swarm-24.yaml: every service must tick at 50 Hz with < 1% missed ticks
# (metrics.json, swarm.missed_tick_share).
schema_version: 1
name: swarm-24
description: 24 vehicles fan out from a 165 m circle to an 800 m circle (live load test)
duration_s: 400
seed: 24
hold_s: 3.0
agents:
  - {id: a0, start: [163.6, 21.5], goal: [-104.4, 793.2], altitude_m: 20.0}
  - {id: a1, start: [152.4, 63.1], goal: [-306.1, 739.1], altitude_m: 22.0}
  - {id: a2, start: [130.9, 100.4], goal: [-487.0, 634.7], altitude_m: 24.0}
  - {id: a3, start: [100.4, 130.9], goal: [-634.7, 487.0], altitude_m: 26.0}
  - {id: a4, start: [63.1, 152.4], goal: [-739.1, 306.1], altitude_m: 28.0}
  - {id: a5, start: [21.5, 163.6], goal: [-793.2, 104.4], altitude_m: 30.0}
  - {id: a6, start: [-21.5, 163.6], goal: [-793.2, -104.4], altitude_m: 20.0}
  - {id: a7, start: [-63.1, 152.4], goal: [-739.1, -306.1], altitude_m: 22.0}
  - {id: a8, start: [-100.4, 130.9], goal: [-634.7, -487.0], altitude_m: 24.0}
  - {id: a9, start: [-130.9, 100.4], goal: [-487.0, -634.7], altitude_m: 26.0}
  - {id: a10, start: [-152.4, 63.1], goal: [-306.1, -739.1], altitude_m: 28.0}
  - {id: a11, start: [-163.6, 21.5], goal: [-104.4, -793.2], altitude_m: 30.0}
  - {id: a12, start: [-163.6, -21.5], goal: [104.4, -793.2], altitude_m: 20.0}
  - {id: a13, start: [-152.4, -63.1], goal: [306.1, -739.1], altitude_m: 22.0}
  - {id: a14, start: [-130.9, -100.4], goal: [487.0, -634.7], altitude_m: 24.0}
  - {id: a15, start: [-100.4, -130.9], goal: [634.7, -487.0], altitude_m: 26.0}
  - {id: a16, start: [-63.1, -152.4], goal: [739.1, -306.1], altitude_m: 28.0}
  - {id: a17, start: [-21.5, -163.6], goal: [793.2, -104.4], altitude_m: 30.0}
  - {id: a18, start: [21.5, -163.6], goal: [793.2, 104.4], altitude_m: 20.0}
  - {id: a19, start: [63.1, -152.4], goal: [739.1, 306.1], altitude_m: 22.0}
  - {id: a20, start: [100.4, -130.9], goal: [634.7, 487.0], altitude_m: 24.0}
  - {id: a21, start: [130.9, -100.4], goal: [487.0, 634.7], altitude_m: 26.0}
  - {id: a22, start: [152.4, -63.1], goal: [306.1, 739.1], altitude_m: 28.0}
  - {id: a23, start: [163.6, -21.5], goal: [104.4, 793.2], altitude_m: 30.0}
wind: {kind: constant}
sensing: {model: uniform}
law: {w_av: [2.0, 1.0], delta_w: 0.6}
