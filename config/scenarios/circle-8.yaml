# Eight agents on a circle of radius 150 m fly to the antipodal point (goals 114.8 m apart > R_c).
schema_version: 1
name: circle-8
description: 8-agent antipodal swap on a 150 m circle, spatial wind, sensing error
duration_s: 400
seed: 8
agents:
  - {id: a0, start: [150.0, 0.0], goal: [-150.0, 0.0]}
  - {id: a1, start: [106.1, 106.1], goal: [-106.1, -106.1]}
  - {id: a2, start: [0.0, 150.0], goal: [0.0, -150.0]}
  - {id: a3, start: [-106.1, 106.1], goal: [106.1, -106.1]}
  - {id: a4, start: [-150.0, 0.0], goal: [150.0, 0.0]}
  - {id: a5, start: [-106.1, -106.1], goal: [106.1, 106.1]}
  - {id: a6, start: [0.0, -150.0], goal: [0.0, 150.0]}
  - {id: a7, start: [106.1, -106.1], goal: [-106.1, 106.1]}
wind: {kind: spatial}
sensing: {model: bias}
