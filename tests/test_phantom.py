"""The procedural knee phantom (recon.phantom) and the README figure made from it (sessions.figures).

No network, no bone population: the phantom is our own geometry.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.motion import deep_knee_bend
from recon.overlay import BONE_COLOURS
from recon.phantom import PHANTOM_BONES, phantom_knee, phantom_knee_meshes
from recon.render import occluding_contour, silhouette_mask
from recon.synth import FluoroscopeSettings, fluoroscope_cameras, synth_bone, synthesize_knee
from sessions.figures import README_FIGURE, readme_figure

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def knee():
    return phantom_knee()


@pytest.fixture(scope="module")
def frame60(knee):
    """A 320x240 sagittal frame of the phantom at 60 deg flexion (default settings), with its poses."""
    camera = fluoroscope_cameras(1, FluoroscopeSettings(width=320, height=240))[0]
    motion = deep_knee_bend(knee, 3)  # 0, 60, 120 deg
    assert motion.flexion_deg[1] == pytest.approx(60.0)
    poses = motion.poses(1)
    bones = {name: synth_bone(mesh) for name, mesh in knee.meshes().items()}
    return camera, poses, synthesize_knee(knee, bones, poses, camera, rng=0)


def _extent(v, axis):
    return float(v[:, axis].max() - v[:, axis].min())


# -- meshes --------------------------------------------------------------------------------------


def test_bones_are_closed_outward_and_of_adult_size(knee):
    meshes = knee.meshes()
    assert tuple(meshes) == PHANTOM_BONES
    for name, mesh in meshes.items():
        assert mesh.is_closed, name
        assert mesh.volume_mm3 > 0, name  # outward winding
        assert 3000 <= mesh.n_faces <= 10000, (name, mesh.n_faces)
        assert mesh.n_vertices - len(mesh.edges) + mesh.n_faces == 2, name  # one genus-0 surface
    f, t, b = (meshes[k].vertices for k in PHANTOM_BONES)
    # Femur: truncated 200 mm up the shaft; 70-90 mm across the epicondyles; condyles 50-70 mm deep.
    assert f[:, 1].max() > 190 and -35 < f[:, 1].min() < -20
    assert 70 < knee.epicondylar_width_mm < 90
    distal = f[f[:, 1] < 15]
    assert 70 < _extent(distal, 2) < 90 and 50 < _extent(distal, 0) < 70
    shaft = f[np.abs(f[:, 1] - 150) < 10]
    assert 22 < _extent(shaft, 0) < 34
    # Tibia: plateau about 75 x 47 mm, shaft 200 mm.
    plateau = t[t[:, 1] > -15]
    assert 65 < _extent(plateau, 2) < 85 and 40 < _extent(plateau, 0) < 56
    assert t[:, 1].min() < -190
    # Fibula: lateral (z is lateral for a right knee), posterior, its head below the plateau.
    assert b[:, 2].mean() > 15 and b[:, 0].mean() < -5 and -30 < b[:, 1].max() < -10
    assert 200_000 < meshes["femur"].volume_mm3 < 320_000


def test_left_phantom_is_the_mirror_image():
    right = phantom_knee_meshes(grid_mm=2.5, target_faces=3000)
    left = phantom_knee_meshes("left", grid_mm=2.5, target_faces=3000)
    for name in PHANTOM_BONES:
        assert left[name].is_closed and left[name].volume_mm3 > 0
        assert np.allclose(left[name].vertices, right[name].vertices * [1.0, 1.0, -1.0], atol=1e-6)
    assert left["fibula"].vertices[:, 2].mean() < -15  # lateral is -z on a left knee
    with pytest.raises(ValueError):
        phantom_knee_meshes("up")
    with pytest.raises(ValueError):
        phantom_knee_meshes(grid_mm=0.1)


# -- the knee ------------------------------------------------------------------------------------


def test_phantom_knee_frames_and_seating(knee):
    lm = knee.landmarks_mm
    lat, med = lm["femur/lateral_epicondyle"], lm["femur/medial_epicondyle"]
    assert np.allclose(0.5 * (lat + med), 0.0, atol=1e-9)  # femur origin: the epicondyle midpoint
    assert lat[2] > 35 and med[2] < -35 and abs(lat[0]) < 1e-9 and abs(lat[1]) < 2
    hip = lm["femur/hip_centre"]
    assert np.allclose(hip[[0, 2]], 0.0, atol=1e-9) and hip[1] > 400  # y is the mechanical axis
    assert np.allclose(knee.tibia.vertices[knee.tibia_articular].mean(axis=0), 0.0, atol=1e-9)
    ankle = lm["tibia/ankle_centre"]
    assert np.allclose(ankle[[0, 2]], 0.0, atol=1e-9) and ankle[1] < -350
    assert lm["tibia/lateral_condyle"][2] > 30 and lm["tibia/medial_condyle"][2] < -30
    # Seated on both compartments with the cartilage gap, a near-neutral joint.
    assert knee.contact.medial_gap_mm == pytest.approx(4.0, abs=0.05)
    assert knee.contact.lateral_gap_mm == pytest.approx(4.0, abs=0.05)
    assert abs(knee.neutral.adduction_deg) < 5
    assert 20 < knee.neutral.femur_origin_in_tibia_mm[1] < 40
    # Flexed, the femur still rests on the plateau (the notch clears the eminence).
    for flexion in (60.0, 120.0):
        contact = knee.measure_contact(knee.joint_pose(flexion))
        assert contact.medial_gap_mm == pytest.approx(4.0, abs=0.1), flexion
        assert contact.lateral_gap_mm == pytest.approx(4.0, abs=0.1), flexion
        assert contact.min_gap_mm > 1.0, flexion


# -- a synthetic frame ---------------------------------------------------------------------------


def test_sagittal_frame_shows_dark_bone_in_lighter_soft_tissue(knee, frame60):
    camera, poses, out = frame60
    img = out.image.astype(float)
    bone = np.zeros(img.shape, bool)
    for name, mesh in knee.meshes().items():
        bone |= silhouette_mask(mesh, poses[name], camera)
    kernel = np.ones((7, 7), np.uint8)
    bone_core = cv2.erode(bone.astype(np.uint8), kernel) > 0
    soft_only = (out.path_lengths_mm["soft_tissue"] > 20) & ~(cv2.dilate(bone.astype(np.uint8), kernel) > 0)
    air = out.path_lengths_mm["soft_tissue"] == 0
    assert bone_core.sum() > 5000 and soft_only.sum() > 2000 and air.sum() > 1000
    assert img[bone_core].mean() < img[soft_only].mean() - 20
    assert img[soft_only].mean() < img[air].mean() - 10


def test_femur_contour_has_a_double_condyle_outline(knee, frame60):
    camera, poses, _ = frame60
    femur = knee.femur
    contour = occluding_contour(femur, poses["femur"], camera)
    edges = contour.edges
    # More than one closed curve: a single simple outline has as many edges as vertices.
    assert len(edges) - len(np.unique(edges)) + 1 > 1
    # Contour edges that lie inside the filled silhouette (not on its boundary): internal outlines.
    inside = cv2.erode(silhouette_mask(femur, poses["femur"], camera).astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    mid = contour.points_px.mean(axis=1)
    ij = np.clip(np.round(mid).astype(int), 0, [camera.width - 1, camera.height - 1])
    internal = inside[ij[:, 1], ij[:, 0]]
    length = np.linalg.norm(contour.points_px[:, 1] - contour.points_px[:, 0], axis=1)
    where = femur.vertices[edges].mean(axis=1)
    distal = where[:, 1] < 25
    condyle = internal & distal & (np.abs(where[:, 2]) > 12)  # the second condyle's outline
    notch = internal & distal & (np.abs(where[:, 2]) <= 12)   # the notch roof (Blumensaat's line)
    assert length[condyle].sum() > 40
    assert length[notch].sum() > 40


# -- the README figure ---------------------------------------------------------------------------


def test_readme_figure_is_the_frame_beside_its_overlay(knee):
    rgb = readme_figure(width=160, height=120, knee=knee)
    assert rgb.shape == (120, 320, 3) and rgb.dtype == np.uint8
    left, right = rgb[:, :160].astype(int), rgb[:, 160:].astype(int)
    assert np.all(left[..., 0] == left[..., 1]) and np.all(left[..., 1] == left[..., 2])  # grey frame
    for bone in ("femur", "tibia"):
        colour = np.array(BONE_COLOURS[bone])
        assert np.any(np.all(np.abs(right - colour) < 40, axis=-1)), bone


def test_committed_readme_figure_is_small_and_sized():
    path = REPO / README_FIGURE
    assert path.is_file(), f"regenerate it: python -m sessions.figures -> {path}"
    assert path.stat().st_size < 400_000
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert image is not None and image.shape == (480, 1280, 3)
