# The target sensor goes quiet from 20 s to 50 s of mission time: the target-loss ladder
# (vehicle_agent.target_loss) orbits the last estimate 5 s after the last sample, hands each
# vehicle to its autopilot's hold at 15 s and sends it home at 25 s (it stays there: samples
# coming back after the hold do not take the vehicle back, resume_after_hold: false).
name: target-outage
duration_s: 80.0
target:
  start_m: [5.0, 5.0]
  speed_m_s: 0.3
  sensor_period_s: 1.0
  sensor_outages: [{start_s: 20.0, end_s: 50.0}]
vehicles:
  speed_m_s: 1.0
  steering_tau_s: 1.0
  initial:
    - {position_m: [0.0, 0.0], heading_rad: 0.0}
    - {position_m: [3.0, 0.0], heading_rad: 1.5708}
    - {position_m: [0.0, 3.0], heading_rad: 3.1416}
control: {law: beacon}
comms: {period_s: 1.0, delay_s: 0.5}
safety:
  target_lost: {orbit_after_s: 5.0, hold_after_s: 15.0, rtl_after_s: 25.0}
