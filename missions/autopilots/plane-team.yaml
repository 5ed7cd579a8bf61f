# Three planes on real autopilot SITL: swarmtrack mission run missions/autopilots/plane-team.yaml
#   --autopilot ardupilot-plane (or px4-plane).  The default mission at plane scale: the laws run
#   at unit speed on positions divided by V, and these planes cruise at 22 m/s (ArduPlane's
#   AIRSPEED_CRUISE in SITL), so every length is 22 times the default's: starts 66 m apart, the
#   target at 6.6 m/s, rho_t0 220 m, the beacon orbit's radius V / omega0 = 110 m (a 24 deg bank).
#   Each plane takes off from its start along its heading (ArduPlane's TAKEOFF mode, 60, 75, 90 m),
#   then loiters in GUIDED until mission time 0: the mission as flown starts where the planes
#   really are then (the summary says where, and simulates that).
name: plane-team
duration_s: 150.0
home: {lat_deg: 47.397742, lon_deg: 8.545594}
target:
  start_m: [110.0, 110.0]
  speed_m_s: 6.6
  heading_rad: 0.0
  turns:
    - {start_s: 100.0, end_s: 150.0, rate_rad_s: 0.05}
  sensor_period_s: 1.0
vehicles:
  speed_m_s: 22.0
  steering_tau_s: 0.3        # what the simulator assumes; the summary also flies the fitted one
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
    - {position_m: [66.0, 0.0], heading_rad: 1.5708}
    - {position_m: [0.0, 66.0], heading_rad: 3.1416}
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
  rho_t0_m: 220.0
