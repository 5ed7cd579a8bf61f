# Teams of 3 on real autopilot SITL, 5 runs each: ArduCopter and PX4 quadcopters on the copter
# mission, ArduPlane on the plane mission (missions/autopilots/), in real time.  Needs
# SWARMTRACK_ARDUPILOT_DIR and SWARMTRACK_PX4_DIR on every worker (docs/autopilots.md); a run
# without them is a failed row with the runner's one-line reason.  The runs fly the files' starts
# (take-off points); each team's J is set beside the simulator from starts moved by what the runs
# measured they did to them (their summaries' fidelity block: docs/fidelity.md).
#   swarmtrack campaign missions/campaigns/real-autopilots.yaml --workers 1 --out logs/campaign-real
# 15 runs of 60 s (the files' 150 s cut: `overrides`) plus each team's pre-flight (about 95 s for
# ArduPilot, 40 s for PX4) and summary: about 45 min on one worker.  Each run is judged by its
# own calibrated simulator as flown (column `own`), the entry by those pooled (docs/campaigns.md).  A machine of 2 cores holds one real team at a time (--workers 1); more machines: one
# worker each (docs/campaigns.md).  Format: docs/campaigns.md.
name: real-autopilots
missions:
  - mission: ../autopilots/copter-team.yaml
    name: arducopter
    runs: 5
    autopilot: ardupilot-copter
    overrides: {duration_s: 60.0}
  - mission: ../autopilots/copter-team.yaml
    name: px4-quad
    runs: 5
    autopilot: px4-copter
    overrides: {duration_s: 60.0}
  - mission: ../autopilots/plane-team.yaml
    name: arduplane
    runs: 5
    autopilot: ardupilot-plane
    overrides: {duration_s: 60.0}
simulator_samples: 64
