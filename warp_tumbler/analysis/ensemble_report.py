"""An ensemble's results for people: the per-point table (terminal and markdown), and the report
with each quantity against each varied parameter (error bars: the 95% interval over members) and
the pooled angle histograms. matplotlib is imported only when a figure is drawn.
"""

from __future__ import annotations

import datetime
import math
import re
from itertools import groupby
from pathlib import Path

import numpy as np

from warp_tumbler.analysis.ensemble import ANGLE_BIN_WIDTH, DEGREES, PERCENTILE_LEVELS, QUANTITIES, EnsembleAnalysis
from warp_tumbler.analysis.statistics import MeanInterval

POINTS_PER_ANGLE_FIGURE = 24


def format_interval(value: MeanInterval, scale: float = 1.0, digits: int = 2, members_used: int | None = None) -> str:
    """'mean ± half-width', '(n=1)' for one value (no interval), '—' for none; '(n=k)' is added
    when fewer members than `members_used` had a value."""
    if value.count == 0:
        return "—"
    text = f"{value.mean * scale:.{digits}f}"
    if value.count == 1:
        return f"{text} (n=1)"
    text += f" ± {value.half_width * scale:.{digits}f}"
    return text if members_used is None or value.count == members_used else f"{text} (n={value.count})"


def format_parameter(value: float) -> str:
    return f"{value:.6g}"


def point_table(result: EnsembleAnalysis, *, every_quantity: bool) -> tuple[list[str], list[list[str]]]:
    """(header, rows) of the per-point table: the point, its parameters, members used and left
    out, each quantity's mean ± interval (every_quantity=False: the terminal's short selection)."""
    keys = result.ensemble.parameter_keys
    quantities = [q for q in QUANTITIES if every_quantity or q.terminal]
    header = ["point", *keys, "used", "failed", *(q.label for q in quantities)]
    rows = []
    for p in result.points:
        rows.append([str(p.point), *(format_parameter(p.parameters[k]) for k in keys), str(len(p.used)),
                     str(len(p.failed)),
                     *(format_interval(p.quantities[q.name], q.scale, members_used=len(p.used)) for q in quantities)])
    return header, rows


def aligned_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """Plain-text columns, right-aligned, two spaces apart."""
    widths = [max(len(cell) for cell in column) for column in zip(header, *rows)]
    return ["  ".join(cell.rjust(w) for cell, w in zip(line, widths)) for line in [header, *rows]]


def markdown_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header),
            *("| " + " | ".join(row) + " |" for row in rows)]


def interval_note(result: EnsembleAnalysis) -> str:
    return (f"mean ± {result.confidence:.0%} confidence half-width t·s/√n over each point's members; "
            "(n=1): a single value, no interval; (n=k): members with a value, if fewer than used")


def member_notes(result: EnsembleAnalysis) -> list[str]:
    """One line per member left out: its index, point, seed and why."""
    return [f"member {r.member.index} (point {r.member.point}, seed {r.member.seed}): {r.note}; left out"
            for r in result.members if not r.used]


def points_text(result: EnsembleAnalysis) -> str:
    count = len(result.points)
    return f"{count} parameter point{'s' if count != 1 else ''}"


def spin_up_warning(result: EnsembleAnalysis) -> str | None:
    early = [r for r in result.used if r.spin_up_snapshots]
    if not early:
        return None
    worst = max(r.spin_up_snapshots for r in early)
    return (f"{len(early)} of the {len(result.used)} analysed members have snapshots from their drum's spin-up (up "
            f"to {worst} of {result.ensemble.snapshot_count}), when the bed is still being lifted: record from later "
            "([output] record_start) before comparing with the seed's Table 1")


def summary_lines(result: EnsembleAnalysis) -> list[str]:
    """The terminal's account of an ensemble: what it holds, members left out, the per-point table."""
    e = result.ensemble
    start, end = e.time_span
    lines = [f"{e.path}: ensemble of {len(e.members)} members of scene {e.name} at {points_text(result)}, "
             f"{e.medium}, varied {', '.join(e.varied) or 'nothing'}; {e.snapshot_count} snapshots over "
             f"{end - start:.3g} s, status {e.status}"]
    lines += [f"  {line}" for line in member_notes(result)]
    warning = spin_up_warning(result)
    if warning:
        lines.append(f"  warning: {warning}")
    lines += [f"  {line}" for line in aligned_table(*point_table(result, every_quantity=False))]
    lines.append(f"  {interval_note(result)}")
    return lines


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def plot_against_parameter(plt, path: Path, result: EnsembleAnalysis, key: str | None) -> None:
    """Every quantity's point means with their intervals against parameter `key` (None: the point
    index), one line per combination of the other parameters; grey dots are single members."""
    keys = result.ensemble.parameter_keys
    others = [k for k in keys if k != key]

    def x_of(p):
        return p.parameters[key] if key is not None else float(p.point)

    def series_key(p):
        return tuple(p.parameters[k] for k in others)

    columns = 3
    rows = math.ceil(len(QUANTITIES) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(4.2 * columns, 3.2 * rows), squeeze=False)
    groups = [(label, sorted(group, key=x_of)) for label, group in
              groupby(sorted(result.points, key=series_key), key=series_key)]
    every_x = [x_of(p) for p in result.points]
    dodge = 0.012 * ((max(every_x) - min(every_x)) or 1.0)  # series side by side where they share an x
    for ax, q in zip(axes.ravel(), QUANTITIES):
        for k, (label, group) in enumerate(groups):
            color = f"C{k % 10}"
            shift = (k - 0.5 * (len(groups) - 1)) * dodge
            x = np.array([x_of(p) for p in group]) + shift
            stats = [p.quantities[q.name] for p in group]
            mean = np.array([s.mean for s in stats]) * q.scale
            half = np.array([s.half_width if np.isfinite(s.half_width) else 0.0 for s in stats]) * q.scale
            name = ", ".join(f"{k2} = {format_parameter(v)}" for k2, v in zip(others, label)) or None
            ax.errorbar(x, mean, yerr=half, fmt="o-", color=color, capsize=3, ms=4, lw=1, label=name)
            single = np.array([s.count == 1 for s in stats])
            if single.any():
                ax.plot(x[single], mean[single], "o", mfc="white", color=color, ms=4, zorder=4)
            for p in group:
                values = [r.value(q) * q.scale for r in result.members if r.used and r.member.point == p.point]
                ax.plot(np.full(len(values), x_of(p) + shift), values, ".", color="0.6", ms=3, zorder=0)
        ax.set_xlabel(key if key is not None else "point", fontsize=8)
        ax.set_title(q.long_label, fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in axes.ravel()[len(QUANTITIES):]:
        ax.axis("off")
    if len(groups) > 1:
        axes[0, 0].legend(fontsize=6, loc="best")
    fig.suptitle(f"{result.ensemble.name}: point means ± {result.confidence:.0%} interval over members "
                 "(open: one member, no interval; grey: members)", fontsize=9)
    fig.subplots_adjust(left=0.07, right=0.98, bottom=0.08, top=0.9, wspace=0.3, hspace=0.55)  # tight_layout: 2x slower
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_angle_histograms(plt, path: Path, result: EnsembleAnalysis, points) -> None:
    """Histograms of the pooled static and dynamic angles of `points`, one panel per point."""
    columns = min(4, len(points))
    rows = math.ceil(len(points) / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.6 * columns, 2.5 * rows + 0.6), squeeze=False)
    edges = result.angle_edges * DEGREES
    keys = result.ensemble.parameter_keys
    for ax, p in zip(axes.ravel(), points):
        for which, color, name in (("static_angle", "tab:red", "static"), ("dynamic_angle", "tab:blue", "dynamic")):
            distribution = getattr(p, which)
            if distribution.values.size:
                ax.stairs(distribution.counts, edges, color=color, label=f"{name} (n = {distribution.values.size})")
                ax.axvline(distribution.percentiles[PERCENTILE_LEVELS.index(50.0)] * DEGREES, color=color, ls="--",
                           lw=0.8)
        ax.set_title(f"point {p.point}: " + ", ".join(f"{k} = {format_parameter(p.parameters[k])}" for k in keys),
                     fontsize=7)
        ax.set_xlabel("angle [°]", fontsize=7)
        ax.set_ylabel("avalanches", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.legend(fontsize=6)
    for ax in axes.ravel()[len(points):]:
        ax.axis("off")
    fig.suptitle(f"{result.ensemble.name}: angles of repose of every avalanche of a point's members "
                 "(dashed: median)", fontsize=9)
    width, height = fig.get_size_inches()
    fig.subplots_adjust(left=0.5 / width, right=1.0 - 0.15 / width, bottom=0.45 / height, top=1.0 - 0.55 / height,
                        wspace=0.35, hspace=0.7)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def angle_table(result: EnsembleAnalysis) -> list[str]:
    levels = " / ".join(f"{level:g}" for level in PERCENTILE_LEVELS)
    rows = []
    for p in result.points:
        cells = [str(p.point)]
        for which in ("static_angle", "dynamic_angle"):
            d = getattr(p, which)
            cells += [str(d.values.size),
                      " / ".join(f"{v * DEGREES:.1f}" for v in d.percentiles) if d.values.size else "—"]
        rows.append(cells)
    return markdown_table(["point", "static: avalanches", f"static: percentiles {levels} [°]", "dynamic: avalanches",
                           f"dynamic: percentiles {levels} [°]"], rows)


def member_table(result: EnsembleAnalysis) -> list[str]:
    keys = result.ensemble.parameter_keys
    rows = []
    for r in result.members:
        m = r.member
        rows.append([str(m.index), str(m.point), str(m.seed), *(format_parameter(m.parameters[k]) for k in keys),
                     "used" if r.used else r.note.replace("|", "/"),
                     *(f"{r.value(q) * q.scale:.2f}" if np.isfinite(r.value(q)) else "—" for q in QUANTITIES)])
    return markdown_table(["member", "point", "seed", *keys, "status", *(q.label for q in QUANTITIES)], rows)


def write_ensemble_report(directory: Path, result: EnsembleAnalysis) -> Path:
    """report.md and its figures for one ensemble in `directory`; returns the markdown's path."""
    from warp_tumbler import __version__
    from warp_tumbler.analysis.report import ensure_matplotlib

    plt = ensure_matplotlib()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    e = result.ensemble
    figures = []
    for key in e.parameter_keys or (None,):
        name = f"against_{_safe(key)}.png" if key is not None else "against_point.png"
        plot_against_parameter(plt, directory / name, result, key)
        figures.append((key or "point", name))
    angle_figures = []
    if result.angle_edges.size:
        for k in range(0, len(result.points), POINTS_PER_ANGLE_FIGURE):
            name = "angles.png" if k == 0 else f"angles_{k // POINTS_PER_ANGLE_FIGURE + 1}.png"
            plot_angle_histograms(plt, directory / name, result, result.points[k:k + POINTS_PER_ANGLE_FIGURE])
            angle_figures.append(name)
    created = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    start, end = e.time_span
    lines = ["# warp-tumbler ensemble analysis", "",
             f"Made {created} by warp-tumbler {__version__} (`warp-tumbler analyze`); method in docs/ANALYSIS.md. "
             f"`{e.path}`: {len(e.members)} members of scene {e.name} ({e.medium}) at {points_text(result)}, "
             f"varied {', '.join(f'`{k}`' for k in e.varied) or 'nothing'}; {e.snapshot_count} snapshots "
             f"from t = {start:.3g} s to {end:.3g} s; run status {e.status}.", ""]
    if result.used:
        settings, d = result.used[0].analysis.settings, result.used[0].analysis.particle_diameter
        lines += [f"Settings (first analysed member, d = {d * 1e3:.4g} mm): surface fitted over the central "
                  f"{settings.fit_fraction:.0%} of the chord; avalanche hysteresis "
                  f"{math.degrees(settings.min_drop):.2g}°; "
                  f"strip {settings.strip_width / d:.3g} d wide, {settings.sublayer_count} sub-layers over 2R; "
                  f"sliding box {settings.box_height / d:.3g} d; surface band {settings.surface_band / d:.3g} d.", ""]
    warning = spin_up_warning(result)
    if warning:
        lines += [f"**Warning**: {warning}.", ""]
    lines += ["## Per parameter point", "", interval_note(result) + ". Angles are each member's mean over its "
              "avalanches (bed angle: over its snapshots); the peak speeds each member's mean or median over its "
              "avalanches.", "", *markdown_table(*point_table(result, every_quantity=True)), ""]
    notes = member_notes(result)
    if notes:
        lines += ["Members left out of the statistics:", "", *(f"- {line}" for line in notes), ""]
    lines += ["## Quantities against the varied parameters", ""]
    for key, name in figures:
        lines += [f"![quantities against {key}]({name})", ""]
    lines += ["## Pooled angles of repose", "",
              "Every avalanche's static (peak) and dynamic (trough) angle of a point's analysed members; bins of "
              f"{math.degrees(ANGLE_BIN_WIDTH):.2g}°.", "", *angle_table(result), ""]
    if angle_figures:
        lines += [*(f"![angle histograms]({name})" for name in angle_figures), ""]
    else:
        lines += ["No member showed a complete avalanche: no angle histogram.", ""]
    lines += ["## Members", "", *member_table(result), ""]
    report = directory / "report.md"
    report.write_text("\n".join(lines))
    return report
