"""The rerun viewer's layout for a mission's recording (``gcs.recording`` sends it as the default
blueprint): the map framed on the mission, the events, and time series over the whole mission."""

from __future__ import annotations

import numpy as np
import rerun.blueprint as rrb

from sitl.target import TargetTrajectory
from vehicle_agent.mission import Mission

#: The recording's one timeline: mission time, a duration in seconds from mission time 0.
TIMELINE = "mission_time"


def map_bounds(mission: Mission) -> rrb.VisualBounds2D:
    """The map's initial view: the vehicles' starts and the target's planned path, with a margin
    of the beacon orbit radius and rho_t0 (a live viewer would otherwise frame the first few
    points only).  In the view's space, which is the mission frame with y negated."""
    positions, _ = mission.initial_states()
    path = TargetTrajectory(mission.target).state(np.linspace(0.0, mission.duration_s, 200)).position_m
    points = np.concatenate([np.atleast_1d(positions), path])
    margin = max(mission.cost.rho_t0_m, mission.vehicles.speed_m_s / mission.control.omega0) + 2.0
    return rrb.VisualBounds2D(x_range=[points.real.min() - margin, points.real.max() + margin],
                              y_range=[-points.imag.max() - margin, -points.imag.min() + margin])


def mission_blueprint(mission: Mission) -> rrb.Blueprint:
    """The viewer layout: map and events on the left; on the right the distances and the running
    cost over the whole mission, and tabs with each vehicle's turn rates and the radio's delays
    and neighbour ages (tabs, so that each plot and its legend get the room).  The viewer opens
    following the newest data: on a finished recording, the end, with the whole trails drawn."""
    whole_mission = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
                                                          end=rrb.TimeRangeBoundary.absolute(seconds=mission.duration_s)))

    def series(name: str, origin: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, origin=origin, axis_x=whole_mission)

    turn_rates = [series(f"Turn rate UAV {k} (rad/s)", f"/turn_rate/vehicle_{k}")
                  for k in range(1, mission.vehicle_count + 1)]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="Map (x east, y north, m)", origin="/", contents=["+ /map/**"],
                                  visual_bounds=map_bounds(mission)),
                rrb.TextLogView(name="Events", origin="/log"),
                row_shares=[4, 1],
            ),
            rrb.Vertical(
                series("Distance to target (m)", "/distance"),
                series("Running cost J(t), eq. (29)", "/cost"),
                rrb.Tabs(*turn_rates, series("Delays and neighbour ages (s)", "/comms"),
                         series("Swarm link (bytes/s)", "/radio"),
                         series("Separation: the closest pair, 3D (m)", "/separation"), name="Turn rates, radio"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        collapse_panels=True,
    )
