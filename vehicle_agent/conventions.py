"""Conventions every swarmtrack process shares, each written once: who is who on the wire
(MAVLink system and component ids), where a mission on one host listens by default, how programs
exit, and the physical constants.

System ids: vehicle k of a mission (k = 1..N, its place in the mission file) is sysid k, for its
autopilot and for its agent alike (``Mission.vehicle_sysids``); the ground target is
``TARGET_SYSID``, so a team has at most ``MAX_VEHICLES``; a ground station is ``GCS_SYSID``.
Component ids are MAVLink's: the autopilot 1, the agent 191 (the companion computer) and its
reports to the ground station 192, a ground station 190 (mission planner).  Every link of every
process numbers its frames on its own (``vehicle_agent.links.MavlinkEncoder``), as an autopilot's
MAVLink channels do.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

# -- who is who ---------------------------------------------------------------------------------
TARGET_SYSID = 200
MAX_VEHICLES = TARGET_SYSID - 1
GCS_SYSID = 255
AUTOPILOT_COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1  # 1
AGENT_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER  # 191
#: The agent's reports to the ground station (its ``--log`` link: SYSTEM_TIME, NAMED_VALUE_FLOAT,
#: DEBUG_FLOAT_ARRAY, STATUSTEXT): a second component of the companion, so that the two streams
#: a ground station hears from one agent (the swarm broadcasts it overhears, and the reports)
#: each number their frames alone, and its loss counter sees no false gaps.
AGENT_REPORT_COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER2  # 192
GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER  # 190

# -- where a mission on one host listens by default (UDP on 127.0.0.1) -----------------------------
#: Vehicle k's autopilot link: our SITL vehicle (and PX4) send to OFFBOARD_BASE_PORT + k - 1.
OFFBOARD_BASE_PORT = 14540
#: Where our SITL vehicles also send, for a ground station (QGroundControl, MAVProxy).
GCS_PORT = 14550
RELAY_PORT = 14600
LOGGER_PORT = 14700

# -- how programs exit ------------------------------------------------------------------------------
EXIT_OK = 0
#: A death stopped the mission, or a child was down at its end (the viewer: it failed).
EXIT_CHILD_DOWN = 1
#: A bad flag, mission file or connection string: one line on stderr, nothing started.
EXIT_USAGE = 2
#: The mission flew to its end, but its recording has gaps: J is not the mission's.
EXIT_J_INCOMPLETE = 3
#: Ctrl-C (128 + SIGINT).
EXIT_INTERRUPTED = 130

# -- physics ----------------------------------------------------------------------------------------
GRAVITY_M_S2 = 9.80665
