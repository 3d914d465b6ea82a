# Two agents fly east, side by side; one class-B body crosses their paths flying south-west.
schema_version: 1
name: obstacle-2
description: 2 agents and 1 crossing obstacle, constant wind, random-walk sensing error
duration_s: 300
seed: 2
agents:
  - {id: a0, start: [60.0, -200.0], goal: [60.0, 200.0]}
  - {id: a1, start: [-60.0, -200.0], goal: [-60.0, 200.0]}
obstacles:
  - {id: b0, motion: constant, start: [150.0, -60.0], velocity: [-3.0, -1.0]}
wind: {kind: constant}
sensing: {model: walk}
