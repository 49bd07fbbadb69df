"""`warp-tumbler bench`: fixed, versioned cases that report cost beside error, with the Pareto front.

    warp-tumbler bench --suite quick                 (CPU-sized, ~1 min here)
    warp-tumbler bench --suite settling --device cuda:0 --out bench-results
    warp-tumbler bench --suite consistency --device cuda:0      (against the committed CPU reference)
    warp-tumbler bench --suite consistency --device cuda:0 --reference cpu    (the CPU run here instead)
    warp-tumbler bench --suite consistency --device cpu --save-reference ref.npz, then elsewhere
    warp-tumbler bench --suite consistency --device cuda:0 --reference ref.npz

Each suite writes SUITE.json (every number, the device, versions, date), SUITE.md (the table) and
SUITE.png (error against cost, the front marked) into --out.
"""

from __future__ import annotations

import argparse
import datetime
import platform
import sys
import time
from pathlib import Path


def add_cli(sub):
    from warp_tumbler.bench.suites import CONSISTENCY, SUITES

    p = sub.add_parser("bench", help="cost against error for fixed cases; Pareto tables and plots",
                       description=__doc__.splitlines()[0])
    p.add_argument("--suite", default="quick", choices=[*SUITES, CONSISTENCY],
                   help="which cases (default: quick, sized for a CPU)")
    p.add_argument("--device", default="auto", help="cpu, cuda:0, ... (default: cuda:0 if present, else cpu)")
    p.add_argument("--out", type=Path, default=Path("bench-results"), help="directory for SUITE.{json,md,png}")
    p.add_argument("--list", action="store_true", help="print the suites' settings and exit")
    p.add_argument("--reference", default=None,
                   help="consistency: compare with this saved run, or 'cpu' to run on the CPU here too "
                        "(default: the committed CPU reference, warp_tumbler/bench/consistency_cpu.npz)")
    p.add_argument("--save-reference", type=Path, default=None,
                   help="consistency: run on --device and save the result as a reference .npz, then exit")
    p.set_defaults(func=run_bench)


def provenance(device: str) -> dict:
    import warp as wp

    from warp_tumbler import __version__
    from warp_tumbler.bench.cases import device_label

    return {"device": device_label(device), "warp_tumbler": __version__, "warp": wp.__version__,
            "python": platform.python_version(), "host": platform.node(),
            "date": datetime.datetime.now().isoformat(timespec="seconds")}


def run_suite(suite, device: str, log=print) -> dict:
    """Every setting of `suite` on `device`: rows with cost, error and the Pareto front."""
    from warp_tumbler.bench import cases
    from warp_tumbler.bench.pareto import pareto_front, setting_label

    reference = None
    if suite.reference is not None:
        log(f"[{suite.name}] reference: {setting_label(suite.reference, {})}")
        reference = suite.case(device=device, **suite.reference, **suite.case_options)
    rows = []
    for setting in suite.settings():
        label = setting_label(setting, suite.baseline)
        start = time.perf_counter()
        out = suite.case(device=device, **setting, **suite.case_options)
        if reference is not None:
            out["error"] = cases.velocity_error(out.pop("sphere_velocity"), reference["sphere_velocity"])
        rows.append({"label": label, "setting": setting, **out})
        log(f"[{suite.name}] {label}: error {out['error']:.3g}, {out['wall_s_per_sim_s']:.3g} wall s per sim s "
            f"({time.perf_counter() - start:.1f} s)")
    if reference is not None:
        reference.pop("sphere_velocity")
    return {"suite": suite.name, "version": suite.version, "description": suite.description, "error": suite.error,
            "baseline": suite.baseline, "reference_setting": suite.reference, "reference_run": reference,
            "rows": rows, "pareto": pareto_front(rows), **provenance(device)}


def run_bench(args: argparse.Namespace) -> int:
    from warp_tumbler.bench import cases, pareto
    from warp_tumbler.bench.suites import CONSISTENCY, CONSISTENCY_DESCRIPTION, SUITES
    from warp_tumbler.errors import UserError
    from warp_tumbler.simulate_command import pick_device

    if args.list:
        for name, suite in SUITES.items():
            print(f"{name} (v{suite.version}): {suite.description}")
            for s in suite.settings():
                print("   ", pareto.setting_label(s, suite.baseline))
        print(f"{CONSISTENCY}: {CONSISTENCY_DESCRIPTION}")
        return 0
    device = pick_device(args.device)
    if args.out.exists() and not args.out.is_dir():
        raise UserError(f"--out {args.out}: exists and is not a directory")
    args.out.mkdir(parents=True, exist_ok=True)
    if args.suite == CONSISTENCY and args.save_reference is not None:
        cases.save_reference(args.save_reference, device)
        print(f"consistency reference (version {cases.CONSISTENCY_VERSION}) written to {args.save_reference}")
        return 0
    if args.suite == CONSISTENCY:
        if args.reference == "cpu":
            reference, reference_device, reference_date = cases.agreement_runs("cpu"), provenance("cpu")["device"], "now"
        else:
            path = None if args.reference is None else Path(args.reference)
            if path is not None and not path.is_file():
                raise UserError(f"--reference {path}: no such file")
            try:
                reference = cases.load_reference(path)
            except cases.StaleReference as error:
                raise UserError(str(error)) from None
            meta = reference.pop("meta")
            reference_device, reference_date = meta["device"], meta["date"] or "undated"
        rows = cases.agreement(device, reference)
        for row in rows:
            row["rounding_excess"] = cases.rounding_excess(row)
        result = {"suite": CONSISTENCY, "reference_device": f"{reference_device}, {reference_date}",
                  "reference_version": cases.CONSISTENCY_VERSION, "rows": rows, **provenance(device)}
        table = pareto.consistency_table(result)
    else:
        result = run_suite(SUITES[args.suite], device, log=lambda m: print(m, file=sys.stderr, flush=True))
        table = pareto.markdown_table(result)
        if not pareto.plot_pareto(result, args.out / f"{args.suite}.png"):
            print("matplotlib not installed: no plot (pip install warp-tumbler[plot])", file=sys.stderr)
    pareto.write_json(result, args.out / f"{args.suite}.json")
    (args.out / f"{args.suite}.md").write_text(table)
    print(table)
    if args.suite == CONSISTENCY and any(row["rounding_excess"] for row in result["rows"]):
        print("consistency: some rows differ from the reference by more than rounding", file=sys.stderr)
        return 1
    return 0
