"""The viewer's default layout: the 3D drum on the left; the liquid slice and the plots on the right.

Given to the sink as the application's default blueprint (``save``/``connect_grpc``'s
``default_blueprint``), not forced active: a layout the user has arranged in the viewer survives the
next run, and "reset blueprint" brings this one back.
"""

from __future__ import annotations

from warp_tumbler.viz import require_rerun

require_rerun()
import rerun.blueprint as rrb  # noqa: E402  (after the install check)

from warp_tumbler.viz import paths  # noqa: E402

TIMELINE = "sim_time"


def plot_views(*, liquid: bool, dem_dt: float) -> list:
    """One time-series view per unit, so no curve is flattened by another's scale."""
    views = [
        rrb.TimeSeriesView(origin=paths.BED_ANGLE, name="bed angle [°]"),
        rrb.TimeSeriesView(origin=paths.KINETIC_ENERGY, name="kinetic energy [J]"),
        rrb.TimeSeriesView(origin=paths.CONTACTS, name="sphere–sphere contacts"),
        rrb.TimeSeriesView(origin=paths.MAX_OVERLAP, name="largest overlap [% of d]"),
        # a constant series gets an axis of ±1 around it, on which a step of microseconds reads as 0
        rrb.TimeSeriesView(origin=paths.STEP_SIZE, name="DEM step [s]",
                           axis_y=rrb.ScalarAxis(range=(0.0, 1.5 * dem_dt))),
        rrb.TimeSeriesView(origin=paths.SIM_RATE, name="simulated s per wall s"),
    ]
    if liquid:
        views += [rrb.TimeSeriesView(origin=paths.PRESSURE_ITERATIONS, name="pressure iterations"),
                  rrb.TimeSeriesView(origin=paths.PRESSURE_RESIDUAL, name="pressure residual")]
    return views


def drum_camera(*, drum_radius: float, drum_width: float):
    """Looking into the drum through its front plate (z = W), a little from the side, +y up."""
    return rrb.EyeControls3D(position=[0.8 * drum_radius, 0.5 * drum_radius, drum_width + 3.5 * drum_radius],
                             look_target=[0.2 * drum_radius, 0.0, 0.5 * drum_width], eye_up=[0.0, 1.0, 0.0])


def default_blueprint(*, liquid: bool, drum_radius: float, drum_width: float, dem_dt: float):
    """3D view | (mid-plane slice over) a grid of plots; the time panel on the simulation time."""
    drum = rrb.Spatial3DView(origin=paths.WORLD, name="drum (spheres coloured by speed)",
                             eye_controls=drum_camera(drum_radius=drum_radius, drum_width=drum_width))
    plots = rrb.Grid(*plot_views(liquid=liquid, dem_dt=dem_dt), grid_columns=2, name="time series")
    if liquid:
        right = rrb.Vertical(rrb.Spatial2DView(origin=paths.MIDPLANE, name="liquid on the mid-plane z = W/2"),
                             plots, row_shares=[2, 3])
    else:
        right = plots
    return rrb.Blueprint(rrb.Horizontal(drum, right, column_shares=[3, 2]),
                         rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)
