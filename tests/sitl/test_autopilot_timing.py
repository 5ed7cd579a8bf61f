"""When the SITL aircraft moves and when a setpoint takes effect (``KinematicAutopilot.advance_to``).

The in-process simulator applies a command from the instant of its control tick (zero-order hold,
eq. (2) held between ticks) and starts every vehicle at mission time 0.  The emulator must do the
same with setpoints that arrive between its 100 Hz physics steps, or the multi-process stack
carries up to one physics step (10 ms) of actuation delay, enough to move J by several per cent
on the paper's configuration 4 (a 5 ms shift of the control ticks moves the beacon law's J by 2 %).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl.kinematic_autopilot import KinematicAutopilot, VehicleConfig
from vehicle_agent.flight_modes import PX4_MAIN_OFFBOARD

START = 10.0 + 20.0j
HEADING_RAD = 0.4
SPEED_M_S = 2.0


def flying(tau_s: float, boot_time_s: float) -> KinematicAutopilot:
    autopilot = KinematicAutopilot(VehicleConfig(speed_m_s=SPEED_M_S, tau_s=tau_s, start_position_m=START,
                                                 start_heading_rad=HEADING_RAD), boot_time_s=boot_time_s)
    autopilot.armed, autopilot.mode = True, (PX4_MAIN_OFFBOARD, 0)
    autopilot._accept_setpoint(boot_time_s, turn_rate=0.0)
    return autopilot


def test_motion_starts_at_mission_time_zero_exactly_whatever_the_boot_time():
    autopilot = flying(tau_s=0.0, boot_time_s=-0.0153)  # the 10 ms physics grid is off zero
    autopilot.advance_to(-0.001)
    assert autopilot.position_m == START
    autopilot.advance_to(0.0567)
    assert autopilot.time_s == 0.0567
    expected = START + SPEED_M_S * 0.0567 * np.exp(1j * HEADING_RAD)
    assert abs(autopilot.position_m - expected) < 1e-12


@pytest.mark.parametrize("tau_s", [0.0, 1.0])
def test_a_setpoint_between_physics_steps_takes_effect_when_it_arrives(tau_s):
    """Eq. (31): from the arrival t0 = 0.0567 s the turn rate follows u (1 - exp(-(t - t0)/tau))
    (or jumps to u with tau = 0), and the heading integrates it, to 1e-12."""
    u, t0, t1 = 0.4, 0.0567, 1.0
    autopilot = flying(tau_s, boot_time_s=-0.0153)
    autopilot.advance_to(t0)
    autopilot._accept_setpoint(t0, turn_rate=u)
    autopilot.advance_to(t1)
    elapsed = t1 - t0
    if tau_s == 0.0:
        turn_rate, turned = u, u * elapsed
    else:
        decay = math.exp(-elapsed / tau_s)
        turn_rate, turned = u * (1.0 - decay), u * elapsed - u * tau_s * (1.0 - decay)
    assert autopilot.turn_rate_rad_s == pytest.approx(turn_rate, abs=1e-12)
    assert autopilot.heading_rad == pytest.approx(HEADING_RAD + turned, abs=1e-12)
