"""sessions.store: the study database, per-frame state, history, conflicts, migrations, file hashes."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from _study_helpers import make_study, random_pose
from recon.pose import Pose
from sessions import store
from sessions.store import Study, StudyConflictError, StudyError, StudyIntegrityError


@pytest.fixture
def study(tmp_path):
    s = make_study(tmp_path, n=6)
    yield s
    s.close()


def test_new_study_layout_and_pragmas(study):
    assert (study.folder / store.DB_NAME).is_file()
    assert study.schema_version == store.SCHEMA_VERSION
    assert study.conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert study.conn.execute("PRAGMA foreign_keys").fetchone()[0] == 1
    assert study.conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
    assert study.n_frames == 6 and study.camera_names() == ["cam1"] and study.bones() == ["femur", "tibia"]
    assert study.frame_numbers().tolist() == [0, 1, 2, 3, 4, 5]
    assert (study.folder / "frames" / "cam1" / "000000.tif").is_file()
    assert study.integrity_check() == "ok"
    img = study.read_frame("cam1", 3)
    assert img.shape == (32, 48) and img.dtype == np.uint8


def test_pose_round_trip_revision_and_kinds(study):
    rng = np.random.default_rng(0)
    p = random_pose(rng)
    rev = study.save_pose(2, "femur", p, "seed")
    rec = study.pose(2, "femur")
    assert rec.kind == "seed" and rec.revision == rev == study.revision
    np.testing.assert_array_equal(rec.pose.matrix, p.matrix)  # bit-exact
    q = random_pose(rng)
    study.save_pose(2, "femur", q, "optimised", cost=1.5, uncertainty={"x_mm": 0.2}, settings={"method": "lm"},
                    flagged=True, flag_reason="cost outlier")
    cur = study.pose(2, "femur")
    assert cur.kind == "optimised" and cur.cost == 1.5 and cur.uncertainty == {"x_mm": 0.2}
    assert cur.settings == {"method": "lm"} and cur.flagged and cur.flag_reason == "cost outlier"
    assert study.pose(2, "femur", "seed").pose.allclose(p)
    mats = study.pose_matrices("femur")
    assert np.isnan(mats[0]).all() and np.allclose(mats[2], q.matrix)
    status = study.frame_status("femur")
    assert status["seeded"].tolist() == [False, False, True, False, False, False]
    assert status["flagged"][2] and status["optimised"][2]
    with pytest.raises(StudyError, match="no frame 6"):
        study.save_pose(6, "femur", p)
    with pytest.raises(StudyError, match="no bone 'patella'"):
        study.save_pose(0, "patella", p)
    with pytest.raises(StudyError, match="kind"):
        study.save_pose(0, "femur", p, "guess")


def test_optimistic_revision_check_refuses_stale_writes(study):
    p = Pose.from_jt_euler312(1, 2, 3, 4, 5, 6)
    r1 = study.save_pose(0, "tibia", p, expected_revision=0)
    with pytest.raises(StudyConflictError, match="changed by tester"):
        study.save_pose(0, "tibia", p, expected_revision=0)  # someone saw "no pose yet", but there is one
    r2 = study.save_pose(0, "tibia", p, expected_revision=r1)
    assert r2 > r1
    before = study.revision
    with pytest.raises(StudyConflictError):
        study.save_pose(0, "tibia", p, expected_revision=r1)
    assert study.revision == before  # nothing written


def test_accept_records_who_and_a_pose_change_revokes_it(study):
    study.save_pose(1, "femur", Pose.identity())
    with pytest.raises(StudyError, match=r"frame\(s\) 2 have no seed or optimised pose"):
        study.accept([1, 2], "femur")
    assert study.accepted() == []  # all or nothing
    study.accept([1], "femur", who="alice")
    (acc,) = study.accepted("femur")
    assert acc["who"] == "alice" and acc["pose_kind"] == "seed" and acc["at"].endswith("Z")
    study.save_pose(1, "femur", Pose.from_jt_euler312(1, 0, 0, 0, 0, 0), "optimised")
    assert study.accepted_frames("femur") == []
    assert "revoked" in study.history(limit=1)[0].summary
    study.save_pose(1, "femur", Pose.identity(), "reference")  # reference poses do not touch acceptance
    study.accept([1], "femur")
    study.save_pose(1, "femur", Pose.identity(), "reference")
    assert study.accepted_frames("femur") == [1]
    study.unaccept([1], "femur")
    assert study.accepted_frames("femur") == []


def test_undo_redo_are_linear_and_logged(study):
    a, b, c = (Pose.from_jt_euler312(i, 0, 0, 0, 0, 0) for i in (1, 2, 3))
    study.save_pose(0, "femur", a)
    study.save_pose(0, "femur", b)
    study.accept([0], "femur")
    assert study.undo().action == "accept femur"
    assert study.accepted_frames("femur") == []
    assert study.undo().action == "save seed pose"
    assert study.pose(0, "femur").pose.allclose(a)
    assert study.redo() is not None
    assert study.pose(0, "femur").pose.allclose(b)
    study.save_pose(3, "tibia", c)  # a new change drops the redo stack
    assert study.redo() is None
    assert study.undo().summary.startswith("frame 3 tibia")
    assert study.pose(3, "tibia") is None
    assert study.undo().summary.startswith("frame 0 femur")
    assert study.pose(0, "femur").pose.allclose(a)
    study.undo()
    assert study.pose(0, "femur") is None
    assert study.undo() is None  # imports and creation are logged, not undoable
    hist = study.history()
    kinds = [e.kind for e in hist]
    assert kinds.count("undo") == 5 and kinds.count("redo") == 1
    assert all(e.state == "undone" for e in hist if e.kind == "do")
    assert all(e.who == "tester" and e.at for e in hist)


def test_undo_refuses_when_the_row_changed_underneath(study, tmp_path):
    study.save_pose(0, "femur", Pose.identity())
    # Simulate a change outside the history (a bug or hand edit): undo must not clobber it.
    study.conn.execute("UPDATE poses SET cost = 9 WHERE idx = 0")
    with pytest.raises(StudyConflictError, match="changed since"):
        study.undo()


def test_event_log_is_append_only(study):
    study.save_pose(0, "femur", Pose.identity())
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        study.conn.execute("UPDATE events SET who = 'mallory'")
    with pytest.raises(sqlite3.IntegrityError, match="append-only"):
        study.conn.execute("DELETE FROM events")


def test_grouped_transaction_is_one_undo_step(study):
    with study.transaction("track sequence") as tx:
        for f in range(6):
            study.write_pose(tx, f, "femur", Pose.from_jt_euler312(f, 0, 0, 0, 0, 0), "optimised", cost=float(f))
    assert study.frame_status("femur")["optimised"].all()
    assert study.pose(3, "femur", "optimised").cost == 3.0
    assert np.allclose(study.pose(3, "femur", "optimised").pose.translation_mm, [3, 0, 0])
    study.undo()
    assert not study.frame_status("femur")["optimised"].any()
    with pytest.raises(RuntimeError):
        with study.transaction("fails halfway") as tx:
            study.write_pose(tx, 0, "femur", Pose.identity(), "seed")
            raise RuntimeError("boom")
    assert study.pose(0, "femur") is None  # rolled back
    with pytest.raises(StudyError, match="pose kind"):
        with study.transaction("bad kind") as tx:
            study.write_pose(tx, 0, "femur", Pose.identity(), "guess")


def test_two_connections_never_lose_an_update(study):
    other = Study.open(study.folder, user="bob", verify="none")
    try:
        rec_rev = study.save_pose(4, "femur", Pose.identity())
        # Both read revision rec_rev, both try to write with it: exactly one wins.
        other.save_pose(4, "femur", Pose.from_jt_euler312(1, 0, 0, 0, 0, 0), expected_revision=rec_rev)
        with pytest.raises(StudyConflictError, match="changed by bob"):
            study.save_pose(4, "femur", Pose.from_jt_euler312(2, 0, 0, 0, 0, 0), expected_revision=rec_rev)
        # Read-modify-write in one immediate transaction: interleaved nudges all count.
        for _ in range(5):
            study.modify_pose(4, "femur", lambda p: Pose.from_rt(p.rotation, p.translation_mm + [1, 0, 0]))
            other.modify_pose(4, "femur", lambda p: Pose.from_rt(p.rotation, p.translation_mm + [1, 0, 0]))
        assert study.pose(4, "femur").pose.translation_mm[0] == pytest.approx(11.0)
        who = {e.who for e in study.history() if e.kind == "do"}
        assert who == {"tester", "bob"}
    finally:
        other.close()


def test_contours_notes_shape_results_and_meshes(study):
    from sessions.bench import synthetic_femur

    study.set_contour(2, "cam1", "femur", [[[1, 2], [3.5, 4]], [[10, 10], [11, 12], [13, 10]]])
    lines = study.contour(2, "cam1", "femur")
    assert len(lines) == 2 and lines[1].shape == (3, 2) and lines[0][1, 0] == 3.5
    with pytest.raises(StudyError, match="polyline 0"):
        study.set_contour(2, "cam1", "femur", [[1, 2, 3]])
    with pytest.raises(StudyError, match="no camera 'cam9'"):
        study.set_contour(2, "cam9", "femur", [[[1, 2]]])
    rev = study.history(limit=1)[0].id
    with pytest.raises(StudyConflictError):
        study.set_contour(2, "cam1", "femur", [], expected_revision=rev - 1)
    study.set_contour(2, "cam1", "femur", [], expected_revision=rev)
    assert study.contour(2, "cam1", "femur") == []
    study.undo()
    assert len(study.contour(2, "cam1", "femur")) == 2
    study.set_note(3, "motion blur")
    study.set_note(3, "tibia edge hidden", bone="tibia")
    assert [n["text"] for n in study.notes()] == ["motion blur", "tibia edge hidden"]
    mesh = synthetic_femur(n_around=12, n_along=10)
    sid = study.add_shape_result("femur", "pca", np.arange(5.0), cost=0.7, frames=[0, 1], mesh=mesh)
    (res,) = study.shape_results("femur")
    assert res["id"] == sid and res["parameters"] == [0, 1, 2, 3, 4] and res["frames"] == [0, 1]
    (m,) = study.meshes("femur")
    assert (study.folder / m["path"]).is_file() and m["shape_result_id"] == sid
    assert study.check_files() == []


def test_open_verifies_file_hashes(study):
    folder = study.folder
    study.close()
    frame = folder / "frames" / "cam1" / "000003.tif"
    data = bytearray(frame.read_bytes())
    data[-1] ^= 0xFF  # same size, different content
    frame.write_bytes(bytes(data))
    with pytest.raises(StudyIntegrityError, match="000003.tif: content changed"):
        Study.open(folder)
    with Study.open(folder, verify="quick") as s:  # sizes only: not detected
        assert s.problems == []
        with pytest.raises(StudyIntegrityError, match="sha256"):
            s.read_frame("cam1", 3)
    (folder / "models" / "tibia.stl").unlink()
    with Study.open(folder, strict=False) as s:
        assert len(s.problems) == 2 and any("tibia.stl: missing" in p for p in s.problems)


def test_not_a_study_and_newer_schema(tmp_path, study):
    with pytest.raises(store.StudyNotFoundError, match="not a fluorokin study"):
        Study.open(tmp_path / "nothing")
    study.conn.execute("PRAGMA user_version = 99")
    folder = study.folder
    study.close()
    with pytest.raises(StudyError, match="schema version 99 is newer"):
        Study.open(folder)


def test_migration_from_schema_version_1(tmp_path):
    folder = tmp_path / "old"
    folder.mkdir()
    conn = sqlite3.connect(folder / store.DB_NAME, isolation_level=None)
    for statement in store._split_sql(store._SCHEMA_V1):
        conn.execute(statement)
    conn.execute("PRAGMA user_version = 1")
    conn.executemany("INSERT INTO meta VALUES (?, ?)", [("name", "old"), ("side", "left"), ("fluorokin_schema", "1")])
    conn.execute("INSERT INTO frames VALUES (0, 7)")
    conn.execute("INSERT INTO models VALUES ('femur', 0, 'mesh', 'x.stl', 'models/x.stl', '0', 3, 1, NULL, NULL, NULL)")
    blob = np.eye(4).astype("<f8").tobytes()
    conn.execute("INSERT INTO events (id, at, who, kind, action, summary, ref, undoable, changes_json) "
                 "VALUES (1, 'then', 'old', 'log', 'create', 'created', NULL, 0, '[]')")
    conn.execute("INSERT INTO poses (idx, bone, kind, matrix, revision, who, at) VALUES (0, 'femur', 'seed', ?, 1, 'old', 'then')",
                 (blob,))
    conn.close()
    with Study.open(folder, verify="none") as s:
        assert s.schema_version == store.SCHEMA_VERSION and s.side == "left"
        rec = s.pose(0, "femur")
        assert rec.pose.allclose(Pose.identity()) and rec.flagged is False
        assert s.history(limit=1)[0].action == "migrate"
        s.save_pose(0, "femur", Pose.identity(), "optimised", flagged=True)
        assert s.frame_status("femur")["flagged"][0]


def test_frame_ranges():
    assert store.parse_frame_ranges("0-3,7, 9-10") == [0, 1, 2, 3, 7, 9, 10]
    assert store.parse_frame_ranges("all", 3) == [0, 1, 2]
    for bad, msg in (("3-1", "backwards"), ("a", "not a frame number"), ("", "no frames"), ("5", "do not exist")):
        with pytest.raises(StudyError, match=msg):
            store.parse_frame_ranges(bad, 4)
    assert store._ranges([5, 0, 1, 2, 7, 8]) == "0-2,5,7-8"


def test_summary_is_json_ready(study):
    s = study.summary()
    json.dumps(s)
    assert s["frames"] == 6 and s["bones"][0]["acs"] == "model-axes:+x+y+z"


def test_threads_sharing_one_study_are_serialised(study):
    from concurrent.futures import ThreadPoolExecutor

    study.save_pose(5, "tibia", Pose.identity())

    def nudge(_):
        study.modify_pose(5, "tibia", lambda p: Pose.from_rt(p.rotation, p.translation_mm + [0, 1, 0]))

    with ThreadPoolExecutor(4) as pool:
        list(pool.map(nudge, range(60)))
    assert study.pose(5, "tibia").pose.translation_mm[1] == pytest.approx(60)
    assert study.integrity_check() == "ok"
