"""``fluorokin bench markers``: the report's shape and the one-step-vs-RSA claim on a short run."""

from __future__ import annotations

import json

import pytest

from sessions.bench import write_report
from sessions.bench_markers import MARKER_TARGETS_MS, bench_markers, format_table


@pytest.fixture(scope="module")
def report():
    return bench_markers(runs=1, epochs=2, model_based=False, use_population=False)


def test_report_has_the_benchmark_shape(report, tmp_path):
    for key in ("machine", "library_versions", "runs", "results", "tables"):
        assert key in report
    assert set(report["results"]) == set(MARKER_TARGETS_MS)
    for row in report["results"].values():
        assert set(row) == {"median_ms", "p90_ms", "min_ms", "target_ms", "meets_target"}
    t = report["tables"]
    assert set(t["table1_rms_px"]) == {"femur", "tibia"}
    assert t["model_vs_marker"] is None
    path = write_report(report, tmp_path / "bench-markers.json")
    assert json.loads(path.read_text())["benchmark"] == "markers"


def test_numbers_meet_the_issue_targets(report):
    t = report["tables"]
    for s in t["beads"]["grid"].values():
        assert s["missed"] == 0 and s["median_px"] <= 0.1
    for d in t["distortion"].values():
        assert d["residual"]["polynomial"]["rms_px"] <= 0.1
    assert max(t["calibration"]["rms_px"]) < 0.1
    for r in t["table1_rms_px"].values():
        assert r["epochs"] == 2
        assert r["one_step_rms_px"] <= r["rsa_rms_px"] + 1e-9


def test_table_prints_every_section(report):
    text = format_table(report)
    for heading in ("median ms", "Bead centres", "Distortion residual", "Biplane calibration", "Table 1", "Table 2"):
        assert heading in text
