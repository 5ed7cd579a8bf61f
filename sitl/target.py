"""The ground target's motion: constant speed, piecewise-constant turn rate, in closed form.

The target of a mission starts at ``target.start_m`` with ``target.heading_rad`` and turns at
the sum of the rates of the ``target.turns`` segments active at each instant.  Between
breakpoints it flies exact circular arcs (or straight lines), so its state at any time is
computed without integration error.  Positions are complex ``x + i y`` (mission frame, metres).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vehicle_agent.kinematics import arc_chord
from vehicle_agent.mission import Target


@dataclass(frozen=True)
class TargetState:
    """Target state at one or many times; every field has the shape of the times asked for."""

    position_m: NDArray[np.complex128]
    velocity_m_s: NDArray[np.complex128]
    heading_rad: NDArray[np.float64]
    turn_rate_rad_s: NDArray[np.float64]


class TargetTrajectory:
    """Closed-form trajectory of one mission's target."""

    def __init__(self, target: Target) -> None:
        self.speed_m_s = float(target.speed_m_s)
        self.heading0_rad = float(target.heading_rad)
        self.start_m = complex(target.start_m[0], target.start_m[1])
        self._starts = np.array([s.start_s for s in target.turns], dtype=float)
        self._ends = np.array([s.end_s for s in target.turns], dtype=float)
        self._rates = np.array([s.rate_rad_s for s in target.turns], dtype=float)
        self._breaks = np.unique(np.concatenate([[0.0], self._starts, self._ends]))
        heading_at_breaks = self._heading(self._breaks)
        position = [self.start_m]
        for i in range(len(self._breaks) - 1):
            duration = self._breaks[i + 1] - self._breaks[i]
            position.append(
                position[-1]
                + self.speed_m_s
                * complex(arc_chord(heading_at_breaks[i], heading_at_breaks[i + 1], duration))
            )
        self._position_at_breaks = np.array(position)
        self._heading_at_breaks = heading_at_breaks

    def _heading(self, time_s: NDArray) -> NDArray[np.float64]:
        t = np.asarray(time_s, dtype=float)[..., None]
        turned = self._rates * np.clip(t - self._starts, 0.0, self._ends - self._starts)
        return self.heading0_rad + turned.sum(axis=-1)

    def _turn_rate(self, time_s: NDArray) -> NDArray[np.float64]:
        t = np.asarray(time_s, dtype=float)[..., None]
        active = (t >= self._starts) & (t < self._ends)
        return (self._rates * active).sum(axis=-1)

    def state(self, time_s: ArrayLike) -> TargetState:
        """The target's state at ``time_s`` (any shape, seconds >= 0)."""
        t = np.asarray(time_s, dtype=float)
        index = np.clip(np.searchsorted(self._breaks, t, side="right") - 1, 0, None)
        heading = self._heading(t)
        position = self._position_at_breaks[index] + self.speed_m_s * arc_chord(
            self._heading_at_breaks[index], heading, t - self._breaks[index]
        )
        return TargetState(
            position_m=np.asarray(position),
            velocity_m_s=self.speed_m_s * np.exp(1j * heading),
            heading_rad=heading,
            turn_rate_rad_s=self._turn_rate(t),
        )
