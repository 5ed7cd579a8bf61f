# The default team with no relay: every agent broadcasts its state to the others on the network
# itself (a Wi-Fi mesh, a LAN), so nothing delays it but the network (delay_s 0).
#   swarmtrack mission run missions/no-relay.yaml --swarm-link broadcast --speedup 3
#   swarmtrack mission run missions/no-relay.yaml --hosts netns --swarm-link multicast   (root: a host per vehicle)
# J compares with `swarmtrack sim missions/no-relay.yaml` (the same laws at zero delay).
name: no-relay
duration_s: 60.0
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
  delay_s: 0.0
  jitter_s: 0.0
  loss: 0.0
cost:
  rho_t0_m: 10.0
