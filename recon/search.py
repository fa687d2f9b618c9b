"""Derivative-free minimisers of a scalar objective ``f(x) -> float`` over a parameter vector.

Two searches, usable by any cost (edge distance of a registration, a hybrid energy, an NCC
against a rendered image ...):

:func:`pattern_search`
    A pattern (compass) search, as in the KPCA paper: poll ``x +/- steps[i] * d_i`` along every
    direction ``d_i`` of the pattern (the coordinate axes unless ``directions`` is given), move
    to the best improving poll point and double that direction's step, else halve every step;
    stop when every step is below its tolerance.
:func:`cubic_fit_search`
    Fregly et al. (2005)'s univariate cubic-fit search: one parameter at a time, in a given
    order (in-plane DOFs first), the whole sequence repeated until the objective stops
    improving. Each 1-D search samples seven equally spaced points, recentres them (shifting
    the window, same spacing) until the lowest sample is the middle one, fits a cubic by
    linear least squares, and steers the spacing by the fit's adjusted R^2 and standard
    error of the estimate ``s`` (:func:`fit_region`, :func:`next_step`): region 1 (R^2 low,
    ``s`` low: the window is so narrow that noise dominates) doubles it, region 2 (R^2 high,
    ``s`` low) tests for convergence and halves it when not converged, region 3 (R^2 high,
    ``s`` high) halves it, region 4 (both bad) quarters it. The minimum is computed
    analytically from the converged cubic.

Both take ``callback`` and ``cancel`` in the sense of :mod:`recon.progress`, generic over
``x``: ``callback(iteration, x, cost)`` is called once per iteration with the best point so
far (a pattern-search move; one finished 1-D search of the cubic-fit search) -- a caller that
owns poses wraps it into a :class:`recon.progress.Progress`. ``cancel`` (a
:class:`~recon.progress.CancelToken`) is checked before every poll sweep / every 7-point
fit, i.e. at least once per iteration, and raises :class:`~recon.progress.Cancelled` whose
``partial`` is the :class:`SearchResult` of the best point so far. An objective may also
raise ``Cancelled`` itself; it propagates unchanged.

Both return a :class:`SearchResult`. Non-finite objective values are treated as ``+inf``
(never accepted), so an objective can refuse a point by returning ``inf``.

Where :func:`cubic_fit_search` deviates from the paper (which gives the rule but not every
constant)
--------------------------------------------------------------------------------------------
* The thresholds are parameters: ``r2_min=0.99`` as in the paper; ``s_max`` (the paper's
  ``s < 1``) is in the objective's units -- Fregly's cost was a mean edge distance in pixels,
  so ``1`` means "noise below a pixel" only for an objective in pixels.
* "The previous region was stored and used to avoid stepping over region 2": whenever the
  rule reverses the direction of the previous change of spacing (grow after shrink or
  shrink after grow), the exponent applied to the rule's factor halves (2, then sqrt 2,
  then 2^(1/4) ...: a bisection in log-spacing between a region-1 and a region-3/4 spacing).
* Convergence of one 1-D search: in region 2, the analytic minimum lies within
  ``tolerances[i]`` of the centre sample, or the spacing has shrunk below ``tolerances[i]``.
  Safeguards the paper does not need to state: the spacing stays within ``[tolerances[i]/4,
  max_steps[i]]`` (region 1 at the largest spacing = a flat direction: keep the lowest
  sample), at most ``max_shifts`` recentring shifts and ``max_fits`` fits per 1-D search,
  and the analytic minimum is moved to only if its evaluated cost is no higher than the
  lowest sample's. A region-1 fit right after a non-converged region-2 fit ends the 1-D
  search: a finer spacing than that fit's only sees noise.
* The result is the lowest value sampled. For random noise that is the luckiest draw and
  the paper's "minimum of the converged cubic" would be the better estimate; our costs'
  "noise" is deterministic (contour points switching edges), and keeping the lowest cost
  measured better: on the synthetic block of tests/test_register.py, 0.05 px / 0.10 deg
  median error against 0.09 px / 0.16 deg when moving to the cubic's minimum whenever it
  lies within the fit's ``s``.
* The paper's sequence order came from a sensitivity analysis; here it is ``dof_order``
  (default: the parameter order). The 1-D searches run along the coordinate axes of ``x``
  (the paper's pose parameters) unless ``directions`` are given: registration
  (:mod:`recon.register`, method "cubic") passes the eigenvectors of the local Gauss-Newton
  Hessian, because one-parameter-at-a-time searches zig-zag in the coupled out-of-plane
  valley of single-plane registration.
* The whole sequence stops when a sweep lowers the objective by less than ``ftol_abs`` or
  ``ftol_rel * |f|``, or when no parameter moved by more than its tolerance.
* The spacing found for a parameter is carried into its next 1-D search (as a starting
  spacing, floored at twice its tolerance) instead of restarting from the "wide initial
  spacing" every sweep.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .progress import Cancelled, CancelToken

__all__ = [
    "SearchResult", "pattern_search", "cubic_fit_search", "CubicFit", "fit_cubic", "fit_region", "next_step",
    "REGION_FACTORS",
]

#: Spacing factor per region of Fregly's Fig. 6 (region 2: halve when not converged).
REGION_FACTORS = {1: 2.0, 2: 0.5, 3: 0.5, 4: 0.25}

SearchCallback = Callable[[int, np.ndarray, float], None]


@dataclass
class SearchResult:
    """The outcome of a search.

    x : best parameter vector found. cost : ``f(x)``.
    iterations : pattern moves / 1-D searches. evaluations : calls of ``f``.
    converged : the stopping rule was met (not the evaluation or iteration budget).
    history : ``(iteration, cost)`` after every iteration (the best cost so far).
    cancelled : True for the partial result carried by :class:`~recon.progress.Cancelled`.
    regions : cubic-fit search only: the region (1-4) of every cubic fit, in order.
    """

    x: np.ndarray
    cost: float
    iterations: int
    evaluations: int
    converged: bool
    history: list = field(default_factory=list)
    cancelled: bool = False
    regions: list = field(default_factory=list)


class _Objective:
    """Counts evaluations and keeps the best point."""

    def __init__(self, f, x0, max_evaluations):
        self.f = f
        self.evaluations = 0
        self.max_evaluations = int(max_evaluations) if max_evaluations is not None else None
        self.best_x = np.array(x0, float)
        self.best_cost = math.inf
        self.iterations = 0
        self.history: list = []
        self.regions: list = []

    @property
    def exhausted(self) -> bool:
        return self.max_evaluations is not None and self.evaluations >= self.max_evaluations

    def __call__(self, x) -> float:
        x = np.array(x, float)
        value = float(self.f(x))
        self.evaluations += 1
        if not math.isfinite(value):
            value = math.inf
        if value < self.best_cost:
            self.best_cost, self.best_x = value, x
        return value

    def result(self, converged: bool, cancelled: bool = False) -> SearchResult:
        return SearchResult(self.best_x.copy(), self.best_cost, self.iterations, self.evaluations, bool(converged),
                            list(self.history), cancelled, list(self.regions))

    def check(self, cancel: CancelToken | None) -> None:
        if cancel is not None and cancel.cancelled:
            raise Cancelled("search cancelled", self.result(False, cancelled=True))

    def iterated(self, callback: SearchCallback | None) -> None:
        self.iterations += 1
        self.history.append((self.iterations, self.best_cost))
        if callback is not None:
            callback(self.iterations, self.best_x.copy(), self.best_cost)


def _vector(values, n: int, what: str) -> np.ndarray:
    a = np.broadcast_to(np.asarray(values, float), (n,)).copy()
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ValueError(f"{what} must be positive numbers, got {values!r}")
    return a


# ---------------------------------------------------------------------------------------------
# Pattern search
# ---------------------------------------------------------------------------------------------
def pattern_search(
    f: Callable[[np.ndarray], float],
    x0,
    steps,
    *,
    tolerances,
    directions=None,
    max_steps=None,
    max_evaluations: int | None = 10000,
    max_iterations: int | None = None,
    callback: SearchCallback | None = None,
    cancel: CancelToken | None = None,
) -> SearchResult:
    """Minimise ``f`` by a pattern search from ``x0``.

    Parameters
    ----------
    f : objective ``f(x: ndarray (n,)) -> float``.
    x0 : start, shape (n,).
    steps : initial step per direction (scalar or (m,)), in the units of ``x`` along ``d_i``.
    tolerances : stop when every step is below its tolerance (scalar or (m,)).
    directions : (m, n) poll directions (rows), default the n coordinate axes.
    max_steps : cap on each step when it doubles (scalar or (m,)), default unbounded.
    max_evaluations, max_iterations : budgets (``None``: unlimited); ``max_iterations``
        counts poll sweeps. Hitting a budget returns ``converged=False``.
    callback, cancel : see the module notes; ``callback`` after every move.

    A sweep polls ``x +/- steps[i] * d_i`` for every i; the best improving point is taken and
    its step doubled (capped at ``max_steps``), otherwise all steps are halved.
    """
    x = np.array(x0, float).reshape(-1)
    n = len(x)
    dirs = np.eye(n) if directions is None else np.asarray(directions, float).reshape(-1, n)
    m = len(dirs)
    h = _vector(steps, m, "steps")
    tol = _vector(tolerances, m, "tolerances")
    cap = np.full(m, np.inf) if max_steps is None else _vector(max_steps, m, "max_steps")
    h = np.minimum(h, cap)
    obj = _Objective(f, x, max_evaluations)
    fx = obj(x)
    sweeps = 0
    while True:
        obj.check(cancel)
        if max_iterations is not None and sweeps >= max_iterations:
            return obj.result(False)
        sweeps += 1
        best = None
        for i in range(m):
            for sign in (1.0, -1.0):
                if obj.exhausted:
                    return obj.result(False)
                trial = x + sign * h[i] * dirs[i]
                value = obj(trial)
                if value < fx and (best is None or value < best[0]):
                    best = (value, trial, i)
        if best is not None:
            fx, x, i = best
            h[i] = min(2.0 * h[i], cap[i])
            obj.iterated(callback)
        else:
            h *= 0.5
            if np.all(h < tol):
                return obj.result(True)


# ---------------------------------------------------------------------------------------------
# Fregly's univariate cubic-fit search
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CubicFit:
    """A least-squares cubic ``y = c0 + c1 u + c2 u^2 + c3 u^3`` through samples ``(u, y)``.

    r2_adjusted : adjusted R^2 (``1 - (1 - R^2) (n - 1) / (n - 4)``; 0 when the samples
        are all equal). s : standard error of the estimate, ``sqrt(SSE / (n - 4))``, in the
        units of ``y``. minimum_u : the cubic's local minimum within ``[u.min(), u.max()]``
        (analytic), or ``None`` when it has none there.
    """

    coefficients: np.ndarray
    r2_adjusted: float
    s: float
    minimum_u: float | None


def fit_cubic(u, y) -> CubicFit:
    """Least-squares cubic through ``n >= 5`` samples, its adjusted R^2, ``s`` and its minimum."""
    u = np.asarray(u, float)
    y = np.asarray(y, float)
    n = len(u)
    if n < 5 or len(y) != n:
        raise ValueError("a cubic fit with goodness-of-fit needs at least 5 samples")
    a = np.vander(u, 4, increasing=True)
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    resid = y - a @ coef
    sse = float(resid @ resid)
    sst = float(((y - y.mean()) ** 2).sum())
    s = math.sqrt(sse / (n - 4))
    if sst <= 1e-300 * max(1.0, float(np.abs(y).max()) ** 2):
        r2 = 0.0
    else:
        r2 = 1.0 - (sse / sst) * (n - 1) / (n - 4)
    c1, c2, c3 = float(coef[1]), float(coef[2]), float(coef[3])
    lo, hi = float(u.min()), float(u.max())
    candidates = []
    if abs(c3) > 1e-12 * max(abs(c2), abs(c1), 1e-300):
        disc = c2 * c2 - 3.0 * c1 * c3
        if disc >= 0:
            r = math.sqrt(disc)
            candidates = [(-c2 + r) / (3.0 * c3), (-c2 - r) / (3.0 * c3)]
    elif c2 > 0:
        candidates = [-c1 / (2.0 * c2)]
    minimum = None
    for t in candidates:
        if lo <= t <= hi and 2.0 * c2 + 6.0 * c3 * t > 0:
            minimum = float(t)
    return CubicFit(coef, float(r2), float(s), minimum)


def fit_region(r2_adjusted: float, s: float, *, r2_min: float = 0.99, s_max: float = 1.0) -> int:
    """Fregly's Fig. 6 region of a cubic fit: 1 (R^2 < r2_min, s < s_max), 2 (R^2 >= r2_min,
    s < s_max), 3 (R^2 >= r2_min, s >= s_max), 4 (R^2 < r2_min, s >= s_max)."""
    good = r2_adjusted >= r2_min
    quiet = s < s_max
    if quiet:
        return 2 if good else 1
    return 3 if good else 4


def next_step(step: float, region: int, previous_region: int | None = None, *,
              damping: float = 1.0) -> tuple[float, float]:
    """The next sample spacing after a fit in ``region`` (region 2: the fit did not converge).

    Returns ``(new_step, new_damping)``. Region 1 doubles, 2 and 3 halve, 4 quarters
    (Fregly's rule), each factor raised to the power ``damping``. When the change reverses
    the previous one (``previous_region`` grew the spacing and this one shrinks it, or the
    other way round) the damping halves first, so that the spacing closes in on region 2
    instead of jumping over it back and forth (a bisection in log-spacing).
    """
    factor = REGION_FACTORS[int(region)]
    if previous_region is not None:
        before = REGION_FACTORS[int(previous_region)]
        if (before > 1.0) != (factor > 1.0):
            damping *= 0.5
    return step * factor ** damping, damping


def _line_search(obj: _Objective, x: np.ndarray, fx: float, i: int, h: float, tol: float, h_max: float, *,
                 r2_min: float, s_max: float, max_shifts: int, max_fits: int, cancel):
    """One 1-D cubic-fit search along coordinate ``i``. Returns ``(x, fx, h, converged)``."""
    e = np.zeros(len(x))
    e[i] = 1.0
    h_min = 0.25 * tol
    previous = None
    damping = 1.0
    centre = x.copy()
    f_centre = fx
    memo = {float(x[i]): fx}  # samples already taken on this line, by coordinate

    def sample(k):
        p = centre + k * h * e
        key = float(p[i])
        if key not in memo:
            memo[key] = obj(p)
        return memo[key]

    for _fit in range(max_fits):
        obj.check(cancel)
        # 1. seven samples about the centre; 2. recentre until the lowest is in the middle
        values = {0: f_centre}
        for k in (-3, -2, -1, 1, 2, 3):
            values[k] = sample(k)
        shift = 0
        for _ in range(max_shifts):
            window = range(shift - 3, shift + 4)
            k_min = min(window, key=lambda k: values[k])
            if k_min == shift:
                break
            shift = k_min
            for k in range(shift - 3, shift + 4):
                if k not in values:
                    if obj.exhausted:
                        break
                    values[k] = sample(k)
            if obj.exhausted:
                break
        ks = np.arange(shift - 3, shift + 4)
        ys = np.array([values[k] for k in ks])
        k_low = int(ks[np.argmin(ys)])
        centre = centre + k_low * h * e
        f_centre = float(ys.min())
        if not np.all(np.isfinite(ys)):
            # points the objective refuses: shrink towards the admissible lowest sample
            region = 4
        else:
            # 3. cubic by least squares; 4. adjusted R^2 and s
            fit = fit_cubic(ks - k_low, ys)
            region = fit_region(fit.r2_adjusted, fit.s, r2_min=r2_min, s_max=s_max)
        obj.regions.append(region)
        if obj.exhausted:
            return centre, f_centre, h, False
        if region == 2:
            # 6. the analytic minimum of the converged cubic
            u = fit.minimum_u
            if u is not None and u != 0.0:
                trial = centre + u * h * e
                value = obj(trial)
                moved = abs(u) * h
                if value <= f_centre:
                    centre, f_centre = trial, value
            else:
                moved = 0.0
            if moved <= tol or h <= tol:
                return centre, f_centre, h, True
        elif region == 1 and (h >= h_max or previous == 2):
            # flat at the noise level even at the widest spacing, or a finer spacing than a
            # region-2 fit's is noise: that fit was as good as this cost allows
            return centre, f_centre, h, True
        elif h <= h_min:
            return centre, f_centre, h, True  # as fine as the tolerance asks
        # 5. steer the spacing
        h, damping = next_step(h, region, previous, damping=damping)
        h = float(np.clip(h, h_min, h_max))
        previous = region
    return centre, f_centre, h, False


def cubic_fit_search(
    f: Callable[[np.ndarray], float],
    x0,
    steps,
    *,
    tolerances,
    dof_order: Sequence[int] | None = None,
    directions=None,
    max_steps=None,
    r2_min: float = 0.99,
    s_max: float = 1.0,
    ftol_abs: float = 0.0,
    ftol_rel: float = 1e-6,
    max_sweeps: int = 20,
    max_shifts: int = 20,
    max_fits: int = 12,
    max_evaluations: int | None = 20000,
    callback: SearchCallback | None = None,
    cancel: CancelToken | None = None,
) -> SearchResult:
    """Minimise ``f`` by Fregly's univariate cubic-fit search from ``x0`` (see the module notes).

    Parameters
    ----------
    f : objective ``f(x: ndarray (n,)) -> float``; its noise scale is what ``s_max`` compares.
    x0 : start, shape (n,).
    steps : initial ("wide") sample spacing per parameter (scalar or (n,)), units of ``x``.
    tolerances : per parameter (scalar or (n,)): a 1-D search has converged when the cubic's
        minimum is within this of the centre sample (or the spacing is below it); the
        sequence has converged when no parameter moved by more than its tolerance in a sweep.
    dof_order : the order of the 1-D searches in a sweep (indices; a subset searches only
        those parameters), default ``0 .. n-1``. Fregly: in-plane DOFs first.
    directions : optional (m, n) search directions (rows): the 1-D searches run along
        ``x0 + sum_i t_i d_i`` over the coefficients ``t`` (``steps``, ``tolerances``,
        ``max_steps`` and ``dof_order`` then refer to the m directions); default the
        coordinate axes of ``x``. ``SearchResult.x`` is always in the space of ``x``.
    max_steps : the largest spacing per parameter, default 16 x ``steps``.
    r2_min, s_max : the region thresholds (paper: 0.99 and 1, the latter in the objective's
        units).
    ftol_abs, ftol_rel : stop when a sweep lowers ``f`` by less than ``max(ftol_abs,
        ftol_rel * |f|)``.
    max_sweeps : sweeps over ``dof_order``. max_shifts, max_fits : per 1-D search.
    max_evaluations : budget of calls of ``f`` (``None``: unlimited).
    callback, cancel : see the module notes; ``callback`` after every 1-D search.

    Returns a :class:`SearchResult` (``regions`` lists the region of every fit).
    """
    x_start = np.array(x0, float).reshape(-1)
    if directions is not None:
        dirs = np.asarray(directions, float).reshape(-1, len(x_start))

        def along(t):
            return f(x_start + dirs.T @ t)

        along_cb = None
        if callback is not None:
            def along_cb(iteration, t, value):
                callback(iteration, x_start + dirs.T @ t, value)

        try:
            res = cubic_fit_search(
                along, np.zeros(len(dirs)), steps, tolerances=tolerances, dof_order=dof_order,
                max_steps=max_steps, r2_min=r2_min, s_max=s_max, ftol_abs=ftol_abs, ftol_rel=ftol_rel,
                max_sweeps=max_sweeps, max_shifts=max_shifts, max_fits=max_fits,
                max_evaluations=max_evaluations, callback=along_cb, cancel=cancel)
        except Cancelled as exc:
            if isinstance(exc.partial, SearchResult):
                exc.partial.x = x_start + dirs.T @ exc.partial.x
            raise
        res.x = x_start + dirs.T @ res.x
        return res
    x = x_start
    n = len(x)
    h = _vector(steps, n, "steps")
    tol = _vector(tolerances, n, "tolerances")
    h_max = 16.0 * h if max_steps is None else _vector(max_steps, n, "max_steps")
    order = list(range(n)) if dof_order is None else [int(i) for i in dof_order]
    if not order or any(not 0 <= i < n for i in order):
        raise ValueError(f"dof_order must index the {n} parameters, got {dof_order!r}")
    if not (0.0 < r2_min <= 1.0) or not s_max > 0:
        raise ValueError("need 0 < r2_min <= 1 and s_max > 0")
    obj = _Objective(f, x, max_evaluations)
    fx = obj(x)
    for _sweep in range(max_sweeps):
        f_before = fx
        moved = np.zeros(n, bool)
        for i in order:
            obj.check(cancel)
            if obj.exhausted:
                return obj.result(False)
            xi_before = x[i]
            x, fx, h_i, _ok = _line_search(obj, x, fx, i, float(h[i]), float(tol[i]), float(h_max[i]),
                                           r2_min=r2_min, s_max=s_max, max_shifts=max_shifts, max_fits=max_fits,
                                           cancel=cancel)
            h[i] = max(h_i, 2.0 * tol[i])
            moved[i] = abs(x[i] - xi_before) > tol[i]
            obj.iterated(callback)
        if not np.isfinite(fx):
            return obj.result(False)
        gain = f_before - fx
        if gain <= max(ftol_abs, ftol_rel * abs(fx)) or not moved.any():
            return obj.result(True)
    return obj.result(False)
