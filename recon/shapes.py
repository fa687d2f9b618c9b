"""Statistical shape models of bones: a mean surface, linear modes, and the training subjects' scores.

A :class:`BonePopulation` is one bone's share of a (possibly coupled) PCA shape
model: ``vertices = mean + modes @ scores`` with ``scores`` in the modes' own
units (mm; a score's variance across the population is ``variances_mm2``).
Reading the model from disk is :mod:`sessions.population`'s job; this module
does no file I/O.

In a coupled model (several bones sharing one PCA) every bone's
``BonePopulation`` shares the same score vector: using one vector on the femur,
tibia and fibula gives one consistent subject.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .mesh import SurfaceMesh

__all__ = ["BonePopulation", "OUTLIER_SUBJECTS"]

#: Training subjects of the articulated-ssm 0.2.0 right-side population that are outliers (from the
#: design notes; they also have the three largest squared Mahalanobis distances of their scores: 288,
#: 53 and 47 against 34 for the next). Exclude them when a "typical" subject is wanted. The left-side
#: model has 324 subjects in another order, so these indices do not apply to it.
OUTLIER_SUBJECTS = (89, 170, 271)


def _readonly(a, dtype) -> np.ndarray:
    a = np.array(a, dtype=dtype, copy=True)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class BonePopulation:
    """One bone of a PCA shape model (all lengths mm).

    Attributes
    ----------
    bone : str
        "femur", "tibia" or "fibula".
    side : str
        "right" or "left".
    mean_vertices : (N, 3) float64
        Mean shape, mm, in the model's frame (for articulated-ssm the ISB pelvis
        frame: x anterior, y superior, z to the patient's right).
    faces : (F, 3) int32
        Triangles into ``mean_vertices``, wound outward.
    modes : (3N, M) float64
        This bone's rows of the (coupled) PCA modes, vertex-major (x0, y0, z0, x1, ...).
    variances_mm2 : (M,) float64
        Variance of each mode's score over the training population (mm^2).
    subject_scores : (M, S) float64
        Raw scores of the S training subjects: ``mean + modes @ subject_scores[:, i]``
        rebuilds subject i (to the model's M-mode accuracy).
    landmarks : dict[str, ndarray]
        Region or landmark name -> vertex indices (int64, into this bone's vertices).
    outlier_subjects : tuple[int, ...]
        Training subjects known to be outliers (:data:`OUTLIER_SUBJECTS` for the
        right side of articulated-ssm; none established for the left side).
    """

    bone: str
    side: str
    mean_vertices: np.ndarray
    faces: np.ndarray
    modes: np.ndarray
    variances_mm2: np.ndarray
    subject_scores: np.ndarray
    landmarks: dict = field(default_factory=dict)
    outlier_subjects: tuple = ()

    def __post_init__(self):
        mean = _readonly(self.mean_vertices, np.float64)
        faces = _readonly(self.faces, np.int32)
        modes = _readonly(self.modes, np.float64)
        var = _readonly(self.variances_mm2, np.float64).reshape(-1)
        scores = _readonly(self.subject_scores, np.float64)
        if mean.ndim != 2 or mean.shape[1] != 3:
            raise ValueError(f"{self.bone}: mean_vertices must be (N, 3), got {mean.shape}")
        n = len(mean)
        if faces.ndim != 2 or faces.shape[1] != 3 or (faces.size and (faces.min() < 0 or faces.max() >= n)):
            raise ValueError(f"{self.bone}: faces must be (F, 3) indices into {n} vertices")
        if modes.ndim != 2 or modes.shape[0] != 3 * n:
            raise ValueError(f"{self.bone}: modes must be (3N, M) = ({3 * n}, M), got {modes.shape}")
        m = modes.shape[1]
        if var.shape != (m,):
            raise ValueError(f"{self.bone}: variances_mm2 must have shape ({m},), got {var.shape}")
        if np.any(var < 0):
            raise ValueError(f"{self.bone}: variances must be non-negative")
        if scores.ndim != 2 or scores.shape[0] != m:
            raise ValueError(f"{self.bone}: subject_scores must be (M, S) with M = {m}, got {scores.shape}")
        landmarks = {}
        for name, idx in dict(self.landmarks).items():
            idx = _readonly(np.atleast_1d(idx), np.int64)
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise ValueError(f"{self.bone}: landmark {name!r} refers to vertices outside 0..{n - 1}")
            landmarks[str(name)] = idx
        outliers = tuple(int(i) for i in self.outlier_subjects)
        if any(not 0 <= i < scores.shape[1] for i in outliers):
            raise ValueError(f"{self.bone}: outlier_subjects must be subject indices 0..{scores.shape[1] - 1}")
        object.__setattr__(self, "outlier_subjects", outliers)
        for key, value in (("mean_vertices", mean), ("faces", faces), ("modes", modes),
                           ("variances_mm2", var), ("subject_scores", scores), ("landmarks", landmarks)):
            object.__setattr__(self, key, value)

    # -- sizes ----------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return len(self.mean_vertices)

    @property
    def n_modes(self) -> int:
        return self.modes.shape[1]

    @property
    def n_subjects(self) -> int:
        return self.subject_scores.shape[1]

    @property
    def sd_mm(self) -> np.ndarray:
        """Standard deviation of each mode's score (mm)."""
        return np.sqrt(self.variances_mm2)

    @property
    def inlier_subjects(self) -> np.ndarray:
        """Indices of the training subjects that are not in :attr:`outlier_subjects`."""
        return np.setdiff1d(np.arange(self.n_subjects), np.array(self.outlier_subjects, dtype=np.int64))

    # -- shapes ---------------------------------------------------------------
    @property
    def name(self) -> str:
        return f"{self.side}_{self.bone}"

    @cached_property
    def _mean_mesh(self) -> SurfaceMesh:
        return SurfaceMesh(self.mean_vertices, self.faces, name=f"{self.name}_mean")

    def mean_mesh(self) -> SurfaceMesh:
        """The mean shape as a surface mesh (mm)."""
        return self._mean_mesh

    def mesh(self, vertices, name: str | None = None) -> SurfaceMesh:
        """This bone's connectivity with new vertex positions (N, 3) mm; shares the edge topology."""
        template = self._mean_mesh
        template.edges  # compute the topology once; meshes made from the template share it
        mesh = SurfaceMesh(vertices, template.faces, name=name or f"{self.name}_instance")
        if mesh.n_vertices != self.n_vertices:
            raise ValueError(f"{self.name}: expected ({self.n_vertices}, 3) vertices, got {mesh.vertices.shape}")
        mesh.__dict__["_edge_topology"] = template.__dict__["_edge_topology"]  # as SurfaceMesh.with_vertices does
        return mesh

    def instance_vertices(self, scores) -> np.ndarray:
        """``mean + modes[:, :k] @ scores`` as (N, 3) mm; ``scores`` is (k,) raw scores, k <= M."""
        s = np.asarray(scores, dtype=np.float64)
        if s.ndim != 1 or not 0 < len(s) <= self.n_modes:
            raise ValueError(f"{self.name}: scores must have shape (k,) with 1 <= k <= {self.n_modes}, got {s.shape}")
        if not np.all(np.isfinite(s)):
            raise ValueError(f"{self.name}: scores must be finite")
        flat = self.mean_vertices.reshape(-1) + self.modes[:, : len(s)] @ s
        return flat.reshape(-1, 3)

    def instance_mesh(self, scores, name: str | None = None) -> SurfaceMesh:
        """:meth:`instance_vertices` as a mesh."""
        return self.mesh(self.instance_vertices(scores), name=name)

    def subject_vertices(self, i: int) -> np.ndarray:
        """Training subject ``i`` rebuilt from its scores, (N, 3) mm."""
        return self.instance_vertices(self.subject_scores[:, self._subject_index(i)])

    def subject_mesh(self, i: int) -> SurfaceMesh:
        """Training subject ``i`` as a mesh named e.g. ``right_femur_subject007``."""
        i = self._subject_index(i)
        return self.mesh(self.subject_vertices(i), name=f"{self.name}_subject{i:03d}")

    def _subject_index(self, i) -> int:
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)):
            raise TypeError(f"subject index must be an integer, got {type(i).__name__}")
        if not -self.n_subjects <= i < self.n_subjects:
            raise IndexError(f"{self.name}: subject {i} out of range (0..{self.n_subjects - 1})")
        return int(i) % self.n_subjects

    def standardised_scores(self, scores) -> np.ndarray:
        """Raw scores (k,) mm -> scores in standard deviations."""
        s = np.asarray(scores, dtype=np.float64)
        return s / self.sd_mm[: s.shape[0]]

    def sample_scores(self, rng, clip_sd: float = 3.0) -> np.ndarray:
        """Random raw scores (M,) mm: independent Gaussians with ``variances_mm2``, clipped to +/- ``clip_sd`` SD.

        ``rng`` is a :class:`numpy.random.Generator` (or a seed). For a coupled
        model, sample once and use the same vector for every bone of a subject.
        """
        rng = np.random.default_rng(rng)
        if not clip_sd > 0:
            raise ValueError(f"clip_sd must be positive, got {clip_sd}")
        z = np.clip(rng.standard_normal(self.n_modes), -clip_sd, clip_sd)
        return z * self.sd_mm
