"""The viewer without a browser: scene geometry, uploads, host safety, tracking, the view command, the app's
server-side actions (the browser tests in tests/browser drive the same methods through Chromium)."""

from __future__ import annotations

import json
import socket

import numpy as np
import pytest

from recon.camera import Camera
from recon.pose import Pose
from recon.progress import Cancelled, CancelToken, Progress
from viewer.geometry import (
    detector_for, diverging_colours, gizmo_matrix, matrix_from_wxyz_position, nudge_pose, pose_from_gizmo,
    wxyz_from_matrix,
)


def _camera(world_to_camera=None) -> Camera:
    return Camera(width=640, height=480, fx=2500.0, fy=2500.0, cx=319.5, cy=239.5, pixel_pitch_mm=0.4,
                  world_to_camera=np.eye(4) if world_to_camera is None else world_to_camera)


@pytest.mark.parametrize("tilted", [False, True])
def test_a_click_ray_through_a_pixel_lands_on_that_pixel_of_the_detector(tilted):
    w2c = np.eye(4)
    if tilted:
        w2c = Pose.from_jt_euler312(30.0, -20.0, 100.0, 20.0, -35.0, 70.0).matrix
    cam = _camera(w2c)
    det = detector_for(cam)
    assert det.distance_mm == pytest.approx(1000.0)
    uv = np.array([[12.3, 400.7], [319.5, 239.5], [639.0, 0.0]])
    world = det.pixel_to_world(uv)
    # the detector point of a pixel projects back onto that pixel (it is on the pixel's ray)
    assert np.allclose(cam.project(world), uv, atol=1e-6)
    # and a ray from any viewpoint through it hits the plane there
    eye = det.source + np.array([300.0, -200.0, 50.0])
    for p, want in zip(world, uv):
        assert np.allclose(det.ray_to_pixel(eye, p - eye), want, atol=1e-6)
    assert det.ray_to_pixel(eye, -(world[0] - eye)) is None  # pointing away
    w_mm, h_mm = det.size_mm
    assert w_mm == pytest.approx(640 * 0.4) and h_mm == pytest.approx(480 * 0.4)
    assert np.allclose(np.linalg.norm(det.corners[1] - det.corners[0]), w_mm)


def test_gizmo_round_trip_and_nudges_about_the_pivot():
    pose = Pose.from_jt_euler312(5.0, -8.0, 790.0, 12.0, -40.0, 7.0)
    pivot = np.array([3.0, -20.0, 10.0])
    g = gizmo_matrix(pose, pivot)
    assert np.allclose(g[:3, 3], pose.apply(pivot[None])[0])
    back = pose_from_gizmo(wxyz_from_matrix(g[:3, :3]), g[:3, 3], pivot)
    assert back.allclose(pose, atol_mm=1e-9, atol_deg=1e-9)
    assert np.allclose(matrix_from_wxyz_position(wxyz_from_matrix(g[:3, :3]), g[:3, 3]), g)
    view = np.eye(3)
    moved = nudge_pose(pose, pivot, view, 0, 2.5)             # +2.5 mm along view x
    assert np.allclose(moved.translation_mm - pose.translation_mm, [2.5, 0, 0])
    turned = nudge_pose(pose, pivot, view, 5, 3.0)            # 3 deg about view z through the pivot
    assert np.allclose(turned.apply(pivot[None]), pose.apply(pivot[None]))
    assert pose.distance(turned)[1] == pytest.approx(3.0)


def test_diverging_colours_are_white_at_zero_and_saturate_at_the_limit():
    c, limit = diverging_colours(np.array([-2.0, 0.0, 2.0, 5.0]), limit=2.0)
    assert limit == 2.0
    assert tuple(c[1]) == (247, 247, 247) and tuple(c[0]) == (33, 102, 172) and tuple(c[2]) == tuple(c[3])


def test_uploads_are_size_and_type_checked():
    from viewer.app import MAX_UPLOAD_BYTES, UploadError, check_upload

    assert check_upload("poses.JTS", b"JT_EULER_312\nx,y,z\n1,2,3,4,5,6\n") == ".jts"
    with pytest.raises(UploadError, match="limited"):
        check_upload("big.csv", b"1" * (MAX_UPLOAD_BYTES + 1))
    with pytest.raises(UploadError, match="only pose files"):
        check_upload("model.stl", b"solid x")
    with pytest.raises(UploadError, match="not a text"):
        check_upload("poses.tra", b"1,2\x00,3")
    with pytest.raises(UploadError, match="empty"):
        check_upload("poses.tra", b"")
    with pytest.raises(UploadError, match="UTF-8"):
        check_upload("poses.csv", b"\xff\xfe\xfa")


def test_another_host_than_loopback_warns():
    from viewer.view_cmd import host_warning

    assert host_warning("127.0.0.1") is None and host_warning("localhost") is None
    assert "anyone who can reach" in host_warning("0.0.0.0")


def test_view_and_demo_commands_are_wired():
    from viewer.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["view", "S", "--port", "9000", "--host", "0.0.0.0"])
    assert (args.study, args.port, args.host) == ("S", 9000, "0.0.0.0")
    args = parser.parse_args(["demo"])
    assert args.terminal is False and args.host == "127.0.0.1"
    assert parser.parse_args(["demo", "--no-browser"]).terminal is True


# ---------------------------------------------------------------------------------------------
# tracking
# ---------------------------------------------------------------------------------------------
class _FakeResult:
    def __init__(self, poses, iterations=3):
        self.poses, self.iterations, self.cost, self.flags = poses, iterations, 0.1, []


def _fake_register(step_mm=1.0, log=None):
    def register(meshes, views, init, *, options=None, callback=None, cancel=None):
        if log is not None:
            log.append((views, {n: p.translation_mm.copy() for n, p in init.items()}))
        out = {}
        for it in range(3):
            if cancel is not None and cancel.cancelled:
                raise Cancelled("x", None)
            out = {n: Pose.from_rt(np.eye(3), p.translation_mm + step_mm) for n, p in init.items()}
            if callback:
                callback(Progress(it + 1, out, 1.0 / (it + 1), stage="lm"))
        return _FakeResult(out)
    return register


def test_track_sequence_seeds_each_frame_from_the_previous_result():
    from recon.track import track_sequence

    log, reports, stored = [], [], []
    init = {"femur": Pose.identity()}
    res = track_sequence({"femur": None}, lambda f: f"views {f}", [3, 4, 5], init, register=_fake_register(log=log),
                         callback=reports.append, on_frame=lambda f, r: stored.append(f))
    assert list(res) == [3, 4, 5] and stored == [3, 4, 5]
    assert [v for v, _ in log] == ["views 3", "views 4", "views 5"]
    assert [s["femur"][0] for _, s in log] == [0.0, 1.0, 2.0]        # seeded from the previous frame
    assert [r.iteration for r in reports] == list(range(1, 10))      # one running count
    assert reports[0].stage.startswith("frame 3 (1/3)")


def test_track_sequence_skips_accepted_frames_and_carries_their_pose_on():
    from recon.track import track_sequence

    log = []
    accepted = {4: {"femur": Pose.from_rt(np.eye(3), [50.0, 0, 0])}}
    res = track_sequence({"femur": None}, lambda f: f, [3, 4, 5], {"femur": Pose.identity()},
                         register=_fake_register(log=log), skip=lambda f: f in accepted, seed_for=accepted.get)
    assert list(res) == [3, 5]
    assert log[1][1]["femur"][0] == 50.0


def test_track_sequence_cancel_keeps_the_finished_frames():
    from recon.track import track_sequence

    token = CancelToken()

    def on_frame(frame, result):
        if frame == 4:
            token.cancel()

    with pytest.raises(Cancelled) as info:
        track_sequence({"femur": None}, lambda f: f, [3, 4, 5, 6], {"femur": Pose.identity()},
                       register=_fake_register(), on_frame=on_frame, cancel=token)
    assert sorted(info.value.partial) == [3, 4]


# ---------------------------------------------------------------------------------------------
# the app, server side (no browser)
# ---------------------------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def app(tmp_path_factory):
    from sessions.population import PopulationUnavailable
    from viewer.app import FluorokinApp
    from viewer.demo_study import build_demo_study

    try:
        folder = build_demo_study(tmp_path_factory.mktemp("demo"), frames=4, echo=lambda *a: None)
    except PopulationUnavailable as exc:
        pytest.skip(str(exc))
    viewer = FluorokinApp(folder, port=_free_port(), user="unit-test")
    yield viewer
    viewer.stop()


@pytest.mark.network
def test_the_demo_study_has_mean_models_truth_and_a_few_seeds(app):
    st = app.study
    assert st.bones() == ["femur", "tibia", "fibula"] and st.camera_names() == ["cam1"]
    status = st.frame_status("femur")
    assert status["seeded"].sum() == 3 and status["reference"].all()
    ref, seed = st.pose(0, "femur", "reference").pose, st.pose(0, "femur", "seed").pose
    t, r = ref.distance(seed)
    assert 2.0 < t < 10.0 and 1.0 < r < 10.0
    assert (st.folder / "evaluation" / "femur_true.ply").is_file()


@pytest.mark.network
def test_nudge_copy_reset_and_undo_go_through_the_study(app):
    app.show_frame(1)
    assert app.pose_source["femur"].startswith("from frame")
    before = app.poses["femur"]
    app.nudge("femur", 0, +1)                          # +1 mm along camera-1 x
    rec = app.study.pose(1, "femur", "seed")
    assert rec is not None and np.allclose(rec.pose.translation_mm - before.translation_mm, [1.0, 0, 0])
    app.copy_pose("femur", -1)
    assert app.study.pose(1, "femur", "seed").pose.allclose(app.study.pose(0, "femur").pose)
    app.undo_redo("undo")
    assert np.allclose(app.study.pose(1, "femur", "seed").pose.translation_mm, rec.pose.translation_mm)
    app.reset_pose("femur")
    assert app.study.pose(1, "femur") is None


@pytest.mark.network
def test_contours_feed_the_evidence_and_an_optimisation_stores_a_flagged_or_clean_result(app):
    app.show_frame(0)
    app.g_contour_bone.value = "femur"
    for uv in [(200.0, 100.0), (210.0, 130.0), (220.0, 160.0)]:
        app.add_contour_point("cam1", uv)
    assert len(app.study.contour(0, "cam1", "femur")[0]) == 3
    assert app.delete_contour_point("cam1", (221.0, 161.0))
    ev, used = app.evidence("cam1", 0, ["femur"])
    assert used and ev.edges[100, 200] and ev.edges[130, 210] and not ev.edges[160, 220]
    run = app.start_run("frame")
    assert run is not None and app.start_run("frame") is None      # one run at a time
    done = app.wait_for_run(120)
    assert done.outcome == "done" and done.score_after < done.score_before
    rec = app.study.pose(0, "femur", "optimised")
    assert rec.settings["evidence"] == "image edges + user contours" and rec.uncertainty["std_jts"]
    app.toggle_accept("femur")
    assert app.study.accepted_frames("femur") == [0]
    name, content, info = app.export_bytes("csv")
    assert name.endswith(".csv") and b"femur" in content and info["rows"] >= 1
    dm = app.distance_map("femur", "truth")
    assert dm["min"] < 0 < dm["max"]


@pytest.mark.network
def test_fluorokin_demo_starts_the_viewer_and_prints_its_url(tmp_path):
    import subprocess
    import sys

    port = _free_port()
    out = subprocess.run([sys.executable, "-m", "viewer.cli", "demo", "--out", str(tmp_path), "--frames", "3",
                          "--port", str(port), "--run-for", "1"], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert f"open http://127.0.0.1:{port} in a browser" in out.stdout
    assert (tmp_path / "viewer-study" / "study.sqlite").is_file()
    # a second start reuses the study (the analyst's work is kept)
    out = subprocess.run([sys.executable, "-m", "viewer.cli", "demo", "--out", str(tmp_path), "--frames", "3",
                          "--port", str(port), "--run-for", "0.2"], capture_output=True, text=True, timeout=300)
    assert "reusing the demo study" in out.stdout


@pytest.mark.network
def test_view_on_another_host_warns(tmp_path, app):
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "viewer.cli", "view", str(app.study.folder), "--host", "0.0.0.0",
                          "--port", str(_free_port()), "--run-for", "0.2"], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "warning: listening on 0.0.0.0" in out.stderr


@pytest.mark.network
def test_viewer_benchmark_reports_its_measurements_without_a_browser(tmp_path, capsys):
    """`fluorokin bench viewer` runs and reports; its speed targets are judged by the benchmark, not here."""
    from viewer.bench_viewer import format_table
    from viewer.cli import main

    out = tmp_path / "bench-viewer.json"
    assert main(["bench", "viewer", "--runs", "1", "--client", "none", "--out", str(out)]) == 0
    assert "gizmo->overlay" in capsys.readouterr().out
    report = json.loads(out.read_text())
    r = report["results"]
    for name in ("gizmo->overlay", "cancel->stopped"):
        assert r[name]["median_ms"] > 0 and r[name]["target_ms"] > 0, format_table(report)
    # the stream is throttled to 30 Hz: never faster, whatever the machine's load
    assert 0 < report["stream_hz_median"] <= 31.0, format_table(report)


def test_track_sequence_velocity_prediction_repeats_the_last_motion():
    from recon.track import track_sequence

    log = []
    track_sequence({"femur": None}, lambda f: f, [3, 4, 5], {"femur": Pose.identity()},
                   register=_fake_register(log=log), predict="velocity")
    assert [s["femur"][0] for _, s in log] == [0.0, 2.0, 5.0]
    with pytest.raises(ValueError):
        track_sequence({"femur": None}, lambda f: f, [3], {"femur": Pose.identity()},
                       register=_fake_register(), predict="spline")


@pytest.mark.network
def test_navigation_jumps_to_unaccepted_and_flagged_frames(app):
    app.show_frame(0)
    for f in range(app.n_frames):
        for b in app.bones:
            if app.study.pose(f, b) is not None and f != 2:
                app.study.accept(f, b)
    app._navigate("unaccepted")
    unaccepted = [f for f in range(1, app.n_frames)
                  if any(f not in app.study.accepted_frames(b) for b in app.bones)]
    assert app.frame == unaccepted[0] and 2 in unaccepted   # frames without a pose count as unaccepted
    app.show_frame(2)
    app._navigate("next ▶")
    assert app.frame == 3
    app._navigate("◀ prev")
    assert app.frame == 2
    strip = app._strip_html(app._status())
    assert strip.count('title="frame') == app.n_frames * len(app.bones) and "#2e7d32" in strip
