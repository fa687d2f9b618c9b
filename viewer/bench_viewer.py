"""Viewer benchmark: gizmo-to-overlay latency, optimiser streaming rate and cancel latency, server side.

``fluorokin bench viewer [--runs N] [--client auto|chromium|none] [--out FILE]`` builds the demo
study (mean-shape models, 6 frames) in a temporary folder, serves it with :class:`FluorokinApp`
on a free port and, with ``--client chromium`` (the default when ``/usr/bin/chromium`` and
Playwright are there), connects a headless Chromium tab so that every update is really
serialised and sent over the websocket. Then:

* **gizmo -> overlay**: the gizmo's server-side callback (:meth:`FluorokinApp.on_gizmo`, what a
  drag fires) is driven at 60 Hz along a path; each sample is the time from the callback to
  the re-projected contours drawn into the frame and handed to viser (target <= 50 ms).
* **stream interval**: "optimise this frame" from the demo's seed; the intervals between
  pushes of poses + overlay + cost to the browser (<= 30 Hz by design; target >= 25 Hz, i.e. a
  median interval <= 40 ms).
* **cancel -> stopped**: Cancel after a few iterations; time until the worker has stopped
  (the engine checks its token every iteration; target <= 100 ms).

The table has the same columns as ``fluorokin bench render|session``; the JSON report the same
shape (``results`` of median / p90 / min / target).
"""

from __future__ import annotations

import socket
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["bench_viewer", "format_table"]

CHROMIUM = Path("/usr/bin/chromium")
_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _chromium_available() -> bool:
    try:
        import playwright  # noqa: F401
    except ImportError:
        return False
    return CHROMIUM.is_file()


def bench_viewer(runs: int = 5, client: str = "auto") -> dict:
    from sessions.bench import _versions, timing_stats

    from .app import FluorokinApp
    from .demo_study import build_demo_study
    from .geometry import gizmo_matrix, wxyz_from_matrix

    if client == "auto":
        client = "chromium" if _chromium_available() else "none"
    with tempfile.TemporaryDirectory(prefix="fluorokin-bench-viewer-") as tmp:
        folder = build_demo_study(Path(tmp), frames=6, echo=lambda *a: None)
        app = FluorokinApp(folder, port=_free_port(), user="bench")
        pw = context = None
        try:
            if client == "chromium":
                from playwright.sync_api import sync_playwright

                pw = sync_playwright().start()
                context = pw.chromium.launch_persistent_context(
                    str(Path(tmp) / "profile"), executable_path=str(CHROMIUM), args=_ARGS, headless=True,
                    viewport={"width": 1200, "height": 800})
                page = context.new_page()
                page.goto(app.url)
                page.wait_for_selector("canvas", timeout=60_000)
                end = time.monotonic() + 60
                while not app.server.get_clients() and time.monotonic() < end:
                    time.sleep(0.05)
                page.wait_for_timeout(6000)
            frame = 0
            app.show_frame(frame, force=True)
            time.sleep(0.5)
            # gizmo -> overlay
            app.metrics["gizmo_to_overlay_ms"].clear()
            bone = "femur"
            start = app.poses[bone]
            for k in range(40 * runs):
                g = gizmo_matrix(start, app.centres[bone])
                g[:3, 3] += np.array([8.0 * np.sin(k / 10.0), 4.0 * np.cos(k / 7.0), 0.0])
                app.on_gizmo(bone, wxyz_from_matrix(g[:3, :3]), g[:3, 3], "update")
                time.sleep(1 / 60)
            time.sleep(0.3)
            gizmo = np.array(app.metrics["gizmo_to_overlay_ms"])
            app.on_gizmo(bone, wxyz_from_matrix(gizmo_matrix(start, app.centres[bone])[:3, :3]),
                         gizmo_matrix(start, app.centres[bone])[:3, 3], "end")
            # streaming
            intervals, iterations_per_s, pushes = [], [], []
            for r in range(runs):
                app.show_frame(frame, force=True)
                run = app.start_run("frame")
                done = app.wait_for_run(300)
                t = np.array(done.push_times)
                intervals.extend(np.diff(t) * 1e3)
                pushes.append(done.pushed)
                iterations_per_s.append(done.reports / (done.finished_at - done.started))
                app.reset_pose("femur")  # back to the seed for the next run
                app.reset_pose("tibia")
                app.show_frame(frame, force=True)
            # cancel
            cancel_ms = []
            for r in range(runs):
                run = app.start_run("frame")
                end = time.monotonic() + 30
                while run.reports < 5 and time.monotonic() < end:
                    time.sleep(0.002)
                app.cancel_run()
                done = app.wait_for_run(60)
                if done.outcome == "cancelled":
                    cancel_ms.append(1e3 * (done.finished_at - done.cancel_requested_at))
            overlay = np.array(app.metrics["overlay_ms"])
        finally:
            if context is not None:
                context.close()
            if pw is not None:
                pw.stop()
            app.stop()
    import os
    import platform

    stream = np.array(intervals)
    results = {
        "gizmo->overlay": timing_stats(gizmo, 50.0),
        "overlay push": timing_stats(overlay, None),
        "stream interval": timing_stats(stream, 40.0),
        "cancel->stopped": timing_stats(np.array(cancel_ms), 100.0),
    }
    return {
        "benchmark": "viewer", "client": client, "runs": runs, "results": results,
        "stream_hz_median": float(1e3 / np.median(stream)) if len(stream) else None,
        "pushes_per_run": pushes, "engine_iterations_per_s": float(np.median(iterations_per_s)),
        "samples": {"gizmo": len(gizmo), "stream_intervals": len(stream), "cancels": len(cancel_ms)},
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform()},
        "library_versions": _versions(),
    }


def format_table(report: dict) -> str:
    from sessions.bench import results_table

    header = [
        f"viewer benchmark: demo study, client {report['client']}, {report['runs']} runs, "
        f"{report['machine']['cpu_count']} CPUs, {report['machine']['platform']}",
        f"stream: {report['stream_hz_median']:.1f} Hz median (<= 30 Hz by design), "
        f"{report['engine_iterations_per_s']:.0f} engine iterations/s, pushes per run {report['pushes_per_run']}",
    ]
    return results_table(report, header)
