"""BonePopulation on a small synthetic shape model (no download needed)."""

import numpy as np
import pytest
import trimesh

from recon.shapes import OUTLIER_SUBJECTS, BonePopulation


@pytest.fixture()
def population():
    ball = trimesh.creation.icosphere(subdivisions=1, radius=10.0)
    n = len(ball.vertices)
    rng = np.random.default_rng(1)
    size = (ball.vertices / 10.0).reshape(-1)          # mode 0: uniform scaling (1 mm per unit score)
    stretch = (ball.vertices * [0, 1, 0] / 10.0).reshape(-1)  # mode 1: stretch along y
    modes = np.linalg.qr(np.column_stack([size, stretch]))[0]
    scores = rng.normal(size=(2, 400)) * np.array([[5.0], [2.0]])
    return BonePopulation(
        bone="femur", side="right", mean_vertices=ball.vertices, faces=ball.faces, modes=modes,
        variances_mm2=np.array([25.0, 4.0]), subject_scores=scores,
        landmarks={"top": [int(np.argmax(ball.vertices[:, 1]))], "ring": np.arange(5)},
        outlier_subjects=OUTLIER_SUBJECTS,
    )


def test_sizes_and_mean_mesh(population):
    assert population.n_modes == 2 and population.n_subjects == 400 and population.n_vertices == 42
    mesh = population.mean_mesh()
    assert mesh.is_closed and mesh.volume_mm3 > 0
    assert mesh.name == "right_femur_mean"
    assert mesh is population.mean_mesh()


def test_arrays_are_read_only(population):
    for a in (population.mean_vertices, population.modes, population.subject_scores, population.landmarks["ring"]):
        with pytest.raises(ValueError):
            a[0] = 0


def test_instance_vertices_with_all_or_first_modes(population):
    s = np.array([3.0, -1.0])
    expected = population.mean_vertices + (population.modes @ s).reshape(-1, 3)
    np.testing.assert_allclose(population.instance_vertices(s), expected)
    np.testing.assert_allclose(population.instance_vertices(s[:1]),
                               population.mean_vertices + (population.modes[:, :1] @ s[:1]).reshape(-1, 3))
    np.testing.assert_allclose(population.instance_vertices(np.zeros(2)), population.mean_vertices)
    with pytest.raises(ValueError):
        population.instance_vertices(np.zeros(3))
    with pytest.raises(ValueError):
        population.instance_vertices(np.zeros((2, 1)))


def test_subject_meshes_share_topology(population):
    mesh = population.subject_mesh(7)
    assert mesh.name == "right_femur_subject007"
    np.testing.assert_allclose(mesh.vertices, population.instance_vertices(population.subject_scores[:, 7]))
    assert mesh.is_closed
    assert mesh.edges is population.mean_mesh().edges
    with pytest.raises(IndexError):
        population.subject_vertices(400)
    with pytest.raises(TypeError):
        population.subject_vertices(1.5)


def test_sample_scores_are_gaussian_and_clipped(population):
    rng = np.random.default_rng(0)
    samples = np.array([population.sample_scores(rng) for _ in range(4000)])
    assert samples.shape == (4000, 2)
    np.testing.assert_allclose(samples.std(axis=0), [5.0, 2.0], rtol=0.05)
    assert np.all(np.abs(samples) <= 3.0 * population.sd_mm + 1e-12)
    tight = np.array([population.sample_scores(rng, clip_sd=1.0) for _ in range(200)])
    assert np.all(np.abs(tight) <= population.sd_mm + 1e-12)
    np.testing.assert_array_equal(population.sample_scores(5), population.sample_scores(5))


def test_standardised_scores(population):
    np.testing.assert_allclose(population.standardised_scores([10.0, 2.0]), [2.0, 1.0])


def test_outliers_and_inliers(population):
    assert OUTLIER_SUBJECTS == (89, 170, 271)
    inliers = population.inlier_subjects
    assert len(inliers) == 397 and not set(OUTLIER_SUBJECTS) & set(inliers.tolist())


def test_validation():
    v = np.zeros((4, 3))
    f = np.array([[0, 1, 2]])
    with pytest.raises(ValueError, match="modes"):
        BonePopulation("tibia", "right", v, f, np.zeros((11, 2)), np.ones(2), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="landmark"):
        BonePopulation("tibia", "right", v, f, np.zeros((12, 2)), np.ones(2), np.zeros((2, 3)), {"x": [4]})
    with pytest.raises(ValueError, match="subject_scores"):
        BonePopulation("tibia", "right", v, f, np.zeros((12, 2)), np.ones(2), np.zeros((3, 3)))
