# A target that drives away at 0.5 m/s, and a 40 m fence about home: without the fence the team
# follows it out (83 m from home after 150 s in the simulator); with it every vehicle turns back
# 10 m inside the circle (vehicle_agent.fence) and tracks from the boundary.  docs/safety.md.
name: fence-flee
duration_s: 150.0
target: {start_m: [5.0, 5.0], speed_m_s: 0.5, heading_rad: 0.0, sensor_period_s: 1.0}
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
  fence: {radius_m: 40.0, margin_m: 10.0}
