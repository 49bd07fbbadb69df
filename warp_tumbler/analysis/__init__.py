"""Analysis of finished runs: angles of repose, the flowing layer, surface speeds, the seed's Table 1.

Pure numpy on the arrays of docs/FORMAT.md; the method is in docs/ANALYSIS.md.

    from warp_tumbler.analysis import analyze_snapshots, read_run
    run = read_run("runs/air_2rpm.h5")
    result = analyze_snapshots(run.time, run.position, run.velocity, run.radius,
                               drum_radius=run.drum_radius, drum_width=run.drum_width,
                               angular_velocity=run.angular_velocity, gravity=run.gravity)
    result.summary().thickness_in_diameters

Modules: frame (canonical frame and bed-aligned coordinates), surface (free-surface fit),
avalanches (static/dynamic angles), strip (profile, sliding box, fluxes), core (settings, result,
pipeline), run_data (HDF5 in and out), command (the `analyze` sub-command), report (markdown and
figures), ensemble (ensemble run files: members, per-point statistics), statistics (Student-t
intervals), ensemble_report (an ensemble's tables and figures), synthetic (test snapshots).

An ensemble run file (many drums in one file):

    from warp_tumbler.analysis import AnalysisSettings, analyze_ensemble, read_ensemble
    result = analyze_ensemble(read_ensemble("runs/sweep.h5"), AnalysisSettings())
    result.points[0].quantities["thickness_in_diameters"].half_width
"""

from warp_tumbler.analysis.command import add_cli
from warp_tumbler.analysis.core import SEED_TABLE_1, AnalysisSettings, RunAnalysis, analyze_snapshots
from warp_tumbler.analysis.ensemble import MemberInfo, analyze_ensemble, read_ensemble, read_member
from warp_tumbler.analysis.run_data import RunData, RunFileError, read_run, write_analysis

__all__ = ["add_cli", "analyze_snapshots", "AnalysisSettings", "RunAnalysis", "SEED_TABLE_1", "read_run",
           "write_analysis", "RunData", "RunFileError", "read_ensemble", "read_member", "analyze_ensemble",
           "MemberInfo"]
