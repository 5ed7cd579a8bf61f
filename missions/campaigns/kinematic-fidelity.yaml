# The stack against the simulator on our kinematic SITL: 20 runs each of the default mission, the
# paper's beacon scenario with delay and the Klein scenario with delay, from starts moved by 1 cm
# and 0.002 rad (seed = run index), beside 64 simulator draws of the same perturbation.
#   swarmtrack campaign missions/campaigns/kinematic-fidelity.yaml --out logs/campaign-kinematic
# 60 runs at speedup 3: about 5300 s of missions (the default mission 55 s each with its start-up,
# the paper's 300 s ones 105 s each), about 45 min on 2 workers; --workers 1 where the machine
# also has other work (two missions at once on two busy cores move J: docs/fidelity.md).
# Format: docs/campaigns.md.
name: kinematic-fidelity
missions:
  - mission: ../default.yaml
    runs: 20
    speedup: 3
    perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
  - mission: ../paper/beacon-delay.yaml
    runs: 20
    speedup: 3
    perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
  - mission: ../paper/klein-delay.yaml
    runs: 20
    speedup: 3
    perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
simulator_samples: 64
