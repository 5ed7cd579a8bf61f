"""The target-loss ladder: what a vehicle does when its target sensor goes quiet.

The paper's agents steer on their last target estimate for as long as the mission lasts.  With
``safety.target_lost`` (``vehicle_agent.mission.TargetLost``; on by default), each step begins a
time after the last usable target sample:

    TRACK   the law on the estimate, as before (the hold or predict estimator)
    ORBIT   ``orbit_after_s``: the law with the target held still at its estimate of that
            instant (zero velocity): the team circles where the target was last believed to be
    HOLD    ``hold_after_s``: the vehicle goes to its autopilot's hold (LOITER / AUTO.LOITER,
            ``Profile.stop_modes["hold"]``); the agent sends no setpoints
    RTL     ``rtl_after_s`` (null: never): return to launch (``stop_modes["rtl"]``)

A sample that comes back returns a vehicle to TRACK from ORBIT; from HOLD or RTL only with
``resume_after_hold`` (the autopilot has the vehicle then: taking it back is the mission's call).
A vehicle flying alone (every peer silent) goes from ORBIT straight to HOLD: with neither target nor
team there is nothing left to track.

:func:`ladder_step` is the rule for one vehicle (the agent, each control tick); :func:`ladder_steps`
the same over arrays (the in-process simulator, which flies our kinematic SITL's AUTO_LOITER and
AUTO_RTL for HOLD and RTL), so that ``sim`` and the stack fly the same outages alike.
"""

from __future__ import annotations

from enum import IntEnum

import numpy as np
from numpy.typing import ArrayLike, NDArray


class Step(IntEnum):
    """A rung of the ladder, in order (the simulator keeps them as ints)."""

    TRACK = 0
    ORBIT = 1
    HOLD = 2
    RTL = 3


def ladder_step(lost_s: float, ladder, previous: Step = Step.TRACK, alone: bool = False) -> Step:
    """The step for a vehicle whose last target sample is ``lost_s`` old (mission s); ``ladder``
    is a ``TargetLost`` (None: always TRACK); ``previous`` the step it was on; ``alone``: every
    peer silent."""
    if ladder is None:
        return Step.TRACK
    step = Step.TRACK
    for name, rung in (("orbit_after_s", Step.ORBIT), ("hold_after_s", Step.HOLD), ("rtl_after_s", Step.RTL)):
        after_s = getattr(ladder, name)
        if after_s is not None and lost_s >= after_s:
            step = rung
    if alone and step == Step.ORBIT and ladder.hold_after_s is not None:
        step = Step.HOLD
    if previous >= Step.HOLD and not ladder.resume_after_hold:
        step = max(step, previous)
    return Step(step)


def ladder_steps(lost_s: ArrayLike, orbit_after_s: ArrayLike, hold_after_s: ArrayLike, rtl_after_s: ArrayLike,
                 resume_after_hold: ArrayLike, previous: ArrayLike) -> NDArray[np.int64]:
    """:func:`ladder_step` over arrays (never alone: the simulator drops no peer): the thresholds
    are inf where a step is null (or the ladder is off); ``previous`` int steps; all broadcast."""
    lost = np.asarray(lost_s)
    step = np.where(lost >= np.asarray(rtl_after_s), Step.RTL,
                    np.where(lost >= np.asarray(hold_after_s), Step.HOLD,
                             np.where(lost >= np.asarray(orbit_after_s), Step.ORBIT, Step.TRACK)))
    previous = np.asarray(previous)
    sticky = (previous >= Step.HOLD) & ~np.asarray(resume_after_hold, dtype=bool)
    return np.where(sticky, np.maximum(step, previous), step).astype(np.int64)
