"""`warp-tumbler bench`: the Pareto front, the report files, and a tiny suite run end to end (CPU)."""

import json
from dataclasses import replace

import pytest

from warp_tumbler.bench import run_suite
from warp_tumbler.bench.pareto import markdown_table, pareto_front, plot_pareto, write_json
from warp_tumbler.bench.suites import SUITES
from warp_tumbler.cli import main


def test_pareto_front_keeps_only_undominated_rows():
    rows = [{"wall_s_per_sim_s": c, "error": e} for c, e in
            [(1.0, 0.5), (2.0, 0.2), (3.0, 0.3), (4.0, 0.05), (2.0, 0.2), (0.5, 0.9), (5.0, 0.05)]]
    # (3, 0.3) is beaten by (2, 0.2); (5, 0.05) by (4, 0.05); equal rows do not dominate each other
    assert pareto_front(rows) == [0, 1, 3, 4, 5]


def test_suite_settings_are_baseline_then_one_change_each():
    suite = SUITES["oil_5rpm"]
    settings = suite.settings()
    assert settings[0] == suite.baseline
    for s in settings[1:]:
        changed = [k for k in s if s[k] != suite.baseline[k]]
        assert len(changed) == 1
    assert len(settings) == 1 + sum(len([v for v in vs if v != suite.baseline[k]]) for k, vs in suite.sweeps.items())


def test_tiny_settling_suite_runs_and_reports(tmp_path, device):
    """A smoke test of the suite's machinery on two coarse settings of the settling sphere: the
    coarser grid must be cheaper, and the error below 60% is a sanity bound (a sphere left at rest or
    blown up fails it), not an accuracy claim: the coupling's accuracy and its convergence in dt
    and h are tests/test_direct_forcing.py and docs/COUPLING.md."""
    suite = replace(SUITES["quick"], baseline={"cells_per_diameter": 4.0, "time_step_fraction": 0.4,
                                                "pressure_tolerance": 1.0e-6},
                    sweeps={"cells_per_diameter": [3.0]}, case_options={"duration": 0.06})
    result = run_suite(suite, device, log=lambda m: None)
    rows = result["rows"]
    assert [r["label"] for r in rows] == ["baseline", "cells_per_diameter=3"]
    assert rows[1]["wall_s_per_sim_s"] < rows[0]["wall_s_per_sim_s"]
    for r in rows:
        assert 0.0 <= r["error"] < 0.6
        assert r["value"] > 0.0  # settling downwards
    write_json(result, tmp_path / "quick.json")
    back = json.loads((tmp_path / "quick.json").read_text())
    assert back["rows"][0]["error"] == pytest.approx(rows[0]["error"])
    table = markdown_table(result)
    assert "| baseline |" in table and result["device"] in table
    if plot_pareto(result, tmp_path / "quick.png"):
        assert (tmp_path / "quick.png").stat().st_size > 1000


def test_bench_cli_lists_suites(capsys):
    assert main(["bench", "--list"]) == 0
    out = capsys.readouterr().out
    for name in [*SUITES, "consistency"]:
        assert f"\n{name}" in f"\n{out}"


def test_gpu_check_summary_counts_the_junit_report_and_the_consistency_rows(tmp_path, capsys):
    """benchmarks/gpu_check_summary.py (the table benchmarks/gpu_check.sh prints): counts from pytest's
    JUnit XML (an xfail is a skip there) and the consistency rows within rounding; a failure in either
    is named and fails the check."""
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "gpu_check_summary", Path(__file__).parents[1] / "benchmarks" / "gpu_check_summary.py")
    summary = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(summary)
    (tmp_path / "cuda_tests.xml").write_text(
        '<testsuites><testsuite name="pytest" tests="4">'
        '<testcase classname="tests.test_a" name="test_ok"/><testcase classname="tests.test_a" name="test_ok2"/>'
        '<testcase classname="tests.test_b" name="test_bad"><failure message="x"/></testcase>'
        '<testcase classname="tests.test_c" name="test_cpu_only"><skipped message="s"/></testcase>'
        '</testsuite></testsuites>')
    rows = [{"case": "air_5rpm fill falling", "time_s": 0.005, "rounding_excess": []},
            {"case": "test_liquid_tiny", "time_s": 0.04, "rounding_excess": ["max_velocity_diff_m_s = 0.1 > 0.001"]}]
    (tmp_path / "consistency.json").write_text(json.dumps(
        {"rows": rows, "device": "cuda:0 (NVIDIA H100 80GB HBM3)", "date": "2026-12-22T10:00:00", "warp": "1.19.0",
         "reference_device": "cpu (CPU), 2026-12-22"}))
    assert summary.main([str(tmp_path), "--tests-status", "1", "--consistency-status", "1", "--commit", "abc1234"]) == 1
    out = capsys.readouterr().out
    assert "| cuda:0 (NVIDIA H100 80GB HBM3) | 2026-12-22 | 1.19.0 | abc1234 | 2 | 1 | 0 | 1 | 1/2 |" in out
    assert "failed: tests.test_b::test_bad" in out and "test_liquid_tiny at 0.04 s" in out and "FAIL" in out
    (tmp_path / "cuda_tests.xml").write_text('<testsuite name="pytest"><testcase classname="t" name="ok"/></testsuite>')
    rows[1]["rounding_excess"] = []
    (tmp_path / "consistency.json").write_text(json.dumps({"rows": rows, "device": "d", "date": "2026-12-22"}))
    assert summary.main([str(tmp_path), "--tests-status", "0", "--consistency-status", "0"]) == 0
    assert "GPU check: PASS" in capsys.readouterr().out
