# The stack against the simulator on our kinematic SITL: 20 runs each of the default mission
# (150 s, chaotic at 1 cm: docs/fidelity.md), the paper's beacon scenario with delay (chaotic) and
# the Klein scenario with delay (calm at 1 cm), the paper's two cut to 90 s, every run from starts
# moved by 1 cm and 0.002 rad (seed = run index), beside 64 simulator draws of that perturbation
# plus what the runs measured they did to their starts.
#   swarmtrack campaign missions/campaigns/kinematic-fidelity.yaml --out logs/campaign-kinematic
# 60 runs at speedup 3: the default mission about 55 s each with its start-up and summary, the 90 s
# ones about 40 s: about 45 min on one worker, 25 on two (--workers 1 where the machine also has
# other work: two missions at once on two busy cores move J, docs/fidelity.md).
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
    overrides: {duration_s: 90.0}
  - mission: ../paper/klein-delay.yaml
    runs: 20
    speedup: 3
    perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
    overrides: {duration_s: 90.0}
simulator_samples: 64
