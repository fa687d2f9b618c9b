"""The browser application: one :class:`FluorokinApp` builds the viser scene and GUI over a study.

What the analyst sees (issue 6):

* **Scene** -- per X-ray camera its source and detector (frustum lines) and the current frame
  as an image on the detector plane; the bone models at their current poses, each under a
  transform gizmo; on the image, the projected occluding contour of every bone in its colour
  (drawn into the image with :mod:`recon.overlay`), optionally the detected image edges,
  and the user contours with their points. "X-ray view" puts the browser camera at a
  source looking at its detector (the comparison view); "Free 3-D view" goes back.
* **Frames** -- slider, previous / next, next unaccepted, next flagged, a status strip.
* **Pose** -- gizmo drags update the overlay live; nudges per DOF along the camera-1 view
  axes through the bone centre; copy from the previous / next frame; reset. Seeds are saved
  to the study when a drag ends and on every nudge.
* **Optimise** -- this frame, or track forward / backward, in a worker thread; the poses,
  overlay, cost and a progress bar are pushed at up to 30 Hz (inside ``server.atomic()``);
  Cancel stops the engine at its next iteration.
* **Contours** -- click on the image to add points to a bone's contour, drag one to move it,
  shift-click (or the delete tool) to delete it, clear. Saved to the study; the next
  optimisation of that frame uses them as edge evidence (see :meth:`FluorokinApp.evidence`).
* **Accept** per bone (who and when are stored), **Review** (surface-distance map, kinematics,
  cost and uncertainty plots), **Export** (the CLI's export functions, as downloads) and a
  size- and type-checked pose upload.

Threads: viser runs plain ``def`` callbacks in a thread pool, so they may overlap. Study access
goes through :attr:`FluorokinApp.db` (one lock), app state through :attr:`FluorokinApp.lock`.
One render thread pushes scene updates (coalescing bursts of gizmo events, throttling the
optimiser stream to :data:`STREAM_HZ`); optimisation runs in its own worker thread.
Nothing blocks the server's event loop.
"""

from __future__ import annotations

import logging
import tempfile
import threading
import time
import traceback
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from recon.overlay import bone_colour, draw_points, draw_segments, to_display_rgb
from recon.pose import Pose
from recon.progress import Cancelled, CancelToken, Progress

from .geometry import (
    Detector, colour_bar_html, detector_for, diverging_colours, gizmo_matrix, nudge_pose, pose_from_gizmo,
    wxyz_from_matrix,
)

__all__ = ["FluorokinApp", "STREAM_HZ", "MAX_UPLOAD_BYTES", "UPLOAD_SUFFIXES", "check_upload", "UploadError"]

log = logging.getLogger("fluorokin.viewer")

#: Upper bound of the optimiser stream to the browser.
STREAM_HZ = 30.0
#: Uploads larger than this are refused.
MAX_UPLOAD_BYTES = 5 * 1024 * 1024
#: Pose files the upload accepts (read by :func:`sessions.imports.import_poses`).
UPLOAD_SUFFIXES = (".jts", ".jtak", ".tra", ".csv", ".json")
#: Flags of the engine that are informational, not a reason to review a frame (bone shafts
#: always leave a knee fluoroscopy field of view).
_INFO_FLAGS = {"partly_outside_view"}
_NUDGE_DOFS = ("x (mm)", "y (mm)", "z (mm)", "rot x (deg)", "rot y (deg)", "rot z (deg)")
_EDGE_RGB = np.array([60, 255, 90], np.uint8)
_CONTOUR_PICK_PX = 12.0


class UploadError(ValueError):
    pass


def check_upload(name: str, content: bytes, *, max_bytes: int = MAX_UPLOAD_BYTES,
                 suffixes=UPLOAD_SUFFIXES) -> str:
    """Refuse uploads that are too large, of a type we do not read, or not text; returns the safe suffix."""
    size = len(content)
    if size == 0:
        raise UploadError(f"{name!r} is empty")
    if size > max_bytes:
        raise UploadError(f"{name!r} is {size / 1e6:.1f} MB; uploads are limited to {max_bytes / 1e6:.0f} MB")
    suffix = Path(str(name)).suffix.lower()
    if suffix not in suffixes:
        raise UploadError(f"{name!r}: only pose files are accepted ({', '.join(suffixes)})")
    if b"\x00" in content[:65536]:
        raise UploadError(f"{name!r} is not a text file")
    try:
        content.decode("utf-8")
    except UnicodeDecodeError:
        raise UploadError(f"{name!r} is not UTF-8 text") from None
    return suffix


@dataclass
class RunState:
    """One optimisation run (a frame, or a tracked sequence)."""

    kind: str                    # "frame" | "forward" | "backward"
    frame: int                   # the frame being registered now
    bones: list
    cancel: CancelToken
    init_poses: dict
    started: float = field(default_factory=time.perf_counter)
    latest: Progress | None = None
    last_pushed: Progress | None = None
    reports: int = 0
    pushed: int = 0
    push_times: list = field(default_factory=list)
    cancel_requested_at: float | None = None
    finished_at: float | None = None
    outcome: str = "running"     # running | done | cancelled | failed
    message: str = ""
    frames_total: int = 1
    frames_done: int = 0
    result: object = None
    costs: list = field(default_factory=list)
    stages: list = field(default_factory=list)
    options: object = None
    score_before: float | None = None
    score_after: float | None = None


class FluorokinApp:
    """The viewer over one study. ``FluorokinApp(study_folder, port=...)`` starts serving at once."""

    def __init__(self, study, *, host: str = "127.0.0.1", port: int = 8080, user: str | None = None,
                 verify: str = "quick", label: str | None = None):
        import viser

        from sessions.store import Study

        self.study = study if isinstance(study, Study) else Study.open(Path(study), user=user, verify=verify)
        self.user = self.study.user if user is None else user
        self.db = threading.RLock()          # every study access
        self.lock = threading.RLock()        # app state (frame, poses, contours, run)
        self.host, self.port = host, int(port)
        self.server = viser.ViserServer(host=host, port=self.port, label=label or f"fluorokin: {self.study.name}",
                                        verbose=False)
        self.metrics: dict[str, list] = {"overlay_ms": [], "gizmo_to_overlay_ms": [], "cancel_ms": [],
                                         "stream_hz": []}
        self._load_study()
        self.frame = 0
        self.poses: dict[str, Pose] = {}
        self.pose_source: dict[str, str] = {}
        self.contours: dict[tuple, list] = {}
        self.run: RunState | None = None
        self.last_run: RunState | None = None
        self._grab: dict | None = None
        self._dirty_gizmos: set[str] = set()
        self._gizmo_request: dict[str, float] = {}
        self._stopped = False
        self._wake = threading.Event()
        self._caches: OrderedDict = OrderedDict()
        self._suppress_slider = False
        self._distance: dict[str, dict] = {}
        self._build_scene()
        self._build_gui()
        self.server.on_client_connect(self._on_connect)
        self._render_thread = threading.Thread(target=self._render_loop, name="fluorokin-render", daemon=True)
        self._render_thread.start()
        self.show_frame(self._first_frame(), force=True)

    # ------------------------------------------------------------------------------------------
    # Study
    # ------------------------------------------------------------------------------------------
    def _load_study(self) -> None:
        from recon.render import occluding_contour  # noqa: F401  (numba compile early, not on the first drag)

        with self.db:
            st = self.study
            self.n_frames = st.n_frames
            self.camera_names = st.camera_names()
            self.cameras = st.cameras()
            self.bones = st.bones()
            self.meshes = {b: st.load_model_mesh(b) for b in self.bones}
            self.frame_numbers = st.frame_numbers()
        self.detectors: dict[str, Detector] = {c: detector_for(self.cameras[c], self._fallback_detector_mm(c))
                                               for c in self.camera_names}
        self.centres = {b: self._pivot(b) for b in self.bones}
        self.view_rotation = self.detectors[self.camera_names[0]].rotation
        default = [b for b in ("femur", "tibia") if b in self.bones] or self.bones[:2]
        self.default_optimise = default[:2]

    def _fallback_detector_mm(self, camera: str) -> float:
        """Where to draw a detector whose distance the calibration does not give (no pixel pitch): behind the
        bones (1.3 x their depth at the first stored poses), else 1000 mm. The image is the same at any distance."""
        from .geometry import DEFAULT_DETECTOR_MM

        cam = self.cameras[camera]
        depths = []
        with self.db:
            for bone in self.bones:
                mats = self.study.pose_matrices(bone)
                posed = [m for m in mats if np.all(np.isfinite(m))]
                if posed:
                    centre = Pose(posed[0]).apply(self.meshes[bone].vertices.mean(axis=0)[None])
                    depths.append(float(cam.to_camera(centre)[0, 2]))
        depths = [d for d in depths if d > 0]
        return max(DEFAULT_DETECTOR_MM, 1.3 * float(np.median(depths))) if depths else DEFAULT_DETECTOR_MM

    def _pivot(self, bone: str) -> np.ndarray:
        """The gizmo's pivot in model coordinates: the centre of the part of the bone camera 1 sees at its
        first stored pose (the knee end, not the shaft's middle), else the vertex centroid."""
        v = self.meshes[bone].vertices
        with self.db:
            mats = self.study.pose_matrices(bone)
        posed = [m for m in mats if np.all(np.isfinite(m))]
        if posed:
            cam = self.cameras[self.camera_names[0]]
            uv = cam.project(Pose(posed[0]).apply(v))
            inside = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) \
                & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
            if inside.sum() >= 20:
                return v[inside].mean(axis=0)
        return v.mean(axis=0)

    def _on_connect(self, client) -> None:
        try:
            self.free_view(client)
        except Exception:  # the tab closed while connecting
            log.exception("client setup failed")

    def _first_frame(self) -> int:
        with self.db:
            for f in range(self.n_frames):
                if any(self.study.pose(f, b) is not None for b in self.bones):
                    return f
        return 0

    def _status(self) -> dict:
        with self.db:
            return {b: self.study.frame_status(b) for b in self.bones}

    def _pose_for_frame(self, frame: int, bone: str) -> tuple[Pose, str]:
        """The pose shown: the frame's own (optimised, else seed), else the nearest posed frame's, else a default."""
        with self.db:
            rec = self.study.pose(frame, bone)
            if rec is not None:
                return rec.pose, rec.kind
            mats = self.study.pose_matrices(bone)
        have = np.nonzero(np.all(np.isfinite(mats.reshape(len(mats), -1)), axis=1))[0]
        if len(have):
            k = int(have[np.argmin(np.abs(have - frame))])
            return Pose(mats[k]), f"from frame {k}"
        det = self.detectors[self.camera_names[0]]
        m = np.eye(4)
        m[:3, :3] = det.rotation @ np.diag([1.0, -1.0, -1.0])  # model +y (superior) up in the image
        m[:3, 3] = det.source + det.rotation[:, 2] * 0.8 * det.distance_mm - m[:3, :3] @ self.centres[bone]
        return Pose(m), "default"

    # ------------------------------------------------------------------------------------------
    # Images and evidence (cached per camera and frame)
    # ------------------------------------------------------------------------------------------
    def _cached(self, key, make, limit: int = 64):
        with self.lock:
            if key in self._caches:
                self._caches.move_to_end(key)
                return self._caches[key]
        value = make()
        with self.lock:
            self._caches[key] = value
            while len(self._caches) > limit:
                self._caches.popitem(last=False)
        return value

    def frame_image(self, camera: str, frame: int) -> np.ndarray:
        def make():
            with self.db:
                return self.study.read_frame(camera, frame, check_hash=False)
        return self._cached(("image", camera, frame), make)

    def _base_rgb(self, camera: str, frame: int) -> np.ndarray:
        return self._cached(("rgb", camera, frame), lambda: to_display_rgb(self.frame_image(camera, frame)))

    def detected_edges(self, camera: str, frame: int) -> np.ndarray:
        return self.image_evidence(camera, frame).edges

    def image_evidence(self, camera: str, frame: int):
        from recon.costs import frame_evidence

        return self._cached(("evidence", camera, frame),
                            lambda: frame_evidence(self.frame_image(camera, frame), self.cameras[camera]), limit=32)

    def evidence(self, camera: str, frame: int, bones=None):
        """The edge evidence an optimisation of ``frame`` uses in ``camera``.

        The detected image edges, except where the analyst drew a contour of one of ``bones``:
        there the contour polylines (rasterised, 1 px) replace the detected edges within
        6 px of them, so the edited contour is the evidence for that bone's outline. With a
        contour the frame is registered with the distance-map edge model (a drawn polyline has
        no image gradient to give sub-pixel edges). Returns ``(FrameEvidence, used_contours)``.
        """
        from recon.costs import FrameEvidence

        base = self.image_evidence(camera, frame)
        lines = []
        with self.lock:
            for bone in (bones or self.bones):
                lines += [p for p in self.contours.get((frame, camera, bone), []) if len(p)]
        if not lines:
            return base, False
        drawn = np.zeros(base.edges.shape, np.uint8)
        for p in lines:
            pts = np.round(np.asarray(p, float) * 16).astype(np.int32).reshape(-1, 1, 2)
            if len(pts) == 1:
                cv2.circle(drawn, tuple(int(v) for v in pts[0, 0]), 0, 1, -1, shift=4)
            else:
                cv2.polylines(drawn, [pts], False, 1, 1, cv2.LINE_8, shift=4)
        near = cv2.dilate(drawn, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (13, 13))) > 0
        edges = (base.edges & ~near) | (drawn > 0)
        return FrameEvidence.from_edges(edges, self.cameras[camera], ignore_mask=base.ignore_mask), True

    def edge_score(self, frame: int, poses: dict, bones, truncate_px: float = 10.0) -> float:
        """Mean distance (px, truncated) from the bones' projected outlines to the image edges, in view."""
        from recon.features import sample_map
        from recon.render import occluding_contour

        values = []
        for cam in self.camera_names:
            ev = self.image_evidence(cam, frame)
            camera = self.cameras[cam]
            dist = np.minimum(ev.distance_px, np.float32(truncate_px))
            for b in bones:
                pts = occluding_contour(self.meshes[b], poses[b], camera).sample(2.0)
                inside = (pts[:, 0] >= 0) & (pts[:, 0] <= camera.width - 1) & (pts[:, 1] >= 0) & (pts[:, 1] <= camera.height - 1)
                if inside.any():
                    values.append(sample_map(dist, pts[inside]))
        return float(np.mean(np.concatenate(values))) if values else float("nan")

    # ------------------------------------------------------------------------------------------
    # Scene
    # ------------------------------------------------------------------------------------------
    def _build_scene(self) -> None:
        scene = self.server.scene
        first = self.detectors[self.camera_names[0]]
        scene.set_up_direction(tuple(-first.rotation[:, 1]))
        self.image_handles = {}
        for cam, det in self.detectors.items():
            scene.add_line_segments(f"/cameras/{cam}/frustum", det.frustum_segments(), colors=(250, 210, 60),
                                    thickness=2.0, thickness_units="screen")
            scene.add_icosphere(f"/cameras/{cam}/source", radius=8.0, color=(250, 210, 60), position=tuple(det.source))
            scene.add_label(f"/cameras/{cam}/label", f"{cam} source", position=tuple(det.source))
            w_mm, h_mm = det.size_mm
            blank = np.zeros((det.camera.height, det.camera.width, 3), np.uint8)
            handle = scene.add_image(f"/cameras/{cam}/image", blank, render_width=w_mm, render_height=h_mm,
                                     format="jpeg", jpeg_quality=90, wxyz=tuple(wxyz_from_matrix(det.rotation)),
                                     position=tuple(det.centre), cast_shadow=False, receive_shadow=False)
            self.image_handles[cam] = handle
            self._wire_image(cam, handle)
        self.gizmos, self.mesh_handles, self.distance_handles = {}, {}, {}
        for i, bone in enumerate(self.bones):
            mesh = self.meshes[bone]
            gizmo = scene.add_transform_controls(f"/bones/{bone}", scale=45.0, line_width=3.0, depth_test=False)
            self.gizmos[bone] = gizmo
            self.mesh_handles[bone] = scene.add_mesh_simple(
                f"/bones/{bone}/mesh", mesh.vertices - self.centres[bone], mesh.faces, color=bone_colour(bone, i),
                opacity=0.85, side="double")
            self._wire_gizmo(bone, gizmo)

    def _wire_gizmo(self, bone: str, gizmo) -> None:
        @gizmo.on_update
        def _(event) -> None:
            self.on_gizmo(bone, event.target.wxyz, event.target.position, event.phase)

    def _wire_image(self, cam: str, handle) -> None:
        @handle.on_click
        def _(event) -> None:
            self.on_image_click(cam, event.ray_origin, event.ray_direction, shift=False)

        @handle.on_click(modifier="shift")
        def _(event) -> None:
            self.on_image_click(cam, event.ray_origin, event.ray_direction, shift=True)

    def _image_drag(self, cam: str):
        def on_drag(event) -> None:
            cam_pos = np.asarray(event.client.camera.position, float)
            point = np.asarray(event.start_position if event.phase == "start" else event.end_position, float)
            uv = self.detectors[cam].ray_to_pixel(cam_pos, point - cam_pos)
            if uv is not None:
                self.on_image_drag(cam, event.phase, uv)
            elif event.phase == "end":
                self.on_image_drag(cam, "end", None)
        return on_drag

    # ------------------------------------------------------------------------------------------
    # GUI
    # ------------------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        n = self.n_frames
        gui.add_markdown(f"**{self.study.name}** · {n} frames · {', '.join(self.camera_names)} · "
                         f"analyst **{self.user}**")
        self.g_frame = gui.add_slider("Frame", min=0, max=max(n - 1, 1), step=1, initial_value=0,
                                      disabled=n < 2)
        self.g_nav = gui.add_button_group("Go", ("◀ prev", "next ▶", "unaccepted", "flagged"))
        self.g_strip = gui.add_html("")
        self.g_frame_info = gui.add_markdown("")
        self.g_frame.on_update(lambda _e: None if self._suppress_slider else self.show_frame(int(self.g_frame.value)))
        self.g_nav.on_click(lambda e: self._navigate(e.target.value))

        with gui.add_folder("View"):
            self.g_xray = {}
            for cam in self.camera_names:
                b = gui.add_button(f"X-ray view {cam}", hint="browser camera at the X-ray source, looking at the detector")
                b.on_click(lambda e, c=cam: self.xray_view(c, e.client))
                self.g_xray[cam] = b
            gui.add_button("Free 3-D view").on_click(lambda e: self.free_view(e.client))
            self.g_show_edges = gui.add_checkbox("Detected edges", False)
            self.g_show_contours = gui.add_checkbox("Projected contours", True)
            self.g_show_meshes = gui.add_checkbox("Bone meshes", True)
            self.g_show_gizmos = gui.add_checkbox("Gizmos", True)
            self.g_line_width = gui.add_slider("Line width", min=1, max=3, step=1, initial_value=1)
            for h in (self.g_show_edges, self.g_show_contours, self.g_line_width):
                h.on_update(lambda _e: self.request_render())
            self.g_show_meshes.on_update(lambda _e: self._update_visibility())
            self.g_show_gizmos.on_update(lambda _e: self._update_visibility())
        with gui.add_folder("History", expand_by_default=False):
            row = gui.add_button_group("Study", ("undo", "redo"))
            row.on_click(lambda e: self.undo_redo(e.target.value, e.client))

        tabs = gui.add_tab_group()
        with tabs.add_tab("Pose"):
            self._build_pose_tab(gui)
        with tabs.add_tab("Optimise"):
            self._build_optimise_tab(gui)
        with tabs.add_tab("Contours"):
            self._build_contour_tab(gui)
        with tabs.add_tab("Review"):
            self._build_review_tab(gui)
        with tabs.add_tab("Export"):
            self._build_export_tab(gui)

    def _build_pose_tab(self, gui) -> None:
        self.g_bone = gui.add_dropdown("Bone", tuple(self.bones), initial_value=self.bones[0])
        self.g_pose_info = gui.add_markdown("")
        self.g_step_mm = gui.add_number("Step (mm)", 1.0, min=0.01, max=50.0, step=0.1)
        self.g_step_deg = gui.add_number("Step (deg)", 1.0, min=0.01, max=45.0, step=0.1)
        self.g_nudges = []
        for dof, label in enumerate(_NUDGE_DOFS):
            g = gui.add_button_group(label, ("−", "+"), hint="along / about camera-1 view axes through the bone centre")
            g.on_click(lambda e, d=dof: self.nudge(self.g_bone.value, d, -1 if e.target.value == "−" else 1))
            self.g_nudges.append(g)
        self.g_copy = gui.add_button_group("Copy pose", ("from previous", "from next"))
        self.g_copy.on_click(lambda e: self.copy_pose(self.g_bone.value, -1 if e.target.value == "from previous" else 1))
        self.g_reset = gui.add_button("Reset pose", hint="delete this frame's seed and optimised pose of the bone")
        self.g_reset.on_click(lambda _e: self.reset_pose(self.g_bone.value))
        gui.add_markdown("**Acceptance**")
        self.g_accept = {}
        for bone in self.bones:
            b = gui.add_button(f"Accept {bone}")
            b.on_click(lambda e, bb=bone: self.toggle_accept(bb, e.client))
            self.g_accept[bone] = b
        self.g_accept_all = gui.add_button("Accept all bones")
        self.g_accept_all.on_click(lambda e: self.accept_all(e.client))
        self.g_accept_info = gui.add_markdown("")
        self.g_bone.on_update(lambda _e: self._update_pose_info())

    def _build_optimise_tab(self, gui) -> None:
        self.g_opt_bones = {b: gui.add_checkbox(f"optimise {b}", b in self.default_optimise) for b in self.bones}
        self.g_starts = gui.add_dropdown("Starts", ("auto", "single", "mirror"), initial_value="auto",
                                         hint="auto: the seed plus out-of-plane tilts and the mirror pose (robust); "
                                              "single: the seed only (fast, for tracking smooth motion)")
        self.g_predict = gui.add_dropdown("Track seed", ("previous", "velocity", "spline"), initial_value="previous",
                                          hint="each tracked frame starts from the previous frame's result, or from "
                                               "it moved once more by the last frame-to-frame motion, or (spline) "
                                               "from a cubic spline through the seeded frames")
        self.g_optimise = gui.add_button("Optimise this frame", color="green")
        self.g_track = gui.add_button_group("Track", ("◀ backward", "forward ▶"))
        from sessions.reconstruction import SHAPE_METHODS

        self.g_shape_method = gui.add_dropdown("Shape model", SHAPE_METHODS, initial_value=SHAPE_METHODS[0],
                                               hint="pca: linear PCA; kpca: Gaussian kernel PCA with pre-images")
        self.g_reconstruct = gui.add_button("Reconstruct shape",
                                            hint="shape and pose of the ticked bones from every accepted frame; the "
                                                 "meshes are stored in the study (Review: distance map)")
        self.g_cancel = gui.add_button("Cancel", color="red", disabled=True)
        self.g_progress = gui.add_progress_bar(0.0, animated=False)
        self.g_run_info = gui.add_markdown("idle")
        self.g_optimise.on_click(lambda e: self.start_run("frame", e.client))
        self.g_track.on_click(lambda e: self.start_run("backward" if "backward" in e.target.value else "forward", e.client))
        self.g_reconstruct.on_click(lambda e: self.start_run("shape", e.client))
        self.g_cancel.on_click(lambda _e: self.cancel_run())

    def _build_contour_tab(self, gui) -> None:
        self.g_contour_bone = gui.add_dropdown("Contour of", tuple(self.bones), initial_value=self.bones[0])
        self.g_contour_cam = gui.add_dropdown("Camera", tuple(self.camera_names), initial_value=self.camera_names[0])
        self.g_tool = gui.add_dropdown("Tool", ("off", "edit", "delete"), initial_value="off",
                                       hint="edit: click adds a point, drag moves one, shift-click deletes; "
                                            "delete: click deletes")
        self.g_contour_buttons = gui.add_button_group("Contour", ("new polyline", "clear"))
        self.g_contour_info = gui.add_markdown("")
        self.g_tool.on_update(lambda _e: self._tool_changed())
        self.g_contour_bone.on_update(lambda _e: self._update_contour_info())
        self.g_contour_cam.on_update(lambda _e: self._update_contour_info())
        self.g_contour_buttons.on_click(lambda e: self.new_polyline() if e.target.value == "new polyline"
                                        else self.clear_contour())
        self._new_polyline_pending = False
        self._drag_registered = False

    def _build_review_tab(self, gui) -> None:
        self.g_dist_bone = gui.add_dropdown("Distance map of", tuple(self.bones), initial_value=self.bones[0])
        self.g_dist_shape = gui.add_dropdown("shape", tuple(self._shape_choices(self.bones[0])),
                                             hint="the study's model, or a stored (reconstructed) mesh")
        self.g_dist_ref = gui.add_dropdown("against", tuple(self._reference_choices(self.bones[0])) or ("none",))
        self.g_dist_superimpose = gui.add_checkbox(
            "superimpose", True, hint="rigid superimposition on corresponding vertices first (KPCA paper eq. 19), "
                                      "when both meshes are in the SSM's vertex order; off: as placed in the model frame")
        self.g_dist_show = gui.add_button("Show distance map")
        self.g_dist_hide = gui.add_button("Hide distance map")
        self.g_dist_bar = gui.add_html("")
        self.g_dist_stats = gui.add_markdown("")
        self.g_dist_bone.on_update(lambda _e: self._refresh_reference_choices())
        self.g_dist_show.on_click(lambda e: self.show_distance_map(self.g_dist_bone.value, self.g_dist_ref.value, e.client,
                                                                   shape=self.g_dist_shape.value,
                                                                   superimpose=self.g_dist_superimpose.value))
        self.g_dist_hide.on_click(lambda _e: self.hide_distance_map(self.g_dist_bone.value))
        gui.add_markdown("**Kinematics** (Grood & Suntay; accepted frames marked)")
        self.g_plots_refresh = gui.add_button("Refresh plots")
        self.g_plots_refresh.on_click(lambda _e: self.refresh_plots())
        import plotly.graph_objects as go

        empty = go.Figure()
        self.g_plot_angles = gui.add_plotly(empty, aspect=1.4)
        self.g_plot_trans = gui.add_plotly(empty, aspect=1.4)
        self.g_plot_cost = gui.add_plotly(empty, aspect=1.4)
        self.refresh_plots()

    def _build_export_tab(self, gui) -> None:
        self.g_accepted_only = gui.add_checkbox("Accepted frames only", True)
        self.g_export = gui.add_button_group("Download", ("CSV", "JSON", ".tra"))
        self.g_export.on_click(lambda e: self.download(e.target.value.lstrip(".").lower(), e.client))
        self.g_export_bone = gui.add_dropdown("Bone (.jts, mesh)", tuple(self.bones), initial_value=self.bones[0])
        self.g_export_jts = gui.add_button("Download .jts")
        self.g_export_jts.on_click(lambda e: self.download("jts", e.client))
        self.g_export_mesh = gui.add_button("Download mesh (.ply)",
                                            hint="the bone's model, with distance_mm to the reference when there is one")
        self.g_export_mesh.on_click(lambda e: self.download("mesh", e.client))
        gui.add_markdown(f"**Import seed poses** ({', '.join(UPLOAD_SUFFIXES)}, at most "
                         f"{MAX_UPLOAD_BYTES // (1024 * 1024)} MB) for the bone above, in camera 1's frame")
        self.g_upload = gui.add_upload_button("Upload pose file")
        self.g_upload.on_upload(lambda e: self.upload_poses(e.target.value.name, e.target.value.content, e.client))
        self.g_export_info = gui.add_markdown("")

    # ------------------------------------------------------------------------------------------
    # Frames
    # ------------------------------------------------------------------------------------------
    def show_frame(self, frame: int, force: bool = False) -> None:
        frame = int(np.clip(frame, 0, self.n_frames - 1))
        with self.lock:
            if self.run is not None and self.run.frame != frame and not force:
                self._set_slider(self.frame)
                return
            if frame == self.frame and not force:
                return
            self.frame = frame
            for bone in self.bones:
                self.poses[bone], self.pose_source[bone] = self._pose_for_frame(frame, bone)
            self._load_contours(frame)
            self._dirty_gizmos |= set(self.bones)
        self._set_slider(frame)
        self._refresh_frame_gui()
        self.request_render()

    def _set_slider(self, frame: int) -> None:
        if int(self.g_frame.value) != frame:
            self._suppress_slider = True
            try:
                self.g_frame.value = frame
            finally:
                self._suppress_slider = False

    def _load_contours(self, frame: int) -> None:
        with self.db:
            for cam in self.camera_names:
                for bone in self.bones:
                    self.contours[(frame, cam, bone)] = [p.copy() for p in self.study.contour(frame, cam, bone)]

    def _navigate(self, what: str) -> None:
        f = self.frame
        if what.startswith("◀"):
            return self.show_frame(f - 1)
        if what.startswith("next"):
            return self.show_frame(f + 1)
        status = self._status()
        posed_bones = [b for b in self.bones if status[b]["seeded"].any() or status[b]["optimised"].any()] or self.bones
        order = [(f + k) % self.n_frames for k in range(1, self.n_frames + 1)]
        for g in order:
            if what == "unaccepted" and any(not status[b]["accepted"][g] for b in posed_bones):
                return self.show_frame(g)
            if what == "flagged" and any(status[b]["flagged"][g] for b in self.bones):
                return self.show_frame(g)
        self._notify_all("Nothing found", f"no {what} frame in this study")

    def _refresh_frame_gui(self) -> None:
        status = self._status()
        self.g_strip.content = self._strip_html(status)
        number = int(self.frame_numbers[self.frame]) if len(self.frame_numbers) else self.frame
        with self.lock:
            src = ", ".join(f"{b}: {self.pose_source.get(b, '-')}" for b in self.bones)
        self.g_frame_info.content = f"frame **{self.frame}** (sequence #{number}) · poses: {src}"
        with self.db:
            acc = {a["bone"]: a for a in self.study.accepted() if a["frame"] == self.frame}
        lines = []
        for bone in self.bones:
            a = acc.get(bone)
            self.g_accept[bone].label = f"Un-accept {bone}" if a else f"Accept {bone}"
            lines.append(f"- {bone}: " + (f"accepted by **{a['who']}** at {a['at']}" if a else "not accepted"))
        self.g_accept_info.content = "\n".join(lines)
        self._update_pose_info()
        self._update_contour_info()

    def _strip_html(self, status: dict) -> str:
        n = self.n_frames
        w = max(3, min(14, 300 // max(n, 1)))
        rows = []
        for bone in self.bones:
            st = status[bone]
            cells = []
            for f in range(n):
                colour = ("#2e7d32" if st["accepted"][f] else "#1565c0" if st["optimised"][f]
                          else "#f9a825" if st["seeded"][f] else "#d0d0d0")
                border = "2px solid #000" if f == self.frame else ("2px solid #e53935" if st["flagged"][f] else "0")
                cells.append(f'<span title="frame {f}" style="display:inline-block;width:{w}px;height:10px;'
                             f'background:{colour};border-bottom:{border};margin-right:1px"></span>')
            rows.append(f'<div style="white-space:nowrap;font-size:0.75em"><span style="display:inline-block;'
                        f'width:44px">{bone}</span>{"".join(cells)}</div>')
        legend = ('<div style="font-size:0.7em;color:#555">grey none · amber seeded · blue optimised · '
                  'green accepted · red underline flagged · black underline current</div>')
        return f'<div id="fluorokin-status">{"".join(rows)}{legend}</div>'

    def _update_pose_info(self) -> None:
        bone = self.g_bone.value
        with self.lock:
            pose = self.poses.get(bone)
            src = self.pose_source.get(bone, "")
        if pose is None:
            return
        v = pose.as_jt_euler312()
        self.g_pose_info.content = (f"{bone} ({src}): x {v[0]:.1f}, y {v[1]:.1f}, z {v[2]:.1f} mm · "
                                    f"z_rot {v[3]:.1f}, x_rot {v[4]:.1f}, y_rot {v[5]:.1f} deg")

    def _update_visibility(self) -> None:
        with self.server.atomic():
            for bone in self.bones:
                dist = bone in self._distance and self._distance[bone].get("visible")
                self.mesh_handles[bone].visible = bool(self.g_show_meshes.value) and not dist
                if bone in self.distance_handles:
                    self.distance_handles[bone].visible = bool(self.g_show_meshes.value) and bool(dist)
                self.gizmos[bone].visible = bool(self.g_show_gizmos.value)

    # ------------------------------------------------------------------------------------------
    # Rendering (one thread)
    # ------------------------------------------------------------------------------------------
    def request_render(self) -> None:
        self._wake.set()

    def compose(self, camera: str, frame: int, poses: dict, contours: dict | None = None) -> np.ndarray:
        """The frame of ``camera`` with projected contours, detected edges and user contours drawn in."""
        from recon.render import occluding_contour

        rgb = self._base_rgb(camera, frame).copy()
        if self.g_show_edges.value:
            edges = self.detected_edges(camera, frame)
            rgb[edges] = (0.35 * rgb[edges] + 0.65 * _EDGE_RGB).astype(np.uint8)
        width = int(self.g_line_width.value)
        cam = self.cameras[camera]
        if self.g_show_contours.value:
            for i, bone in enumerate(self.bones):
                if bone in poses:
                    draw_segments(rgb, occluding_contour(self.meshes[bone], poses[bone], cam).points_px,
                                  bone_colour(bone, i), width)
        for i, bone in enumerate(self.bones):
            lines = (contours or {}).get((frame, camera, bone), [])
            colour = tuple(int(0.5 * c + 127) for c in bone_colour(bone, i))
            for p in lines:
                if len(p) > 1:
                    draw_segments(rgb, np.stack([p[:-1], p[1:]], axis=1), colour, width + 1)
                draw_points(rgb, p, (255, 255, 255), 3)
        return rgb

    def _render_loop(self) -> None:
        last_stream = 0.0
        while not self._stopped:
            if not self._wake.wait(timeout=0.25):
                continue
            if self._stopped:
                break
            self._wake.clear()
            with self.lock:
                run = self.run
            if run is not None:  # every push during a run is a stream update: at most STREAM_HZ
                due = last_stream + 1.0 / STREAM_HZ
                now = time.perf_counter()
                if now < due:
                    time.sleep(due - now)
                last_stream = time.perf_counter()
            try:
                self._push()
            except Exception:  # never let the render thread die
                log.exception("render failed")

    def _push(self) -> None:
        t0 = time.perf_counter()
        with self.lock:
            frame = self.frame
            run = self.run
            poses = dict(self.poses)
            streamed = None
            if run is not None and run.latest is not None:
                streamed = run.latest
                poses.update({b: p for b, p in streamed.poses.items() if b in poses})
                frame = run.frame
            dirty = set(self._dirty_gizmos) | (set(streamed.poses) if streamed is not None else set())
            self._dirty_gizmos.clear()
            requests = dict(self._gizmo_request)
            self._gizmo_request.clear()
            contours = {k: [p.copy() for p in v] for k, v in self.contours.items() if k[0] == frame}
        images = {cam: self.compose(cam, frame, poses, contours) for cam in self.camera_names}
        t_composed = time.perf_counter()
        with self.server.atomic():
            for bone in dirty:
                if bone in poses:
                    g = gizmo_matrix(poses[bone], self.centres[bone])
                    self.gizmos[bone].wxyz = tuple(wxyz_from_matrix(g[:3, :3]))
                    self.gizmos[bone].position = tuple(g[:3, 3])
            for cam, rgb in images.items():
                self.image_handles[cam].image = rgb
            if streamed is not None:
                self._show_progress(run, streamed)
        t1 = time.perf_counter()
        self.metrics["overlay_ms"].append((t1 - t0) * 1e3)
        self.metrics.setdefault("push_compose_ms", []).append((t_composed - t0) * 1e3)
        for t_req in requests.values():
            self.metrics["gizmo_to_overlay_ms"].append((t1 - t_req) * 1e3)
            self.metrics.setdefault("gizmo_wait_ms", []).append((t0 - t_req) * 1e3)
        if streamed is not None and streamed is not run.last_pushed:
            run.last_pushed = streamed
            run.pushed += 1
            run.push_times.append(t1)

    def _show_progress(self, run: RunState, p: Progress) -> None:
        with self.lock:  # a finished run's last push must not overwrite its summary
            if self.run is not run:
                return
            self._show_progress_locked(run, p)

    def _show_progress_locked(self, run: RunState, p: Progress) -> None:
        if run.kind == "frame":
            fraction = 1.0 - np.exp(-p.iteration / 60.0)  # iterations are open-ended: an asymptotic bar
        else:
            fraction = (run.frames_done + 0.5) / max(run.frames_total, 1)
        self.g_progress.value = float(np.clip(100.0 * fraction, 0.0, 99.0))
        elapsed = time.perf_counter() - run.started
        self.g_run_info.content = (f"**{run.kind}** frame {run.frame} · iteration {p.iteration} · cost {p.cost:.4g} · "
                                   f"{p.stage} · {elapsed:.1f} s")

    # ------------------------------------------------------------------------------------------
    # Pose seeding
    # ------------------------------------------------------------------------------------------
    def _editable(self) -> bool:
        with self.lock:
            return self.run is None

    def on_gizmo(self, bone: str, wxyz, position, phase: str = "update") -> None:
        """A gizmo moved (the browser's drag, or a test driving the same callback)."""
        t = time.perf_counter()
        with self.lock:
            if self.run is not None:
                self._dirty_gizmos.add(bone)  # snap it back to the streamed pose
                self.request_render()
                return
            self.poses[bone] = pose_from_gizmo(wxyz, position, self.centres[bone])
            self.pose_source[bone] = "seed (unsaved)" if phase != "end" else "seed"
            self._gizmo_request.setdefault(bone, t)
            frame, pose = self.frame, self.poses[bone]
        self.request_render()
        if phase == "end":
            self.save_seed(frame, bone, pose)

    def save_seed(self, frame: int, bone: str, pose: Pose) -> None:
        """A manual pose: the seed of this frame and bone; an optimised pose there is dropped (same event)."""
        with self.db:
            st = self.study
            with st.transaction(f"manual pose {bone}", self.user) as tx:
                st.write_pose(tx, frame, bone, pose, "seed", source="viewer: manual")
                if tx.read("poses", (int(frame), bone, "optimised")) is not None:
                    tx.write("poses", (int(frame), bone, "optimised"), None)
                    tx.note(f"frame {frame} {bone} optimised pose replaced by the manual seed")
        with self.lock:
            if self.frame == frame:
                self.pose_source[bone] = "seed"
        self._refresh_frame_gui()

    def nudge(self, bone: str, dof: int, sign: int) -> None:
        if not self._editable():
            return
        step = float(self.g_step_mm.value if dof < 3 else self.g_step_deg.value) * sign
        with self.lock:
            pose = nudge_pose(self.poses[bone], self.centres[bone], self.view_rotation, dof, step)
            self.poses[bone] = pose
            self._dirty_gizmos.add(bone)
            frame = self.frame
        self.request_render()
        self.save_seed(frame, bone, pose)

    def copy_pose(self, bone: str, direction: int) -> None:
        if not self._editable():
            return
        src = self.frame + direction
        if not 0 <= src < self.n_frames:
            return self._notify_all("No such frame", f"frame {src} does not exist")
        with self.db:
            rec = self.study.pose(src, bone)
        if rec is None:
            return self._notify_all("Nothing to copy", f"frame {src} has no pose of {bone}")
        with self.lock:
            self.poses[bone] = rec.pose
            self._dirty_gizmos.add(bone)
            frame = self.frame
        self.request_render()
        self.save_seed(frame, bone, rec.pose)

    def reset_pose(self, bone: str) -> None:
        if not self._editable():
            return
        frame = self.frame
        with self.db:
            st = self.study
            with st.transaction(f"reset pose {bone}", self.user) as tx:
                for kind in ("seed", "optimised"):
                    if tx.read("poses", (frame, bone, kind)) is not None:
                        tx.write("poses", (frame, bone, kind), None)
                        tx.note(f"frame {frame} {bone} {kind} pose deleted (reset)")
                if tx.read("accepted", (frame, bone)) is not None:
                    tx.write("accepted", (frame, bone), None)
        self.show_frame(frame, force=True)

    def undo_redo(self, what: str, client=None) -> None:
        if not self._editable():
            return
        from sessions.store import StudyConflictError

        try:
            with self.db:
                ev = self.study.undo(self.user) if what == "undo" else self.study.redo(self.user)
        except StudyConflictError as exc:
            return self._notify(client, f"Cannot {what}", str(exc), error=True)
        self._notify(client, what.capitalize(), ev.summary if ev else f"nothing to {what}")
        self._caches_clear_contours()
        self.show_frame(self.frame, force=True)
        self.refresh_plots()

    def _caches_clear_contours(self) -> None:
        with self.lock:
            self.contours.clear()

    # ------------------------------------------------------------------------------------------
    # Camera
    # ------------------------------------------------------------------------------------------
    def xray_view(self, camera: str, client) -> None:
        """Put a browser camera at the X-ray source looking at the detector centre (matching field of view)."""
        if client is None:
            return
        det = self.detectors[camera]
        self.g_show_meshes.value = False  # the comparison view: the image and its overlay
        with client.atomic():
            client.camera.near, client.camera.far = 5.0, 1e5  # the scene is in mm
            client.camera.fov = det.view_fov_rad()
            client.camera.up_direction = tuple(-det.rotation[:, 1])
            client.camera.position = tuple(det.source)
            client.camera.look_at = tuple(det.centre)

    def free_view(self, client) -> None:
        if client is None:
            return
        det = self.detectors[self.camera_names[0]]
        with self.lock:
            centre = np.mean([gizmo_matrix(p, self.centres[b])[:3, 3] for b, p in self.poses.items()], axis=0)
        side = det.rotation[:, 0]
        self.g_show_meshes.value = True
        with client.atomic():
            client.camera.near, client.camera.far = 5.0, 1e5
            client.camera.fov = np.radians(50.0)
            client.camera.up_direction = tuple(-det.rotation[:, 1])
            client.camera.position = tuple(centre + 1400.0 * side - 500.0 * det.rotation[:, 2])
            client.camera.look_at = tuple((centre + det.centre) / 2.0)

    # ------------------------------------------------------------------------------------------
    # Contours
    # ------------------------------------------------------------------------------------------
    def _tool_changed(self) -> None:
        # gizmos sit on the image in the X-ray view and would catch the clicks meant for it
        self.g_show_gizmos.value = self.g_tool.value == "off"
        want = self.g_tool.value == "edit"
        if want and not self._drag_registered:
            for cam, h in self.image_handles.items():
                h.on_drag("left")(self._image_drag(cam))
            self._drag_registered = True
        elif not want and self._drag_registered:
            for h in self.image_handles.values():
                h.remove_drag_callback("all")
            self._drag_registered = False
        self._update_contour_info()

    def _contour_key(self, cam: str | None = None) -> tuple:
        return (self.frame, cam or self.g_contour_cam.value, self.g_contour_bone.value)

    def _update_contour_info(self) -> None:
        with self.lock:
            lines = self.contours.get(self._contour_key(), [])
        n = sum(len(p) for p in lines)
        self.g_contour_info.content = (f"{self.g_contour_bone.value} in {self.g_contour_cam.value}, frame {self.frame}: "
                                       f"{len(lines)} polyline(s), {n} point(s) · tool **{self.g_tool.value}**")

    def on_image_click(self, cam: str, ray_origin, ray_direction, shift: bool = False) -> None:
        tool = self.g_tool.value
        if tool == "off" or not self._editable():
            return
        uv = self.detectors[cam].ray_to_pixel(ray_origin, ray_direction)
        if uv is None:
            return
        c = self.cameras[cam]
        if not (-0.5 <= uv[0] <= c.width - 0.5 and -0.5 <= uv[1] <= c.height - 0.5):
            return
        if shift or tool == "delete":
            self.delete_contour_point(cam, uv)
        else:
            self.add_contour_point(cam, uv)

    def add_contour_point(self, cam: str, uv) -> None:
        with self.lock:
            key = self._contour_key(cam)
            lines = self.contours.setdefault(key, [])
            if not lines or self._new_polyline_pending:
                lines.append(np.zeros((0, 2)))
                self._new_polyline_pending = False
            lines[-1] = np.vstack([lines[-1], np.asarray(uv, float).reshape(1, 2)])
        self._save_contour(key)

    def _nearest_point(self, key, uv) -> tuple[int, int] | None:
        lines = self.contours.get(key, [])
        best, where = _CONTOUR_PICK_PX, None
        for i, p in enumerate(lines):
            if len(p):
                d = np.hypot(*(p - np.asarray(uv, float)).T)
                j = int(np.argmin(d))
                if d[j] < best:
                    best, where = float(d[j]), (i, j)
        return where

    def delete_contour_point(self, cam: str, uv) -> bool:
        with self.lock:
            key = self._contour_key(cam)
            where = self._nearest_point(key, uv)
            if where is None:
                return False
            i, j = where
            lines = self.contours[key]
            lines[i] = np.delete(lines[i], j, axis=0)
            self.contours[key] = [p for p in lines if len(p)]
        self._save_contour(key)
        return True

    def on_image_drag(self, cam: str, phase: str, uv) -> None:
        if not self._editable():
            return
        with self.lock:
            key = self._contour_key(cam)
            if phase == "start":
                where = self._nearest_point(key, uv) if uv is not None else None
                self._grab = None if where is None else {"key": key, "where": where, "moved": False}
                return
            grab = self._grab
            if grab is None or grab["key"] != key:
                return
            if uv is not None:
                i, j = grab["where"]
                self.contours[key][i][j] = np.asarray(uv, float)
                grab["moved"] = True
            if phase == "end":
                self._grab = None
        self.request_render()
        if phase == "end" and grab["moved"]:
            self._save_contour(key)

    def new_polyline(self) -> None:
        self._new_polyline_pending = True

    def clear_contour(self) -> None:
        if not self._editable():
            return
        with self.lock:
            key = self._contour_key()
            self.contours[key] = []
        self._save_contour(key)

    def _save_contour(self, key) -> None:
        frame, cam, bone = key
        with self.lock:
            lines = [p.copy() for p in self.contours.get(key, []) if len(p)]
        with self.db:
            self.study.set_contour(frame, cam, bone, lines, who=self.user)
        self.request_render()
        self._update_contour_info()

    # ------------------------------------------------------------------------------------------
    # Acceptance
    # ------------------------------------------------------------------------------------------
    def toggle_accept(self, bone: str, client=None) -> None:
        if not self._editable():
            return
        from sessions.store import StudyError

        frame = self.frame
        try:
            with self.db:
                accepted = frame in self.study.accepted_frames(bone)
                self.study.accept(frame, bone, who=self.user, accept=not accepted)
        except StudyError as exc:
            return self._notify(client, "Cannot accept", str(exc), error=True)
        self._refresh_frame_gui()
        self.refresh_plots()

    def accept_all(self, client=None) -> None:
        if not self._editable():
            return
        from sessions.store import StudyError

        with self.db:
            bones = [b for b in self.bones if self.study.pose(self.frame, b) is not None]
            try:
                for b in bones:
                    self.study.accept(self.frame, b, who=self.user)
            except StudyError as exc:
                return self._notify(client, "Cannot accept", str(exc), error=True)
        self._refresh_frame_gui()
        self.refresh_plots()

    # ------------------------------------------------------------------------------------------
    # Optimisation
    # ------------------------------------------------------------------------------------------
    def _set_editing_enabled(self, enabled: bool) -> None:
        # (viser's button groups cannot be disabled: their callbacks check _editable() instead)
        for h in (self.g_frame, self.g_optimise, self.g_reset, self.g_accept_all, *self.g_accept.values()):
            h.disabled = not enabled
        self.g_cancel.disabled = enabled

    def start_run(self, kind: str, client=None) -> RunState | None:
        """Start "frame" (optimise this frame), "forward" / "backward" (track) or "shape" (reconstruct
        the ticked bones' shape from the accepted frames) in a worker thread."""
        bones = [b for b in self.bones if self.g_opt_bones[b].value][:2]
        if not bones:
            self._notify(client, "Nothing to optimise", "tick one or two bones to optimise", error=True)
            return None
        with self.lock:
            if self.run is not None:
                self._notify(client, "Busy", "an optimisation is running; cancel it first", error=True)
                return None
            frame = self.frame
            if kind == "forward":
                frames = list(range(frame + 1, self.n_frames))
            elif kind == "backward":
                frames = list(range(frame - 1, -1, -1))
            elif kind == "shape":
                with self.db:
                    accepted = [set(self.study.accepted_frames(b)) for b in bones]
                frames = sorted(set.intersection(*accepted))
                if not frames:
                    self._notify(client, "No accepted frames", f"accept frames of {' and '.join(bones)} first: only "
                                 "accepted frames feed shape reconstruction", error=True)
                    return None
                frame = frames[0]  # shape iterations stream the first accepted frame's poses
                self.frame = frame
            else:
                frames = [frame]
            if not frames:
                self._notify(client, "Nothing to track", f"no frames {kind} of frame {frame}")
                return None
            run = RunState(kind, frame, bones, CancelToken(), {b: self.poses[b] for b in bones},
                           frames_total=len(frames), options=self.registration_options())
            worker = threading.Thread(target=self._worker, args=(run, frames), name="fluorokin-optimise",
                                      daemon=True)
            # started before it is published: whoever sees ``self.run`` can join the thread. The worker's
            # bookkeeping (_finish_run) takes this lock, so it cannot overtake the lines below.
            worker.start()
            self._worker_thread = worker
            self.run = run
            self._set_editing_enabled(False)
            self.g_progress.value = 0.0
            self.g_progress.animated = True
            self.g_run_info.content = f"starting {kind} ..."
        return run

    def registration_options(self):
        """The engine's settings for the next run (its defaults, with the chosen starts)."""
        from recon.register import RegistrationOptions

        return RegistrationOptions(starts=str(self.g_starts.value))

    def cancel_run(self) -> None:
        with self.lock:
            run = self.run
            if run is None:
                return
            run.cancel_requested_at = time.perf_counter()
        run.cancel.cancel()

    def _progress_callback(self, run: RunState):
        def callback(p: Progress) -> None:
            with self.lock:
                run.latest = p
                run.reports += 1
                run.costs.append(float(p.cost))
                run.stages.append(p.stage)
            self._wake.set()
        return callback

    def _worker(self, run: RunState, frames: list[int]) -> None:
        from recon.register import register_frame

        meshes = {b: self.meshes[b] for b in run.bones}
        try:
            if run.kind == "frame":
                views = [self.evidence(c, run.frame, run.bones)[0] for c in self.camera_names]
                used = any(self.evidence(c, run.frame, run.bones)[1] for c in self.camera_names)
                run.score_before = self.edge_score(run.frame, run.init_poses, run.bones)
                result = register_frame(meshes, views, dict(run.init_poses), options=run.options,
                                        callback=self._progress_callback(run), cancel=run.cancel)
                run.result = result
                run.score_after = self.edge_score(run.frame, result.poses, run.bones)
                self._store_result(run.frame, result, used)
                run.frames_done = 1
            elif run.kind == "shape":
                self._reconstruct(run, frames)
            else:
                self._track(run, frames, meshes)
            run.outcome = "done"
        except Cancelled:
            run.outcome = "cancelled"
        except Exception as exc:  # report, never kill the app
            run.outcome = "failed"
            run.message = f"{type(exc).__name__}: {exc}"
            log.error("optimisation failed: %s", traceback.format_exc())
        finally:
            run.finished_at = time.perf_counter()
            self._finish_run(run)

    def _reconstruct(self, run: RunState, frames: list[int]) -> None:
        """Shape + pose of the run's bones over the accepted frames (:func:`sessions.reconstruction.reconstruct_study`).

        The accepted poses were registered with the current models, so the engine starts from
        them (no first pose-only pass); its iterations stream the first accepted frame's poses.
        The meshes are stored only when the whole run finished (a cancel stores nothing).
        """
        from sessions.reconstruction import reconstruct_study

        def evidence(camera: str, frame: int):
            return self.evidence(camera, frame, run.bones)

        run.result = reconstruct_study(self.study, run.bones, str(self.g_shape_method.value), evidence=evidence,
                                       callback=self._progress_callback(run), cancel=run.cancel, who=self.user,
                                       stage1=False, lock=self.db)
        run.frames_done = len(frames)
        self._refresh_reference_choices()

    def _track(self, run: RunState, frames: list[int], meshes: dict) -> None:
        """Track from the shown frame's poses (an anchor: not re-registered) through ``frames``, via
        :func:`sessions.tracking.track_study` (accepted frames are carried on, results stored and
        flagged there); this adds the slider, the live poses and the status strip."""
        from sessions.tracking import study_seeds, track_study

        predict = str(self.g_predict.value)
        seeds = {int(run.frame): dict(run.init_poses)}
        spline_seeds = None
        if predict == "spline":
            with self.db:
                spline_seeds = {**study_seeds(self.study, run.bones), **seeds}

        def before_frame(frame: int) -> None:
            with self.lock:
                run.frame = frame
                run.latest = None
                self.frame = frame
                self._load_contours(frame)
            self._set_slider(frame)

        def on_frame(frame: int, result) -> None:
            with self.lock:
                run.frames_done += 1
                for b in run.bones:
                    self.poses[b] = result.poses[b]
                    self.pose_source[b] = "optimised"
                self._dirty_gizmos |= set(run.bones)
            run.result = result
            self.g_strip.content = self._strip_html(self._status())

        tracked = track_study(self.study, bones=run.bones, frames=frames, seeds=seeds, spline_seeds=spline_seeds,
                              predict=predict, options=run.options, fallback=None, meshes=meshes,
                              evidence=lambda c, f: self.evidence(c, f, run.bones), lock=self.db, who=self.user,
                              source="viewer: optimise", settings={"starts": str(self.g_starts.value)},
                              before_frame=before_frame, on_frame=on_frame, callback=self._progress_callback(run),
                              cancel=run.cancel)
        if tracked.cancelled:
            raise Cancelled("tracking cancelled", tracked.results)

    def _store_result(self, frame: int, result, used_contours: bool) -> None:
        from sessions.tracking import store_result

        with self.db:
            store_result(self.study, frame, result, who=self.user, source="viewer: optimise",
                         settings={"starts": str(self.g_starts.value)}, used_contours=used_contours)

    def _finish_run(self, run: RunState) -> None:
        with self.lock:
            self.run = None
            self.last_run = run
            if run.outcome == "cancelled":
                if run.cancel_requested_at is not None:
                    self.metrics["cancel_ms"].append((run.finished_at - run.cancel_requested_at) * 1e3)
                frame = run.frame
            else:
                frame = run.frame
            if len(run.push_times) > 2:
                span = run.push_times[-1] - run.push_times[0]
                if span > 0:
                    self.metrics["stream_hz"].append((len(run.push_times) - 1) / span)
        self._set_editing_enabled(True)
        self.g_progress.animated = False
        self.g_progress.value = 100.0 if run.outcome == "done" else 0.0
        elapsed = run.finished_at - run.started
        text = f"**{run.outcome}** ({run.kind}, {elapsed:.1f} s, {run.reports} iterations, {run.pushed} updates pushed)"
        if run.kind == "shape" and run.outcome == "done":
            rec = run.result
            text += (f" · {len(rec.frames)} accepted frames · final cost {rec.result.cost:.4g} · stored "
                     + ", ".join(f"{b} mesh #{m}" for b, m in rec.mesh_ids.items()))
        elif run.result is not None and run.outcome == "done":
            text += f" · final cost {run.result.cost:.4g}"
            if run.score_before is not None:
                text += f" · edge distance {run.score_before:.2f} → {run.score_after:.2f} px"
            flags = [f for f in run.result.flags if f not in _INFO_FLAGS]
            if flags:
                text += f" · flagged: {', '.join(flags)}"
        if run.outcome == "cancelled" and run.cancel_requested_at is not None:
            text += f" · stopped {1e3 * (run.finished_at - run.cancel_requested_at):.0f} ms after Cancel; nothing saved"
            text += " for this frame" if run.kind != "frame" else ""
        if run.message:
            text += f" · {run.message}"
        self.g_run_info.content = text
        self.show_frame(frame, force=True)
        self.refresh_plots()

    def wait_for_run(self, timeout: float = 60.0) -> RunState | None:
        """Block until the current run (and its bookkeeping) has finished; returns it."""
        thread = getattr(self, "_worker_thread", None)
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                raise TimeoutError("the optimisation did not finish in time")
        return self.last_run

    # ------------------------------------------------------------------------------------------
    # Review
    # ------------------------------------------------------------------------------------------
    def _reference_choices(self, bone: str) -> list[str]:
        out = []
        if (self.study.folder / "evaluation" / f"{bone}_true.ply").is_file():
            out.append("truth")
        with self.db:
            out += [f"mesh #{m['id']} ({m['role']})" for m in self.study.meshes(bone)]
        return out

    def _shape_choices(self, bone: str) -> list[str]:
        with self.db:
            return ["model"] + [f"mesh #{m['id']} ({m['role']})" for m in self.study.meshes(bone)]

    def _refresh_reference_choices(self) -> None:
        bone = self.g_dist_bone.value
        choices = self._reference_choices(bone) or ["none"]
        self.g_dist_ref.options = tuple(choices)
        self.g_dist_ref.value = choices[0]
        shapes = self._shape_choices(bone)
        self.g_dist_shape.options = tuple(shapes)
        self.g_dist_shape.value = shapes[-1]  # the newest reconstruction, else the model

    def _reference_mesh(self, bone: str, choice: str):
        from sessions.models import load_mesh

        if choice == "truth":
            return load_mesh(self.study.folder / "evaluation" / f"{bone}_true.ply", kind="other")
        if choice.startswith("mesh #"):
            mid = int(choice.split("#", 1)[1].split()[0])
            with self.db:
                rows = [m for m in self.study.meshes() if m["id"] == mid]
            if rows:
                return load_mesh(self.study.folder / rows[0]["path"], kind="other")
        return None

    def distance_map(self, bone: str, choice: str, shape: str = "model", superimpose: bool = False) -> dict | None:
        """Signed distance (mm, + outside) of every vertex of ``shape`` (the model, or a stored mesh
        "mesh #id ...") to the reference surface ``choice``; stats. ``superimpose``: when both
        meshes have the same vertex count (SSM order), first the rigid superimposition on
        corresponding vertices (eq. 19's), so that the map shows shape, not placement."""
        from recon.shape_data import apply_transform, similarity_transform
        from recon.surface_distance import point_to_surface

        ref = self._reference_mesh(bone, choice)
        mesh = self.meshes[bone] if shape == "model" else self._reference_mesh(bone, shape)
        if ref is None or mesh is None:
            return None
        vertices = mesh.vertices
        superimposed = bool(superimpose) and len(vertices) == len(ref.vertices)
        if superimposed:
            vertices = apply_transform(similarity_transform(vertices, ref.vertices), vertices)
        d = point_to_surface(vertices, ref.vertices, ref.faces)
        a = np.abs(d)
        return {"values": d, "min": float(d.min()), "mean": float(a.mean()), "max": float(d.max()),
                "rms": float(np.sqrt(np.mean(d ** 2))), "reference": choice, "shape": shape,
                "superimposed": superimposed, "mesh": mesh}

    def show_distance_map(self, bone: str, choice: str, client=None, *, shape: str = "model",
                          superimpose: bool = False) -> dict | None:
        import trimesh

        dm = self.distance_map(bone, choice, shape, superimpose)
        if dm is None:
            self._notify(client, "No reference", f"{bone} has no reference mesh to compare with", error=True)
            return None
        colours, limit = diverging_colours(dm["values"])
        mesh = dm.pop("mesh")  # drawn where the model is (same model frame), coloured by its distances
        tm = trimesh.Trimesh(mesh.vertices - self.centres[bone], mesh.faces, process=False)
        tm.visual.vertex_colors = np.c_[colours, np.full(len(colours), 255, np.uint8)]
        if bone in self.distance_handles:
            self.distance_handles[bone].remove()
        self.distance_handles[bone] = self.server.scene.add_mesh_trimesh(f"/bones/{bone}/distance", tm)
        dm["visible"] = True
        dm["limit"] = limit
        self._distance[bone] = dm
        self._update_visibility()
        how = ", superimposed" if dm["superimposed"] else ""
        self.g_dist_bar.content = colour_bar_html(limit, f"{bone} {shape} vs {choice}{how}: signed distance (mm, + outside)")
        self.g_dist_stats.content = (f"min **{dm['min']:.2f}** · mean |d| **{dm['mean']:.2f}** · max **{dm['max']:.2f}** mm "
                                     f"· rms {dm['rms']:.2f} mm · {len(dm['values'])} vertices")
        return dm

    def hide_distance_map(self, bone: str) -> None:
        if bone in self._distance:
            self._distance[bone]["visible"] = False
        self._update_visibility()

    def kinematics_series(self) -> dict:
        from sessions.exports import knee_kinematics, select_poses

        with self.db:
            sel = select_poses(self.study, accepted_only=False)
            knee = knee_kinematics(self.study, sel)
            acc = {b: set(self.study.accepted_frames(b)) for b in self.bones}
            recs = self.study.pose_records(kind="optimised")
        return {"knee": knee, "accepted": acc, "optimised": recs}

    def refresh_plots(self) -> None:
        import plotly.graph_objects as go

        from recon.kinematics import JOINT_FIELDS

        data = self.kinematics_series()
        knee = data["knee"]
        frames = knee["frames"]
        both = set.intersection(*[data["accepted"].get(b, set()) for b in ("femur", "tibia")]) \
            if all(b in data["accepted"] for b in ("femur", "tibia")) else set()
        layout = dict(margin=dict(l=40, r=10, t=30, b=35), height=260, legend=dict(orientation="h", y=-0.25),
                      xaxis_title="frame")

        def figure(cols, title, unit):
            fig = go.Figure()
            for c in cols:
                fig.add_trace(go.Scatter(x=frames, y=knee["values"][:, c] if len(frames) else [], mode="lines",
                                         name=JOINT_FIELDS[c]))
                mark = [i for i, f in enumerate(frames) if int(f) in both]
                if mark:
                    fig.add_trace(go.Scatter(x=frames[mark], y=knee["values"][mark, c], mode="markers",
                                             marker=dict(size=7, symbol="circle-open", color="green"),
                                             name="accepted", showlegend=c == cols[0]))
            fig.update_layout(title=title, yaxis_title=unit, **layout)
            return fig

        self.g_plot_angles.figure = figure([0, 1, 2], "angles", "deg")
        self.g_plot_trans.figure = figure([3, 4, 5], "translations", "mm")
        fig = go.Figure()
        for bone in self.bones:
            recs = [r for r in data["optimised"] if r.bone == bone]
            if not recs:
                continue
            fig.add_trace(go.Scatter(x=[r.frame for r in recs], y=[r.cost for r in recs], mode="lines+markers",
                                     name=f"{bone} cost"))
            unc = []
            for r in recs:
                std = (r.uncertainty or {}).get("std_jts") or {}
                vals = [float(std[k]) for k in ("x_mm", "y_mm") if std.get(k) is not None]
                unc.append(float(np.nanmax(vals)) if vals and np.isfinite(vals).any() else np.nan)
            fig.add_trace(go.Scatter(x=[r.frame for r in recs], y=unc, mode="lines", yaxis="y2",
                                     line=dict(dash="dot"), name=f"{bone} in-plane σ (mm)"))
        fig.update_layout(title="cost and uncertainty per frame", yaxis_title="cost",
                          yaxis2=dict(overlaying="y", side="right", title="σ mm"), **layout)
        self.g_plot_cost.figure = fig

    # ------------------------------------------------------------------------------------------
    # Export and import
    # ------------------------------------------------------------------------------------------
    def export_bytes(self, what: str) -> tuple[str, bytes, dict]:
        """Run the CLI's export for ``what`` (csv, json, tra, jts, mesh) into memory: (filename, content, info)."""
        from sessions.exports import export, export_mesh

        accepted_only = bool(self.g_accepted_only.value)
        bone = self.g_export_bone.value
        stem = "".join(ch if ch.isalnum() or ch in "-_" else "_" for ch in self.study.name)
        with tempfile.TemporaryDirectory(prefix="fluorokin-export-") as tmp:
            if what == "mesh":
                path = Path(tmp) / f"{stem}_{bone}.ply"
                ref = "truth" if (self.study.folder / "evaluation" / f"{bone}_true.ply").is_file() else None
                with self.db:
                    info = export_mesh(self.study, path, bone=bone, reference=ref)
            else:
                path = Path(tmp) / (f"{stem}_{bone}.jts" if what == "jts" else f"{stem}.{what}")
                kw = {"accepted_only": accepted_only}
                if what == "jts":
                    kw["bone"] = bone
                with self.db:
                    info = export(self.study, what, path, **kw)
            return path.name, path.read_bytes(), info

    def download(self, what: str, client) -> None:
        from sessions.store import StudyError

        try:
            name, content, info = self.export_bytes(what)
        except StudyError as exc:
            return self._notify(client, f"Cannot export {what}", str(exc), error=True)
        self.g_export_info.content = f"exported **{name}** ({len(content)} bytes): {info}"
        if client is not None:
            client.send_file_download(name, content, save_immediately=True)

    def upload_poses(self, name: str, content: bytes, client=None) -> dict | None:
        from sessions.imports import import_poses
        from sessions.store import StudyError

        try:
            suffix = check_upload(name, content)
        except UploadError as exc:
            self._notify(client, "Upload refused", str(exc), error=True)
            return None
        bone = self.g_export_bone.value
        with tempfile.TemporaryDirectory(prefix="fluorokin-upload-") as tmp:
            path = Path(tmp) / f"upload{suffix}"
            path.write_bytes(content)
            try:
                with self.db:
                    info = import_poses(self.study, bone, path, self.camera_names[0], kind="seed", who=self.user)
            except StudyError as exc:
                self._notify(client, "Upload not imported", str(exc), error=True)
                return None
        self._notify(client, "Poses imported", f"{bone}: {len(info['frames'])} seed pose(s) from {name}")
        self.show_frame(self.frame, force=True)
        return info

    # ------------------------------------------------------------------------------------------
    # Misc
    # ------------------------------------------------------------------------------------------
    def _notify(self, client, title: str, body: str, error: bool = False) -> None:
        log.info("%s: %s", title, body)
        if client is not None:
            try:
                client.add_notification(title, body, auto_close_seconds=6.0, color="red" if error else None)
            except Exception:  # a closed tab
                pass

    def _notify_all(self, title: str, body: str) -> None:
        for client in self.server.get_clients().values():
            self._notify(client, title, body)

    @property
    def url(self) -> str:
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"http://{host}:{self.server.get_port()}"

    def stop(self) -> None:
        self._stopped = True
        self._wake.set()
        with self.lock:
            run = self.run
        if run is not None:
            run.cancel.cancel()
        thread = getattr(self, "_worker_thread", None)
        if thread is not None:
            thread.join(30)
        self._render_thread.join(5)
        self.server.stop()
        with self.db:
            self.study.close()
