"""Pareto front, markdown table, JSON and a PNG of error against cost."""

from __future__ import annotations

import json
from pathlib import Path


def pareto_front(rows: list[dict], cost: str = "wall_s_per_sim_s", error: str = "error") -> list[int]:
    """Indices of the rows no other row beats in both cost and error (both lower is better)."""
    front = []
    for i, r in enumerate(rows):
        dominated = any(
            (o[cost] <= r[cost] and o[error] <= r[error]) and (o[cost] < r[cost] or o[error] < r[error])
            for j, o in enumerate(rows) if j != i)
        if not dominated:
            front.append(i)
    return front


def setting_label(setting: dict, baseline: dict) -> str:
    changed = [f"{k}={v:g}" for k, v in setting.items() if baseline.get(k) != v]
    return ", ".join(changed) or "baseline"


def markdown_table(result: dict) -> str:
    """The suite's rows: setting, cost, error, Pareto mark; the header says what ran where."""
    rows, front = result["rows"], set(result["pareto"])
    lines = [f"### {result['suite']} (v{result['version']}) on {result['device']}, {result['date']}",
             "", result["description"] + ".", f"Error: {result['error']}. Baseline: "
             + ", ".join(f"{k}={v:g}" for k, v in result["baseline"].items()) + ". ◆ = on the Pareto front.", "",
             "| setting | wall s / sim s | per step | error | value | Pareto |", "|---|---|---|---|---|---|"]
    for i, r in enumerate(rows):
        per_step = (f"{r['ms_per_step']:.3g} ms" if "ms_per_step" in r else
                    f"{r['us_per_substep']:.3g} µs" if "us_per_substep" in r else "")
        value = f"{r['value']:.4g}" if isinstance(r.get("value"), float) else ""
        lines.append(f"| {r['label']} | {r['wall_s_per_sim_s']:.3g} | {per_step} | {r['error']:.3g} | {value} | "
                     f"{'◆' if i in front else ''} |")
    return "\n".join(lines) + "\n"


def consistency_table(result: dict) -> str:
    """Each row's differences and whether they are within the rounding bounds (bench.cases.ROUNDING_BOUNDS)."""
    def within(row):
        if "rounding_excess" not in row:
            return ""
        return "yes" if not row["rounding_excess"] else "NO: " + "; ".join(row["rounding_excess"])

    lines = [f"### consistency: {result['device']} against {result['reference_device']}, {result['date']}", "",
             "| case | t [s] | max Δx / d | median Δx / d | max Δv [m/s] | max Δu mid-plane [m/s] | to rounding |",
             "|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        cell = lambda k: f"{r[k]:.3g}" if k in r else ""  # noqa: E731
        lines.append(f"| {r['case']} | {r['time_s']:g} | {cell('max_position_diff_over_d')} | "
                     f"{cell('median_position_diff_over_d')} | {cell('max_velocity_diff_m_s')} | "
                     f"{cell('max_midplane_velocity_diff_m_s')} | {within(r)} |")
    return "\n".join(lines) + "\n"


def write_json(result: dict, path: Path):
    path.write_text(json.dumps(result, indent=1, default=float) + "\n")


def plot_pareto(result: dict, path: Path) -> bool:
    """Error against cost, log-log, the front joined; False if matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    from warp_tumbler.analysis.report import plain_log_ticks

    rows, front = result["rows"], result["pareto"]
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    cost = [r["wall_s_per_sim_s"] for r in rows]
    err = [max(r["error"], 1e-12) for r in rows]
    order = sorted(front, key=lambda i: cost[i])
    ax.plot([cost[i] for i in order], [err[i] for i in order], "-", color="C3", label="Pareto front", zorder=1)
    # each point numbered, its setting in the legend: long labels beside close points would overlap
    for i, (c, e, r) in enumerate(zip(cost, err, rows)):
        ax.scatter(c, e, color="C3" if i in front else "0.5", zorder=2, label=f"{i + 1}: {r['label']}")
        ax.annotate(str(i + 1), (c, e), fontsize=8, xytext=(4, 4), textcoords="offset points")
    ax.set_xscale("log")
    ax.set_yscale("log")
    plain_log_ticks(ax.xaxis)
    plain_log_ticks(ax.yaxis)
    ax.set_xlabel("wall s per simulated s")
    ax.set_ylabel("error")
    ax.set_title(f"{result['suite']} v{result['version']}, {result['device']}", fontsize=9)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True
