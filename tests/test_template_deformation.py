"""Karade's template deformation: 2-D ICP and SOM (recon.som), Laplacian surface deformation and the
contour pipeline (recon.laplacian). Synthetic shapes; one ``network`` test on the population femur."""

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.laplacian import (
    LaplacianDeformer, closest_points_on_rays, deform_to_contours, laplacian_deform, outline_polylines,
    silhouette_vertices, uniform_laplacian,
)
from recon.mesh import SurfaceMesh
from recon.shape_data import apply_transform, surface_rms
from recon.som import contour_points, distance_to_polylines, icp_similarity_2d, resample_polyline, som_adapt
from recon.surface_distance import point_to_surface
from recon.synth import FluoroscopeSettings, fluoroscope_cameras


def _sphere(subdivisions=3, radius=30.0, centre=(0.0, 0.0, 800.0)):
    s = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return SurfaceMesh(np.asarray(s.vertices) + centre, np.asarray(s.faces), name="sphere")


def _circle(n, r=50.0, c=(320.0, 240.0), phase=0.0):
    t = np.linspace(0, 2 * np.pi, n, endpoint=False) + phase
    return np.column_stack([c[0] + r * np.cos(t), c[1] + r * np.sin(t)])


# ---------------------------------------------------------------------------------------------
# Laplacian surface deformation
# ---------------------------------------------------------------------------------------------
def test_uniform_laplacian_rows():
    mesh = _sphere(1)
    lap = uniform_laplacian(mesh.n_vertices, mesh.faces)
    np.testing.assert_allclose(lap.diagonal(), 1.0)
    np.testing.assert_allclose(np.asarray(lap.sum(axis=1)).ravel(), 0.0, atol=1e-12)
    # off-diagonal entries are -1/|N(i)| for the edge neighbours
    row = lap.getrow(0).toarray().ravel()
    nbrs = np.flatnonzero(row < 0)
    np.testing.assert_allclose(row[nbrs], -1.0 / len(nbrs))
    assert set(nbrs) == set(mesh.edges[np.any(mesh.edges == 0, axis=1)].ravel()) - {0}


@pytest.mark.parametrize("kind", ["none", "similarity", "affine"])
def test_laplacian_deformation_with_targets_at_the_current_positions_is_the_identity(kind):
    mesh = _sphere(2)
    ids = np.arange(0, mesh.n_vertices, 7)
    out = laplacian_deform(mesh.vertices, mesh.faces, ids, mesh.vertices[ids], delta_transform=kind)
    np.testing.assert_allclose(out, mesh.vertices, atol=1e-8)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_laplacian_deformation_recovers_a_known_affine_map(seed):
    rng = np.random.default_rng(seed)
    mesh = _sphere(2)
    a = np.eye(3) + rng.normal(scale=0.15, size=(3, 3))
    if np.linalg.det(a) < 0.2:
        a = np.eye(3) + 0.1 * np.diag(rng.uniform(-1, 1, 3))
    t = rng.normal(size=3) * 20.0
    truth = mesh.vertices @ a.T + t
    ids = rng.choice(mesh.n_vertices, size=12, replace=False)
    out = laplacian_deform(mesh.vertices, mesh.faces, ids, truth[ids], delta_transform="affine")
    np.testing.assert_allclose(out, truth, atol=1e-6)


def test_laplacian_deformation_translation_is_exact_without_a_delta_map():
    mesh = _sphere(2)
    ids = np.array([0, 5, 40])
    shift = np.array([3.0, -2.0, 7.0])
    out = laplacian_deform(mesh.vertices, mesh.faces, ids, mesh.vertices[ids] + shift)
    np.testing.assert_allclose(out, mesh.vertices + shift, atol=1e-8)


def test_laplacian_deformation_pulls_the_anchor_and_spreads_smoothly():
    mesh = _sphere(3)
    top = int(np.argmax(mesh.vertices[:, 2]))
    bottom = int(np.argmin(mesh.vertices[:, 2]))
    target = mesh.vertices[top] + [0, 0, 5.0]
    deformer = LaplacianDeformer(mesh.vertices, mesh.faces, weight=10.0)
    out = deformer.deform([top, bottom], [target, mesh.vertices[bottom]])
    assert np.linalg.norm(out[top] - target) < 0.5
    assert np.linalg.norm(out[bottom] - mesh.vertices[bottom]) < 0.5
    moved = np.linalg.norm(out - mesh.vertices, axis=1)
    # the displacement spreads smoothly from the fixed to the pulled pole (about half at the equator)
    equator = np.abs(mesh.vertices[:, 2] - 800.0) < 3.0
    assert 1.5 < moved[equator].mean() < 3.5
    z = mesh.vertices[:, 2]
    assert np.corrcoef(np.argsort(np.argsort(z)), np.argsort(np.argsort(moved)))[0, 1] > 0.95
    # duplicate anchors are allowed (one vertex constrained from two views)
    twice = deformer.deform([top, top, bottom], [target, target, mesh.vertices[bottom]])
    assert np.linalg.norm(twice[top] - target) <= np.linalg.norm(out[top] - target) + 1e-9


def test_laplacian_deformation_rejects_bad_anchors():
    mesh = _sphere(1)
    d = LaplacianDeformer(mesh.vertices, mesh.faces)
    with pytest.raises(ValueError):
        d.deform([], np.zeros((0, 3)))
    with pytest.raises(ValueError):
        d.deform([0, 1], np.zeros((1, 3)))
    with pytest.raises(IndexError):
        d.deform([mesh.n_vertices], np.zeros((1, 3)))
    with pytest.raises(ValueError):
        LaplacianDeformer(mesh.vertices, mesh.faces, delta_transform="rigid")


# ---------------------------------------------------------------------------------------------
# 2-D correspondence
# ---------------------------------------------------------------------------------------------
@settings(max_examples=20, deadline=None)
@given(angle=st.floats(-0.3, 0.3), scale=st.floats(0.8, 1.25), dx=st.floats(-8, 8), dy=st.floats(-8, 8))
def test_icp_2d_recovers_a_similarity_of_a_shape(angle, scale, dx, dy):
    t = np.linspace(0, 2 * np.pi, 200, endpoint=False)
    shape = np.column_stack([320 + 60 * np.cos(t), 240 + 30 * np.sin(t) + 10 * np.sin(3 * t)])
    c, s = np.cos(angle), np.sin(angle)
    m = np.array([[scale * c, -scale * s, dx], [scale * s, scale * c, dy], [0, 0, 1]])
    centre = shape.mean(axis=0)
    moved = apply_transform(m, shape - centre) + centre
    dense = resample_polyline(shape, 0.1, closed=True)  # closest points need a dense target
    res = icp_similarity_2d(moved, dense)
    assert res.mad < 0.05
    np.testing.assert_allclose(res.points, shape, atol=0.2)


def test_som_adapts_template_points_onto_the_input_contour():
    target = resample_polyline(_circle(60, r=50.0), 1.0, closed=True)
    template = _circle(40, r=44.0, c=(323.0, 238.0), phase=0.05)
    res = som_adapt(template, target, mad_threshold=0.375)
    assert res.points.shape == template.shape  # number and order kept
    assert res.mad < 0.375 and res.converged
    r = np.linalg.norm(res.points - [320.0, 240.0], axis=1)
    np.testing.assert_allclose(r, 50.0, atol=1.0)
    # points already on the contour barely move
    on = som_adapt(target[::10], target, mad_threshold=0.2)
    assert np.abs(on.points - target[::10]).max() < 1e-9 and on.cycles == 0
    # deterministic
    np.testing.assert_array_equal(som_adapt(template, target, mad_threshold=0.375).points, res.points)


def test_contour_helpers():
    line = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 5.0]])
    dense = resample_polyline(line, 1.0)
    assert len(dense) == 16 and np.max(np.linalg.norm(np.diff(dense, axis=0), axis=1)) <= 1.0 + 1e-12
    pts = contour_points([line, line + 20.0], 2.0)
    assert len(pts) == 2 * len(resample_polyline(line, 2.0))
    d = distance_to_polylines([[5.0, 3.0], [12.0, 2.0], [10.0, 5.0]], [line])
    np.testing.assert_allclose(d, [3.0, 2.0, 0.0])
    with pytest.raises(ValueError):
        contour_points([])


def test_closest_points_on_rays_project_back_onto_their_pixels():
    cam = fluoroscope_cameras(views=2)[1]
    rng = np.random.default_rng(0)
    uv = rng.uniform([50, 50], [590, 430], size=(20, 2))
    points = rng.normal(size=(20, 3)) * 30 + [0, 0, 800]
    q = closest_points_on_rays(cam, uv, points)
    np.testing.assert_allclose(cam.project(q), uv, atol=1e-6)
    origin, d = cam.backproject(uv)
    np.testing.assert_allclose(np.einsum("ij,ij->i", points - q, d), 0.0, atol=1e-8)  # perpendicular


# ---------------------------------------------------------------------------------------------
# The pipeline on synthetic silhouettes
# ---------------------------------------------------------------------------------------------
def _ellipsoid_case():
    template = _sphere(3, radius=30.0)
    c = np.array([0.0, 0.0, 800.0])
    target = SurfaceMesh((template.vertices - c) * [1.25, 0.95, 1.1] + c + [2.0, -1.0, 0.0], template.faces)
    cams = fluoroscope_cameras(views=2, settings=FluoroscopeSettings(biplane_angle_deg=90.0))
    return template, target, cams


def test_silhouette_vertices_lie_on_the_outline():
    template, _, cams = _ellipsoid_case()
    for cam in cams:
        ids, uv = silhouette_vertices(template, cam)
        assert len(ids) > 40
        lines = outline_polylines(template, cam)
        assert distance_to_polylines(uv, lines).max() <= 1.0


@pytest.mark.parametrize("correspondence", ["som", "closest"])
def test_deforming_a_sphere_to_ellipsoid_contours_in_two_views(correspondence):
    template, target, cams = _ellipsoid_case()
    contours = [outline_polylines(target, cam) for cam in cams]
    res = deform_to_contours(template, cams, contours, correspondence=correspondence, iterations=2)
    before = np.abs(point_to_surface(template.vertices, target.vertices, target.faces))
    aligned = np.abs(point_to_surface(res.aligned.vertices, target.vertices, target.faces))
    after = np.abs(point_to_surface(res.mesh.vertices, target.vertices, target.faces))
    assert aligned.mean() < 0.8 * before.mean()  # a similarity cannot undo the anisotropy ...
    assert after.mean() < 0.3 * aligned.mean()  # ... the Laplacian deformation does
    assert res.mesh.n_vertices == template.n_vertices
    assert [s.stage for s in res.steps] == ["align", "deform", "deform"]
    # the deformed outline matches the input outline to about a pixel
    for cam, lines in zip(cams, contours):
        _, uv = silhouette_vertices(res.mesh, cam)
        assert np.mean(distance_to_polylines(uv, lines)) < 1.0


def test_user_edited_contours_sparse_polylines_are_accepted():
    template, target, cams = _ellipsoid_case()
    dense = [outline_polylines(target, cam) for cam in cams]
    # a user clicks every 15th outline point and closes nothing: sparse polylines per camera
    clicked = [[line[::15] for line in lines] for lines in dense]
    res = deform_to_contours(template, cams, clicked)
    after = np.abs(point_to_surface(res.mesh.vertices, target.vertices, target.faces))
    before = np.abs(point_to_surface(template.vertices, target.vertices, target.faces))
    assert after.mean() < 0.5 * before.mean()
    with pytest.raises(ValueError):
        deform_to_contours(template, cams, clicked[:1])
    with pytest.raises(ValueError):
        deform_to_contours(template, cams, [clicked[0], [np.array([[np.nan, 1.0], [2.0, 3.0]])]])


@pytest.mark.network
def test_mean_femur_deformed_to_a_held_out_subject(population):
    from recon.knee import femur_frame, landmarks_from_population
    from recon.motion import sagittal_view_rotation
    from recon.shape_data import DEFAULT_TEST_SUBJECTS

    fem = population["femur"]
    lm = landmarks_from_population(population)
    pose = np.eye(4)
    pose[:3, :3] = sagittal_view_rotation("right", 0.0)
    pose[:3, 3] = [0.0, 0.0, 800.0]

    def place(v):
        m = pose @ np.linalg.inv(femur_frame(v, lm))
        return v @ m[:3, :3].T + m[:3, 3]

    cams = fluoroscope_cameras(views=2, settings=FluoroscopeSettings(biplane_angle_deg=90.0))
    template = SurfaceMesh(place(fem.mean_vertices), fem.faces)
    truth = place(fem.subject_vertices(DEFAULT_TEST_SUBJECTS[0]))
    contours = [outline_polylines(SurfaceMesh(truth, fem.faces), cam) for cam in cams]
    res = deform_to_contours(template, cams, contours, correspondence="closest")
    seen = np.all([np.all((cam.project(truth) > 0) & (cam.project(truth) < [cam.width - 1, cam.height - 1]), axis=1)
                   for cam in cams], axis=0)
    p2s = {k: np.abs(point_to_surface(v[seen], truth, fem.faces)).mean()
           for k, v in (("before", template.vertices), ("aligned", res.aligned.vertices), ("after", res.mesh.vertices))}
    assert p2s["aligned"] < 0.5 * p2s["before"]
    assert p2s["after"] < p2s["aligned"]
    assert surface_rms(res.mesh.vertices, truth) < surface_rms(template.vertices, truth)
