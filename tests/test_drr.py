"""recon.drr: the homogeneous-bone DRR and its normalised cross-correlation with the frame (Autoscoper-like).

Attenuated synthetic frames of the population's mean knee (tests/_energy_helpers.py).
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from _energy_helpers import inplane_errors, knee_scene, moved, perturbed
from recon.drr import DrrNccCost, drr_image, ncc
from recon.energy import EnergySum, Roi, register_energy
from recon.mesh import SurfaceMesh
from recon.pose import pose_distance


# -- NCC ---------------------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10 ** 6), gain=st.floats(0.01, 100.0), offset=st.floats(-50.0, 50.0),
       negate=st.booleans())
def test_ncc_is_invariant_to_gain_and_offset_and_bounded(seed, gain, offset, negate):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(17, 23)).astype(np.float32)
    b = (-1 if negate else 1) * gain * a + offset
    assert ncc(a, b) == pytest.approx(-1.0 if negate else 1.0, abs=1e-4)
    c = rng.normal(size=a.shape)
    assert -1.0 - 1e-9 <= ncc(a, c) <= 1.0 + 1e-9
    support = rng.random(a.shape) > 0.5
    assert ncc(a, b, support) == pytest.approx(-1.0 if negate else 1.0, abs=1e-4)


def test_ncc_of_a_constant_image_is_zero_and_shapes_must_agree():
    a = np.random.default_rng(0).normal(size=(8, 8))
    assert ncc(a, np.full((8, 8), 3.0)) == 0.0
    assert ncc(a, a, np.zeros((8, 8), bool)) == 0.0  # empty support
    with pytest.raises(ValueError, match="different shapes"):
        ncc(a, np.zeros((8, 9)))


# -- the cost on synthetic knee frames ---------------------------------------------------------
@pytest.fixture(scope="module")
def scene(population):
    return knee_scene(population, views=2)


def _articular_centre(scene):
    return scene.knee.femur.vertices[scene.knee.femur_articular].mean(axis=0)


@pytest.mark.network
@pytest.mark.parametrize("n_views, dofs", [(1, (0, 1, 2, 3, 4)), (2, (0, 1, 2, 3, 4, 5))])
def test_ncc_cost_is_lowest_at_the_true_pose_and_rises_along_every_dof(scene, n_views, dofs):
    cost = DrrNccCost([scene.femur], scene.cameras[:n_views], scene.images[:n_views])
    truth = scene.truth[0]
    best = cost.evaluate([truth])
    assert 0.5 < best.scores["NCC"] <= 1.0
    assert best.total == pytest.approx(1.0 - best.scores["NCC"]) and best.terms == {"ncc": best.total}
    assert set(best.scores) == {"NCC", *(f"NCC/{c.name}" for c in scene.cameras[:n_views])}
    for dof in dofs:
        values = [cost.evaluate([moved(truth, scene.femur, dof, a)]).total for a in (-2.0, -1.0, -0.5, 0.5, 1.0, 2.0)]
        assert min(values) > best.total, (dof, values)
        # monotone within a degree / millimetre (the rotations turn about the femur's centroid, far up
        # its shaft: 2 deg already moves the knee by ~5 mm, past the NCC's basin)
        assert values[1] > values[2] and values[4] > values[3], (dof, values)


@pytest.mark.network
def test_drr_is_the_transmission_of_the_path_length(scene):
    cam = scene.cameras[0]
    roi = Roi(0, 0, cam.width, cam.height)
    t, path = drr_image([scene.femur], scene.truth[:1], cam, roi, mu_per_mm=0.05)
    assert path.max() > 30.0 and (path > 0).mean() > 0.1  # through the condyles: tens of mm
    assert np.allclose(t, np.exp(-0.05 * path), atol=1e-6)
    sub = Roi(100, 50, 80, 60)
    _, part = drr_image([scene.femur], scene.truth[:1], cam, sub)
    assert np.allclose(part, path[sub.slices], atol=1e-3)  # the ROI render is a crop of the full one


@pytest.mark.network
def test_pattern_search_with_the_drr_cost_recovers_a_perturbed_pose(scene):
    cost = DrrNccCost([scene.femur], scene.cameras[:1], scene.images[:1])
    rng = np.random.default_rng(0)
    centre = _articular_centre(scene)
    truth = scene.truth[0].pose
    for _ in range(2):
        start = perturbed(scene.truth[0], scene.femur, rng, mm=2.0, deg=3.0)
        res = register_energy(cost, [start], method="pattern")
        dx, dy, dz, drz = inplane_errors(res.pose, truth, centre)
        print(f"drr: {dx:+.2f} {dy:+.2f} mm {drz:+.2f} deg (depth {dz:+.1f} mm), {res.evaluations} evaluations, "
              f"{res.seconds:.1f} s")
        assert abs(dx) < 1.0 and abs(dy) < 1.0 and abs(drz) < 1.0
        assert abs(dz) < 5.0  # the DRR models the attenuation profile: depth, too, is found roughly
        assert res.scores["NCC"] > cost.evaluate([start]).scores["NCC"]


@pytest.mark.network
def test_freglys_cubic_fit_search_with_the_drr_cost(scene):
    cost = DrrNccCost([scene.femur], scene.cameras[:1], scene.images[:1])
    start = perturbed(scene.truth[0], scene.femur, np.random.default_rng(1), mm=2.0, deg=3.0)
    res = register_energy(cost, [start], method="cubic")
    dx, dy, dz, drz = inplane_errors(res.pose, scene.truth[0].pose, _articular_centre(scene))
    print(f"drr cubic: {dx:+.2f} {dy:+.2f} mm {drz:+.2f} deg (depth {dz:+.1f} mm), {res.evaluations} evaluations")
    assert abs(dx) < 1.0 and abs(dy) < 1.0 and abs(drz) < 1.0 and res.method == "cubic"


@pytest.mark.network
def test_biplane_registration_with_the_drr_cost_finds_all_six_dofs(scene):
    cost = DrrNccCost([scene.femur], scene.cameras, scene.images)
    start = perturbed(scene.truth[0], scene.femur, np.random.default_rng(5), mm=2.0, deg=3.0)
    res = register_energy(cost, [start], method="pattern")
    c = _articular_centre(scene)[None]
    d = res.pose.apply(c)[0] - scene.truth[0].pose.apply(c)[0]
    _, rot_deg = pose_distance(res.pose, scene.truth[0].pose)
    print(f"drr biplane: {np.round(d, 2)} mm, {rot_deg:.2f} deg, {res.evaluations} evaluations, {res.seconds:.1f} s")
    assert np.all(np.abs(d) < 0.5) and rot_deg < 0.5


@pytest.mark.network
def test_two_bones_one_drr_and_the_mask_roi(scene):
    two = DrrNccCost(scene.meshes, scene.cameras, scene.images)
    v = two.evaluate(scene.truth)
    off = two.evaluate([moved(scene.truth[0], scene.femur, 3, 1.5), scene.truth[1]])
    assert v.total < off.total
    masked = DrrNccCost([scene.femur], scene.cameras[:1], scene.images[:1], roi="mask")
    m = masked.evaluate(scene.truth[:1])
    assert -1.0 <= m.scores["NCC"] <= 1.0
    # usable in a weighted sum with other energies over the same meshes
    s = EnergySum([("drr", 2.0, two)])
    assert s.evaluate(scene.truth).total == pytest.approx(2.0 * v.total)
    # entirely outside the field of view: no correlation (cost 1, worse than any fit near the bone)
    p = scene.truth[0].pose
    from recon.costs import BoneState
    from recon.pose import Pose

    away = masked.evaluate([BoneState(Pose.from_rt(p.rotation, p.translation_mm + [2000.0, 0.0, 0.0]))])
    assert away.scores["NCC"] == 0.0 and away.total == 1.0


def test_bad_input_is_refused_clearly():
    from recon.camera import Camera

    cam = Camera(width=64, height=48, fx=500.0, fy=500.0, cx=31.5, cy=23.5, name="cam1")
    box = trimesh.creation.box((10, 10, 10))
    closed = SurfaceMesh(np.asarray(box.vertices), np.asarray(box.faces), name="box")
    open_mesh = SurfaceMesh(np.asarray(box.vertices), np.asarray(box.faces)[:-2], name="open box")
    img = np.zeros((48, 64), np.uint8)
    with pytest.raises(ValueError, match="open box: the DRR needs a closed mesh"):
        DrrNccCost([open_mesh], [cam], [img])
    with pytest.raises(ValueError, match=r"camera 'cam1': the image is 60x48 px but the calibration is for 64x48"):
        DrrNccCost([closed], [cam], [np.zeros((48, 60), np.uint8)])
    with pytest.raises(ValueError, match="1 cameras but 2 images"):
        DrrNccCost([closed], [cam], [img, img])
    with pytest.raises(ValueError, match="roi must be"):
        DrrNccCost([closed], [cam], [img], roi="circle")
    with pytest.raises(ValueError, match="mu_per_mm"):
        DrrNccCost([closed], [cam], [img], mu_per_mm=0.0)
