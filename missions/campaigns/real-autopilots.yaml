# Teams of 3 on real autopilot SITL, 5 runs each: ArduCopter and PX4 quadcopters on the copter
# mission, ArduPlane on the plane mission (missions/autopilots/), in real time.  Needs
# SWARMTRACK_ARDUPILOT_DIR and SWARMTRACK_PX4_DIR on every worker (docs/autopilots.md); a run
# without them is a failed row with the runner's one-line reason.  The runs fly the files' starts
# (take-off points); each team's J is set beside the simulator from starts moved by what the runs
# measured they did to them (their summaries' fidelity block: docs/fidelity.md).
#   swarmtrack campaign missions/campaigns/real-autopilots.yaml --workers 1 --out logs/campaign-real
# 15 runs of 150 s plus each team's pre-flight (about 95 s for ArduPilot): about an hour on one
# worker.  A machine of 2 cores holds one real team at a time (--workers 1); more machines: one
# worker each (docs/campaigns.md).  Format: docs/campaigns.md.
name: real-autopilots
missions:
  - mission: ../autopilots/copter-team.yaml
    name: arducopter
    runs: 5
    autopilot: ardupilot-copter
  - mission: ../autopilots/copter-team.yaml
    name: px4-quad
    runs: 5
    autopilot: px4-copter
  - mission: ../autopilots/plane-team.yaml
    name: arduplane
    runs: 5
    autopilot: ardupilot-plane
simulator_samples: 64
