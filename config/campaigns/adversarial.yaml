# Adversarial campaign: each family breaks one named assumption on purpose (docs/campaigns.md,
# "Adversarial families"), so the report shows what the law does outside its guarantee and
# whether the assumption check names the break. Small fleets, like nominal.yaml.
schema_version: 1
name: adversarial
description: one assumption broken per family
seed: 15
scenarios: 1000
families:
  - name: starts-inside-d_s
    description: Assumption 3 (starts), one pair starts inside d_s
    breaks: starts
    accept: any
    class_a: {min: 2, max: 5}
    layouts: [random, grid, crossing]
  - name: start-inside-barrier
    description: product S3, one pair starts between d_s and the barrier's start distance
    breaks: start_distance
    accept: any
    class_a: {min: 2, max: 5}
    layouts: [random, grid, crossing]
  - name: goals-close
    description: Assumption 3 (goals), two goals 0.6-1.9 R_c apart (< 2 R_c)
    breaks: goals
    accept: any
    class_a: {min: 2, max: 5}
  - name: body-on-goal
    description: Assumption 5 (goals clear), a class-B body circles a goal inside R_c
    breaks: goals_clear
    accept: any
    class_a: {min: 2, max: 4}
  - name: tight-swarm
    description: Assumption 5 (obstacle spacing), a V swarm tighter than 2 d_s crosses the fleet
    breaks: obstacle_spacing
    accept: any
    class_a: {min: 2, max: 4}
    layouts: [random, crossing, grid]
  - name: fast-body
    description: product S4, a class-B body faster than the agents can flee
    breaks: obstacle_speed
    accept: any
    class_a: {min: 2, max: 4}
    layouts: [random, crossing, grid]
  - name: sensing-beyond-eps_s
    description: sensing error 1.5-3 eps_s (outside Assumption 2's bound; invisible to the check)
    breaks: sensing_bound
    accept: any
    class_a: {min: 2, max: 6}
    sensing: {models: [uniform, bias, walk], bound_fraction: {min: 1.5, max: 3.0}}
  - name: lattice-inside
    description: sim_bridge.search's inside family (8-24 agents on a lattice, one pair inside d_s)
    generator: search-inside
    weight: 0.25
    breaks: starts
    accept: any
