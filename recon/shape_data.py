"""Training data for bone shape models: Procrustes alignment, a held-out split, leave-one-out.

The bone population (:class:`recon.shapes.BonePopulation`, read by
:mod:`sessions.population`) gives every training subject's femur and tibia in vertex
correspondence. :func:`training_set` turns one bone of it into the arrays the shape
models (:mod:`recon.ssm`, :mod:`recon.kpca`) are fitted to.

Alignment: rigid, size kept
---------------------------
Shapes are aligned by generalised Procrustes analysis (:func:`procrustes_align`),
**rigid by default** (rotation + translation, no scaling). The population's mode 0 is
overall size (femur length 220-539 mm); the reconstruction has to recover the
patient's size from the images, so size must stay in the shape model rather than be
divided out. ``alignment="similarity"`` (scaling too) is available for studying shape
without size; ``"none"`` keeps the population's own frame.

The gauge is fixed to the first reference (the population mean unless another is
given): after every iteration the new mean is rigidly (or, with scaling, by
similarity) registered back onto the reference, so the aligned shapes and the models'
means stay in the population's ISB frame (x anterior, y superior, z right) and a
model instance can be compared with the population's own meshes directly.

Held-out split
--------------
:func:`held_out_split` draws ``n_test`` evaluation subjects (default 10) with
``numpy.random.default_rng(seed)`` (default seed :data:`DEFAULT_SPLIT_SEED`) from the
subjects that are not outliers; the outliers (``OUTLIER_SUBJECTS`` = 89, 170, 271 for
the right side) are excluded from both training and evaluation. The test subjects
never enter training. With the defaults on the 327-subject right-side population the
evaluation subjects are :data:`DEFAULT_TEST_SUBJECTS` (checked by a test).

Caveat, stated plainly
----------------------
The population's subject meshes are 10-mode PCA reconstructions (``mean + modes @
scores``): every training shape lies in one 10-dimensional affine subspace (before
alignment; rigid alignment moves them only by fractions of a millimetre, the subjects
already share one frame). A linear PCA with 10 components therefore reproduces a
held-out subject almost exactly, and any "generalisation" number at 10 components
measures alignment residue, not anatomy. Evaluate against the number of components
(1..10) instead, where the curve says how fast a model captures the population.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterator

import numpy as np

from .mesh import SurfaceMesh

__all__ = [
    "DEFAULT_SPLIT_SEED", "DEFAULT_TEST_SUBJECTS", "HeldOutSplit", "held_out_split", "similarity_transform",
    "apply_transform", "ProcrustesResult", "procrustes_align", "ShapeTrainingSet", "training_set",
    "leave_one_out", "surface_rms",
]

#: Seed of the documented held-out split (issue 4).
DEFAULT_SPLIT_SEED = 4
#: The evaluation subjects of ``held_out_split(327, n_test=10, seed=4, exclude=(89, 170, 271))``.
DEFAULT_TEST_SUBJECTS = (26, 147, 163, 198, 230, 282, 301, 302, 314, 315)

_ALIGNMENTS = ("rigid", "similarity", "none")


def surface_rms(a, b) -> float:
    """Eq. 19 of the KPCA paper: ``sqrt(mean_i |a_i - b_i|^2)`` over corresponding points (mm)."""
    a = np.asarray(a, float).reshape(-1, 3)
    b = np.asarray(b, float).reshape(-1, 3)
    if a.shape != b.shape:
        raise ValueError(f"surface_rms needs corresponding point sets of equal size, got {a.shape} and {b.shape}")
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


# ---------------------------------------------------------------------------------------------
# Split
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HeldOutSplit:
    """Subject indices: ``train`` and ``test`` are disjoint; ``excluded`` are in neither."""

    n_subjects: int
    train: tuple
    test: tuple
    excluded: tuple
    seed: int

    def __post_init__(self):
        tr, te, ex = set(self.train), set(self.test), set(self.excluded)
        if tr & te or tr & ex or te & ex:
            raise ValueError("train, test and excluded subjects must be disjoint")
        if not all(0 <= i < self.n_subjects for i in tr | te | ex):
            raise ValueError(f"subject indices must be in 0..{self.n_subjects - 1}")

    def describe(self) -> str:
        return (f"{len(self.train)} training subjects, {len(self.test)} held-out evaluation subjects "
                f"{list(self.test)} (seed {self.seed}), excluded from both: {list(self.excluded)}")


def held_out_split(n_subjects: int, n_test: int = 10, seed: int = DEFAULT_SPLIT_SEED,
                   exclude=None) -> HeldOutSplit:
    """A deterministic split: ``n_test`` evaluation subjects drawn with ``default_rng(seed)``.

    ``exclude`` (default: :data:`recon.shapes.OUTLIER_SUBJECTS` when ``n_subjects`` is 327,
    else none) are left out of both sets.
    """
    from .shapes import OUTLIER_SUBJECTS

    n_subjects = int(n_subjects)
    if exclude is None:
        exclude = OUTLIER_SUBJECTS if n_subjects == 327 else ()
    excluded = tuple(sorted({int(i) for i in exclude if 0 <= int(i) < n_subjects}))
    candidates = np.setdiff1d(np.arange(n_subjects), np.array(excluded, dtype=np.int64))
    n_test = int(n_test)
    if not 0 <= n_test < len(candidates):
        raise ValueError(f"n_test must be in 0..{len(candidates) - 1} (some subjects must remain to train), got {n_test}")
    test = np.sort(np.random.default_rng(int(seed)).choice(candidates, size=n_test, replace=False))
    train = np.setdiff1d(candidates, test)
    return HeldOutSplit(n_subjects, tuple(int(i) for i in train), tuple(int(i) for i in test), excluded, int(seed))


def leave_one_out(n: int, subset=None) -> Iterator[tuple[np.ndarray, int]]:
    """``(training indices, held-out index)`` for each held-out index in ``subset`` (default all of 0..n-1)."""
    n = int(n)
    if n < 2:
        raise ValueError("leave-one-out needs at least two shapes")
    every = np.arange(n)
    for i in (every if subset is None else np.asarray(subset, dtype=np.int64)):
        if not 0 <= i < n:
            raise IndexError(f"held-out index {i} out of range 0..{n - 1}")
        yield np.delete(every, i), int(i)


# ---------------------------------------------------------------------------------------------
# Procrustes
# ---------------------------------------------------------------------------------------------
def similarity_transform(source, target, scaling: bool = False, weights=None) -> np.ndarray:
    """Least-squares 4x4 ``T`` with ``T(source) ~ target`` (Umeyama 1991), rigid unless ``scaling``.

    ``source``, ``target``: (N, d) corresponding points, d = 2 or 3 (the returned matrix is
    (d+1, d+1)); optional non-negative ``weights`` (N,). Reflections are excluded.
    """
    a = np.asarray(source, float)
    b = np.asarray(target, float)
    if a.shape != b.shape or a.ndim != 2 or a.shape[1] not in (2, 3):
        raise ValueError(f"need two (N, 2) or (N, 3) point sets of equal shape, got {a.shape}, {b.shape}")
    d = a.shape[1]
    w = np.ones(len(a)) if weights is None else np.asarray(weights, float).reshape(-1)
    if len(w) != len(a) or np.any(w < 0) or not w.sum() > 0:
        raise ValueError("weights must be non-negative, one per point, not all zero")
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    a0, b0 = a - ca, b - cb
    cov = (b0 * w[:, None]).T @ a0
    u, s, vt = np.linalg.svd(cov)
    e = np.ones(d)
    e[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    r = (u * e) @ vt
    scale = 1.0
    if scaling:
        var_a = float(np.sum(w * np.sum(a0 ** 2, axis=1)))
        scale = float(np.sum(s * e) / var_a) if var_a > 0 else 1.0
    m = np.eye(d + 1)
    m[:d, :d] = scale * r
    m[:d, d] = cb - scale * r @ ca
    return m


def apply_transform(matrix, points) -> np.ndarray:
    """Points (..., d) mapped by a (d+1, d+1) homogeneous transform."""
    m = np.asarray(matrix, float)
    p = np.asarray(points, float)
    d = m.shape[0] - 1
    return p @ m[:d, :d].T + m[:d, d]


def _apply_batch(transforms, x) -> np.ndarray:
    return np.matmul(x, np.transpose(transforms[:, :3, :3], (0, 2, 1))) + transforms[:, None, :3, 3]


def _batch_similarity(x, target, scaling: bool) -> np.ndarray:
    """:func:`similarity_transform` of every shape of (S, N, 3) ``x`` onto (N, 3) ``target`` at once."""
    ca = x.mean(axis=1)
    cb = target.mean(axis=0)
    a0 = x - ca[:, None, :]
    b0 = target - cb
    cov = np.matmul(b0.T[None], a0) / x.shape[1]
    u, sv, vt = np.linalg.svd(cov)
    e = np.ones((len(x), 3))
    e[:, 2] = np.where(np.linalg.det(u @ vt) < 0, -1.0, 1.0)
    r = np.einsum("sij,sj,sjk->sik", u, e, vt)
    scale = np.ones(len(x))
    if scaling:
        var_a = np.mean(np.sum(a0 ** 2, axis=2), axis=1)
        scale = np.sum(sv * e, axis=1) / np.where(var_a > 0, var_a, 1.0)
    m = np.repeat(np.eye(4)[None], len(x), axis=0)
    m[:, :3, :3] = scale[:, None, None] * r
    m[:, :3, 3] = cb - np.einsum("sij,sj->si", m[:, :3, :3], ca)
    return m


@dataclass(frozen=True, eq=False)
class ProcrustesResult:
    """``aligned[i] = apply_transform(transforms[i], shapes[i])``; ``mean`` is the aligned mean."""

    aligned: np.ndarray
    transforms: np.ndarray
    mean: np.ndarray
    iterations: int
    converged: bool


def procrustes_align(shapes, reference=None, scaling: bool = False, max_iterations: int = 50,
                     tol_mm: float = 1e-6) -> ProcrustesResult:
    """Generalised Procrustes analysis of (S, N, 3) corresponding shapes.

    Each iteration aligns every shape to the current mean (:func:`similarity_transform`,
    rigid unless ``scaling``), averages, and registers the new mean back onto
    ``reference`` (default: the plain mean of the inputs) so the result keeps the
    reference's position, orientation (and, with scaling, size). Stops when the mean
    moves less than ``tol_mm`` (RMS per vertex).
    """
    x = np.asarray(shapes, float)
    if x.ndim != 3 or x.shape[2] != 3 or len(x) < 1:
        raise ValueError(f"shapes must be (S, N, 3), got {x.shape}")
    ref = x.mean(axis=0) if reference is None else np.asarray(reference, float)
    if ref.shape != x.shape[1:]:
        raise ValueError(f"reference must be ({x.shape[1]}, 3), got {ref.shape}")
    mean = ref.copy()
    converged = False
    it = 0
    for it in range(1, int(max_iterations) + 1):
        transforms = _batch_similarity(x, mean, scaling)
        aligned = _apply_batch(transforms, x)
        new = apply_transform(similarity_transform(aligned.mean(axis=0), ref, scaling), aligned.mean(axis=0))
        change = float(np.sqrt(np.mean(np.sum((new - mean) ** 2, axis=1))))
        mean = new
        if change < tol_mm:
            converged = True
            break
    transforms = _batch_similarity(x, mean, scaling)
    aligned = _apply_batch(transforms, x)
    return ProcrustesResult(aligned, transforms, aligned.mean(axis=0), it, converged)


# ---------------------------------------------------------------------------------------------
# Training sets
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ShapeTrainingSet:
    """One bone's aligned training and held-out shapes (mm).

    Attributes
    ----------
    bone : str
    shapes : (S, N, 3) aligned training shapes; ``subjects[i]`` is the population index of ``shapes[i]``.
    test_shapes : (T, N, 3) held-out shapes aligned onto the training mean (same alignment kind);
        ``test_subjects[i]`` their population indices. Never used for fitting.
    mean : (N, 3) the aligned training mean.
    faces : (F, 3) or None (None when only a subset of the vertices was taken).
    vertex_ids : (N,) the population vertex indices kept.
    alignment : "rigid", "similarity" or "none".
    split : the :class:`HeldOutSplit`.
    """

    bone: str
    shapes: np.ndarray
    subjects: np.ndarray
    test_shapes: np.ndarray
    test_subjects: np.ndarray
    mean: np.ndarray
    faces: np.ndarray | None
    vertex_ids: np.ndarray
    alignment: str
    split: HeldOutSplit

    @property
    def n_vertices(self) -> int:
        return self.shapes.shape[1]

    @property
    def n_train(self) -> int:
        return len(self.shapes)

    @property
    def matrix(self) -> np.ndarray:
        """Training shapes as rows (S, 3N), vertex-major (x0, y0, z0, x1, ...)."""
        return self.shapes.reshape(len(self.shapes), -1)

    @property
    def test_matrix(self) -> np.ndarray:
        return self.test_shapes.reshape(len(self.test_shapes), -1)

    def mesh(self, vertices, name: str | None = None) -> SurfaceMesh:
        if self.faces is None:
            raise ValueError("this training set keeps a vertex subset only; it has no faces")
        return SurfaceMesh(np.asarray(vertices, float).reshape(-1, 3), self.faces, name=name or f"{self.bone}_shape")


def training_set(population, split: HeldOutSplit | None = None, alignment: str = "rigid",
                 vertex_ids=None, max_train: int | None = None) -> ShapeTrainingSet:
    """Aligned training and held-out shapes of one bone of a :class:`recon.shapes.BonePopulation`.

    ``split`` defaults to :func:`held_out_split` (10 evaluation subjects, seed
    :data:`DEFAULT_SPLIT_SEED`, outliers excluded). ``alignment`` "rigid" (default; keeps
    size, see the module notes), "similarity" or "none". ``vertex_ids`` keeps a subset of
    the vertices (for fast experiments; the result then has no faces); ``max_train`` keeps
    only the first training subjects (again for speed).
    """
    if alignment not in _ALIGNMENTS:
        raise ValueError(f"alignment must be one of {_ALIGNMENTS}, got {alignment!r}")
    if split is None:
        split = held_out_split(population.n_subjects, exclude=population.outlier_subjects)
    if split.n_subjects != population.n_subjects:
        raise ValueError(f"the split is for {split.n_subjects} subjects, the population has {population.n_subjects}")
    train = np.array(split.train, dtype=np.int64)
    if max_train is not None:
        train = train[: int(max_train)]
    test = np.array(split.test, dtype=np.int64)
    if vertex_ids is None:
        ids = np.arange(population.n_vertices)
        faces = population.faces
    else:
        ids = np.unique(np.asarray(vertex_ids, dtype=np.int64))
        if ids.size < 3 or ids[0] < 0 or ids[-1] >= population.n_vertices:
            raise ValueError("vertex_ids must hold at least 3 valid vertex indices")
        faces = None

    def shapes_of(indices):
        if len(indices) == 0:
            return np.zeros((0, len(ids), 3))
        flat = population.mean_vertices.reshape(-1)[None, :] + (population.modes @ population.subject_scores[:, indices]).T
        return flat.reshape(len(indices), -1, 3)[:, ids, :]

    x = shapes_of(train)
    t = shapes_of(test)
    ref = population.mean_vertices[ids]
    if alignment == "none":
        aligned, mean = x, x.mean(axis=0)
        test_aligned = t
    else:
        scaling = alignment == "similarity"
        result = procrustes_align(x, reference=ref, scaling=scaling)
        aligned, mean = result.aligned, result.mean
        test_aligned = np.stack([apply_transform(similarity_transform(s, mean, scaling), s) for s in t]) if len(t) else t
    for a in (aligned, test_aligned, mean, ids):
        a.setflags(write=False)
    return ShapeTrainingSet(population.bone, aligned, train, test_aligned, test, mean, faces, ids, alignment, split)
