"""`warp-tumbler analyze RUN.h5 [RUN.h5 …] [--report DIR]`: a finished run into the seed's results; an
ensemble run file (many drums) member by member, with per-point means and intervals."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from warp_tumbler.analysis.core import AnalysisSettings, RunAnalysis
from warp_tumbler.analysis.run_data import RunData, RunFileError, analyze_run, read_run, write_analysis
from warp_tumbler.errors import UserError


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "analyze", help="angles of repose, flowing layer and Table 1 from finished runs",
        description="Analyse finished run files: bed angle of every snapshot, static and dynamic angles of "
                    "repose, the strip's velocity profile, flowing-layer thickness, surface speeds and the "
                    "mass-flux check. Results go into each file's /analysis group (replacing an earlier "
                    "one); --report adds a markdown report with figures, and a Table 1 beside the seed's "
                    "numbers over all the runs given. An ensemble run file (several drums) is analysed member "
                    "by member, with each parameter point's mean and 95%% confidence interval over its members. "
                    "Lengths in metres; d is the mean sphere diameter. Method: docs/ANALYSIS.md.")
    p.add_argument("runs", nargs="+", metavar="RUN.h5", help="run files written by `warp-tumbler simulate`")
    p.add_argument("--report", metavar="DIR", help="write report.md and PNG figures into DIR (needs matplotlib); "
                   "with several files, each ensemble's report goes into DIR/<file stem>/")
    p.add_argument("--no-write", action="store_true", help="leave the run files untouched (no /analysis)")
    p.add_argument("--fit-fraction", type=float, metavar="F", help="central fraction of the surface chord fitted "
                   "(default 0.8)")
    p.add_argument("--min-drop-deg", type=float, metavar="DEG", help="avalanche hysteresis in degrees (default 1)")
    p.add_argument("--strip-width", type=float, metavar="M", help="strip width along the surface (default 2 d)")
    p.add_argument("--sublayers", type=int, metavar="N", help="sub-layers across the strip's 2R (default 30)")
    p.add_argument("--strip-alignment", choices=("snapshot", "mean"),
                   help="strip follows each snapshot's bed angle (default) or the mean angle")
    p.add_argument("--box-height", type=float, metavar="M", help="sliding-box height (default d)")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="ensembles: analyse N members at once in worker processes (default 1)")
    p.add_argument("--start", type=float, metavar="T", help="analyse the snapshots from time T [s] on (default: all)")
    p.add_argument("--end", type=float, metavar="T", help="analyse the snapshots up to time T [s] (default: all)")
    p.add_argument("--surface-band", type=float, metavar="M",
                   help="depth below the surface whose speed is a snapshot's surface speed (default d)")
    p.set_defaults(func=run_analyze)


def settings_from_args(args: argparse.Namespace) -> AnalysisSettings:
    chosen = dict(fit_fraction=args.fit_fraction, strip_width=args.strip_width, sublayer_count=args.sublayers,
                  strip_alignment=args.strip_alignment, box_height=args.box_height, surface_band=args.surface_band,
                  min_drop=None if args.min_drop_deg is None else math.radians(args.min_drop_deg),
                  start_time=args.start, end_time=args.end)
    return AnalysisSettings(**{k: v for k, v in chosen.items() if v is not None})


def summary_lines(run: RunData, analysis: RunAnalysis) -> list[str]:
    """A few lines per run for the terminal."""
    from warp_tumbler.analysis.report import format_number, format_spread

    s = analysis.summary()
    deg = 180.0 / math.pi
    lines = [f"{run.path}: {run.name}, {run.medium}, {s.rotation_rpm:g} rpm, {analysis.time.size} snapshots "
             f"over {analysis.time[-1] - analysis.time[0]:.3g} s, status {run.status}",
             f"  bed angle {format_spread(s.bed_angle, deg, unit='°')}; static {format_spread(s.static_angle, deg, unit='°')}; "
             f"dynamic {format_spread(s.dynamic_angle, deg, unit='°')}",
             f"  δ/d = {format_number(s.thickness_in_diameters)}; U_surface/ΩR = {format_number(s.surface_speed_ratio)} "
             f"(mean profile max), {format_number(s.speed_at_surface_ratio)} (at the mean surface); avalanche peaks "
             f"{format_spread(s.avalanche_peak_speed_ratio)}",
             f"  layer flux / rigid-rotation flux = {format_number(s.flux_ratio)}"]
    if run.status != "complete":
        lines.append(f"  note: run status is {run.status!r}; analysed its {analysis.time.size} finished snapshots")
    spin_up = run.spin_up_note(analysis.time)
    if spin_up is not None:
        lines.append(f"  warning: {spin_up}")
    return lines


def run_analyze(args: argparse.Namespace) -> int:
    try:
        settings = settings_from_args(args)
        settings.validate()
    except ValueError as e:
        raise UserError(str(e)) from None
    if args.report:
        from warp_tumbler.analysis.report import ensure_matplotlib

        try:
            ensure_matplotlib()  # fail before the work, not after
        except ImportError as e:
            raise UserError(str(e)) from None
    if args.jobs < 1:
        raise UserError(f"--jobs {args.jobs}: must be >= 1")
    ensembles = [path for path in args.runs if _is_ensemble(path)]
    results = []
    for path in args.runs:
        if path in ensembles:
            result = analyze_ensemble_file(path, settings, write=not args.no_write, jobs=args.jobs)
            if args.report:
                from warp_tumbler.analysis.ensemble_report import write_ensemble_report

                directory = Path(args.report) if len(args.runs) == 1 else Path(args.report) / Path(path).stem
                print(f"report: {write_ensemble_report(directory, result)}")
            continue
        try:
            run = read_run(path)
            analysis = analyze_run(run, settings)
            if not args.no_write:
                write_analysis(run.path, analysis)
        except RunFileError as e:
            raise UserError(str(e)) from None
        except ValueError as e:
            raise UserError(f"{path}: {e}") from None
        print("\n".join(summary_lines(run, analysis)))
        results.append((run, analysis))
    if args.report and results:
        from warp_tumbler.analysis.report import write_report

        report = write_report(Path(args.report), results)
        print(f"report: {report}")
    if len(results) > 1:
        from warp_tumbler.analysis.report import table_1_markdown

        print()
        print(table_1_markdown(results))
    sys.stdout.flush()
    return 0


def _is_ensemble(path: str) -> bool:
    from warp_tumbler.analysis.ensemble import is_ensemble

    try:
        return is_ensemble(path)
    except RunFileError as e:
        raise UserError(str(e)) from None


def analyze_ensemble_file(path: str, settings: AnalysisSettings, *, write: bool, jobs: int = 1):
    """Every member of an ensemble run file, the per-point table printed, the results written into
    its /analysis (unless write is False); UserError when /members is damaged or no member could
    be analysed."""
    from warp_tumbler.analysis.ensemble import analyze_ensemble, read_ensemble, write_ensemble_analysis
    from warp_tumbler.analysis.ensemble_report import summary_lines as ensemble_summary_lines

    try:
        ensemble = read_ensemble(path)
        result = analyze_ensemble(ensemble, settings, jobs=jobs)
        if not result.used:
            notes = "; ".join(f"member {r.member.index}: {r.note}" for r in result.members[:3])
            more = "; …" if len(result.members) > 3 else ""
            raise UserError(f"{path}: no member could be analysed ({notes}{more})")
        if write:
            write_ensemble_analysis(path, result)
    except RunFileError as e:
        raise UserError(str(e)) from None
    print("\n".join(ensemble_summary_lines(result)))
    return result
