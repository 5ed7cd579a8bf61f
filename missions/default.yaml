# The shipped default mission: three vehicles, beacon spacing law, 0.5 s communication delay
# and a 1 s steering lag (the paper's configuration 4 with the beacon term).
#   swarmtrack mission run missions/default.yaml --speedup 3     (150 s of mission time in ~1 min)
# 150 s rather than the paper's 300 s: single runs of this loop over 300 s move J by a few per
# cent for centimetre-level perturbations (swarmtrack sim on perturbed starts shows it), so a
# multi-process run can only agree with the simulator as well as that; at 150 s, to ~0.5 %.
name: default-beacon
duration_s: 150.0
dt_s: 0.01
seed: 0
home: {lat_deg: 47.397742, lon_deg: 8.545594}
target:
  start_m: [5.0, 5.0]
  speed_m_s: 0.3
  heading_rad: 0.0
  turns:
    - {start_s: 100.0, end_s: 150.0, rate_rad_s: 0.05}
  sensor_period_s: 1.0
vehicles:
  speed_m_s: 1.0
  steering_tau_s: 1.0
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
    - {position_m: [3.0, 0.0], heading_rad: 1.5708}
    - {position_m: [0.0, 3.0], heading_rad: 3.1416}
control:
  law: beacon
  K: 0.5
  alpha: 0.3
  omega0: 0.2
  Ks: 0.1
  rate_hz: 50
  estimator: hold
comms:
  period_s: 1.0
  delay_s: 0.5
  jitter_s: 0.0
  loss: 0.0
cost:
  rho_t0_m: 10.0
