"""Scalar (derivative-free) registration energies: one protocol, weighted sums, the region of interest.

The residual terms of :mod:`recon.costs` come with Jacobians for least squares. Some similarity
measures do not: the KPCA paper's hybrid energy (:mod:`recon.hybrid`) and the DRR normalised
cross-correlation (:mod:`recon.drr`) are scalar functions of the poses, minimised by
derivative-free searches (:mod:`recon.search`). They share this small protocol:

* an *energy* has ``meshes`` (the bones, in parameter order) and ``evaluate(states) ->
  EnergyValue`` for one :class:`recon.costs.BoneState` per mesh;
* :class:`EnergyValue` holds the ``total`` being minimised (dimensionless, lower is better),
  the weighted ``terms`` that add up to it, and unweighted diagnostic ``scores``;
* :class:`EnergySum` is a weighted sum of energies over the same meshes (e.g. the edge
  :class:`recon.costs.FrameCost` through :class:`FrameCostEnergy` plus the KPCA collision
  score :class:`recon.hybrid.CondyleCollision`);
* :func:`projection_roi` and :func:`render_in_roi` render a model only over the image box its
  projection can cover, which keeps one evaluation cheap.

Registration with any energy is :func:`register_energy`: a derivative-free search
(:mod:`recon.search`) over the local pose parameters of :func:`recon.costs.apply_step`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from .camera import Camera
from .costs import BoneState, FrameCost, _box_corners, model_centre, visible_centre
from .mesh import SurfaceMesh

__all__ = ["EnergyValue", "EnergySum", "FrameCostEnergy", "projection_roi", "crop_camera", "render_in_roi", "Roi",
           "EnergyResult", "register_energy", "ENERGY_DOFS", "ENERGY_METHODS", "hessian_directions", "energy_cameras",
           "visible_centre"]


@dataclass(frozen=True)
class EnergyValue:
    """One evaluation: ``total`` = sum of ``terms`` (weighted, dimensionless); ``scores``: the raw
    (unweighted) quantities the terms come from, for reports."""

    total: float
    terms: dict = field(default_factory=dict)
    scores: dict = field(default_factory=dict)


class FrameCostEnergy:
    """The scalar cost of a :class:`recon.costs.FrameCost` (``sum(residuals**2)`` of a fresh
    linearisation, without the Jacobian) as an energy."""

    def __init__(self, cost: FrameCost):
        self.cost = cost
        self.meshes = list(cost.meshes)
        self.views = list(cost.views)

    def evaluate(self, states: Sequence[BoneState]) -> EnergyValue:
        lin = self.cost.linearise(list(states), jacobian=False)
        return EnergyValue(float(lin.cost), dict(lin.terms), {})


class EnergySum:
    """``sum_k weight_k * energy_k`` over the same meshes.

    ``parts``: ``(name, weight, energy)`` triples. The terms of part ``name`` appear as
    ``"name.term"`` (weighted by the part's weight), its scores as ``"name.score"``.
    """

    def __init__(self, parts: Sequence[tuple[str, float, object]]):
        parts = [(str(n), float(w), e) for n, w, e in parts]
        if not parts:
            raise ValueError("an energy sum needs at least one part")
        names = [n for n, _, _ in parts]
        if len(set(names)) != len(names):
            raise ValueError(f"energy part names must differ, got {names}")
        for n, w, _ in parts:
            if not (math.isfinite(w) and w >= 0):
                raise ValueError(f"the weight of energy part {n!r} must be a non-negative number, got {w}")
        first = parts[0][2].meshes
        for n, _, e in parts[1:]:
            if len(e.meshes) != len(first) or any(a is not b for a, b in zip(e.meshes, first)):
                raise ValueError(f"energy part {n!r} is over other meshes than {parts[0][0]!r}")
        self.parts = parts
        self.meshes = list(first)

    def evaluate(self, states: Sequence[BoneState]) -> EnergyValue:
        total = 0.0
        terms, scores = {}, {}
        for name, weight, energy in self.parts:
            if weight == 0:
                continue
            v = energy.evaluate(states)
            total += weight * v.total
            for k, t in v.terms.items():
                terms[f"{name}.{k}"] = weight * t
            for k, s in v.scores.items():
                scores[f"{name}.{k}"] = s
        return EnergyValue(total, terms, scores)


# ---------------------------------------------------------------------------------------------
# Regions of interest
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Roi:
    """An image box: columns ``x0 .. x0 + width - 1``, rows ``y0 .. y0 + height - 1`` (px)."""

    x0: int
    y0: int
    width: int
    height: int

    @property
    def empty(self) -> bool:
        return self.width <= 0 or self.height <= 0

    @property
    def slices(self) -> tuple[slice, slice]:
        return slice(self.y0, self.y0 + self.height), slice(self.x0, self.x0 + self.width)

    def union(self, other: "Roi") -> "Roi":
        if self.empty:
            return other
        if other.empty:
            return self
        x0, y0 = min(self.x0, other.x0), min(self.y0, other.y0)
        x1 = max(self.x0 + self.width, other.x0 + other.width)
        y1 = max(self.y0 + self.height, other.y0 + other.height)
        return Roi(x0, y0, x1 - x0, y1 - y0)


def projection_roi(mesh: SurfaceMesh, state: BoneState, camera: Camera, margin_px: float = 0.0) -> Roi:
    """The image box (clipped to the image) that contains the projection of ``mesh`` at ``state``,
    grown by ``margin_px``: the projected corners of the model's bounding box (a perspective
    projection keeps the mesh inside their hull). With distortion the box is grown by 10 % of
    its size; with a corner behind the source it is the whole image."""
    corners = _box_corners(mesh)
    uv = camera.project(state.world_points(corners, model_centre(mesh)))
    if not np.all(np.isfinite(uv)):
        return Roi(0, 0, camera.width, camera.height)
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    if camera.distortion is not None and not camera.distortion.is_identity:
        grow = 0.1 * (hi - lo)
        lo, hi = lo - grow, hi + grow
    x0 = max(int(math.floor(lo[0] - margin_px)), 0)
    y0 = max(int(math.floor(lo[1] - margin_px)), 0)
    x1 = min(int(math.ceil(hi[0] + margin_px)), camera.width - 1)
    y1 = min(int(math.ceil(hi[1] + margin_px)), camera.height - 1)
    return Roi(x0, y0, x1 - x0 + 1, y1 - y0 + 1)


def crop_camera(camera: Camera, roi: Roi) -> Camera:
    """The camera whose image is ``roi`` of ``camera``'s (no distortion: see :func:`render_in_roi`)."""
    return replace(camera, width=max(roi.width, 1), height=max(roi.height, 1), cx=camera.cx - roi.x0,
                   cy=camera.cy - roi.y0)


def render_in_roi(render, mesh: SurfaceMesh, pose, camera: Camera, roi: Roi) -> np.ndarray:
    """``render(mesh, pose, camera)`` (a :mod:`recon.render` image function) over ``roi`` only.

    Without distortion a cropped camera is rasterised (the cost scales with the box); with
    distortion the whole image is rendered and cut (the renderer's distortion canvas is per
    camera)."""
    if roi.empty:
        return render(mesh, pose, crop_camera(camera, Roi(0, 0, 1, 1)))[:0, :0]
    if camera.distortion is not None and not camera.distortion.is_identity:
        return render(mesh, pose, camera)[roi.slices]
    return render(mesh, pose, crop_camera(camera, roi))


# ---------------------------------------------------------------------------------------------
# Registration with a scalar energy
# ---------------------------------------------------------------------------------------------
#: Local parameters of one bone in :func:`register_energy`: rotations (deg) about the camera-1
#: axes through the bone's rotation centre, then that centre's translation (mm) along them.
ENERGY_DOFS = ("rx_deg", "ry_deg", "rz_deg", "x_mm", "y_mm", "z_mm")
#: Fregly's order: in-plane DOFs of camera 1 first (x, y, rotation about the line of sight).
INPLANE_FIRST = (3, 4, 2, 0, 1, 5)
ENERGY_METHODS = ("pattern", "cubic")


@dataclass
class EnergyResult:
    """The outcome of :func:`register_energy`.

    poses : final pose per bone name (model -> world, camera 1). states : the same as
    :class:`recon.costs.BoneState`. cost, terms, scores : the energy at the result.
    iterations, evaluations, seconds, converged : of the search. x : the local parameters of
    the result (deg, mm per bone, see :data:`ENERGY_DOFS`). cancelled : True for the partial
    result carried by :class:`recon.progress.Cancelled`.
    """

    poses: dict
    states: list
    cost: float
    terms: dict
    scores: dict
    iterations: int
    evaluations: int
    seconds: float
    converged: bool
    method: str
    x: np.ndarray
    cancelled: bool = False

    @property
    def pose(self):
        """The pose of the first (or only) bone."""
        return next(iter(self.poses.values()))


def _bone_names(meshes, names) -> list[str]:
    if names is not None:
        names = [str(n) for n in names]
    else:
        names = [m.name for m in meshes]
        if len(set(names)) != len(names):
            names = [f"bone{i + 1}" for i in range(len(meshes))]
    if len(names) != len(meshes) or len(set(names)) != len(names):
        raise ValueError(f"need one distinct name per mesh, got {names}")
    return names


def _per_bone(value, n_bones: int, what: str) -> np.ndarray:
    v = np.asarray(value, float)
    if v.ndim == 0:
        v = np.full(6, float(v))
    if v.shape == (6,):
        v = np.tile(v, n_bones)
    if v.shape != (6 * n_bones,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise ValueError(f"{what} must be positive: one number, 6 per bone (deg, deg, deg, mm, mm, mm) or "
                         f"{6 * n_bones} numbers, got {value!r}")
    return v


def hessian_directions(f, x0, h, blocks) -> tuple[np.ndarray, np.ndarray]:
    """Poll directions from a finite-difference Hessian of ``f`` at ``x0``: ``(directions (m, n), steps (m,))``.

    ``h`` (n,) are the difference steps (they also set the scale of each coordinate); ``blocks``
    lists the index groups (one per bone) whose Hessians are taken separately (cross terms
    between bones are ignored). In each block the coordinates are scaled by ``h``, the Hessian
    (second differences with steps ``h``: ``1 + 2k^2`` evaluations for ``k`` coordinates) is
    made positive by taking absolute eigenvalues, and each eigenvector becomes a direction with
    the step that raises the quadratic model as much as one step ``h`` along the stiffest one,
    capped at 4 ``h``. Directions along which the energy is coupled (e.g. depth with
    out-of-plane rotation in one view) are then searched as one.
    """
    x0 = np.asarray(x0, float)
    h = np.asarray(h, float)
    n = len(x0)
    f0 = f(x0)
    dirs, steps = [], []
    for idx in blocks:
        idx = list(idx)
        k = len(idx)
        hess = np.zeros((k, k))

        def at(*moves):
            x = x0.copy()
            for i, s in moves:
                x[idx[i]] += s * h[idx[i]]
            return f(x)

        for i in range(k):
            hess[i, i] = at((i, 1)) - 2 * f0 + at((i, -1))
        for i in range(k):
            for j in range(i + 1, k):
                hess[i, j] = hess[j, i] = (at((i, 1), (j, 1)) - at((i, 1), (j, -1)) - at((i, -1), (j, 1))
                                           + at((i, -1), (j, -1))) / 4.0
        if not np.all(np.isfinite(hess)):
            hess = np.eye(k)
        lam, vec = np.linalg.eigh(hess)
        lam = np.abs(lam)
        top = max(float(lam.max()), 1e-12)
        for q in range(k):
            t = min(math.sqrt(top / max(float(lam[q]), top / 16.0)), 4.0)
            d = np.zeros(n)
            d[idx] = vec[:, q] * h[idx]  # back to the units of x
            dirs.append(d)
            steps.append(t)
    return np.array(dirs), np.array(steps)


def energy_cameras(energy) -> list:
    """The cameras an energy looks through (``cameras`` or its views' cameras; of an
    :class:`EnergySum`, every part's), or ``[]``."""
    if isinstance(energy, EnergySum):
        out = []
        for _, _, e in energy.parts:
            out += [c for c in energy_cameras(e) if all(c is not d for d in out)]
        return out
    cams = getattr(energy, "cameras", None)
    if cams is not None:
        return list(cams)
    views = getattr(energy, "views", None) or []
    return [v.camera for v in views if hasattr(v, "camera")]


def register_energy(energy, init, *, method: str = "pattern", names=None, steps=(2.0, 2.0, 2.0, 1.0, 1.0, 2.0),
                    tolerances=(0.05, 0.05, 0.05, 0.05, 0.05, 0.1), max_steps=(6.0, 6.0, 6.0, 4.0, 4.0, 10.0),
                    inplane_first: bool = True, directions: str = "axes", rotation_centre: str = "visible",
                    max_evaluations: int | None = 4000,
                    search_options: dict | None = None, callback=None, cancel=None) -> EnergyResult:
    """Minimise a scalar ``energy`` (see the module notes) over the poses of its bones.

    Parameters
    ----------
    energy : e.g. :class:`recon.hybrid.HybridEnergy`, :class:`recon.drr.DrrNccCost`,
        :class:`EnergySum`, :class:`FrameCostEnergy` -- or a coarse-to-fine sequence of energies
        over the same meshes (e.g. the hybrid energy with wider and then narrower windows,
        :meth:`recon.hybrid.HybridEnergy.with_scale`), each stage starting where the previous
        one ended; the result's cost and terms are the last energy's.
    init : the initial pose of each mesh (:class:`recon.pose.Pose`, 4x4, or
        :class:`recon.costs.BoneState`), in ``energy.meshes`` order, or a dict by bone name.
    method : "pattern" (:func:`recon.search.pattern_search`, the KPCA paper's optimiser) or
        "cubic" (:func:`recon.search.cubic_fit_search`, Fregly's, in-plane DOFs first; its noise
        threshold ``s_max`` defaults to 0.01 here, in the energies' dimensionless units). On the
        synthetic knee frames it ends where the pattern search does, at 1-3x its evaluations
        (the hybrid energy is rough at sub-pixel scale -- its masks are rasterised -- which
        sends the cubic fits to region 4 often).
    names : bone names (default the meshes' names).
    steps, tolerances, max_steps : per local parameter (:data:`ENERGY_DOFS`: deg about the
        camera-1 axes through the rotation centre, mm along them; one number, 6 (every bone) or 6 per
        bone): the initial step / sample spacing, the stopping size and the largest step.
        The depth (``z_mm``) is nearly flat in a single view: its largest step is kept small so
        that the search does not run along it.
    directions : pattern search only: "axes" (default) polls along the local parameters;
        "hessian" polls, in every stage after the in-plane one, along the eigenvectors of a
        finite-difference Hessian at the stage's start (:func:`hessian_directions`, ~73 more
        evaluations per bone and stage), meant for DOFs that are coupled in one view (depth
        with out-of-plane rotation). Measured on the synthetic knee frames it ended no better
        than "axes" for the hybrid energy and the DRR.
    rotation_centre : "visible" (default): the rotations turn about the centroid of the part of
        each bone that projects into the images at its initial pose (:func:`visible_centre`);
        "centroid": about the vertex centroid (:func:`recon.costs.model_centre`). A long bone's
        centroid lies far up its shaft, outside the field of view: rotating about it moves the
        visible part sideways, so every rotation has to be undone by a translation, a coupling
        that coordinate polls follow badly (measured: biplane femur rotations 1-2.5 deg off about
        the centroid, below 0.5 deg about the visible part).
    inplane_first : begin with a search of the first energy over camera 1's in-plane DOFs only
        (x, y and the rotation about the line of sight of every bone; Fregly orders his search
        the same way), so that an in-plane offset is not absorbed by out-of-plane rotation.
    max_evaluations : evaluation budget of each search.
    search_options : more keywords for the search (e.g. ``{"s_max": 0.01}`` for the cubic fit,
        whose noise threshold is in the energy's units).
    callback, cancel : :mod:`recon.progress`: ``callback(Progress)`` after every iteration of a
        search (poses, cost and the energy's terms at the best point so far; ``iteration``
        counts all stages); a set :class:`~recon.progress.CancelToken` stops it within one
        iteration by raising :class:`~recon.progress.Cancelled` whose ``partial`` is the best
        :class:`EnergyResult` so far.
    """
    import time

    from .costs import apply_step
    from .pose import Pose
    from .progress import Cancelled, Progress, check_cancelled
    from .search import cubic_fit_search, pattern_search

    if method not in ENERGY_METHODS:
        raise ValueError(f"unknown method {method!r} (expected one of {', '.join(ENERGY_METHODS)})")
    if directions not in ("hessian", "axes"):
        raise ValueError(f"directions must be 'hessian' or 'axes', got {directions!r}")
    schedule = list(energy) if isinstance(energy, (list, tuple)) else [energy]
    if not schedule:
        raise ValueError("need at least one energy")
    meshes = list(schedule[0].meshes)
    for e in schedule[1:]:
        if len(e.meshes) != len(meshes) or any(a is not b for a, b in zip(e.meshes, meshes)):
            raise ValueError("every energy of the schedule must be over the same meshes")
    names = _bone_names(meshes, names)
    if isinstance(init, dict):
        missing = [n for n in names if n not in init]
        if missing:
            raise ValueError(f"no initial pose for {', '.join(missing)}")
        init = [init[n] for n in names]
    init = list(init)
    if len(init) != len(meshes):
        raise ValueError(f"expected {len(meshes)} initial poses, got {len(init)}")
    states0 = [s if isinstance(s, BoneState) else BoneState(s if isinstance(s, Pose) else Pose(np.asarray(s, float)))
               for s in init]
    if rotation_centre not in ("visible", "centroid"):
        raise ValueError(f"rotation_centre must be 'visible' or 'centroid', got {rotation_centre!r}")
    cams = energy_cameras(schedule[0]) if rotation_centre == "visible" else []
    centres = [visible_centre(m, s, cams) for m, s in zip(meshes, states0)]
    nb = len(meshes)
    h = _per_bone(steps, nb, "steps")
    tol = _per_bone(tolerances, nb, "tolerances")
    cap = _per_bone(max_steps, nb, "max_steps")
    t0 = time.perf_counter()
    to_local = np.tile(np.r_[np.full(3, math.pi / 180.0), np.ones(3)], nb)

    def states_of(x):
        d = np.asarray(x, float) * to_local
        return [apply_step(s, d[6 * b:6 * b + 6], c) for b, (s, c) in enumerate(zip(states0, centres))]

    stages = []
    if inplane_first:
        stages.append((schedule[0], [6 * b + q for b in range(nb) for q in INPLANE_FIRST[:3]], "in-plane"))
    for k, e in enumerate(schedule):
        stages.append((e, list(range(6 * nb)), f"stage {k + 1}/{len(schedule)}"))

    done = {"iterations": 0, "evaluations": 0}
    x_best = np.zeros(6 * nb)
    cache: dict = {}

    def value_at(e, x) -> EnergyValue:
        key = (id(e), np.asarray(x, float).tobytes())
        v = cache.get(key)
        if v is None:
            v = e.evaluate(states_of(x))
            if len(cache) > 64:
                cache.clear()
            cache[key] = v
        return v

    def result_of(e, x, iterations, evaluations, converged, cancelled=False) -> EnergyResult:
        states = states_of(x)
        v = value_at(e, x)
        return EnergyResult({n: s.pose for n, s in zip(names, states)}, states, float(v.total), dict(v.terms),
                            dict(v.scores), iterations, evaluations, time.perf_counter() - t0, bool(converged),
                            method, np.asarray(x, float).copy(), cancelled)

    converged = True
    for e, dofs, label in stages:
        base = x_best.copy()
        idx = np.asarray(dofs)

        def embed(y, base=base, idx=idx):
            x = base.copy()
            x[idx] = y
            return x

        def f(y, e=e, embed=embed):
            return value_at(e, embed(y)).total

        def report(iteration, y, cost, e=e, embed=embed, label=label):
            if callback is None:
                return
            x = embed(y)
            v = value_at(e, x)
            callback(Progress(done["iterations"] + iteration, {n: s.pose for n, s in zip(names, states_of(x))},
                              float(cost), dict(v.terms), None, f"{method} {label}"))

        opts = dict(search_options or {})
        y0 = base[idx]
        try:
            if method == "pattern" and directions == "hessian" and len(dofs) == 6 * nb:
                check_cancelled(cancel, result_of(e, base, done["iterations"], done["evaluations"], False, True))
                blocks = [list(range(6 * b, 6 * b + 6)) for b in range(nb)]
                dirs, t = hessian_directions(f, y0, h[idx], blocks)
                done["evaluations"] += 1 + 72 * nb
                # steps in units of each direction; tolerances: the coordinate tolerance over the
                # direction's largest per-coordinate extent
                extent = np.max(np.abs(dirs) / tol[idx][None, :], axis=1)
                sr = pattern_search(f, y0, t, tolerances=1.0 / extent, max_steps=4.0 * t, directions=dirs,
                                    max_evaluations=max_evaluations, callback=report, cancel=cancel, **opts)
            elif method == "pattern":
                sr = pattern_search(f, y0, h[idx], tolerances=tol[idx], max_steps=cap[idx],
                                    max_evaluations=max_evaluations, callback=report, cancel=cancel, **opts)
            else:
                opts.setdefault("s_max", 0.01)
                order = [i for i in (6 * b + q for b in range(nb) for q in INPLANE_FIRST) if i in set(dofs)]
                opts.setdefault("dof_order", [dofs.index(i) for i in order])
                sr = cubic_fit_search(f, y0, h[idx], tolerances=tol[idx], max_steps=cap[idx],
                                      max_evaluations=max_evaluations, callback=report, cancel=cancel, **opts)
        except Cancelled as exc:
            partial = exc.partial
            if hasattr(partial, "x"):
                x_part = embed(partial.x)
                res = result_of(e, x_part, done["iterations"] + partial.iterations,
                                done["evaluations"] + partial.evaluations, False, True)
            else:
                res = None
            raise Cancelled("cancelled", res) from None
        x_best = embed(sr.x)
        done["iterations"] += sr.iterations
        done["evaluations"] += sr.evaluations
        converged = bool(sr.converged)
    return result_of(schedule[-1], x_best, done["iterations"], done["evaluations"], converged)
