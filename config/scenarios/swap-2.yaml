# Two agents swap places head-on: the mirror-symmetric case where both fields vanish together
# (Fig. 1's situation); rule (7) turns both to the same side. Paper law and parameters, wind on.
schema_version: 1
name: swap-2
description: 2-agent head-on swap in spatial wind, with sensing error
duration_s: 250
agents:
  - {id: a0, start: [-150.0, 0.0], goal: [150.0, 0.0]}
  - {id: a1, start: [150.0, 0.0], goal: [-150.0, 0.0]}
wind: {kind: spatial}
sensing: {model: uniform}
