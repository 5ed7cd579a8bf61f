"""Measure the SITL vehicle's turn-rate response, through MAVSDK, against the first-order model.

Starts ``swarmtrack sitl vehicle --tau-s TAU`` as a child process, flies it from MAVSDK-Python 4
(arm, offboard, ``set_velocity_body`` with a yaw rate), records ATTITUDE at 50 Hz and prints the
measured turn rate (finite differences of yaw) against eq. (31)'s step response
``u (1 - exp(-(t - t0)/tau))``.

    python bench/sitl_turn_response.py [--tau-s 1.0] [--yawspeed-deg-s -20]
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np


async def _fly(port: int, yawspeed: float, seconds: float):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        telemetry, action, offboard = TelemetryAsync(system), ActionAsync(system), OffboardAsync(system)
        await telemetry.set_rate_attitude_euler(50.0)
        await action.arm()
        await offboard.set_velocity_body(VelocityBodyYawspeed(1.0, 0.0, 0.0, yawspeed))
        await offboard.start()
        samples = []
        async for a in telemetry.subscribe_attitude_euler():
            samples.append((a.timestamp_us / 1e6, a.yaw_deg))
            if samples[-1][0] - samples[0][0] > seconds:
                break
        await offboard.stop()
        return samples


def run(tau_s: float = 1.0, yawspeed_deg_s: float = -20.0) -> dict:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    child = subprocess.Popen([sys.executable, "-m", "sitl", "vehicle", "--out", f"udpout:127.0.0.1:{port}",
                              "--tau-s", str(tau_s)], cwd=Path(__file__).resolve().parents[1])
    try:
        samples = asyncio.run(_fly(port, yawspeed_deg_s, 5 * tau_s + 1.0))
    finally:
        child.terminate()
        child.wait(10)
    t = np.array([s[0] for s in samples])
    yaw = np.degrees(np.unwrap(np.radians([s[1] for s in samples])))
    rate = np.gradient(yaw, t)
    t0 = t[np.argmax(np.abs(rate) > 0.5)] - 0.02
    model = yawspeed_deg_s * (1.0 - np.exp(-(t - t0) / tau_s))
    print(f"SITL turn-rate step response through MAVSDK: command {yawspeed_deg_s:g} deg/s, tau {tau_s:g} s, "
          f"{len(samples)} ATTITUDE samples")
    print("  t - t0 (s)   measured (deg/s)   model (deg/s)   error")
    for target in (0.25, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0):
        i = int(np.argmin(np.abs(t - t0 - target)))
        print(f"  {t[i] - t0:10.2f}   {rate[i]:16.2f}   {model[i]:13.2f}   {rate[i] - model[i]:+6.2f}")
    settled = t > t0 + 0.2
    errors = np.abs(rate[settled] - model[settled])
    print(f"  after t0 + 0.2 s: median |error| {np.median(errors):.3f} deg/s, max {errors.max():.3f} deg/s "
          f"({errors.max() / abs(yawspeed_deg_s) * 100:.1f} % of the command)")
    return {"median_error_deg_s": float(np.median(errors)), "max_error_deg_s": float(errors.max())}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tau-s", type=float, default=1.0)
    parser.add_argument("--yawspeed-deg-s", type=float, default=-20.0)
    args = parser.parse_args()
    run(args.tau_s, args.yawspeed_deg_s)
