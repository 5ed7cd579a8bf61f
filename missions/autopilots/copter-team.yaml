# Three copters on real autopilot SITL: swarmtrack mission run missions/autopilots/copter-team.yaml
#   --autopilot ardupilot-copter (or px4-copter).  The default mission at copter scale: the laws
#   run at unit speed on positions divided by V (2 m/s here), so every length is twice the
#   default's (starts, target path, rho_t0) and the beacon orbit's radius is V / omega0 = 10 m.
#   Each vehicle takes off at its start (10, 13, 16 m) and waits there until mission time 0.
name: copter-team
duration_s: 150.0
home: {lat_deg: 47.397742, lon_deg: 8.545594}
target:
  start_m: [10.0, 10.0]
  speed_m_s: 0.6
  heading_rad: 0.0
  turns:
    - {start_s: 100.0, end_s: 150.0, rate_rad_s: 0.05}
  sensor_period_s: 1.0
vehicles:
  speed_m_s: 2.0
  steering_tau_s: 0.3        # what the simulator assumes; the summary also flies the fitted one
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
    - {position_m: [6.0, 0.0], heading_rad: 1.5708}
    - {position_m: [0.0, 6.0], heading_rad: 3.1416}
control:
  law: beacon
  K: 0.5
  alpha: 0.3
  omega0: 0.2
  Ks: 0.1
  rate_hz: 20
  estimator: hold
comms:
  period_s: 1.0
  delay_s: 0.5
cost:
  rho_t0_m: 20.0
