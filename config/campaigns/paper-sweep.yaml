# The paper's scenarios (Sec. V, config/scenarios/paper-*.yaml) under perturbed parameters: the
# law's mu, lambda and accel_max, the wind's kind and amplitude, and the sensing model, drawn
# per scenario. These are large (26-48 agents, up to 1500 s simulated, minutes each): a campaign
# for a cluster (docs/campaigns.md), or a few dozen scenarios on a laptop.
# Scenarios 3 and 4 violate Assumption 5 on purpose (as in the paper): accept any, recorded.
schema_version: 1
name: paper-sweep
description: the paper's five scenarios with perturbed law, wind and sensing
seed: 1
scenarios: 200
families:
  - name: paper-1
    generator: scenario
    base: paper-1
    accept: any
    law: {mu: {min: 15, max: 60}, lambda: {min: 2.0, max: 4.0}, accel_max: {min: 8, max: 12}}
    wind: {kinds: [spatial, spatiotemporal], amplitude: {min: 0.5, max: 1.0}}
    sensing: {models: [uniform, bias, walk]}
  - name: paper-2
    generator: scenario
    base: paper-2
    accept: any
    law: {mu: {min: 15, max: 60}, lambda: {min: 2.0, max: 4.0}, accel_max: {min: 8, max: 12}}
    wind: {kinds: [spatiotemporal], amplitude: {min: 0.5, max: 1.0}}
    sensing: {models: [uniform, bias, walk]}
  - name: paper-3
    generator: scenario
    base: paper-3
    accept: any
    law: {mu: {min: 15, max: 60}, lambda: {min: 2.0, max: 4.0}, accel_max: {min: 8, max: 12}}
    wind: {kinds: [spatiotemporal], amplitude: {min: 0.5, max: 1.0}}
    sensing: {models: [uniform, bias, walk]}
  - name: paper-4
    generator: scenario
    base: paper-4
    accept: any
    law: {mu: {min: 15, max: 60}, lambda: {min: 2.0, max: 4.0}, accel_max: {min: 8, max: 12}}
    wind: {kinds: [spatial, spatiotemporal], amplitude: {min: 0.5, max: 1.0}}
    sensing: {models: [uniform, bias, walk]}
  - name: paper-5
    generator: scenario
    base: paper-5
    accept: any
    law: {mu: {min: 15, max: 60}, lambda: {min: 2.0, max: 4.0}, accel_max: {min: 8, max: 12}}
    wind: {kinds: [spatial, spatiotemporal], amplitude: {min: 0.5, max: 1.0}}
    sensing: {models: [uniform, bias, walk]}
