# J against communication delay and steering time constant (the paper's Fig. 8 axes), beacon
# spacing law, periodic communication every 1 s, each grid point from 4 random starts.
#   swarmtrack sweep missions/sweeps/delay-tau.yaml            (120 missions x 300 s)
# The format is the docstring of gcs/sweep.py.
name: delay-tau
mission: ../paper/beacon-periodic.yaml   # relative to this file
overrides:
  N: 3                                   # random starts, uniform in a 5 m disc, drawn from each seed
grid:
  comms.delay_s: [0.0, 0.25, 0.5, 1.0, 1.5, 2.0]
  vehicles.steering_tau_s: [0.0, 0.5, 1.0, 2.0, 3.0]
seeds: 4                                 # mission seeds 0, 1, 2, 3
