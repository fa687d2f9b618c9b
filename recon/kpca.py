"""Kernel PCA shape model with a Gaussian kernel and the distance-based pre-image (KPCA paper §2.1).

Notation follows the paper (Eqs. 1-12). Training shapes ``x_i`` (i = 1..S) are flat
vectors of N corresponding vertices (mm).

Kernel and its width
--------------------
``k(x, y) = exp(-d(x, y)^2 / (2 sigma^2))`` where ``d`` is the **RMS per-vertex distance**
``||x - y|| / sqrt(N)`` (mm), not the raw distance of the 3N-vectors. This keeps
``sigma_mm`` a length on the bone's surface that does not depend on the mesh
resolution (the raw distance is ``sqrt(N)`` times larger: ``sigma_raw = sigma_mm *
sqrt(N)``). For the population's femur the median distance between two subjects is
about 25 mm (tibia 20 mm), so the paper's sweep sigma = 1..200 spans "every shape is
its own cluster" (sigma = 1, a nearly diagonal kernel whose compactness curve is a
straight line) to "almost linear PCA" (sigma = 200).

Training (Eqs. 2-6)
-------------------
``K_ij = k(x_i, x_j)``; centred ``Kc = K - 1_S K - K 1_S + 1_S K 1_S`` (Eq. 2, ``1_S`` the
S x S matrix of 1/S); ``Kc alpha = mu alpha`` (Eq. 5, ``mu = S lambda``); each
eigenvector is scaled so its feature-space axis has unit length, ``mu_k (alpha_k .
alpha_k) = 1`` (Eq. 6). The feature-space variance along axis k is ``lambda_k = mu_k /
S``; :meth:`KernelPCA.compactness` is ``cumsum(mu) / sum(mu)`` over all axes (Fig. 16).

Projection (Eq. 7)
------------------
``theta_k = sum_i alpha_ik kc(x_i, x)`` with the test kernel vector centred the same way
(``kc_i = k_i - mean(k) - mean_j K_ij + mean(K)``).

Pre-image (Algorithm 1, Eqs. 8-12; Kwok & Tsang 2004)
-----------------------------------------------------
The feature-space point with parameters ``theta`` is ``P Phi = sum_i w_i Phi(x_i)`` with
``gamma = sum_k theta_k alpha_k`` and ``w = gamma + (1 - sum(gamma)) / S``. Its squared
feature distance to each training shape is ``dt_j^2 = w' K w - 2 (K w)_j + K_jj`` (Eq. 8;
the paper's printed form ``1 - alpha_1 K alpha_1 - 2 K alpha_1`` with its bias ``b``
is this with the centring folded in -- we use the derivation, which is exact). For the
Gaussian kernel the input-space distance follows (Eq. 9) ``d_j^2 = -2 sigma^2 log((K_jj
+ 1 - dt_j^2) / 2)`` (``k(x, x) = 1`` for the pre-image itself). The ``n`` nearest
training shapes ``X = [x_1..x_n]`` are centred (``X H``, mean ``xbar``) and decomposed,
``X H = U Lambda V' = U Z`` (Eq. 10), ``d0_i^2 = ||z_i||^2``; the least-squares point whose
distances to the neighbours best match ``d`` is ``z = -1/2 Lambda^-1 V' (d^2 - d0^2)``
(Eq. 11) and the pre-image ``x = U z + xbar`` (Eq. 12). Where ``dt^2`` is so large that
the logarithm's argument is not positive, that neighbour is unusable; with fewer than
two usable neighbours the training shapes are averaged with the feature-space point's
(clipped, normalised) coefficients ``w``.

Conditioning of Eq. 11. The neighbours' centred matrix has a few large singular values
(size, the leading shape modes) and many tiny ones; Eq. 9's distances are only
approximate for a shape outside the training set, and ``Lambda^-1`` turns their error
into huge displacements along the tiny directions (measured on the femur with 20
neighbours, sigma = 30, 10 components: 6 mm RMS with every direction kept, 0.47 mm
keeping singular values above 1 % of the largest; 50 neighbours: 6500 mm against 0.45
mm). The paper's "assuming that the training patterns span an m-dimensional space" is
this truncation; ``rank_tol`` (default 0.01, relative to the largest singular value)
sets it.

Implementation of Eq. 10: the SVD is not formed on the (3N, n) matrix. The centred
neighbours' Gram matrix ``(X H)'(X H) = V Lambda^2 V'`` follows from their squared
distances by classical scaling (``-1/2 H D H``), and ``U z = X H (V Lambda^-1 z)``, so
the pre-image is a combination of the n neighbours (same result, ~10 ms instead of
~40 ms for the femur). Through the Gram matrix the singular values carry about 1e-8
relative noise, so ``rank_tol`` below ~1e-6 is meaningless.

Degenerate widths: with sigma far below the distances between shapes (sigma = 1 mm here)
every off-diagonal kernel value underflows towards 0, Eq. 9 gives the same distance to
every training shape and the pre-image is a point equidistant from the neighbours (tens
of mm off); the paper likewise reports its extreme sigmas as unusable.

Limits (``sigma -> infinity``): ``Kc -> Xc Xc' / (N sigma^2)``, so the eigenvectors and
compactness become linear PCA's and ``theta_k -> score_k / (sigma sqrt(N))``; with all
training shapes as neighbours the pre-image of a projection then equals linear PCA's
reconstruction (checked by a test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .shape_data import surface_rms

__all__ = ["KernelPCA", "pairwise_sqdist", "generalisation", "compactness_curves", "PAPER_SIGMAS_MM"]

#: The kernel widths of the paper's Figs. 15 and 16 (here: mm of RMS per-vertex distance).
PAPER_SIGMAS_MM = (1.0, 10.0, 30.0, 50.0, 70.0, 100.0, 200.0)


def _as_rows(shapes) -> np.ndarray:
    x = np.asarray(shapes, float)
    if x.ndim == 3:
        x = x.reshape(len(x), -1)
    if x.ndim != 2 or x.shape[1] % 3:
        raise ValueError(f"shapes must be (S, N, 3) or (S, 3N), got {x.shape}")
    return x


def pairwise_sqdist(a, b=None) -> np.ndarray:
    """Mean squared per-vertex distances (mm^2) between the rows of (S, 3N) ``a`` and (T, 3N) ``b``."""
    a = _as_rows(a)
    b = a if b is None else _as_rows(b)
    c = a.mean(axis=0)  # subtract a common vector: same distances, better conditioned products
    a0, b0 = a - c, b - c
    d2 = (np.sum(a0 ** 2, axis=1)[:, None] + np.sum(b0 ** 2, axis=1)[None, :] - 2.0 * a0 @ b0.T)
    d2 = np.maximum(d2, 0.0) / (a.shape[1] // 3)
    if b is a:
        np.fill_diagonal(d2, 0.0)
        d2 = 0.5 * (d2 + d2.T)
    return d2


@dataclass(frozen=True, eq=False)
class KernelPCA:
    """A fitted Gaussian-kernel PCA shape model (see the module notes).

    Attributes: ``training`` (S, 3N) shapes; ``sigma_mm``; ``kernel`` (S, S) uncentred K;
    ``alphas`` (S, K) normalised eigenvectors (Eq. 6); ``mu`` (K,) eigenvalues of the centred
    kernel; ``total_mu`` the sum of all positive eigenvalues; ``sqdist`` (S, S) training
    distances (mm^2); ``n_neighbours`` default for the pre-image.
    """

    training: np.ndarray
    sigma_mm: float
    kernel: np.ndarray
    alphas: np.ndarray
    mu: np.ndarray
    total_mu: float
    sqdist: np.ndarray
    n_neighbours: int = 20
    rank_tol: float = 1e-2

    # -- fitting ----------------------------------------------------------------
    @classmethod
    def fit(cls, shapes, sigma_mm: float, n_components: int | None = None, n_neighbours: int = 20,
            sqdist=None, rank_tol: float = 1e-2) -> "KernelPCA":
        """Fit to (S, N, 3) or (S, 3N) aligned shapes. ``sqdist`` may pass precomputed
        :func:`pairwise_sqdist` of the shapes (only saves time)."""
        x = np.array(_as_rows(shapes), dtype=np.float64, copy=True)
        s = len(x)
        if s < 2:
            raise ValueError("kernel PCA needs at least two training shapes")
        sigma = float(sigma_mm)
        if not (np.isfinite(sigma) and sigma > 0):
            raise ValueError(f"sigma_mm must be a positive length, got {sigma_mm}")
        d2 = pairwise_sqdist(x) if sqdist is None else np.array(sqdist, dtype=np.float64, copy=True)
        if d2.shape != (s, s):
            raise ValueError(f"sqdist must be ({s}, {s}), got {d2.shape}")
        kmat = np.exp(-d2 / (2.0 * sigma * sigma))  # Eq. 1 with the Gaussian kernel
        r = kmat.mean(axis=1)
        kc = kmat - r[:, None] - r[None, :] + kmat.mean()  # Eq. 2
        mu, v = np.linalg.eigh(0.5 * (kc + kc.T))  # Eq. 5
        order = np.argsort(mu)[::-1]
        mu, v = mu[order], v[:, order]
        positive = mu > max(mu[0], 0.0) * 1e-12 if mu[0] > 0 else np.zeros(len(mu), bool)
        rank = int(np.sum(positive))
        total = float(mu[:rank].sum())
        k = rank if n_components is None else int(n_components)
        if not 0 <= k <= rank:
            raise ValueError(f"n_components must be in 0..{rank} (positive kernel eigenvalues), got {n_components}")
        mu, v = mu[:k], v[:, :k]
        flip = np.sign(v[np.argmax(np.abs(v), axis=0), np.arange(k)])
        v = v * np.where(flip == 0, 1.0, flip)
        alphas = np.ascontiguousarray(v / np.sqrt(mu))  # Eq. 6: mu_k (alpha_k . alpha_k) = 1
        model = cls(x, sigma, kmat, alphas, mu, total, d2, int(n_neighbours), float(rank_tol))
        for a in (x, kmat, alphas, mu, d2):
            a.setflags(write=False)
        return model

    # -- sizes ------------------------------------------------------------------
    @property
    def n_components(self) -> int:
        return self.alphas.shape[1]

    @property
    def n_training(self) -> int:
        return len(self.training)

    @property
    def n_vertices(self) -> int:
        return self.training.shape[1] // 3

    @property
    def eigenvalues(self) -> np.ndarray:
        """Feature-space variances ``lambda_k = mu_k / S``."""
        return self.mu / self.n_training

    def compactness(self) -> np.ndarray:
        """Cumulative fraction of the feature-space variance captured by the first 1..K axes (Fig. 16)."""
        return np.cumsum(self.mu) / self.total_mu

    # -- kernel of new shapes ------------------------------------------------------
    def sqdist_to(self, shape) -> np.ndarray:
        """Mean squared per-vertex distances (mm^2) of a shape to every training shape."""
        x = np.asarray(shape, float).reshape(1, -1)
        if x.shape[1] != self.training.shape[1]:
            raise ValueError(f"expected a shape of {self.n_vertices} vertices, got {x.shape[1] // 3}")
        cache = self.__dict__.get("_centred")
        if cache is None:  # the training shapes about their mean, and their squared norms (computed once)
            c = self.training.mean(axis=0)
            t0 = self.training - c
            cache = (c, t0, np.sum(t0 ** 2, axis=1))
            self.__dict__["_centred"] = cache
        c, t0, n0 = cache
        x0 = x[0] - c
        return np.maximum(n0 + x0 @ x0 - 2.0 * (t0 @ x0), 0.0) / self.n_vertices

    def _centred_kernel_vector(self, kvec) -> np.ndarray:
        r = self.kernel.mean(axis=1)
        return kvec - kvec.mean() - r + self.kernel.mean()

    def project(self, shape, n_components: int | None = None) -> np.ndarray:
        """Shape parameters ``theta`` (k,) of a shape (Eq. 7, with centring)."""
        k = self._k(n_components)
        kvec = np.exp(-self.sqdist_to(shape) / (2.0 * self.sigma_mm ** 2))
        return self.alphas[:, :k].T @ self._centred_kernel_vector(kvec)

    def training_parameters(self, n_components: int | None = None) -> np.ndarray:
        """``theta`` of every training shape, (S, k): ``sqrt(mu_k) v_k``."""
        k = self._k(n_components)
        r = self.kernel.mean(axis=1)
        kc = self.kernel - r[:, None] - r[None, :] + self.kernel.mean()
        return kc @ self.alphas[:, :k]

    # -- pre-image (Algorithm 1) -----------------------------------------------------
    def feature_sqdist(self, theta) -> np.ndarray:
        """Squared feature-space distances (S,) from the point with parameters ``theta`` to each Phi(x_j) (Eq. 8)."""
        w = self._weights(theta)
        kw = self.kernel @ w
        return np.maximum(float(w @ kw) - 2.0 * kw + np.diag(self.kernel), 0.0)

    def _weights(self, theta) -> np.ndarray:
        th = np.asarray(theta, float).reshape(-1)
        k = self._k(len(th))
        gamma = self.alphas[:, :k] @ th
        return gamma + (1.0 - gamma.sum()) / self.n_training

    def input_sqdist(self, theta) -> np.ndarray:
        """Input-space squared distances (S,) mm^2 (mean per vertex) by Eq. 9; ``inf`` where undefined.

        The logarithm's argument ``(K_jj + 1 - dt_j^2) / 2 = (1 - w'Kw) / 2 + (Kw)_j`` is
        evaluated in the second form, which does not cancel when ``dt_j^2`` is close to 2.
        """
        w = self._weights(theta)
        kw = self.kernel @ w
        arg = 0.5 * (1.0 - float(w @ kw)) + kw
        with np.errstate(divide="ignore"):
            d2 = np.where(arg > 0, -2.0 * self.sigma_mm ** 2 * np.log(np.clip(arg, 1e-300, 1.0)), np.inf)
        return np.maximum(d2, 0.0)

    def preimage(self, theta, n_neighbours: int | None = None, rank_tol: float | None = None) -> np.ndarray:
        """The input-space shape (N, 3) mm for parameters ``theta`` (Algorithm 1, Eqs. 8-12).

        ``rank_tol``: singular values of the centred neighbours below ``rank_tol`` times the
        largest are dropped (the "m-dimensional span" of Eq. 10); see the module notes.
        """
        n = self.n_neighbours if n_neighbours is None else int(n_neighbours)
        tol = self.rank_tol if rank_tol is None else float(rank_tol)
        if n < 1:
            raise ValueError(f"n_neighbours must be >= 1, got {n_neighbours}")
        d2 = self.input_sqdist(theta)
        order = np.argsort(d2, kind="stable")[: min(n, self.n_training)]
        order = order[np.isfinite(d2[order])]
        if len(order) < 2:  # no usable distances: the training shapes weighted as in the feature-space point
            w = np.clip(self._weights(theta), 0.0, None)
            w = w / w.sum() if w.sum() > 0 else np.full(self.n_training, 1.0 / self.n_training)
            return (w @ self.training).reshape(-1, 3)
        nbrs = self.training[order]  # (n, 3N)
        xbar = nbrs.mean(axis=0)
        # Eq. 10 without forming U: the centred neighbours' Gram matrix X H' X H = V Lambda^2 V' follows
        # from their squared distances (classical scaling), and U = X H V Lambda^-1.
        n_sel = len(order)
        dn = self.sqdist[np.ix_(order, order)] * self.n_vertices
        h = np.eye(n_sel) - 1.0 / n_sel
        gram = -0.5 * h @ dn @ h
        ev, v = np.linalg.eigh(0.5 * (gram + gram.T))
        ev, v = ev[::-1], v[:, ::-1]
        lam = np.sqrt(np.clip(ev, 0.0, None))
        keep = lam > lam[0] * max(tol, 1e-12) if lam[0] > 0 else np.zeros(len(lam), bool)
        if not keep.any():
            return xbar.reshape(-1, 3)
        lam, vt = lam[keep], v[:, keep].T
        z = lam[:, None] * vt  # (m, n): columns z_i
        d0 = np.sum(z ** 2, axis=0)
        target = d2[order] * self.n_vertices  # back to squared distances of the flat vectors
        zhat = -0.5 * (vt @ (target - d0)) / lam  # Eq. 11
        coeff = vt.T @ (zhat / lam)  # U zhat = X H (V Lambda^-1 zhat)
        return (xbar + coeff @ (nbrs - xbar)).reshape(-1, 3)  # Eq. 12

    def approximate(self, shape, n_components: int | None = None, n_neighbours: int | None = None) -> np.ndarray:
        """Project a shape on the first k axes and return its pre-image, (N, 3)."""
        return self.preimage(self.project(shape, n_components), n_neighbours)

    def mean_shape(self, n_neighbours: int | None = None) -> np.ndarray:
        """The model's "mean" shape: the pre-image of the feature-space mean (theta = 0)."""
        return self.preimage(np.zeros(self.n_components), n_neighbours)

    def _k(self, n_components) -> int:
        k = self.n_components if n_components is None else int(n_components)
        if not 0 <= k <= self.n_components:
            raise ValueError(f"n_components must be in 0..{self.n_components}, got {n_components}")
        return k


# ---------------------------------------------------------------------------------------------
# Curves
# ---------------------------------------------------------------------------------------------
def compactness_curves(shapes, sigmas_mm=PAPER_SIGMAS_MM, components: int = 20, sqdist=None) -> dict:
    """Cumulative variance fraction against the number of components for linear PCA and for
    KPCA at each sigma (the paper's Fig. 16). Returns ``{"components": [1..], "pca": [...],
    "kpca": {sigma: [...]}}``."""
    from .ssm import PCAModel

    x = _as_rows(shapes)
    d2 = pairwise_sqdist(x) if sqdist is None else sqdist
    pca = PCAModel.fit(x)
    out = {"components": list(range(1, components + 1)), "pca": _pad(pca.compactness(), components), "kpca": {}}
    for sigma in sigmas_mm:
        model = KernelPCA.fit(x, sigma, sqdist=d2)
        out["kpca"][float(sigma)] = _pad(model.compactness(), components)
    return out


def _pad(curve, n) -> list:
    c = np.asarray(curve, float)[:n]
    if len(c) < n:
        c = np.concatenate([c, np.full(n - len(c), c[-1] if len(c) else 0.0)])
    return [float(v) for v in c]


def generalisation(shapes, sigmas_mm=PAPER_SIGMAS_MM, components=range(1, 11), subset=None,
                   n_neighbours: int = 20, sqdist=None) -> dict:
    """Leave-one-out generalisation of KPCA (the paper's Fig. 15): RMS (eq. 19, mm) between
    each held-out shape and the pre-image of its projection on the first k axes, for every
    sigma. Returns ``{"components": [...], "sigmas_mm": [...], "rms_mm": {sigma: (len(components),
    n_held_out)}, "mean_mm": {sigma: [...]}, "sd_mm": {...}}``. Shapes must be aligned."""
    x = _as_rows(shapes)
    ks = [int(k) for k in components]
    held = np.arange(len(x)) if subset is None else np.asarray(subset, dtype=np.int64)
    d2 = pairwise_sqdist(x) if sqdist is None else np.asarray(sqdist, float)
    rms = {}
    for sigma in sigmas_mm:
        r = np.full((len(ks), len(held)), np.nan)
        for j, i in enumerate(held):
            keep = np.delete(np.arange(len(x)), i)
            model = KernelPCA.fit(x[keep], sigma, sqdist=d2[np.ix_(keep, keep)], n_neighbours=n_neighbours)
            kvec_d2 = d2[keep, i]
            kvec = np.exp(-kvec_d2 / (2.0 * sigma * sigma))
            kc = model._centred_kernel_vector(kvec)
            for a, k in enumerate(ks):
                if k > model.n_components:
                    continue
                theta = model.alphas[:, :k].T @ kc
                r[a, j] = surface_rms(model.preimage(theta), x[i])
        rms[float(sigma)] = r
    return {
        "components": ks, "sigmas_mm": [float(s) for s in sigmas_mm], "rms_mm": rms,
        "mean_mm": {s: np.nanmean(r, axis=1).tolist() for s, r in rms.items()},
        "sd_mm": {s: np.nanstd(r, axis=1).tolist() for s, r in rms.items()},
    }
