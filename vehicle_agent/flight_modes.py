"""Flight modes: the one table of the modes swarmtrack asks for, flies and names.

A HEARTBEAT's ``custom_mode`` is autopilot-specific:

    ArduPilot   the mode number itself (ArduCopter GUIDED 4; ArduPlane TAKEOFF 13, GUIDED 15;
                pymavlink's ``mavutil.mode_mapping_acm`` / ``mode_mapping_apm``)
    PX4         ``main_mode << 16 | sub_mode << 24`` (PX4's ``px4_custom_mode.h``; OFFBOARD is
                main mode 6, AUTO_LOITER main 4 sub 3); our kinematic SITL speaks PX4's modes

The agent's profiles (``vehicle_agent.profiles``), the kinematic SITL (``sitl.kinematic_autopilot``), the
recording (``gcs.recording``) and the benches take the numbers and names from here.  Names of
modes that swarmtrack does not use come from pymavlink (:func:`mode_name`).
"""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2

#: DO_SET_MODE's base mode for a custom mode (param1).
CUSTOM_MODE_ENABLED = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED

ARDUCOPTER_GUIDED = 4
ARDUCOPTER_LOITER = 5
ARDUCOPTER_RTL = 6
ARDUCOPTER_LAND = 9
ARDUPLANE_RTL = 11
ARDUPLANE_LOITER = 12
ARDUPLANE_TAKEOFF = 13
ARDUPLANE_GUIDED = 15

PX4_MAIN_AUTO = 4
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_RTL = 5
PX4_SUB_AUTO_LAND = 6
PX4_MAIN_OFFBOARD = 6

#: Our names of the PX4 (main, sub) modes the kinematic SITL flies (its STATUSTEXT, stats and the
#: recording's heartbeat lines): pymavlink calls AUTO_LOITER "LOITER".
PX4_MODE_NAMES = {(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER): "AUTO_LOITER", (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL): "AUTO_RTL",
                  (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND): "AUTO_LAND", (PX4_MAIN_OFFBOARD, 0): "OFFBOARD"}


def px4_custom_mode(main_mode: int, sub_mode: int = 0) -> int:
    """The HEARTBEAT ``custom_mode`` of PX4 mode (main, sub): ``main << 16 | sub << 24``."""
    return (main_mode << 16) | (sub_mode << 24)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """PX4's (main mode, sub mode) of a HEARTBEAT ``custom_mode`` (the inverse of :func:`px4_custom_mode`)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


PX4_OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)
PX4_AUTO_LOITER = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
PX4_AUTO_RTL = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL)
PX4_AUTO_LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)


def set_mode_params(custom_mode_number: int, sub_mode: int = 0) -> tuple[float, float, float]:
    """DO_SET_MODE's (param1, param2, param3) for a custom mode: ArduPilot takes its mode number
    as param2; PX4 its main mode as param2 and sub mode as param3."""
    return (CUSTOM_MODE_ENABLED, custom_mode_number, sub_mode)


def px4_mode_name(custom_mode: int) -> str:
    """Our name of a PX4 ``custom_mode`` (``OFFBOARD``, ``AUTO_LOITER``), else ``custom mode N``."""
    return PX4_MODE_NAMES.get(px4_main_sub(custom_mode), f"custom mode {custom_mode}")


def mode_name(heartbeat) -> str:
    """The flight mode a HEARTBEAT shows, by name and number (``GUIDED (4)``, ``LOITER (50593792)``:
    pymavlink's table, imported only when it is needed: it takes a third of a second)."""
    from pymavlink import mavutil

    try:
        return f"{mavutil.mode_string_v10(heartbeat)} ({heartbeat.custom_mode})"
    except (AttributeError, KeyError, TypeError):
        return str(heartbeat.custom_mode)
