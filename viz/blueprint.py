"""The viewer's default layout: the 3D drum on the left; the liquid slice and the plots on the right.

Sent as the application's default blueprint, not forced active: a layout the user has arranged in
the viewer survives the next run.
"""

from __future__ import annotations

from warp_tumbler.viz import require_rerun

require_rerun()
import rerun.blueprint as rrb  # noqa: E402  (after the install check)

from warp_tumbler.viz import paths  # noqa: E402

TIMELINE = "sim_time"


def plot_views(*, liquid: bool) -> list:
    """One time-series view per unit, so no curve is flattened by another's scale."""
    views = [
        rrb.TimeSeriesView(origin=paths.BED_ANGLE, name="bed angle [°]"),
        rrb.TimeSeriesView(origin=paths.KINETIC_ENERGY, name="kinetic energy [J]"),
        rrb.TimeSeriesView(origin=paths.CONTACTS, name="sphere–sphere contacts"),
        rrb.TimeSeriesView(origin=paths.MAX_OVERLAP, name="largest overlap [% of d]"),
        rrb.TimeSeriesView(origin=paths.STEP_SIZE, name="DEM step [s]"),
        rrb.TimeSeriesView(origin=paths.SIM_RATE, name="simulated s per wall s"),
    ]
    if liquid:
        views += [rrb.TimeSeriesView(origin=paths.PRESSURE_ITERATIONS, name="pressure iterations"),
                  rrb.TimeSeriesView(origin=paths.PRESSURE_RESIDUAL, name="pressure residual")]
    return views


def default_blueprint(*, liquid: bool):
    """3D view | (mid-plane slice over) a grid of plots; the time panel on the simulation time."""
    drum = rrb.Spatial3DView(origin=paths.WORLD, name="drum (spheres coloured by speed)")
    plots = rrb.Grid(*plot_views(liquid=liquid), grid_columns=2, name="time series")
    if liquid:
        right = rrb.Vertical(rrb.Spatial2DView(origin=paths.MIDPLANE, name="liquid on the mid-plane z = W/2"),
                             plots, row_shares=[1, 1])
    else:
        right = plots
    return rrb.Blueprint(rrb.Horizontal(drum, right, column_shares=[3, 2]),
                         rrb.TimePanel(timeline=TIMELINE), collapse_panels=False)
