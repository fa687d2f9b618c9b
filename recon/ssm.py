"""Linear PCA shape model (point distribution model, Cootes et al. 1995); pure numpy, no files.

A shape is a flat vector of corresponding vertices ``x = (x0, y0, z0, x1, ...)`` (mm).
:meth:`PCAModel.fit` centres the training shapes and takes an economy SVD of the
(S, 3N) data matrix: ``components[:, k]`` are orthonormal (3N,) modes and
``variances_mm2[k] = s_k^2 / (S - 1)`` the sample variance of the training scores
along each (mm^2, of the flat vector: divide by N for the mean squared per-vertex
displacement). A shape's scores are ``components.T @ (x - mean)`` (mm) and
``mean + components[:, :k] @ scores`` rebuilds it from the first ``k`` modes.

Generalisation (leave-one-out RMS against the number of components) and compactness
(cumulative variance fraction) follow Styner et al. 2003 and the KPCA paper's
Fig. 15 / 16; :func:`generalisation` is the linear half of
:func:`recon.kpca.generalisation`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shape_data import apply_transform, similarity_transform, surface_rms

__all__ = ["PCAModel", "generalisation", "fit_to_shape"]


def _as_rows(shapes) -> np.ndarray:
    x = np.asarray(shapes, float)
    if x.ndim == 3:
        if x.shape[2] != 3:
            raise ValueError(f"shapes must be (S, N, 3) or (S, 3N), got {x.shape}")
        x = x.reshape(len(x), -1)
    if x.ndim != 2 or x.shape[1] % 3:
        raise ValueError(f"shapes must be (S, N, 3) or (S, 3N), got {x.shape}")
    return x


@dataclass(frozen=True, eq=False)
class PCAModel:
    """``mean`` (3N,), ``components`` (3N, K) orthonormal, ``variances_mm2`` (K,), ``total_variance_mm2``.

    ``total_variance_mm2`` is the training set's whole variance (sum over all S-1
    possible modes), so :meth:`compactness` is the fraction captured even when only K
    modes are kept.
    """

    mean: np.ndarray
    components: np.ndarray
    variances_mm2: np.ndarray
    total_variance_mm2: float
    n_training: int

    def __post_init__(self):
        for name in ("mean", "components", "variances_mm2"):
            a = np.array(getattr(self, name), dtype=np.float64, copy=True)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        if self.mean.ndim != 1 or self.components.shape[0] != self.mean.shape[0]:
            raise ValueError("components must be (3N, K) with 3N = len(mean)")
        if self.variances_mm2.shape != (self.components.shape[1],):
            raise ValueError("one variance per component")

    # -- fitting ----------------------------------------------------------------
    @classmethod
    def fit(cls, shapes, n_components: int | None = None, gram=None) -> "PCAModel":
        """PCA of (S, N, 3) or (S, 3N) training shapes; keeps ``n_components`` (default all S-1).

        ``gram`` optionally gives the (S, S) inner products of the rows minus any common
        vector ``c`` (``(x - c) @ (x - c).T``), e.g. a block of a Gram matrix computed once
        for many leave-one-out folds; it only saves time.
        """
        x = _as_rows(shapes)
        s = len(x)
        if s < 2:
            raise ValueError("PCA needs at least two training shapes")
        mean = x.mean(axis=0)
        xc = x - mean
        # economy SVD through the (S, S) Gram matrix: S is a few hundred, 3N ~ 15 000
        if gram is None:
            gram = xc @ xc.T
        else:
            g = np.asarray(gram, float)
            if g.shape != (s, s):
                raise ValueError(f"gram must be ({s}, {s}), got {g.shape}")
            r = g.mean(axis=1)
            gram = g - r[:, None] - r[None, :] + g.mean()
        w, v = np.linalg.eigh(0.5 * (gram + gram.T))
        order = np.argsort(w)[::-1]
        w, v = np.clip(w[order], 0.0, None), v[:, order]
        rank = int(np.sum(w > max(w[0], 1e-300) * 1e-12)) if w[0] > 0 else 0
        k = min(rank, s - 1) if n_components is None else int(n_components)
        if not 0 <= k <= min(rank, s - 1):
            raise ValueError(f"n_components must be in 0..{min(rank, s - 1)} for this training set, got {n_components}")
        sv = np.sqrt(w[:k])
        comps = (xc.T @ v[:, :k]) / np.where(sv > 0, sv, 1.0)
        # make the sign deterministic: largest-magnitude loading positive
        flip = np.sign(comps[np.argmax(np.abs(comps), axis=0), np.arange(k)])
        comps *= np.where(flip == 0, 1.0, flip)
        return cls(mean, comps, w[:k] / (s - 1), float(w.sum() / (s - 1)), s)

    # -- sizes ------------------------------------------------------------------
    @property
    def n_components(self) -> int:
        return self.components.shape[1]

    @property
    def n_vertices(self) -> int:
        return self.mean.shape[0] // 3

    @property
    def sd_mm(self) -> np.ndarray:
        return np.sqrt(self.variances_mm2)

    def compactness(self) -> np.ndarray:
        """Cumulative fraction of the training variance captured by the first 1..K components."""
        return np.cumsum(self.variances_mm2) / self.total_variance_mm2

    # -- shapes -----------------------------------------------------------------
    def project(self, shape, n_components: int | None = None) -> np.ndarray:
        """Scores (k,) mm of a (N, 3) or (3N,) shape on the first ``k`` components (default all)."""
        k = self._k(n_components)
        x = np.asarray(shape, float).reshape(-1)
        if x.shape != self.mean.shape:
            raise ValueError(f"expected a shape of {self.n_vertices} vertices, got {x.size // 3}")
        return self.components[:, :k].T @ (x - self.mean)

    def reconstruct(self, scores) -> np.ndarray:
        """``mean + components[:, :k] @ scores`` as (N, 3) mm."""
        s = np.asarray(scores, float).reshape(-1)
        if len(s) > self.n_components:
            raise ValueError(f"at most {self.n_components} scores, got {len(s)}")
        return (self.mean + self.components[:, : len(s)] @ s).reshape(-1, 3)

    def approximate(self, shape, n_components: int | None = None) -> np.ndarray:
        """The model's closest instance (orthogonal projection) to a shape in the model frame, (N, 3)."""
        return self.reconstruct(self.project(shape, n_components))

    def mean_shape(self) -> np.ndarray:
        return self.mean.reshape(-1, 3)

    def _k(self, n_components) -> int:
        k = self.n_components if n_components is None else int(n_components)
        if not 0 <= k <= self.n_components:
            raise ValueError(f"n_components must be in 0..{self.n_components}, got {n_components}")
        return k


def fit_to_shape(approximate, mean_shape, target, scaling: bool = False, iterations: int = 30,
                 tol_mm: float = 1e-6):
    """The best 3-D-to-3-D fit of a shape model to a target shape in vertex correspondence.

    Alternates a rigid (or similarity) alignment of the target onto the model's current
    instance with the model's own approximation (``approximate(aligned_target) -> (N, 3)``,
    e.g. :meth:`PCAModel.approximate` with k components, or a KPCA projection + pre-image).
    Returns ``(instance in the target's frame (N, 3), target -> model 4x4, RMS mm (eq. 19))``.
    """
    target = np.asarray(target, float).reshape(-1, 3)
    current = np.asarray(mean_shape, float).reshape(-1, 3)
    previous = np.inf
    m = np.eye(4)
    for _ in range(int(iterations)):
        m = similarity_transform(target, current, scaling)
        aligned = apply_transform(m, target)
        current = np.asarray(approximate(aligned), float).reshape(-1, 3)
        err = surface_rms(current, aligned)
        if previous - err < tol_mm:
            break
        previous = err
    inv = np.linalg.inv(m)
    instance = apply_transform(inv, current)
    return instance, m, surface_rms(instance, target)


def generalisation(shapes, components=range(1, 11), subset=None) -> dict:
    """Leave-one-out generalisation of linear PCA: RMS (eq. 19, mm) against the number of components.

    For each held-out shape ``i`` (default all; ``subset`` picks some) a PCA is fitted to
    the others and the held-out shape is projected on the first ``k`` components and
    rebuilt. Returns ``{"components": [...], "rms_mm": (len(components), n_held_out),
    "mean_mm": [...], "sd_mm": [...]}``. The shapes must already be aligned (as
    :func:`recon.shape_data.training_set` does); no re-alignment is done per fold.
    """
    x = _as_rows(shapes)
    ks = [int(k) for k in components]
    held = np.arange(len(x)) if subset is None else np.asarray(subset, dtype=np.int64)
    rms = np.zeros((len(ks), len(held)))
    xc = x - x.mean(axis=0)
    gram = xc @ xc.T
    for j, i in enumerate(held):
        keep = np.delete(np.arange(len(x)), i)
        model = PCAModel.fit(x[keep], n_components=max(ks), gram=gram[np.ix_(keep, keep)])
        for a, k in enumerate(ks):
            rms[a, j] = surface_rms(model.approximate(x[i], k), x[i])
    return {"components": ks, "rms_mm": rms, "mean_mm": rms.mean(axis=1).tolist(), "sd_mm": rms.std(axis=1).tolist()}
