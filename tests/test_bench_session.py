"""sessions.bench_session: the report has the bench_render shape (a tiny study, so it is quick)."""

from __future__ import annotations

import json


def test_bench_session_report_shape(tmp_path):
    from sessions.bench_session import bench_session, format_table

    report = bench_session(runs=2, n_frames=12, workdir=tmp_path)
    assert {"machine", "library_versions", "runs", "results"} <= set(report)
    for name in ("open_study", "save_pose", "export_csv", "export_json", "export_tra", "undo"):
        r = report["results"][name]
        assert set(r) == {"median_ms", "p90_ms", "min_ms", "target_ms", "meets_target"}
        assert r["median_ms"] > 0
    assert report["study"]["csv_rows"] == 24
    json.dumps(report)
    table = format_table(report)
    assert "save_pose" in table and "target ms" in table
    assert list(tmp_path.iterdir()) == []  # the temporary study is removed
