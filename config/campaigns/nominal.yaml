# Nominal safety campaign: small fleets inside the paper's assumptions and the product's
# conditions (docs/safety.md S3-S6), every layout, class-B bodies of every kind, every wind and
# sensing model, a few law parameters varied. Sized so 1,000 scenarios run in <= 10 minutes on
# an idle 2-core machine (fts-campaign run config/campaigns/nominal.yaml --out runs/nominal).
# docs/campaigns.md explains every key.
schema_version: 1
name: nominal
description: small fleets, every layout, class-B bodies, wind and sensing, inside the assumptions
seed: 2026
scenarios: 1000
families:
  - name: fleet
    description: 2-6 class-A agents, no class-B bodies
    weight: 3
    class_a: {min: 2, max: 6}
    layouts: [random, circle, crossing, grid]
    travel_m: {min: 80, max: 200}
    wind: {kinds: [constant, spatial, spatiotemporal], amplitude: {min: 0.0, max: 1.0}}
    sensing: {models: [none, uniform, bias, walk]}
    law: {mu: {min: 20, max: 100}}
    accept: product
  - name: obstacles
    description: 2-4 class-A agents among 1-2 class-B bodies (straight, circling, a small swarm)
    weight: 1.5
    class_a: {min: 2, max: 4}
    layouts: [random, crossing, grid]
    travel_m: {min: 60, max: 150}
    duration_factor: 2.5  # 2.0 left 7 of 1,000 short by timing out after a detour
    class_b:
      count: {min: 1, max: 2}
      motions: [straight, straight, circling, swarm]
      speed_mps: {min: 3.0, max: 7.0}
      circle_radius_m: {min: 60, max: 150}
      swarm_size: {min: 2, max: 3}
    wind: {kinds: [constant, spatial, spatiotemporal], amplitude: {min: 0.0, max: 1.0}}
    sensing: {models: [uniform, bias, walk]}
    accept: product
  - name: waypoints
    description: class-B bodies on waypoint loops (corners break S5 only; the paper's
      Assumptions 3 and 5 are kept)
    weight: 0.5
    class_a: {min: 2, max: 4}
    layouts: [random, grid]
    travel_m: {min: 80, max: 200}
    duration_factor: 2.5
    class_b: {count: 1, motions: [waypoints], speed_mps: {min: 2.0, max: 5.0}}
    wind: {kinds: [spatial, spatiotemporal], amplitude: {min: 0.3, max: 1.0}}
    sensing: {models: [uniform, bias]}
    accept: paper
