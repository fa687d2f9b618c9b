"""2-D contour correspondence for template deformation (Karade & Ravi 2014): similarity ICP and a
Kohonen self-organising map.

Both work on point sets in one image plane, in any length unit (pixels here; the paper
uses mm on the image plane -- :func:`som_adapt`'s defaults are the paper's mm values,
convert them with the detector pixel pitch).

* :func:`icp_similarity_2d`: iterative closest point with a 2-D similarity transform
  (rotation, uniform scale, translation; Umeyama) of a source point set (the template's
  projected contour) onto a target contour. Stops when the mean absolute distance (MAD)
  between the moved source and its closest target points changes by less than ``tol``
  (the paper: 0.0001 mm).
* :func:`som_adapt`: the SOM adaptation of the template projection contour points
  ``p_p`` onto the input contour points ``p_c`` (the paper's Eqs. 1-2). In every cycle
  (``t = 0 .. T-1``, ``t_frac = t / T``) each input point ``p_c_k`` in turn picks the
  nearest template point as the winner (Eq. 1) and moves every template point,
  ``p_m += l(t) n(winner, m) (p_c_k - p_m)`` (Eq. 2), with the learning rate ``l(t) = 0.5 +
  t_frac (0.1 - 0.5)``, the neighbourhood ``n = exp(-|p_winner - p_m|^2 / (2 sigma(t)^2))``
  and ``sigma(t) = 3 + t_frac (0.1 - 3)`` (the printed formula lacks the minus sign of the
  exponent, a Gaussian neighbourhood is meant). Cycles stop once the MAD from the
  template points to their closest input points is below ``mad_threshold`` (the paper:
  0.15 mm; checked before every cycle, so a template already on the contour is left alone).
  The template points keep their number and order, so ``before -> after`` is the
  2-D correspondence.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.spatial import cKDTree

from .shape_data import apply_transform, similarity_transform

__all__ = ["ICPResult", "icp_similarity_2d", "SOMResult", "som_adapt", "resample_polyline", "contour_points",
           "distance_to_polylines"]


def _points2d(p, what: str) -> np.ndarray:
    a = np.asarray(p, float)
    if a.ndim != 2 or a.shape[1] != 2 or len(a) == 0 or not np.all(np.isfinite(a)):
        raise ValueError(f"{what} must be a non-empty (N, 2) array of finite points, got shape {a.shape}")
    return a


def resample_polyline(polyline, spacing: float = 1.0, closed: bool = False) -> np.ndarray:
    """Points along a polyline (K, 2) at most ``spacing`` apart (the vertices kept)."""
    p = _points2d(polyline, "a polyline")
    if closed and len(p) > 2 and not np.allclose(p[0], p[-1]):
        p = np.vstack([p, p[:1]])
    if len(p) == 1:
        return p.copy()
    seg = np.diff(p, axis=0)
    length = np.linalg.norm(seg, axis=1)
    out = [p[:1]]
    for a, d, n in zip(p[:-1], seg, np.maximum(1, np.ceil(length / float(spacing)).astype(int))):
        t = (np.arange(1, n + 1) / n)[:, None]
        out.append(a + t * d)
    pts = np.vstack(out)
    if closed:
        pts = pts[:-1]
    return pts


def contour_points(contours, spacing: float = 1.0) -> np.ndarray:
    """One (K, 2) point set from a contour given as an (K, 2) array of points or a list of polylines.

    Each polyline (array (k, 2), pixels) is resampled to at most ``spacing`` between points, so a
    sparsely clicked, user-edited outline counts like a dense one.
    """
    if isinstance(contours, np.ndarray) and contours.ndim == 2:
        contours = [contours]
    lines = [resample_polyline(c, spacing) for c in contours if len(np.asarray(c)) > 0]
    if not lines:
        raise ValueError("the contour has no points")
    return np.vstack(lines)


def distance_to_polylines(points, polylines) -> np.ndarray:
    """Distance from each point (N, 2) to the nearest segment of any polyline."""
    pts = _points2d(points, "points")
    best = np.full(len(pts), np.inf)
    for line in polylines:
        q = _points2d(line, "a polyline")
        if len(q) == 1:
            best = np.minimum(best, np.linalg.norm(pts - q[0], axis=1))
            continue
        a, b = q[:-1], q[1:]
        ab = b - a
        denom = np.maximum(np.sum(ab ** 2, axis=1), 1e-300)
        # chunk to bound memory
        for s in range(0, len(pts), 2048):
            p = pts[s:s + 2048, None, :]
            t = np.clip(np.sum((p - a) * ab, axis=2) / denom, 0.0, 1.0)
            d = np.linalg.norm(p - (a + t[..., None] * ab), axis=2).min(axis=1)
            best[s:s + 2048] = np.minimum(best[s:s + 2048], d)
    return best


# ---------------------------------------------------------------------------------------------
# ICP
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class ICPResult:
    """``transform`` (3x3 homogeneous 2-D similarity, source -> target), ``points`` the moved source,
    ``mad_history`` the MAD after each iteration, ``scale`` the transform's scale."""

    transform: np.ndarray
    points: np.ndarray
    mad_history: list
    converged: bool

    @property
    def scale(self) -> float:
        return float(np.sqrt(abs(np.linalg.det(self.transform[:2, :2]))))

    @property
    def mad(self) -> float:
        return float(self.mad_history[-1]) if self.mad_history else float("nan")


def icp_similarity_2d(source, target, max_iterations: int = 200, tol: float = 1e-4, scaling: bool = True,
                      max_pair_distance: float | None = None) -> ICPResult:
    """Align 2-D ``source`` points onto ``target`` points by ICP with a similarity (or rigid) transform.

    Every iteration pairs each moved source point with its closest target point (pairs farther
    than ``max_pair_distance`` are ignored if given), re-estimates the transform from the
    original source to the paired targets, and records the MAD. Stops when the MAD changes
    by less than ``tol``. The target should be sampled densely (a fraction of a pixel,
    :func:`resample_polyline`): with targets as far apart as the misalignment, closest-point
    pairs lock in a spurious minimum.
    """
    src = _points2d(source, "the source")
    tgt = _points2d(target, "the target")
    tree = cKDTree(tgt)
    m = np.eye(3)
    moved = src.copy()
    history: list[float] = []
    converged = False
    for _ in range(int(max_iterations)):
        dist, idx = tree.query(moved)
        use = np.ones(len(src), bool) if max_pair_distance is None else dist <= max_pair_distance
        if use.sum() < 3:
            break
        m = similarity_transform(src[use], tgt[idx[use]], scaling=scaling)
        moved = apply_transform(m, src)
        mad = float(np.mean(tree.query(moved)[0]))
        if history and abs(history[-1] - mad) < tol:
            history.append(mad)
            converged = True
            break
        history.append(mad)
    return ICPResult(m, moved, history, converged)


# ---------------------------------------------------------------------------------------------
# SOM
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class SOMResult:
    """``points`` (M, 2) adapted template points (same order as the input); ``mad_history`` before the
    first and after every cycle; ``cycles`` run (0 if the template already met the threshold)."""

    points: np.ndarray
    mad_history: list
    cycles: int
    converged: bool

    @property
    def mad(self) -> float:
        return float(self.mad_history[-1]) if self.mad_history else float("nan")


@numba.njit(cache=True, nogil=True)
def _som_cycle(p, targets, order, lr, sigma):
    inv = 1.0 / (2.0 * sigma * sigma)
    m = p.shape[0]
    for kk in range(order.shape[0]):
        k = order[kk]
        cx, cy = targets[k, 0], targets[k, 1]
        best, win = np.inf, 0
        for j in range(m):  # Eq. 1: the winner is the closest template point
            d = (p[j, 0] - cx) ** 2 + (p[j, 1] - cy) ** 2
            if d < best:
                best, win = d, j
        wx, wy = p[win, 0], p[win, 1]
        for j in range(m):  # Eq. 2
            h = np.exp(-((p[j, 0] - wx) ** 2 + (p[j, 1] - wy) ** 2) * inv)
            if h < 1e-12:
                continue
            g = lr * h
            p[j, 0] += g * (cx - p[j, 0])
            p[j, 1] += g * (cy - p[j, 1])


def som_adapt(template, target, cycles: int = 60, learning_rate=(0.5, 0.1), sigma=(3.0, 0.1),
              mad_threshold: float = 0.15, shuffle_seed: int | None = 0) -> SOMResult:
    """Adapt template contour points (M, 2) onto input contour points (K, 2) by the SOM of Eqs. 1-2.

    ``learning_rate`` and ``sigma`` are (start, end) of the linear schedules (the paper's
    0.5 -> 0.1 and 3 -> 0.1, lengths in the points' unit); the schedule runs over ``cycles``
    cycles, and stops early once the MAD (template points to their closest input points) is
    below ``mad_threshold``. Input points are presented in a shuffled order each cycle
    (``shuffle_seed``; ``None`` keeps the given order), deterministic for a given seed.
    """
    p = np.array(_points2d(template, "the template points"), dtype=np.float64, copy=True)
    tgt = np.ascontiguousarray(_points2d(target, "the input contour"), dtype=np.float64)
    cycles = int(cycles)
    if cycles < 1:
        raise ValueError("cycles must be >= 1")
    tree = cKDTree(tgt)
    rng = None if shuffle_seed is None else np.random.default_rng(shuffle_seed)
    l0, l1 = (float(v) for v in learning_rate)
    s0, s1 = (float(v) for v in sigma)
    history: list[float] = [float(np.mean(tree.query(p)[0]))]
    converged = history[0] < mad_threshold
    done = 0
    while not converged and done < cycles:
        frac = done / cycles
        order = np.arange(len(tgt)) if rng is None else rng.permutation(len(tgt))
        _som_cycle(p, tgt, order, l0 + frac * (l1 - l0), max(s0 + frac * (s1 - s0), 1e-9))
        done += 1
        history.append(float(np.mean(tree.query(p)[0])))
        converged = history[-1] < mad_threshold
    return SOMResult(p, history, done, converged)
