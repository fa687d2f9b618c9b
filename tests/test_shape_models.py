"""Shape-model training data (recon.shape_data), linear PCA (recon.ssm) and kernel PCA (recon.kpca).

Most tests use small synthetic shape sets (no network); the ``network`` ones use the real bone
population (the articulated-ssm wheel cached in assets/cache/).
"""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.kpca import KernelPCA, compactness_curves, pairwise_sqdist
from recon.kpca import generalisation as kpca_generalisation
from recon.shape_data import (
    DEFAULT_TEST_SUBJECTS, apply_transform, held_out_split, leave_one_out, procrustes_align,
    similarity_transform, surface_rms, training_set,
)
from recon.shapes import BonePopulation
from recon.ssm import PCAModel, fit_to_shape
from recon.ssm import generalisation as pca_generalisation


def _shapes(n_shapes=40, n_vertices=30, rank=4, seed=0, nonlinear=0.0):
    """Shapes in a ``rank``-dimensional affine subspace (plus an optional quadratic bend)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(size=(n_vertices, 3)) * 20.0
    modes = np.linalg.qr(rng.normal(size=(3 * n_vertices, rank)))[0]
    scores = rng.normal(size=(n_shapes, rank)) * np.linspace(30.0, 5.0, rank)
    flat = base.reshape(-1) + scores @ modes.T
    if nonlinear:
        bend = rng.normal(size=3 * n_vertices)
        bend /= np.linalg.norm(bend)
        flat = flat + nonlinear * (scores[:, :1] ** 2) @ bend[None, :] / 30.0
    return flat.reshape(n_shapes, n_vertices, 3)


def _random_rigid(rng, scale=1.0):
    m = np.eye(4)
    m[:3, :3] = scale * Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.normal(size=3) * 50.0
    return m


# ---------------------------------------------------------------------------------------------
# Training data
# ---------------------------------------------------------------------------------------------
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), scaling=st.booleans(), dim=st.sampled_from([2, 3]))
def test_similarity_transform_recovers_a_known_transform(seed, scaling, dim):
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(12, dim)) * 30.0
    if dim == 3:
        r = Rotation.random(random_state=rng).as_matrix()
    else:
        a = rng.uniform(-np.pi, np.pi)
        r = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    s = rng.uniform(0.5, 2.0) if scaling else 1.0
    m = np.eye(dim + 1)
    m[:dim, :dim] = s * r
    m[:dim, dim] = rng.normal(size=dim) * 40.0
    got = similarity_transform(pts, apply_transform(m, pts), scaling=scaling)
    np.testing.assert_allclose(got, m, atol=1e-8)


def test_similarity_transform_never_reflects():
    pts = np.random.default_rng(3).normal(size=(20, 3))
    mirrored = pts * [1, 1, -1]
    m = similarity_transform(pts, mirrored)
    assert np.linalg.det(m[:3, :3]) > 0


def test_procrustes_undoes_rigid_transforms_and_keeps_the_reference_frame():
    rng = np.random.default_rng(1)
    shapes = _shapes(20, 25, rank=3)
    moved = np.stack([apply_transform(_random_rigid(rng), s) for s in shapes])
    ref = shapes.mean(axis=0)
    res = procrustes_align(moved, reference=ref)
    assert res.converged
    # the same result as aligning the unmoved shapes: the gauge is fixed by the reference
    np.testing.assert_allclose(res.aligned, procrustes_align(shapes, reference=ref).aligned, atol=1e-4)
    assert surface_rms(res.mean, ref) < 1.0
    for i in range(len(moved)):
        np.testing.assert_allclose(apply_transform(res.transforms[i], moved[i]), res.aligned[i], atol=1e-9)


def test_rigid_alignment_keeps_size_similarity_removes_it():
    shapes = _shapes(10, 25, rank=2)
    scaled = shapes.copy()
    c = scaled[5].mean(axis=0)
    scaled[5] = (scaled[5] - c) * 1.5 + c
    rigid = procrustes_align(scaled)
    sim = procrustes_align(scaled, scaling=True)
    spread = lambda s: np.sqrt(np.mean(np.sum((s - s.mean(axis=0)) ** 2, axis=1)))  # noqa: E731
    assert spread(rigid.aligned[5]) == pytest.approx(spread(scaled[5]), rel=1e-9)
    assert spread(sim.aligned[5]) < 1.2 * spread(sim.mean)


def test_held_out_split_is_deterministic_disjoint_and_excludes_outliers():
    a = held_out_split(327)
    b = held_out_split(327)
    assert a == b
    assert a.test == DEFAULT_TEST_SUBJECTS and len(a.test) == 10
    assert a.excluded == (89, 170, 271)
    assert not set(a.test) & set(a.train) and not set(a.excluded) & (set(a.train) | set(a.test))
    assert len(a.train) + len(a.test) + len(a.excluded) == 327
    assert held_out_split(327, seed=5).test != a.test
    assert "seed 4" in a.describe()
    with pytest.raises(ValueError):
        held_out_split(20, n_test=20)


def test_leave_one_out_folds():
    folds = list(leave_one_out(5))
    assert [i for _, i in folds] == [0, 1, 2, 3, 4]
    for train, i in folds:
        assert i not in train and len(train) == 4
    assert [i for _, i in leave_one_out(5, subset=[3, 1])] == [3, 1]
    with pytest.raises(IndexError):
        list(leave_one_out(3, subset=[3]))


def _tiny_population(n_subjects=30, seed=0):
    rng = np.random.default_rng(seed)
    shapes = _shapes(1, 20, rank=1, seed=seed)[0]
    modes = np.linalg.qr(rng.normal(size=(60, 3)))[0]
    return BonePopulation(bone="femur", side="right", mean_vertices=shapes, faces=[[0, 1, 2], [1, 2, 3]],
                          modes=modes, variances_mm2=[100.0, 25.0, 4.0],
                          subject_scores=rng.normal(size=(3, n_subjects)) * [[10.0], [5.0], [2.0]],
                          outlier_subjects=(7,))


def test_training_set_from_a_population():
    pop = _tiny_population()
    split = held_out_split(pop.n_subjects, n_test=5, exclude=pop.outlier_subjects)
    ts = training_set(pop, split)
    assert ts.n_train == 24 and len(ts.test_shapes) == 5
    assert 7 not in ts.subjects and 7 not in ts.test_subjects
    assert not set(ts.subjects) & set(ts.test_subjects)
    assert ts.matrix.shape == (24, 60)
    raw = np.stack([pop.subject_vertices(int(i)) for i in ts.subjects])
    # rigid alignment: every aligned shape is a rigid motion of its subject
    for a, r in zip(ts.shapes, raw):
        m = similarity_transform(r, a)
        np.testing.assert_allclose(apply_transform(m, r), a, atol=1e-9)
    none = training_set(pop, split, alignment="none")
    np.testing.assert_allclose(none.shapes, raw)
    sub = training_set(pop, split, vertex_ids=[0, 3, 5, 9])
    assert sub.n_vertices == 4 and sub.faces is None
    with pytest.raises(ValueError):
        sub.mesh(sub.mean)
    with pytest.raises(ValueError):
        training_set(pop, split, alignment="affine")


# ---------------------------------------------------------------------------------------------
# Linear PCA
# ---------------------------------------------------------------------------------------------
def test_pca_fit_project_reconstruct():
    x = _shapes(30, 20, rank=4)
    model = PCAModel.fit(x)
    assert model.n_components == 4  # the rank of the centred data
    np.testing.assert_allclose(model.components.T @ model.components, np.eye(4), atol=1e-10)
    scores = np.stack([model.project(s) for s in x])
    np.testing.assert_allclose(scores.mean(axis=0), 0.0, atol=1e-8)
    np.testing.assert_allclose(scores.var(axis=0, ddof=1), model.variances_mm2, rtol=1e-8)
    assert np.all(np.diff(model.variances_mm2) <= 0)
    for s, sc in zip(x, scores):
        np.testing.assert_allclose(model.reconstruct(sc), s, atol=1e-8)
    c = model.compactness()
    assert np.all(np.diff(c) >= 0) and c[-1] == pytest.approx(1.0)
    truncated = PCAModel.fit(x, n_components=2)
    assert truncated.compactness()[-1] < 1.0
    np.testing.assert_allclose(truncated.compactness(), c[:2])
    with pytest.raises(ValueError):
        PCAModel.fit(x, n_components=6)


def test_pca_generalisation_is_exact_once_the_subspace_is_spanned():
    x = _shapes(25, 15, rank=3)
    g = pca_generalisation(x, components=[1, 2, 3])
    assert g["mean_mm"][0] > g["mean_mm"][1] > g["mean_mm"][2]
    assert g["mean_mm"][2] < 1e-8
    assert g["rms_mm"].shape == (3, 25)


def test_best_3d_fit_undoes_a_rigid_motion():
    x = _shapes(25, 15, rank=3)
    model = PCAModel.fit(x[:-1])
    target = apply_transform(_random_rigid(np.random.default_rng(2)), x[-1])
    inst, m, rms = fit_to_shape(lambda s: model.approximate(s), model.mean_shape(), target)
    assert rms < 1e-4
    np.testing.assert_allclose(inst, target, atol=1e-3)


# ---------------------------------------------------------------------------------------------
# Kernel PCA
# ---------------------------------------------------------------------------------------------
def test_kpca_normalisation_centring_and_projection():
    x = _shapes(30, 20, rank=3, nonlinear=1.0)
    model = KernelPCA.fit(x, sigma_mm=20.0)
    kmat = model.kernel
    r = kmat.mean(axis=1)
    kc = kmat - r[:, None] - r[None, :] + kmat.mean()
    # Eq. 6: unit-length feature-space axes; the axes are orthogonal
    np.testing.assert_allclose(model.alphas.T @ kc @ model.alphas, np.eye(model.n_components), atol=1e-7)
    np.testing.assert_allclose(model.mu * np.sum(model.alphas ** 2, axis=0), 1.0, rtol=1e-8)
    theta = model.training_parameters()
    np.testing.assert_allclose(theta.mean(axis=0), 0.0, atol=1e-8)  # centred
    np.testing.assert_allclose(np.sum(theta ** 2, axis=0), model.mu, rtol=1e-6)
    np.testing.assert_allclose(model.project(x[4]), theta[4], atol=1e-8)  # Eq. 7
    assert np.all(np.diff(model.compactness()) >= -1e-12) and model.compactness()[-1] == pytest.approx(1.0)


def test_kpca_preimage_of_a_training_shape_returns_it():
    x = _shapes(30, 20, rank=3, nonlinear=1.0)
    for sigma in (15.0, 40.0):
        model = KernelPCA.fit(x, sigma_mm=sigma)
        for i in (0, 7, 19):
            theta = model.project(x[i])
            d2 = model.input_sqdist(theta)
            assert d2[i] == pytest.approx(0.0, abs=1e-6)
            np.testing.assert_allclose(d2, pairwise_sqdist(x)[i], atol=1e-5 * pairwise_sqdist(x).max())
            np.testing.assert_allclose(model.preimage(theta, n_neighbours=10), x[i], atol=1e-3)


def test_kpca_with_a_very_wide_kernel_is_linear_pca():
    x = _shapes(30, 20, rank=4)
    n = x.shape[1]
    pca = PCAModel.fit(x)
    sigma = 1e4
    model = KernelPCA.fit(x, sigma_mm=sigma, n_neighbours=len(x), rank_tol=1e-6)
    np.testing.assert_allclose(model.compactness()[:4], pca.compactness(), atol=1e-6)
    test = x[3] + np.random.default_rng(5).normal(size=x[3].shape) * 0.5  # not a training shape
    theta = model.project(test, 4)
    scores = pca.project(test, 4)
    np.testing.assert_allclose(np.abs(theta) * sigma * np.sqrt(n), np.abs(scores), rtol=1e-4)
    for k in (1, 2, 4):
        np.testing.assert_allclose(model.approximate(test, k), pca.approximate(test, k), atol=1e-3)


def test_kpca_curves_and_generalisation_shapes():
    x = _shapes(20, 12, rank=3, nonlinear=0.5)
    curves = compactness_curves(x, sigmas_mm=(5.0, 1e3), components=5)
    assert curves["components"] == [1, 2, 3, 4, 5]
    # a wider kernel is more compact; a very wide one matches PCA
    assert curves["kpca"][1e3][0] > curves["kpca"][5.0][0]
    np.testing.assert_allclose(curves["kpca"][1e3], curves["pca"], atol=1e-3)
    g = kpca_generalisation(x, sigmas_mm=(1e3,), components=[1, 3], subset=[0, 5, 9])
    lin = pca_generalisation(x, components=[1, 3], subset=[0, 5, 9])
    assert g["rms_mm"][1e3].shape == (2, 3)
    np.testing.assert_allclose(g["mean_mm"][1e3], lin["mean_mm"], rtol=0.05, atol=0.05)


def test_kpca_rejects_bad_input():
    x = _shapes(10, 5, rank=2)
    with pytest.raises(ValueError):
        KernelPCA.fit(x, sigma_mm=0.0)
    with pytest.raises(ValueError):
        KernelPCA.fit(x[:1], sigma_mm=10.0)
    model = KernelPCA.fit(x, sigma_mm=10.0)
    with pytest.raises(ValueError):
        model.project(np.zeros((4, 3)))
    with pytest.raises(ValueError):
        model.project(x[0], n_components=model.n_components + 1)


# ---------------------------------------------------------------------------------------------
# The real population
# ---------------------------------------------------------------------------------------------
@pytest.mark.network
def test_real_population_training_sets(population):
    full = training_set(population["femur"])
    assert full.n_train == 314 and tuple(full.test_subjects) == DEFAULT_TEST_SUBJECTS
    assert full.faces is not None and full.mesh(full.mean).is_closed
    # the gauge: the aligned mean stays in the population's frame
    assert surface_rms(full.mean, population["femur"].mean_vertices) < 1.0
    for bone in ("femur", "tibia"):
        pop = population[bone]
        ts = training_set(pop, vertex_ids=np.arange(0, pop.n_vertices, 5))
        model = PCAModel.fit(ts.shapes, n_components=12)
        # rigid alignment keeps size: the first mode (size) holds almost all the variance
        assert model.compactness()[0] > 0.99
        # the subjects are 10-mode reconstructions: 10 components rebuild a held-out subject almost exactly
        rms10 = [surface_rms(model.approximate(t, 10), t) for t in ts.test_shapes]
        rms1 = [surface_rms(model.approximate(t, 1), t) for t in ts.test_shapes]
        assert max(rms10) < 0.15 and np.mean(rms1) > 0.5


@pytest.mark.network
def test_real_population_kpca_does_not_beat_pca(population):
    ts = training_set(population["femur"], vertex_ids=np.arange(0, population["femur"].n_vertices, 8))
    pca = PCAModel.fit(ts.shapes, n_components=10)
    kpca = KernelPCA.fit(ts.shapes, sigma_mm=50.0)
    for k in (3, 10):
        lin = np.mean([surface_rms(pca.approximate(t, k), t) for t in ts.test_shapes])
        ker = np.mean([surface_rms(kpca.approximate(t, k), t) for t in ts.test_shapes])
        assert lin < ker
