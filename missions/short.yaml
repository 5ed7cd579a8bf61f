# The default mission cut to 15 s (no target turn): for quick checks of the multi-process stack,
# such as the CI campaign (missions/campaigns/ci.yaml): 15 s of mission time in about 13 s of
# wall time at --speedup 3.
name: short-beacon
duration_s: 15.0
dt_s: 0.01
seed: 0
home: {lat_deg: 47.397742, lon_deg: 8.545594}
target:
  start_m: [5.0, 5.0]
  speed_m_s: 0.3
  heading_rad: 0.0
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
