"""Crash safety and concurrent writers, with real processes.

* kill -9 a writer in the middle of a long series of committed saves, reopen: every change
  the writer reported as committed is there, and ``PRAGMA integrity_check`` is ``ok``;
* two processes doing read-modify-write on the same pose never lose an update.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from _study_helpers import make_study
from sessions.store import Study

ROOT = Path(__file__).resolve().parents[1]

WRITER = textwrap.dedent("""
    import sys
    import numpy as np
    from recon.pose import Pose
    from sessions.store import Study

    study = Study.open(sys.argv[1], user="writer", verify="none")
    n = study.n_frames
    for i in range(int(sys.argv[2])):
        pose = Pose.from_jt_euler312(i * 0.001, -i * 0.002, 900 + i * 0.01, i % 90, -(i % 45), (i * 7) % 30)
        if i % 10 == 9:  # now and then a multi-row event (an import-like batch)
            event = study.save_poses("tibia", {f: pose for f in range(n)}, "seed", source=f"batch {i}")
        else:
            event = study.save_pose(i % n, "femur", pose, "seed")
        print(event, i, flush=True)  # printed only after the commit returned
""")

NUDGER = textwrap.dedent("""
    import sys
    from recon.pose import Pose
    from sessions.store import Study

    study = Study.open(sys.argv[1], user=sys.argv[3], verify="none")
    for _ in range(int(sys.argv[2])):
        study.modify_pose(0, "femur", lambda p: Pose.from_rt(p.rotation, p.translation_mm + [1.0, 0.0, 0.0]))
    print("done", flush=True)
""")


def _env():
    return {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _pose(i):
    from recon.pose import Pose

    return Pose.from_jt_euler312(i * 0.001, -i * 0.002, 900 + i * 0.01, i % 90, -(i % 45), (i * 7) % 30)


def test_kill_minus_9_mid_writes_loses_no_committed_change(tmp_path):
    s = make_study(tmp_path, n=5)
    folder = s.folder
    s.close()
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    proc = subprocess.Popen([sys.executable, str(script), str(folder), "1000000"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())
    reported = []
    deadline = time.monotonic() + 60
    try:
        while len(reported) < 300 and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            reported.append(tuple(int(v) for v in line.split()))
        assert len(reported) >= 300, proc.stderr.read()
        os.kill(proc.pid, signal.SIGKILL)  # mid-way through the series (it would run for minutes)
    finally:
        if proc.poll() is None:
            proc.kill()
        rest, _ = proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    reported += [tuple(int(v) for v in line.split()) for line in rest.splitlines() if line.strip()]

    with Study.open(folder) as study:  # full hash check of the files too
        assert study.integrity_check() == "ok"
        ids = {r[0] for r in study.conn.execute("SELECT id FROM events")}
        missing = [e for e, _ in reported if e not in ids]
        assert not missing, f"{len(missing)} committed events lost, e.g. {missing[:3]}"
        # every frame holds its last reported pose, or a later one the killed writer committed
        # without getting to print it
        last: dict[tuple, tuple] = {}
        for event, i in reported:
            bone_frames = [("tibia", f) for f in range(5)] if i % 10 == 9 else [("femur", i % 5)]
            for key in bone_frames:
                last[key] = (event, i)
        for (bone, frame), (event, i) in last.items():
            rec = study.pose(frame, bone, "seed")
            assert rec.revision >= event
            if rec.revision == event:
                np.testing.assert_array_equal(rec.pose.matrix, _pose(i).matrix)
        # the history is consistent with the rows: the newest event touching a row wrote it
        newest = study.history(limit=1, include_changes=True)[0]
        for ch in newest.changes:
            row = study._read_row(ch.table, ch.key)
            assert row["revision"] == newest.id
        # and the study is still writable
        study.save_pose(0, "femur", _pose(0))


def test_two_processes_never_lose_an_update(tmp_path):
    from recon.pose import Pose

    s = make_study(tmp_path, n=2)
    s.save_pose(0, "femur", Pose.identity())
    folder = s.folder
    s.close()
    script = tmp_path / "nudger.py"
    script.write_text(NUDGER)
    n = 40
    procs = [subprocess.Popen([sys.executable, str(script), str(folder), str(n), who], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=_env()) for who in ("tab1", "tab2")]
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0 and "done" in out, err
    with Study.open(folder) as study:
        assert study.pose(0, "femur").pose.translation_mm[0] == pytest.approx(2 * n)
        who = [e.who for e in study.history() if e.action == "modify seed pose"]
        assert sorted(set(who)) == ["tab1", "tab2"] and len(who) == 2 * n
        assert study.integrity_check() == "ok"
