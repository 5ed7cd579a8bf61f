# The campaign CI flies (tests/gcs/test_campaign.py): 2 entries x 2 runs of the 15 s mission at
# speedup 3, one SITL process per vehicle and then one fleet process; about 40 s on 2 workers.
#   swarmtrack campaign missions/campaigns/ci.yaml --out logs/campaign-ci
# The format is the docstring of gcs/campaign.py and docs/campaigns.md.
name: ci
missions:
  - mission: ../short.yaml              # relative to this file
    name: short
    runs: 2
    speedup: 3
    perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
  - mission: ../short.yaml
    name: short-fleet
    runs: 2
    speedup: 3
    args: ["--sitl", "fleet"]
    perturb_starts: {position_sigma_m: 0.01, heading_sigma_rad: 0.002}
simulator_samples: 32
