# Four agents cross at the origin from north, east, south and west (each to the opposite side).
schema_version: 1
name: cross-4
description: 4-agent crossing at the origin in spatial wind, with sensing error
duration_s: 300
seed: 4
agents:
  - {id: a0, start: [200.0, 0.0], goal: [-200.0, 0.0], altitude_m: 30.0}
  - {id: a1, start: [0.0, 200.0], goal: [0.0, -200.0], altitude_m: 32.0}
  - {id: a2, start: [-200.0, 0.0], goal: [200.0, 0.0], altitude_m: 34.0}
  - {id: a3, start: [0.0, -200.0], goal: [0.0, 200.0], altitude_m: 36.0}
wind: {kind: spatial}
sensing: {model: uniform}
