"""The analysis report: markdown, PNG figures (matplotlib, Agg backend) and Table 1 beside the seed's.

matplotlib is imported only when a figure is drawn, so analysis without --report needs none;
`table_1_markdown` needs none either.
"""

from __future__ import annotations

import datetime
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from warp_tumbler.analysis.core import SEED_TABLE_1, RunAnalysis, seed_row
from warp_tumbler.analysis.run_data import RunData
from warp_tumbler.run_file import LIQUID_MIDPLANE, RunFile

MEDIA = ("air", "oil")
INSTALL_HINT = "the report needs matplotlib: pip install -e '.[plot]' (or pip install matplotlib)"


def ensure_matplotlib():
    """The pyplot module on the Agg backend; ImportError with the install command if it is missing."""
    try:
        import matplotlib
    except ImportError:
        raise ImportError(INSTALL_HINT) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def format_number(value: float, digits: int = 2) -> str:
    return "—" if value is None or not np.isfinite(value) else f"{value:.{digits}f}"


def format_spread(stats, scale: float = 1.0, digits: int = 2, unit: str = "") -> str:
    """'mean ± std unit (n = k)' of SampleStatistics, times scale."""
    if stats.count == 0:
        return "none"
    std = f" ± {stats.std * scale:.{digits}f}" if np.isfinite(stats.std) else ""
    return f"{stats.mean * scale:.{digits}f}{std}{unit} (n = {stats.count})"


def run_labels(results) -> list[str]:
    """A short unique label per run (scene name, else file stem), safe as a file name."""
    labels = []
    for run, _ in results:
        base = re.sub(r"[^A-Za-z0-9_.-]+", "_", run.name or run.path.stem)
        label, n = base, 1
        while label in labels:
            n += 1
            label = f"{base}-{n}"
        labels.append(label)
    return labels


def table_1_markdown(results: list[tuple[RunData, RunAnalysis]]) -> str:
    """The seed's Table 1 layout, each run's numbers beside the seed's, air and oil side by side.

    U_surface/ΩR is given twice: the maximum of the time-averaged profile (the rule of docs/METHOD.md
    section 6) and the mean ± std of the avalanche peak speeds (what the seed's 2 and 5 rpm values
    look like).
    """
    by_rpm: dict[float, dict[str, list]] = {}
    for run, analysis in results:
        rpm = round(abs(run.rotation_rpm), 2)
        by_rpm.setdefault(rpm, {m: [] for m in MEDIA})[run.medium if run.medium in MEDIA else "air"].append(
            analysis.summary())
    for _, rpm in SEED_TABLE_1:
        by_rpm.setdefault(rpm, {m: [] for m in MEDIA})
    header = ["rpm"]
    for m in MEDIA:
        header += [f"δ/d {m}", "seed"]
    for m in MEDIA:
        header += [f"U/ΩR {m}: profile max", "avalanche peaks", "seed"]
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for rpm in sorted(by_rpm):
        runs = by_rpm[rpm]
        for i in range(max(1, *(len(v) for v in runs.values()))):
            cells = [f"{rpm:g}"]
            seeds = {m: seed_row(m, rpm) for m in MEDIA}
            for m in MEDIA:
                s = runs[m][i] if i < len(runs[m]) else None
                cells += [format_number(s.thickness_in_diameters) if s else "—",
                          format_number(seeds[m].thickness_in_diameters) if seeds[m] else "—"]
            for m in MEDIA:
                s = runs[m][i] if i < len(runs[m]) else None
                cells += [format_number(s.surface_speed_ratio) if s else "—",
                          format_spread(s.avalanche_peak_speed_ratio) if s else "—",
                          format_number(seeds[m].surface_speed_ratio) if seeds[m] else "—"]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plain_log_ticks(axis) -> None:
    """Tick labels of a log axis as plain numbers (2, 5, 10, 0.05), not 2×10⁰ … 2×10¹; matplotlib's
    LogFormatter still decides which ticks carry a label."""
    from matplotlib.ticker import LogFormatter

    class Plain(LogFormatter):
        def __call__(self, x, pos=None):
            return f"{x:g}" if super().__call__(x, pos) else ""

    axis.set_major_formatter(Plain(labelOnlyBase=False))
    axis.set_minor_formatter(Plain(labelOnlyBase=False, minor_thresholds=(2, 0.5)))


def avalanche_peak_snapshots(analysis: RunAnalysis) -> np.ndarray:
    """Per complete avalanche, the analysed snapshot where its surface speed peaks (its start if the
    speed is unknown throughout)."""
    a, speed = analysis.avalanches, analysis.surface_speed.series
    return np.array([s + int(np.nanargmax(speed[s:e + 1])) if np.isfinite(speed[s:e + 1]).any() else s
                     for s, e in zip(a.start_index, a.end_index)], dtype=int)


@dataclass(frozen=True)
class MidplaneFlow:
    """The liquid's velocity on the drum's mid-plane z = W/2 (the seed's Fig. 5), cell centres."""

    mean: np.ndarray
    """(ny, nx, 3) [m/s]: averaged over the analysed snapshots."""
    avalanche: np.ndarray | None
    """(ny, nx, 3) [m/s]: at the fastest avalanche's peak surface speed (None: no avalanche)."""
    avalanche_time: float | None
    """[s]"""
    origin: np.ndarray
    """(3,) [m]: the cell centre of row 0, column 0."""
    spacing: float
    """[m]"""
    snapshots: int


def midplane_flow(run: RunData, analysis: RunAnalysis) -> MidplaneFlow | None:
    """The mid-plane liquid velocity of a liquid run over its analysed snapshots, time-averaged and
    at the fastest avalanche; None for a run without it (dry)."""
    with RunFile(run.path) as source, source.reading():
        if LIQUID_MIDPLANE not in source:
            return None
        plane = source.dataset(LIQUID_MIDPLANE)
        origin, spacing = source.midplane_geometry()
        times = source.snapshots("time")["time"]
        index = np.array([int(np.argmin(np.abs(times - t))) for t in analysis.time], dtype=int)
        mean = np.zeros(plane.shape[1:], dtype=np.float64)
        for k in index:  # one snapshot at a time: an oil drum's 300 planes are ~80 MB
            mean += plane[k]
        mean /= max(index.size, 1)
        peaks = avalanche_peak_snapshots(analysis)
        avalanche = avalanche_time = None
        if peaks.size:
            fastest = int(peaks[int(np.nanargmax(analysis.surface_speed.series[peaks]))])
            avalanche, avalanche_time = plane[index[fastest]].astype(np.float64), float(analysis.time[fastest])
        return MidplaneFlow(mean=mean, avalanche=avalanche, avalanche_time=avalanche_time,
                            origin=origin, spacing=spacing, snapshots=int(index.size))


def plot_midplane_flow(plt, path: Path, run: RunData, flow: MidplaneFlow) -> None:
    """The seed's Fig. 5: the mid-plane liquid velocity, in-plane vectors over the in-plane speed,
    time-averaged and at an avalanche, so a vortex driven by the avalanches shows or its absence does."""
    panels = [(flow.mean, f"time-averaged over {flow.snapshots} snapshots")]
    if flow.avalanche is not None:
        panels.append((flow.avalanche, f"at the fastest avalanche's peak, t = {flow.avalanche_time:.3g} s"))
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.6), squeeze=False)
    ny, nx, _ = flow.mean.shape
    x = flow.origin[0] + flow.spacing * np.arange(nx)
    y = flow.origin[1] + flow.spacing * np.arange(ny)
    every = max(1, max(nx, ny) // 28)
    X, Y = np.meshgrid(x[::every], y[::every])
    circle = np.linspace(0.0, 2.0 * np.pi, 200)
    for ax, (field, title) in zip(axes[0], panels):
        speed = np.hypot(field[..., 0], field[..., 1])
        image = ax.imshow(speed, origin="lower", extent=(x[0], x[-1], y[0], y[-1]), cmap="viridis")
        ax.quiver(X, Y, field[::every, ::every, 0], field[::every, ::every, 1], color="white", width=0.003)
        ax.plot(run.drum_radius * np.cos(circle), run.drum_radius * np.sin(circle), color="0.8", lw=1)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        fig.colorbar(image, ax=ax, label="in-plane liquid speed [m/s]", shrink=0.8)
    fig.suptitle(f"{run.name}: liquid velocity on the mid-plane z = W/2", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_angle_series(plt, path: Path, run: RunData, analysis: RunAnalysis) -> None:
    """Bed angle against time with the static (peak) and dynamic (trough) angles; surface speed below."""
    a, t = analysis.avalanches, analysis.time
    angle = np.degrees(analysis.surface.angle)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True, height_ratios=(3, 2))
    top.plot(t, angle, lw=1, color="0.3", label="bed angle")
    top.plot(t[a.peak_index], angle[a.peak_index], "v", color="tab:red",
             label=f"static {format_spread(a.static_angle, 180 / math.pi, 1, '°')}")
    top.plot(t[a.trough_index], angle[a.trough_index], "^", color="tab:blue",
             label=f"dynamic {format_spread(a.dynamic_angle, 180 / math.pi, 1, '°')}")
    top.set_ylabel("bed angle [°]")
    top.legend(fontsize=8, loc="best")
    top.set_title(f"{run.name}: {run.medium}, {abs(run.rotation_rpm):g} rpm")
    speed = analysis.surface_speed.series / analysis.rigid_speed
    bottom.plot(t, speed, lw=1, color="0.3", label="surface speed (band below the surface)")
    if a.start_index.size:
        peak_at = avalanche_peak_snapshots(analysis)
        bottom.plot(t[peak_at], analysis.surface_speed.avalanche_peak / analysis.rigid_speed, "o",
                    color="tab:red", ms=4, label="avalanche peaks")
    bottom.axhline(analysis.layer.surface_speed / analysis.rigid_speed, color="tab:green", ls="--", lw=1,
                   label="mean profile max")
    bottom.set_xlabel("time [s]")
    bottom.set_ylabel("U / ΩR")
    bottom.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_profiles(plt, path: Path, entries) -> None:
    """Time-averaged streamwise velocity / ΩR against height above the drum axis (/ d), seed Fig. 4 style.

    entries: [(label, analysis)]. Each run's mean surface (dashed) and layer base (dotted) are marked;
    the thin grey line is rigid rotation, u = Ω·height.
    """
    fig, ax = plt.subplots(figsize=(5.5, 6))
    for k, (label, analysis) in enumerate(entries):
        p, d = analysis.profile, analysis.particle_diameter
        color = f"C{k % 10}"
        good = p.well_sampled
        ax.plot(p.velocity[good] / analysis.rigid_speed, p.height[good] / d, "o-", ms=3, color=color, label=label)
        box = analysis.sliding_box
        ax.plot(box.velocity / analysis.rigid_speed, box.height / d, lw=0.8, alpha=0.5, color=color)
        ax.axhline(analysis.layer.surface_height / d, color=color, ls="--", lw=0.8)
        ax.axhline(analysis.layer.zero_velocity_height / d, color=color, ls=":", lw=0.8)
    first = entries[0][1]
    radius_d = first.drum_radius / first.particle_diameter
    ax.plot([-1, 1], [-radius_d, radius_d], color="0.6", lw=0.8, label="rigid rotation")
    ax.axvline(0.0, color="0.8", lw=0.8)
    ax.set_xlabel("streamwise velocity / ΩR (downhill +)")
    ax.set_ylabel("height above drum axis, normal to the bed / d")
    ax.legend(fontsize=8, loc="best")
    ax.set_title("time-averaged velocity in the strip (-- surface, ··· layer base)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_table_1(plt, path: Path, results) -> None:
    """δ/d and U_surface/ΩR against rpm: the runs (profile max and avalanche peaks) beside the seed."""
    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 4))
    marks = {"air": "o", "oil": "s"}
    colors = {"air": "tab:blue", "oil": "tab:orange"}
    for m in MEDIA:
        seed = sorted((rpm, row) for (medium, rpm), row in SEED_TABLE_1.items() if medium == m)
        rpms = [r for r, _ in seed]
        left.plot(rpms, [row.thickness_in_diameters for _, row in seed], "x--", color=colors[m], label=f"seed {m}")
        right.plot(rpms, [row.surface_speed_ratio for _, row in seed], "x--", color=colors[m], label=f"seed {m}")
    labelled = set()
    for run, analysis in results:
        m = run.medium if run.medium in MEDIA else "air"
        s, rpm = analysis.summary(), abs(run.rotation_rpm)
        label = None if m in labelled else f"this code, {m}"
        labelled.add(m)
        left.plot(rpm, s.thickness_in_diameters, marks[m], color=colors[m], label=label)
        right.plot(rpm, s.surface_speed_ratio, marks[m], color=colors[m], label=label)
        peaks = s.avalanche_peak_speed_ratio
        if peaks.count:
            right.errorbar(rpm, peaks.mean, yerr=peaks.std if np.isfinite(peaks.std) else None, fmt=marks[m],
                           mfc="none", color=colors[m], capsize=3)
    left.set_xlabel("rpm")
    left.set_ylabel("δ / d")
    right.set_xlabel("rpm")
    right.set_ylabel("U_surface / ΩR")
    right.set_yscale("log")
    plain_log_ticks(right.yaxis)
    left.legend(fontsize=8)
    right.legend(fontsize=8, title="filled: profile max, open: avalanche peaks", title_fontsize=7)
    fig.suptitle("Table 1: this code (markers) beside the seed (x)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def run_section(label: str, run: RunData, analysis: RunAnalysis, *, own_profile: bool = True,
                liquid_figure: bool = False) -> list[str]:
    """The report's section of one run; own_profile: link its profile figure (with several runs; one
    run's profile is the report's profiles.png); liquid_figure: link its mid-plane liquid figure."""
    s, f, d = analysis.summary(), analysis.mass_flux, analysis.particle_diameter
    deg = 180.0 / math.pi
    span = analysis.time[-1] - analysis.time[0]
    spin_up = run.spin_up_note(analysis.time)
    return [
        f"### {label}", "",
        f"`{run.path}`: scene {run.name}, {run.medium}, {s.rotation_rpm:g} rpm, {analysis.time.size} snapshots "
        f"from t = {analysis.time[0]:.3g} s over {span:.3g} s ({span * abs(s.rotation_rpm) / 60:.2f} drum turns), "
        f"run status {run.status}.", "", *([f"**Warning**: {spin_up}.", ""] if spin_up else []),
        "| quantity | value |", "| --- | --- |",
        f"| bed angle, all snapshots [°] | {format_spread(s.bed_angle, deg)} |",
        f"| static angle of repose [°] | {format_spread(s.static_angle, deg)} |",
        f"| dynamic angle of repose [°] | {format_spread(s.dynamic_angle, deg)} |",
        f"| angle noise (robust) / hysteresis [°] | {format_number(analysis.avalanches.angle_noise * deg)} / "
        f"{format_number(analysis.avalanches.min_drop * deg)} |",
        f"| surface height at the drum centre [d] | {format_number(analysis.layer.surface_height / d)} |",
        f"| layer base (least mean speed) [d] | {format_number(analysis.layer.zero_velocity_height / d)} |",
        f"| δ/d | {format_number(s.thickness_in_diameters)} |",
        f"| U_surface/ΩR, mean profile max (at height {format_number(analysis.layer.surface_speed_height / d)} d) | "
        f"{format_number(s.surface_speed_ratio)} |",
        f"| mean profile at the mean surface / ΩR | {format_number(s.speed_at_surface_ratio)} |",
        f"| U_surface/ΩR, avalanche peaks | {format_spread(s.avalanche_peak_speed_ratio)}, median "
        f"{format_number(s.avalanche_peak_speed_ratio_median)} |",
        f"| layer flux [m²/s] | {f.layer_flux:.4g} |",
        f"| bed flux below the base [m²/s] | {f.bed_flux:.4g} |",
        f"| bed solid fraction | {format_number(f.bed_solid_fraction, 3)} |",
        f"| rigid-rotation flux φΩ(R² − h₀² − w²/3)/2 [m²/s] | {f.rigid_rotation_flux:.4g} |",
        f"| seed's φΩ(R² − δ²)/2 [m²/s] | {f.seed_formula_flux:.4g} |",
        f"| layer flux / rigid-rotation flux | {format_number(f.ratio)} |", "",
        f"![bed angle]({label}_angle.png)", "", *([f"![profile]({label}_profile.png)", ""] if own_profile else []),
        *([f"![mid-plane liquid velocity]({label}_liquid.png)", ""] if liquid_figure else [])]


def write_report(directory: Path, results: list[tuple[RunData, RunAnalysis]]) -> Path:
    """Write report.md and its figures into `directory`; returns the markdown file's path."""
    from warp_tumbler import __version__

    plt = ensure_matplotlib()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    labels = run_labels(results)
    several = len(results) > 1  # one run's own profile would be profiles.png again
    liquid = set()
    for label, (run, analysis) in zip(labels, results):
        plot_angle_series(plt, directory / f"{label}_angle.png", run, analysis)
        if several:
            plot_profiles(plt, directory / f"{label}_profile.png", [(label, analysis)])
        flow = midplane_flow(run, analysis)
        if flow is not None:
            plot_midplane_flow(plt, directory / f"{label}_liquid.png", run, flow)
            liquid.add(label)
    plot_profiles(plt, directory / "profiles.png", [(label, a) for label, (_, a) in zip(labels, results)])
    plot_table_1(plt, directory / "table1.png", results)
    settings = results[0][1].settings
    d = results[0][1].particle_diameter
    created = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    lines = [
        "# warp-tumbler analysis", "",
        f"Made {created} by warp-tumbler {__version__} (`warp-tumbler analyze`); method in docs/ANALYSIS.md. "
        f"Settings (d = {d * 1e3:.4g} mm): surface fitted over the central {settings.fit_fraction:.0%} of the "
        f"chord; avalanche hysteresis {math.degrees(settings.min_drop):.2g}°; strip {settings.strip_width / d:.3g} d "
        f"wide, {settings.sublayer_count} sub-layers over 2R, aligned per {settings.strip_alignment}; sliding box "
        f"{settings.box_height / d:.3g} d; surface band {settings.surface_band / d:.3g} d.", "",
        "## Table 1 beside the seed", "",
        "U/ΩR twice: the maximum of the time-averaged profile, and the mean ± std of the peak surface speed "
        "of each avalanche. The seed's 2 and 5 rpm values are far above what a steady layer needs "
        "(docs/METHOD.md section 1), so compare them with the avalanche peaks.", "",
        table_1_markdown(results), "", "![Table 1](table1.png)", "", "![profiles](profiles.png)", "",
        "## Runs", ""]
    for label, (run, analysis) in zip(labels, results):
        lines += run_section(label, run, analysis, own_profile=several, liquid_figure=label in liquid)
    report = directory / "report.md"
    report.write_text("\n".join(lines))
    return report
