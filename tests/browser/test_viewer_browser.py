"""The viewer in a real browser: open the demo, drag a gizmo, optimise (streamed), cancel, edit contours,
accept, review and export -- each checked on the server side and in the study on disk."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
PlaywrightTimeout = pytest.importorskip("playwright.sync_api").TimeoutError

from _browser import canvas_box, open_tab, wait_until, world_to_screen

pytestmark = pytest.mark.network  # the demo study comes from the (cached) bone population


def _frame(app, page, frame: int) -> None:
    app.show_frame(frame)
    page.wait_for_timeout(300)


def _saved(app, frame: int) -> dict:
    """What the study holds as optimised poses of ``frame``: revision and matrix per bone (None: none)."""
    out = {}
    for b in app.bones:
        rec = app.study.pose(frame, b, "optimised")
        out[b] = None if rec is None else (rec.revision, rec.pose.matrix.tobytes())
    return out


def _button(page, name: str, exact: bool = True):
    return page.get_by_role("button", name=name, exact=exact)


def test_the_demo_opens_with_its_frame_overlay_and_status_strip(app, page, client, shot):
    assert page.get_by_text(app.study.name).first.is_visible()
    assert page.locator("#fluorokin-status").count() == 1
    assert len(app.metrics["overlay_ms"]) > 0          # the frame image with its overlay was pushed
    handle = app.image_handles[app.camera_names[0]]
    assert handle.image.shape == (app.cameras["cam1"].height, app.cameras["cam1"].width, 3)
    _button(page, "X-ray view cam1").click()
    wait_until(lambda: np.allclose(client.camera.position, app.detectors["cam1"].source, atol=1.0), 30,
               what="the browser camera at the X-ray source")
    page.wait_for_timeout(800)
    shot("xray-view")
    _button(page, "Free 3-D view").click()
    page.wait_for_timeout(800)
    shot()


def test_dragging_the_gizmo_with_the_mouse_moves_the_pose_and_the_overlay(app, page, client, shot):
    """A real mouse drag on the femur gizmo's arrow in the 3-D view (Chromium's pointer events)."""
    from viewer.geometry import gizmo_matrix

    _frame(app, page, 0)
    _button(page, "Free 3-D view").click()
    page.wait_for_timeout(1200)
    box = canvas_box(page)
    before = app.poses["femur"]
    app.metrics["gizmo_to_overlay_ms"].clear()
    pushes = 0
    image_before = app.image_handles["cam1"].image.copy()
    g = gizmo_matrix(before, app.centres["femur"])
    x0, y0 = world_to_screen(client, box, g[:3, 3] + g[:3, 1] * 45.0 * 0.75)  # along the gizmo's y arrow
    page.mouse.move(x0, y0)
    page.mouse.down()
    for k in range(1, 11):
        page.mouse.move(x0 + 2 * k, y0 + 2 * k)
        page.wait_for_timeout(30)
    page.mouse.up()
    wait_until(lambda: app.poses["femur"].distance(before)[0] > 1.0, 10, what="the femur to move")
    wait_until(lambda: len(app.metrics["gizmo_to_overlay_ms"]) > pushes, 10, what="an overlay push")
    wait_until(lambda: app.study.pose(0, "femur", "seed").source == "viewer: manual", 10, what="the seed to be saved")
    moved, _ = app.poses["femur"].distance(before)
    assert 1.0 < moved < 300.0
    saved = app.study.pose(0, "femur", "seed")
    assert saved.pose.allclose(app.poses["femur"], atol_mm=1e-6, atol_deg=1e-6)
    assert not np.array_equal(app.image_handles["cam1"].image, image_before)   # the overlay moved
    # server side, from the gizmo callback to the new overlay handed to viser (Chromium renders in software on
    # the same two cores, so single samples can be slow: the median is the requirement's measure here)
    assert np.median(app.metrics["gizmo_to_overlay_ms"][pushes:]) < 50.0
    shot()


def test_the_gizmo_callback_updates_the_overlay_live(app, page, shot):
    """The gizmo's server-side callback driven directly (the path a drag takes), many times: every burst
    re-draws the overlay and the drag's end saves the seed. The 50 ms target is `fluorokin bench viewer`'s."""
    from viewer.geometry import gizmo_matrix, wxyz_from_matrix

    _frame(app, page, 1)
    start = app.poses["tibia"]
    app.metrics["gizmo_to_overlay_ms"].clear()
    image = app.image_handles["cam1"].image.copy()
    for k in range(20):
        g = gizmo_matrix(start, app.centres["tibia"])
        g[:3, 3] += np.array([0.5 * k, 0.0, 0.0])
        app.on_gizmo("tibia", wxyz_from_matrix(g[:3, :3]), g[:3, 3], "update")
        page.wait_for_timeout(40)
    g[:3, 3] += 0.1
    app.on_gizmo("tibia", wxyz_from_matrix(g[:3, :3]), g[:3, 3], "end")
    wait_until(lambda: len(app.metrics["gizmo_to_overlay_ms"]) >= 10, 10, what="overlay pushes")
    lat = np.array(app.metrics["gizmo_to_overlay_ms"])
    # Typically 4-10 ms; here only a bound that a loaded machine (Chromium rendering in software on the
    # same two cores) does not miss: the overlay follows the drag, it is not queued behind anything.
    assert np.median(lat) < 250.0, lat
    assert not np.array_equal(app.image_handles["cam1"].image, image)
    assert app.study.pose(1, "tibia", "seed").source == "viewer: manual"
    shot()


def test_optimise_streams_poses_and_ends_with_a_better_fit(app, page, shot):
    _frame(app, page, 4)   # the middle seed of the 8-frame demo
    open_tab(page, "Optimise")
    _button(page, "Optimise this frame").click()
    run = wait_until(lambda: app.run, 10, interval=0.01, what="the run to start")
    wait_until(lambda: run.pushed >= 3, 20, interval=0.01, what="streamed updates")
    shot("running")
    done = app.wait_for_run(120)
    assert done is run and run.outcome == "done", run.message
    assert run.pushed >= 5 and run.reports >= run.pushed
    hz = (len(run.push_times) - 1) / (run.push_times[-1] - run.push_times[0])
    assert hz <= 31.0, hz                           # throttled to <= 30 Hz
    assert run.score_after < run.score_before, (run.score_before, run.score_after)
    final_tau = run.stages[-1].rsplit("trunc ", 1)[-1]  # the schedule's last truncation (one view: 3px)
    final_stage = [c for c, st in zip(run.costs, run.stages) if st.endswith(f"trunc {final_tau}")]
    assert final_stage and run.result.cost <= final_stage[0] + 1e-9   # better than where the final stage began
    for bone in run.bones:
        rec = app.study.pose(4, bone, "optimised")
        assert rec is not None and rec.cost == pytest.approx(run.result.cost)
        assert rec.settings["evidence"] == "image edges"
    page.get_by_text("final cost").first.wait_for(timeout=10_000)
    assert "done" in page.get_by_text("final cost").first.inner_text()
    shot()


def test_cancel_stops_the_optimiser_within_one_iteration(app, page, shot):
    _frame(app, page, 7)
    open_tab(page, "Optimise")
    app.g_starts.value = "mirror"                  # more starts: a run long enough to cancel from the browser
    try:
        for attempt in range(3):                   # a run can finish before the click arrives: try again
            before = _saved(app, 7)
            previous = app.last_run
            _button(page, "Optimise this frame").click()
            wait_until(lambda: app.run is not None or app.last_run is not previous, 10, interval=0.005,
                       what="the run to start")
            run = app.run or app.last_run
            wait_until(lambda: run.reports >= 1 or run.finished_at, 20, interval=0.005, what="the first iteration")
            if app.run is run:
                try:
                    # force: skip Playwright's wait for two identical animation frames, which software
                    # WebGL under a 30 Hz stream delivers late; a disabled button would ignore the click
                    _button(page, "Cancel").click(timeout=5_000, force=True)
                except PlaywrightTimeout:          # the run ended first: the button was disabled again
                    pass
            done = app.wait_for_run(60)
            if done.outcome == "cancelled":
                break
    finally:
        app.g_starts.value = "auto"
    assert done.outcome == "cancelled"
    # The run ended as cancelled, not finished. How fast it stops (one iteration, ~10-30 ms) is a speed
    # target: `fluorokin bench viewer` measures cancel->stopped; here only a bound no loaded machine misses.
    stop_ms = 1e3 * (done.finished_at - done.cancel_requested_at)
    assert stop_ms < 1000.0, stop_ms
    assert _saved(app, 7) == before                # nothing saved
    page.get_by_text("after Cancel").first.wait_for(timeout=10_000)
    shot()


def test_cancel_stops_tracking_mid_sequence_and_keeps_the_finished_frames(app, page, shot):
    _frame(app, page, 0)
    open_tab(page, "Optimise")
    _button(page, "forward ▶").click()
    run = wait_until(lambda: app.run, 10, interval=0.01, what="tracking to start")
    wait_until(lambda: run.frames_done >= 1, 90, interval=0.01, what="a tracked frame")
    assert app.frame == run.frame                  # the viewer follows the tracker
    assert app.g_cancel.disabled is False
    # force: skip Playwright's wait for two identical animation frames (slow in software WebGL under the stream)
    _button(page, "Cancel").click(timeout=10_000, force=True)
    done = app.wait_for_run(30)
    shot()
    assert done.outcome == "cancelled" and done.frames_done < done.frames_total, (done.outcome, done.frames_done)
    assert 1e3 * (done.finished_at - done.cancel_requested_at) < 1000.0  # latency target: fluorokin bench viewer
    tracked = [f for f in range(1, app.n_frames) if app.study.pose(f, "femur", "optimised") is not None
               and app.study.pose(f, "femur", "optimised").source == "viewer: optimise"]
    assert done.frames_done >= 1 and set(range(1, 1 + done.frames_done)) <= set(tracked)
    assert app.study.pose(1, "femur", "optimised").settings["starts"] == "auto"


def test_contour_points_are_added_moved_and_deleted_with_the_mouse(app, page, client, shot):
    frame, cam, bone = 2, "cam1", "femur"
    _frame(app, page, frame)
    _button(page, "X-ray view cam1").click()
    wait_until(lambda: np.allclose(client.camera.position, app.detectors[cam].source, atol=1.0)
               and abs(client.camera.fov - app.detectors[cam].view_fov_rad()) < 1e-3, 30, what="X-ray view")
    page.wait_for_timeout(800)
    open_tab(page, "Contours")
    app.g_contour_bone.value = bone
    app.g_tool.value = "edit"
    box = canvas_box(page)
    det = app.detectors[cam]
    targets = [(150.0, 120.0), (170.0, 150.0), (190.0, 185.0)]

    def screen(uv):
        return world_to_screen(client, box, det.pixel_to_world([uv])[0])

    for k, uv in enumerate(targets):
        page.mouse.click(*screen(uv))
        # one at a time (two quick clicks are a double click, which the scene does not report as clicks)
        wait_until(lambda: sum(len(p) for p in app.study.contour(frame, cam, bone)) == k + 1, 10,
                   what=f"contour point {k + 1} in the study")
        page.wait_for_timeout(600)
    pts = wait_until(lambda: (lambda c: c[0] if c and len(c[0]) == 3 else None)(app.study.contour(frame, cam, bone)),
                     10, what="three contour points in the study")
    assert np.abs(pts - np.array(targets)).max() < 2.0, pts
    shot("added")
    # drag the middle point 20 px to the right
    x, y = screen(targets[1])
    page.mouse.move(x, y)
    page.mouse.down()
    x2, _ = screen((targets[1][0] + 20.0, targets[1][1]))
    for k in range(1, 9):
        page.mouse.move(x + (x2 - x) * k / 8, y)
        page.wait_for_timeout(40)
    page.mouse.up()
    moved = wait_until(lambda: (lambda c: c[0] if c and abs(c[0][1, 0] - targets[1][0] - 20) < 3 else None)(
        app.study.contour(frame, cam, bone)), 10, what="the dragged point in the study")
    assert np.abs(moved[[0, 2]] - np.array(targets)[[0, 2]]).max() < 2.0
    shot("moved")
    # shift-click deletes the last point
    page.keyboard.down("Shift")
    page.mouse.click(*screen(targets[2]))
    page.keyboard.up("Shift")
    left = wait_until(lambda: (lambda c: c[0] if c and len(c[0]) == 2 else None)(app.study.contour(frame, cam, bone)),
                      10, what="the point deleted in the study")
    assert np.abs(left[0] - np.array(targets[0])).max() < 2.0
    # the next optimisation of this frame uses the contour as edge evidence
    ev, used = app.evidence(cam, frame, [bone])
    assert used and ev.edges[int(round(targets[0][1])), int(round(targets[0][0]))]
    app.g_tool.value = "off"
    open_tab(page, "Optimise")
    app.g_starts.value = "single"
    previous = app.last_run
    _button(page, "Optimise this frame").click()
    wait_until(lambda: app.run is not None or app.last_run is not previous, 10, interval=0.005, what="the run")
    run = app.wait_for_run(120)
    app.g_starts.value = "auto"
    assert run.outcome == "done" and run.frame == frame
    assert app.study.pose(frame, bone, "optimised").settings["evidence"] == "image edges + user contours"
    shot()
    _button(page, "Free 3-D view").click()


def test_accepting_a_frame_is_recorded_with_who_and_when(app, page, shot):
    _frame(app, page, 4)
    open_tab(page, "Pose")
    _button(page, "Accept femur").click()
    rows = wait_until(lambda: [a for a in app.study.accepted("femur") if a["frame"] == 4], 10, what="acceptance")
    assert rows[0]["who"] == "browser-test" and rows[0]["at"]
    wait_until(lambda: _button(page, "Un-accept femur").count() == 1, 10, what="the button to flip")
    _button(page, "Accept tibia").click()
    wait_until(lambda: 4 in app.study.accepted_frames("tibia"), 10, what="tibia acceptance")
    shot()


def test_review_shows_the_distance_map_and_the_kinematics_plots(app, page, shot):
    open_tab(page, "Review")
    _button(page, "Show distance map").click()
    wait_until(lambda: "femur" in app._distance, 20, what="the distance map")
    dm = app._distance["femur"]
    assert dm["min"] < 0 < dm["max"] and 0 < dm["mean"] < 10   # mean shape vs the subject's true femur
    page.get_by_text("mean |d|").first.wait_for(timeout=10_000)
    assert page.locator(".js-plotly-plot").count() >= 3
    knee = app.kinematics_series()["knee"]
    assert 4 in set(int(f) for f in knee["frames"])
    shot()


def test_export_downloads_parse(app, page, shot, tmp_path):
    from sessions.exports import read_export
    from sessions.pose_files import read_tra

    open_tab(page, "Export")
    with page.expect_download(timeout=30_000) as dl:
        _button(page, "CSV").click()
    path = tmp_path / dl.value.suggested_filename
    dl.value.save_as(path)
    table = read_export(path)
    assert set(table) == {"femur", "tibia"} and 4 in table["femur"]
    assert np.allclose(table["femur"][4], app.study.pose(4, "femur").pose.matrix)
    rows = list(csv.DictReader(io.StringIO(path.read_text())))
    assert rows[0]["accepted_by"] == "browser-test" and rows[0]["flexion_deg"] != ""
    with page.expect_download(timeout=30_000) as dl:
        _button(page, ".tra").click()
    tra = tmp_path / dl.value.suggested_filename
    dl.value.save_as(tra)
    lines = read_tra(tra)
    assert len(lines) == app.n_frames and lines[4][0] is not None and lines[3][0] is None
    with page.expect_download(timeout=30_000) as dl:
        _button(page, "Download mesh (.ply)").click()
    ply = tmp_path / dl.value.suggested_filename
    dl.value.save_as(ply)
    assert b"distance_mm" in ply.read_bytes()[:2000]
    shot()


def test_a_second_tab_stays_responsive_while_optimising(app, page, browser, shot):
    _frame(app, page, 5)
    other = browser.new_page()
    other.goto(app.url)
    other.wait_for_selector("canvas", timeout=60_000)
    other.get_by_text(app.study.name).first.wait_for(timeout=30_000)
    open_tab(page, "Optimise")
    _button(page, "◀ backward").click()           # tracking frames 4 .. 0: a few seconds
    run = wait_until(lambda: app.run, 10, interval=0.01, what="the run")
    was = bool(app.g_show_edges.value)
    other.get_by_text("Detected edges").click()
    wait_until(lambda: bool(app.g_show_edges.value) != was, 5, interval=0.01, what="the other tab's toggle")
    assert app.run is run and run.outcome == "running"   # the toggle came through during the run
    app.cancel_run()
    app.wait_for_run(120)
    other.screenshot(path=str(shot("page").parent / "test_a_second_tab-other.png"))
    other.close()
    app.g_show_edges.value = was


def test_uploads_are_type_checked_and_a_pose_file_imports_seeds(app, page, shot, tmp_path):
    from sessions.exports import export_csv

    open_tab(page, "Export")
    bad = tmp_path / "model.stl"
    bad.write_bytes(b"solid not-a-pose-file\n")
    page.locator("input[type=file]").first.set_input_files(str(bad))
    page.get_by_text("only pose files are accepted").first.wait_for(timeout=15_000)
    shot("refused")
    good = tmp_path / "poses.csv"
    export_csv(app.study, good, accepted_only=False)
    frames_with_seed = set(app.study.frame_status("femur")["seeded"].nonzero()[0])
    events = app.study.revision
    page.locator("input[type=file]").first.set_input_files(str(good))
    wait_until(lambda: app.study.revision > events, 20, what="the upload to be imported")
    status = app.study.frame_status("femur")
    assert set(status["seeded"].nonzero()[0]) >= frames_with_seed and status["seeded"].sum() >= len(frames_with_seed)
    assert app.study.history(limit=1)[0].action.startswith("import seed poses femur")
    shot()


def test_reconstruct_shape_from_the_accepted_frames_streams_and_stores_the_meshes(app, page, shot):
    """Reconstruct shape: accepted frames only feed it; the run streams; the meshes land in the study
    and the review tab maps the reconstruction against the subject's true bone."""
    frames = (1, 3, 5)
    with app.db:  # the analyst's earlier work: poses optimised and accepted on a few frames
        for bone in ("femur", "tibia"):
            app.study.save_poses(bone, {f: app.study.pose(f, bone, "reference").pose for f in frames}, "optimised",
                                 source="browser-test")
            app.study.accept(frames, bone, who="browser-test")
    accepted = sorted(set(app.study.accepted_frames("femur")) & set(app.study.accepted_frames("tibia")))
    meshes_before = len(app.study.meshes())
    open_tab(page, "Optimise")
    _button(page, "Reconstruct shape").click()
    run = wait_until(lambda: app.run, 10, interval=0.01, what="the reconstruction to start")
    assert run.kind == "shape" and app.frame == accepted[0]
    done = app.wait_for_run(600)
    assert done.outcome == "done", done.message
    assert done.reports > 1 and done.pushed >= 1            # iterations were streamed to the browser
    assert done.result.frames == accepted
    stored = app.study.meshes()
    assert len(stored) == meshes_before + 2 and {m["bone"] for m in stored[-2:]} == {"femur", "tibia"}
    results = app.study.shape_results("femur")
    assert results[-1]["method"] == "pca" and results[-1]["frames"] == accepted and results[-1]["who"] == "browser-test"
    page.get_by_text("stored femur mesh").first.wait_for(timeout=10_000)
    shot()
    open_tab(page, "Review")
    app.g_dist_bone.value = "femur"
    app._refresh_reference_choices()
    femur_mesh = [m for m in stored if m["bone"] == "femur"][-1]
    assert app.g_dist_shape.value == f"mesh #{femur_mesh['id']} (reconstructed)"  # the newest reconstruction
    page.wait_for_timeout(300)
    _button(page, "Show distance map").click()
    wait_until(lambda: app._distance.get("femur", {}).get("shape", "").startswith("mesh #"), 20,
               what="the reconstruction's distance map")
    dm = app._distance["femur"]
    assert dm["superimposed"] and 0 < dm["rms"] < 10 and dm["reference"] == "truth"
    page.get_by_text("superimposed").first.wait_for(timeout=10_000)
    shot("distance-map")
