"""Synthetic fluoroscopy: image physics on analytic shapes, and written studies from the bone population.

Tests marked ``network`` use the articulated-ssm wheel (cached in assets/cache/ after one download).
"""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest
import trimesh

from recon.camera import Distortion
from recon.mesh import SurfaceMesh
from recon.render import occluding_contour, silhouette_mask, thickness_image
from recon.synth import (
    BeadGridSettings, Capsule, FluoroscopeSettings, SynthBone, SynthSettings, attenuation_image, bead_grid,
    bead_path_length, cancellous_core, capsule_path_length, expose, flat_image, fluoroscope_cameras, pixel_rays,
    synth_bone, synthesize, synthesize_knee,
)

W, H = 256, 192
QUIET = SynthSettings(soft_tissue=None, photons_per_pixel=0.0, blur_sigma_px=0.0, edge_enhancement=0.0)


def _mesh(tm, name):
    return SurfaceMesh(np.asarray(tm.vertices), np.asarray(tm.faces), name=name)


@pytest.fixture(scope="module")
def camera():
    # 1000 mm principal distance, 0.4 mm pixels at 256 px wide -> f = 2500 px.
    return fluoroscope_cameras(1, FluoroscopeSettings(width=W, height=H, detector_width_mm=102.4))[0]


@pytest.fixture(scope="module")
def sphere():
    return _mesh(trimesh.creation.icosphere(subdivisions=4, radius=20.0), "sphere r20")


def _at(z):
    m = np.eye(4)
    m[2, 3] = z
    return m


# -- image physics --------------------------------------------------------------------------------


def test_beer_lambert_is_monotonic_in_thickness(camera, sphere):
    bone = synth_bone(sphere, QUIET, long_axis_distance_mm=np.zeros(sphere.n_vertices))
    out = synthesize([(bone, _at(800.0))], camera, QUIET)
    outer = thickness_image(sphere, _at(800.0), camera)
    inside = outer > 0.5
    # Transmission exp(-A) falls strictly with the attenuation, and the attenuation with the path.
    order = np.argsort(out.attenuation[inside])
    assert np.all(np.diff(out.transmission[inside][order]) <= 1e-7)
    assert np.allclose(out.transmission, np.exp(-out.attenuation), atol=1e-6)
    # The displayed image: bone DARK, background bright; darker where the path is longer.
    img = out.image.astype(float)
    assert img[~(outer > 0)].mean() > img[inside].mean() + 10
    centre, rim = outer > 0.9 * outer.max(), inside & (outer < 0.3 * outer.max())
    assert img[centre].mean() < img[rim].mean()
    disp = img[inside][order]
    assert np.all(np.diff(disp) <= 0)  # non-increasing


def test_attenuation_is_the_sum_over_materials(camera, sphere):
    t_mm = 2.0
    core = cancellous_core(sphere, t_mm)
    s = QUIET
    att, paths = attenuation_image([(SynthBone("ball", sphere, core), _at(800.0))], camera, s)
    j, i = (H - 1) // 2, (W - 1) // 2  # the principal point: the ray through the centre
    assert paths["cortical"][j, i] == pytest.approx(2 * t_mm, abs=0.1)
    assert paths["cancellous"][j, i] == pytest.approx(2 * (20.0 - t_mm), abs=0.2)
    expected = s.mu_cortical_per_mm * 2 * t_mm + s.mu_cancellous_per_mm * 2 * (20.0 - t_mm)
    assert att[j, i] == pytest.approx(expected, rel=0.01)
    # Cortical bone attenuates most, then cancellous bone, then soft tissue.
    assert s.mu_cortical_per_mm > 2 * s.mu_cancellous_per_mm > s.mu_cancellous_per_mm > s.mu_soft_tissue_per_mm


def test_cortical_core_lies_inside_and_keeps_its_orientation(sphere):
    core = cancellous_core(sphere, 2.0)
    r = np.linalg.norm(core.vertices, axis=1)
    assert np.allclose(r, 18.0, atol=0.05)
    assert 0 < core.volume_mm3 < sphere.volume_mm3
    n0, n1 = sphere.face_normals, core.face_normals
    assert np.all(np.einsum("ij,ij->i", n0, n1) > 0.9)


def test_thin_parts_keep_a_core():
    # A 6 mm thick slab: a 3 mm cortex would eat it; the core keeps about a third of the thickness.
    slab = _mesh(trimesh.creation.box(extents=[60.0, 40.0, 6.0]), "slab")
    core = cancellous_core(slab, 3.0)
    assert core.volume_mm3 > 0
    assert np.ptp(core.vertices[:, 2]) > 1.5


def test_quantum_noise_is_poisson_at_the_set_photon_count():
    n0 = 5000.0
    settings = replace(QUIET, photons_per_pixel=n0)
    att = np.full((200, 200), 1.0, np.float32)
    out = expose(att, settings, rng=np.random.default_rng(1))
    counts = out.counts.astype(float)
    lam = n0 * np.exp(-1.0)
    assert counts.mean() == pytest.approx(lam, rel=0.005)
    assert counts.var() == pytest.approx(lam, rel=0.05)       # Poisson: variance = mean
    assert np.all(counts == np.round(counts))                  # whole photons
    # Deterministic for a seed; different seeds give different noise.
    again = expose(att, settings, rng=np.random.default_rng(1))
    assert np.array_equal(out.image, again.image)
    other = expose(att, settings, rng=np.random.default_rng(2))
    assert not np.array_equal(out.counts, other.counts)
    # No noise when photons_per_pixel is 0.
    assert expose(att, QUIET).counts is None


def test_blur_is_a_gaussian_of_the_set_width():
    att = np.zeros((101, 101), np.float32)
    att[:, 50:] = 2.0  # a step edge
    sharp = expose(att, QUIET).transmission
    assert len(np.unique(sharp)) == 2
    blurred = expose(att, replace(QUIET, blur_sigma_px=1.5)).transmission[50]
    profile = (blurred - blurred.min()) / np.ptp(blurred)
    # 1 - Phi(x / sigma) for a step at 49.5: the 16 %-84 % rise spans 2 sigma.
    x16, x84 = np.interp([0.84, 0.16], profile[::-1], np.arange(101)[::-1])
    assert abs(x16 - x84) == pytest.approx(3.0, abs=0.35)


def test_flat_mode_is_two_level_before_any_blur(camera, sphere):
    flat = replace(QUIET, flat=True, blur_sigma_px=2.0, photons_per_pixel=1000.0)  # flat ignores both
    out = synthesize([(synth_bone(sphere, flat), _at(800.0))], camera, flat)
    values = np.unique(out.image)
    assert len(values) == 2
    mask = silhouette_mask(sphere, _at(800.0), camera)
    assert np.array_equal(out.image == values.min(), mask)  # bone dark, sharp silhouette
    assert values.min() == round(flat.flat_bone_level * 255) and values.max() == round(flat.flat_background_level * 255)
    assert flat_image([(sphere, _at(800.0))], camera, flat).image.tobytes() == out.image.tobytes()


def test_sixteen_bit_output(camera, sphere):
    s = replace(QUIET, bit_depth=16)
    out = synthesize([(synth_bone(sphere, s), _at(800.0))], camera, s)
    assert out.image.dtype == np.uint16 and out.image.max() > 255


def test_capsule_path_length_is_analytic(camera):
    r = 30.0
    # A capsule across the view, perpendicular to the beam, 800 mm away.
    cap = Capsule((-200.0, 0.0, 800.0), (200.0, 0.0, 800.0), r)
    rays = pixel_rays(camera)
    lengths = capsule_path_length([cap], camera, rays)
    # Analytic chord through the infinite cylinder along x: distance from the axis in the y-z plane.
    d = rays
    # Ray o + t d, axis through (0, 0, 800) along x: solve (t dy)^2 + (t dz - 800)^2 = r^2.
    a = d[..., 1] ** 2 + d[..., 2] ** 2
    b = -2 * 800.0 * d[..., 2]
    c = 800.0**2 - r * r
    disc = np.clip(b * b - 4 * a * c, 0, None)
    chord = np.sqrt(disc) / a
    assert np.allclose(lengths, chord, atol=1e-3)
    # The union of two overlapping capsules is less than the sum and at least the larger one.
    other = Capsule((0.0, -100.0, 800.0), (0.0, 100.0, 800.0), 20.0)
    both = capsule_path_length([cap, other], camera, rays)
    alone = capsule_path_length([other], camera, rays)
    assert np.all(both <= lengths + alone + 1e-3)
    assert np.all(both >= np.maximum(lengths, alone) - 1e-3)
    j, i = (H - 1) // 2, (W - 1) // 2
    assert both[j, i] == pytest.approx(2 * r, abs=0.01)  # the thinner capsule lies inside the thicker one there


def test_soft_tissue_is_displaced_by_bone(camera, sphere):
    cap = Capsule((0.0, -300.0, 800.0), (0.0, 300.0, 800.0), 60.0)
    att, paths = attenuation_image([(synth_bone(sphere, QUIET), _at(800.0))], camera, QUIET, capsules=[cap])
    j, i = (H - 1) // 2, (W - 1) // 2
    assert paths["soft_tissue"][j, i] == pytest.approx(120.0 - 40.0, abs=0.3)


def test_distortion_moves_bead_centres_outward(camera):
    cam = camera.with_distortion(Distortion(k1=3.0))
    grid = bead_grid(cam, BeadGridSettings(spacing_mm=10.0, diameter_mm=2.0))
    assert len(grid.positions_mm) > 20
    centre = np.array([cam.cx, cam.cy])
    r_ideal = np.linalg.norm(grid.ideal_px - centre, axis=1)
    r_dist = np.linalg.norm(grid.distorted_px - centre, axis=1)
    off = r_ideal > 20
    assert np.all(r_dist[off] > r_ideal[off])  # pincushion: outward
    assert np.allclose(cam.project(grid.positions_mm), grid.distorted_px)
    assert np.allclose(cam.project(grid.positions_mm, apply_distortion=False), grid.ideal_px)
    # The beads are drawn where the distorted centres say: dark blob centroids match within 0.25 px.
    steel = bead_path_length(grid, cam)
    n, labels, stats, cents = cv2.connectedComponentsWithStats((steel > 0).astype(np.uint8))
    assert n - 1 == len(grid.positions_mm)
    for k in range(1, n):
        ys, xs = np.nonzero(labels == k)
        w = steel[ys, xs]
        c = np.array([np.sum(xs * w), np.sum(ys * w)]) / w.sum()
        assert np.min(np.linalg.norm(grid.distorted_px - c, axis=1)) < 0.25
    # Without distortion the two coincide.
    plain = bead_grid(camera)
    assert np.allclose(plain.ideal_px, plain.distorted_px)


def test_beads_are_dark_in_the_image(camera):
    grid = bead_grid(camera)
    s = replace(QUIET, beads=BeadGridSettings())
    out = synthesize([], camera, s, beads=grid)
    u, v = np.round(grid.distorted_px[0]).astype(int)
    assert out.image[v, u] < out.image[0, 0] - 100


def test_settings_are_validated():
    with pytest.raises(ValueError, match="bit_depth"):
        SynthSettings(bit_depth=12)
    with pytest.raises(ValueError, match="photons_per_pixel"):
        SynthSettings(photons_per_pixel=-1)
    with pytest.raises(ValueError, match="source_to_knee_mm"):
        FluoroscopeSettings(source_to_knee_mm=2000.0)
    with pytest.raises(ValueError, match="views"):
        fluoroscope_cameras(3)


def test_biplane_cameras_look_at_the_knee_from_the_set_angle():
    rig = FluoroscopeSettings(biplane_angle_deg=70.0)
    c1, c2 = fluoroscope_cameras(2, rig)
    assert np.allclose(c1.world_to_camera, np.eye(4))
    angle = np.degrees(np.arccos(c1.viewing_direction @ c2.viewing_direction))
    assert angle == pytest.approx(70.0)
    knee = np.array([rig.knee_position_mm])
    for cam in (c1, c2):
        assert np.allclose(cam.project(knee)[0], [cam.cx, cam.cy])  # the knee point is the image centre
        assert np.linalg.norm(cam.source_position_mm - knee[0]) == pytest.approx(rig.source_to_knee_mm)


@pytest.mark.realdata
def test_real_fluoroscopy_has_the_same_polarity(shared_data, camera, sphere):
    """Real frames show dense objects DARK on a bright background; so do ours."""
    from sessions.images import read_image

    folder = shared_data / "jointtrack-kneel1"
    image = read_image(folder / "images" / "AT_K1_V1_0160.tif").astype(float)
    label = read_image(folder / "labels" / "AT_K1_V1_0160_label_fem.tif") > 0
    background = image[150:400, 50:350]  # open field, left of the knee, below the collimator
    assert image[label].mean() < background.mean() - 50
    ours = synthesize([(synth_bone(sphere, QUIET), _at(800.0))], camera, QUIET).image.astype(float)
    mask = silhouette_mask(sphere, _at(800.0), camera)
    assert ours[mask].mean() < ours[~mask].mean() - 10


# -- from the bone population -------------------------------------------------------------------


@pytest.fixture(scope="module")
def mean_knee(population):
    from recon.knee import knee_from_population

    return knee_from_population(population, "mean")


@pytest.mark.network
def test_sagittal_view_shows_the_double_condyle_contour(mean_knee):
    """The medial and lateral condyles project to two outlines: internal contours the image shows."""
    from recon.motion import deep_knee_bend

    rig = FluoroscopeSettings(width=320, height=240, detector_width_mm=128.0)
    cam = fluoroscope_cameras(1, rig)[0]
    poses = deep_knee_bend(mean_knee, 3, knee_position_mm=rig.knee_position_mm).poses(1)  # 60 deg
    s = replace(SynthSettings(), photons_per_pixel=0.0)
    bones = {n: synth_bone(m, s) for n, m in mean_knee.meshes().items()}
    femur_only = synthesize_knee(mean_knee, {"femur": bones["femur"]}, poses, cam, replace(s, soft_tissue=None))
    mask = silhouette_mask(mean_knee.femur, poses["femur"], cam)
    inside = cv2.distanceTransform(mask.astype(np.uint8), cv2.DIST_L2, 5)
    points = occluding_contour(mean_knee.femur, poses["femur"], cam).sample(1.0)
    ij = np.round(points).astype(int)
    ok = (ij[:, 0] >= 0) & (ij[:, 0] < cam.width) & (ij[:, 1] >= 0) & (ij[:, 1] < cam.height)
    ij = ij[ok]
    internal = ij[inside[ij[:, 1], ij[:, 0]] > 4]  # contour points well inside the outer silhouette
    assert len(internal) > 40
    # The image has edges there: the gradient at the internal contours beats the silhouette interior's.
    img = femur_only.attenuation.astype(np.float64)
    gx, gy = cv2.Sobel(img, cv2.CV_64F, 1, 0), cv2.Sobel(img, cv2.CV_64F, 0, 1)
    grad = cv2.dilate(np.hypot(gx, gy), np.ones((3, 3)))
    interior = grad[inside > 4]
    assert np.median(grad[internal[:, 1], internal[:, 0]]) > 2 * np.median(interior)
    # And the full image (soft tissue, both bones) keeps them.
    full = synthesize_knee(mean_knee, bones, poses, cam, s).attenuation.astype(np.float64)
    gfull = cv2.dilate(np.hypot(cv2.Sobel(full, cv2.CV_64F, 1, 0), cv2.Sobel(full, cv2.CV_64F, 0, 1)), np.ones((3, 3)))
    assert np.median(gfull[internal[:, 1], internal[:, 0]]) > 1.5 * np.median(gfull[inside > 4])


def _read_study(path):
    return json.loads((path / "truth.json").read_text())


def _iou(a, b):
    return np.logical_and(a, b).sum() / max(np.logical_or(a, b).sum(), 1)


@pytest.mark.network
def test_flat_study_round_trips_through_its_files(tmp_path, population):
    from recon.camera import rebase_to_first_camera
    from recon.pose import Pose
    from sessions.calibration import read_calibration
    from sessions.images import read_image
    from sessions.models import load_mesh
    from sessions.synth_study import write_synth_study

    calls = []
    out = write_synth_study(tmp_path / "study", subject=3, motion="dkb", frames=3, views=1, flat=True, seed=1,
                            width=W, height=H, progress=lambda d, t: calls.append((d, t)), populations=population)
    truth = _read_study(out)
    assert truth["format"] == "fluorokin-synth" and truth["version"] == 1 and truth["subject"] == 3
    assert calls == [(1, 3), (2, 3), (3, 3)]
    for name in ("femur", "tibia", "fibula", "mean_femur", "mean_tibia", "mean_fibula"):
        assert (out / "models" / f"{name}.ply").is_file()
    cam = read_calibration(out / "calibration" / "cam1.txt")
    jt = rebase_to_first_camera([read_calibration(out / "calibration" / "cam1_jt.txt", (W, H))])[0]
    assert np.allclose(cam.K, jt.K)
    meshes = {b: load_mesh(out / "models" / f"{b}.ply") for b in ("femur", "tibia", "fibula")}
    for frame in truth["frames"]:
        image = read_image(out / frame["files"]["cam1"])
        assert image.shape == (H, W) and image.dtype == np.uint8
        assert len(np.unique(image)) == 2
        dark = image < image.max()
        union = np.zeros_like(dark)
        for bone, mesh in meshes.items():
            pose = np.array(frame["poses"][bone])
            sil = silhouette_mask(mesh, pose, cam)
            union |= sil
            if bone == "femur":
                assert dark[sil].mean() > 0.99
                assert _iou(sil, dark) > 0.3
            # The JointTrack-frame pose with the JT calibration gives the same silhouette.
            jt_pose = Pose.from_jt_euler312(*frame["pose_jt_euler312"][bone])
            assert np.allclose(jt_pose.matrix, frame["pose_jointtrack_frame"][bone], atol=1e-6)
            assert _iou(silhouette_mask(mesh, jt_pose, jt), sil) > 0.999
        assert _iou(union, dark) > 0.98
        assert np.allclose(frame["poses"]["fibula"], frame["poses"]["tibia"])


@pytest.mark.network
def test_shaded_study_looks_like_fluoroscopy(tmp_path, population):
    from sessions.images import read_image
    from sessions.models import load_mesh
    from sessions.synth_study import write_synth_study

    out = write_synth_study(tmp_path / "s", subject="mean", motion="stair", frames=2, views=1, seed=0,
                            width=W, height=H, image_format="png", populations=population)
    truth = _read_study(out)
    frame = truth["frames"][0]
    image = read_image(out / frame["files"]["cam1"]).astype(float)
    cam = fluoroscope_cameras(1, FluoroscopeSettings(width=W, height=H))[0]
    femur = load_mesh(out / "models" / "femur.ply")
    sil = silhouette_mask(femur, np.array(frame["poses"]["femur"]), cam)
    ring = cv2.dilate(sil.astype(np.uint8), np.ones((15, 15))).astype(bool) & ~sil
    air = np.percentile(image, 99)
    assert image[sil].mean() < image[ring].mean() - 15   # bone darker than the soft tissue around it
    assert image[ring].mean() < air - 15                 # soft tissue darker than air
    assert len(np.unique(image)) > 50                     # shading and noise, not two levels


@pytest.mark.network
def test_biplane_study_with_beads_and_distortion(tmp_path, population):
    from sessions.calibration import read_calibration
    from sessions.synth_study import write_synth_study

    out = write_synth_study(tmp_path / "b", subject="mean", motion="random", frames=2, views=2, seed=4,
                            width=W, height=H, beads=True, distortion_k1=3.0, populations=population)
    truth = _read_study(out)
    assert 60.0 <= truth["biplane_angle_deg"] <= 90.0
    c1 = read_calibration(out / "calibration" / "cam1.txt")
    c2 = read_calibration(out / "calibration" / "cam2.txt", name="cam2")
    angle = np.degrees(np.arccos(np.clip(c1.viewing_direction @ c2.viewing_direction, -1, 1)))
    assert angle == pytest.approx(truth["biplane_angle_deg"], abs=1e-6)
    for name in ("cam1", "cam2"):
        assert truth["cameras"][name]["distortion"]["k1"] == 3.0
        beads = truth["beads"][name]
        ideal, dist = np.array(beads["ideal_px"]), np.array(beads["distorted_px"])
        k = truth["cameras"][name]["K"]
        centre = np.array([k[0][2], k[1][2]])
        r0, r1 = np.linalg.norm(ideal - centre, axis=1), np.linalg.norm(dist - centre, axis=1)
        assert np.all(r1[r0 > 20] > r0[r0 > 20])
        assert (out / truth["frames"][1]["files"][name]).is_file()


@pytest.mark.network
def test_study_arguments_are_checked(tmp_path, population):
    from sessions.synth_study import write_synth_study

    kw = dict(frames=1, views=1, populations=population)
    with pytest.raises(ValueError, match="out of range 0..326"):
        write_synth_study(tmp_path / "a", subject=327, **kw)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "notes.txt").write_text("keep me")
    with pytest.raises(ValueError, match="not empty"):
        write_synth_study(tmp_path / "busy", subject=0, **kw)
    assert (tmp_path / "busy" / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("kwargs, match", [
    (dict(subject=-1), "out of range"),
    (dict(subject="femur"), "subject"),
    (dict(subject=1.5), "subject"),
    (dict(frames=0), "frames"),
    (dict(views=3), "views"),
    (dict(motion="walk"), "unknown motion"),
    (dict(image_format="bmp"), "image_format"),
    (dict(width=4), "width"),
])
def test_study_arguments_are_checked_before_any_work(tmp_path, kwargs, match):
    from sessions.synth_study import write_synth_study

    args = dict(subject=0, motion="dkb", frames=1, views=1)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        write_synth_study(tmp_path / "x", **args)
    assert not (tmp_path / "x").exists()
