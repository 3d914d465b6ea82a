# The separation guarantee's evidence (issue 10): the seeded families of sim_bridge.search,
# run as a campaign. search-random: 2-24 agents, 0-6 class-B bodies, every wind and sensing model,
# kept only when the extended check (the paper's Assumptions 3 and 5 and the product's S3-S6)
# accepts them; search-lattice: the dense triangular lattice just over d_s (the check refuses
# most of them: what it accepts must still keep d_m). docs/safety.md, docs/campaigns.md.
schema_version: 1
name: guarantee
description: issue 10's randomized search, accepted scenarios and the dense lattice
seed: 10
scenarios: 1100
families:
  - name: random-accepted
    description: sim_bridge.search random family, redrawn until the extended check accepts it
    generator: search-random
    weight: 1
    accept: product
  - name: lattice
    description: sim_bridge.search lattice family (dense starts just over d_s), any verdict
    generator: search-lattice
    weight: 0.02
    accept: any
