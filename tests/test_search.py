"""recon.search: Fregly's cubic-fit search (its step rule on 1-D test functions) and the
generic pattern search."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from recon.progress import Cancelled, CancelToken
from recon.search import (
    REGION_FACTORS, SearchResult, cubic_fit_search, fit_cubic, fit_region, next_step, pattern_search,
)


class Recorder:
    """An objective that remembers where it was evaluated."""

    def __init__(self, fn):
        self.fn = fn
        self.points: list[np.ndarray] = []

    def __call__(self, x):
        self.points.append(np.array(x, float))
        return float(self.fn(np.asarray(x, float)))


# -- the cubic fit and the region rule -------------------------------------------------------------
def test_fit_cubic_recovers_an_exact_cubic_and_its_minimum():
    u = np.arange(-3, 4, dtype=float)
    y = 2.0 - 1.0 * u + 0.5 * u ** 2 + 0.05 * u ** 3
    fit = fit_cubic(u, y)
    assert np.allclose(fit.coefficients, [2.0, -1.0, 0.5, 0.05])
    assert fit.r2_adjusted == pytest.approx(1.0) and fit.s == pytest.approx(0.0, abs=1e-9)
    # y' = -1 + u + 0.15 u^2 = 0, the root with y'' > 0
    expected = (-1.0 + math.sqrt(1.0 + 0.6)) / 0.3
    assert fit.minimum_u == pytest.approx(expected)
    # a decreasing cubic has no minimum inside the samples; constant samples have R^2 0
    assert fit_cubic(u, -u).minimum_u is None
    flat = fit_cubic(u, np.ones(7))
    assert flat.r2_adjusted == 0.0 and flat.s == pytest.approx(0.0)


@settings(max_examples=60, deadline=None)
@given(st.floats(-2.5, 2.5), st.floats(0.2, 5.0), st.floats(-0.05, 0.05), st.floats(-100, 100))
def test_fit_cubic_finds_the_minimum_of_any_convex_looking_cubic(u0, curvature, c3, offset):
    u = np.arange(-3, 4, dtype=float)
    # y'(u0) = 0 and y''(u0) = 2 curvature > 0
    y = offset + curvature * (u - u0) ** 2 + c3 * (u - u0) ** 3
    fit = fit_cubic(u, y)
    assert fit.minimum_u == pytest.approx(u0, abs=1e-6)


def test_regions_of_figure_6():
    assert fit_region(0.5, 0.1) == 1
    assert fit_region(0.995, 0.1) == 2
    assert fit_region(0.995, 3.0) == 3
    assert fit_region(0.5, 3.0) == 4
    assert fit_region(0.995, 0.5, s_max=0.25) == 3  # s_max in the objective's units


def test_step_rule_doubles_halves_quarters_and_closes_in_on_region_2():
    assert REGION_FACTORS == {1: 2.0, 2: 0.5, 3: 0.5, 4: 0.25}
    assert next_step(1.0, 1) == (2.0, 1.0)
    assert next_step(1.0, 2) == (0.5, 1.0)
    assert next_step(1.0, 3) == (0.5, 1.0)
    assert next_step(1.0, 4) == (0.25, 1.0)
    # same direction as before: the full factor
    assert next_step(1.0, 1, previous_region=1) == (2.0, 1.0)
    assert next_step(1.0, 4, previous_region=3) == (0.25, 1.0)
    # a reversal (grew, now shrinks; shrank, now grows) halves the exponent: no jumping over region 2
    h, d = next_step(1.0, 4, previous_region=1)
    assert (h, d) == (pytest.approx(0.5), 0.5)
    h, d = next_step(h, 1, previous_region=4, damping=d)
    assert (h, d) == (pytest.approx(0.5 * 2 ** 0.25), 0.25)


def _spreads(rec: Recorder, first: int = 7):
    """Sample spacing of the first fit (its seven samples)."""
    xs = np.sort(np.array([p[0] for p in rec.points[:first]]))
    return float(np.median(np.diff(xs)))


def test_region_1_narrow_samples_on_a_noisy_quadratic_are_widened():
    rng = np.random.default_rng(0)
    rec = Recorder(lambda x: 4.0 * (x[0] - 0.3) ** 2 + rng.normal(0, 0.01))
    res = cubic_fit_search(rec, [0.2], [1e-3], tolerances=1e-3, s_max=1.0, max_steps=[1.0])
    assert res.regions[0] == 1  # the noise hides the parabola in a 6e-3 wide window
    # region 1 doubles the spacing: the fits end far wider than the 6e-3 they began with
    assert np.ptp([p[0] for p in rec.points[-6:]]) > 0.1
    assert 2 in res.regions
    assert res.x[0] == pytest.approx(0.3, abs=0.08)  # the lowest sample: noise 0.01 on curvature 8
    assert res.converged


def test_region_3_a_good_fit_with_large_residuals_is_narrowed():
    rng = np.random.default_rng(1)
    rec = Recorder(lambda x: 1000.0 * x[0] ** 2 + rng.normal(0, 3.0))
    res = cubic_fit_search(rec, [0.5], [2.0], tolerances=1e-3, s_max=1.0)
    assert res.regions[0] == 3  # R^2 ~ 1 over the wide window, but s ~ 3 > 1
    assert abs(res.x[0]) < 0.05 and res.converged


def test_region_4_a_bad_wide_fit_is_quartered():
    rec = Recorder(lambda x: 50.0 * (1.0 - math.exp(-x[0] ** 2)))
    res = cubic_fit_search(rec, [0.4], [3.0], tolerances=1e-4, s_max=1.0)
    assert res.regions[0] == 4  # +/- 9 of a Gaussian well: flat tails, neither cubic nor small
    # the spacing of the next fit is a quarter
    second = np.diff(np.sort([p[0] for p in rec.points[7:13]]))
    assert np.min(second) == pytest.approx(0.75, rel=1e-6)
    assert res.regions[-1] == 2
    assert res.x[0] == pytest.approx(0.0, abs=1e-3) and res.converged


def test_region_2_converges_on_the_analytic_minimum_of_an_asymmetric_valley():
    # Fregly fits cubics because the cost is asymmetric about its minimum
    rec = Recorder(lambda x: (x[0] - 1.0) ** 2 * (1.0 + 0.2 * (x[0] - 1.0)) * 10.0)
    res = cubic_fit_search(rec, [0.0], [0.4], tolerances=1e-6, s_max=1.0)
    assert res.regions[0] == 2
    assert res.x[0] == pytest.approx(1.0, abs=1e-5)
    assert res.evaluations < 40


def test_samples_are_recentred_until_the_lowest_is_in_the_middle():
    rec = Recorder(lambda x: (x[0] - 10.0) ** 2)
    res = cubic_fit_search(rec, [0.0], [1.0], tolerances=1e-6, s_max=1.0, max_steps=[1.0])
    # the first window (-3..3) is shifted with the same spacing until it straddles 10
    first = sorted({round(p[0], 9) for p in rec.points if abs(p[0] - round(p[0])) < 1e-12})
    assert 13.0 in first and all(abs(a - b) == 1.0 for a, b in zip(first, first[1:]))
    assert res.x[0] == pytest.approx(10.0, abs=1e-5)


def test_univariate_sweeps_in_order_and_along_given_directions():
    a = np.array([[3.0, 1.2], [1.2, 1.0]])
    target = np.array([1.0, -2.0])

    def f(x):
        d = np.asarray(x) - target
        return float(d @ a @ d) * 100.0

    rec = Recorder(f)
    res = cubic_fit_search(rec, [0.0, 0.0], [0.3, 0.3], tolerances=1e-5, dof_order=[1, 0], ftol_rel=1e-12)
    assert np.allclose(res.x, target, atol=1e-3) and res.converged
    # dof_order [1, 0]: the first line search moves x[1] only
    assert all(p[0] == 0.0 for p in rec.points[:7]) and len({p[1] for p in rec.points[:7]}) == 7
    # along the eigenvectors of the (coupled) quadratic one sweep suffices
    w, v = np.linalg.eigh(a)
    along = cubic_fit_search(f, [0.0, 0.0], [0.3, 0.3], tolerances=1e-5, directions=v.T, ftol_rel=1e-12)
    assert np.allclose(along.x, target, atol=1e-4)
    assert along.iterations <= 4 < res.iterations
    with pytest.raises(ValueError, match="dof_order"):
        cubic_fit_search(f, [0.0, 0.0], 0.3, tolerances=1e-5, dof_order=[2])
    with pytest.raises(ValueError, match="steps"):
        cubic_fit_search(f, [0.0, 0.0], [0.3, 0.0], tolerances=1e-5)


def test_refused_points_are_never_accepted():
    f = lambda x: math.inf if x[0] > 0.5 else (x[0] - 0.5) ** 2 * 10  # noqa: E731
    res = cubic_fit_search(f, [0.0], [0.2], tolerances=1e-4)
    assert res.x[0] <= 0.5 and res.x[0] > 0.4 and math.isfinite(res.cost)


# -- pattern search --------------------------------------------------------------------------------
def test_pattern_search_minimises_a_quadratic_and_respects_its_budget():
    target = np.array([0.5, -1.25, 2.0])
    f = lambda x: float(((np.asarray(x) - target) ** 2 * [1.0, 10.0, 100.0]).sum())  # noqa: E731
    res = pattern_search(f, np.zeros(3), 1.0, tolerances=1e-6)
    assert isinstance(res, SearchResult) and res.converged
    assert np.allclose(res.x, target, atol=1e-5) and res.cost == pytest.approx(f(res.x))
    assert [c for _, c in res.history] == sorted((c for _, c in res.history), reverse=True)
    short = pattern_search(f, np.zeros(3), 1.0, tolerances=1e-9, max_evaluations=20)
    assert not short.converged and short.evaluations <= 20
    capped = Recorder(f)
    pattern_search(capped, np.zeros(3), 1.0, tolerances=1e-3, max_steps=1.0)
    assert max(np.abs(np.diff([p for p in capped.points], axis=0)).max(axis=1)) <= 2.0 + 1e-12


def test_pattern_search_along_given_directions():
    d = np.array([[1.0, 1.0], [1.0, -1.0]]) / math.sqrt(2.0)
    f = lambda x: float((x[0] + x[1] - 2.0) ** 2 + 50.0 * (x[0] - x[1]) ** 2)  # noqa: E731
    res = pattern_search(f, [3.0, -1.0], 0.5, tolerances=1e-7, directions=d)
    assert np.allclose(res.x, [1.0, 1.0], atol=1e-5)


# -- progress and cancellation ---------------------------------------------------------------------
@pytest.mark.parametrize("which", ["cubic", "pattern"])
def test_callback_every_iteration_and_cancel_within_one(which):
    target = np.array([1.0, -2.0, 0.5])
    counted = Recorder(lambda x: float(((np.asarray(x) - target) ** 2 * [1.0, 5.0, 20.0]).sum()))
    search = cubic_fit_search if which == "cubic" else pattern_search
    seen = []
    res = search(counted, np.zeros(3), 0.2, tolerances=1e-4, callback=lambda i, x, c: seen.append((i, c)))
    assert [i for i, _ in seen] == list(range(1, res.iterations + 1)) and res.iterations > 3
    assert [c for _, c in seen] == [c for _, c in res.history]

    token = CancelToken()
    at_cancel = {}

    def stop_at_two(i, x, c):
        if i == 2:
            token.cancel()
            at_cancel["evaluations"] = len(counted.points)

    counted.points.clear()
    with pytest.raises(Cancelled) as info:
        search(counted, np.zeros(3), 0.2, tolerances=1e-4, callback=stop_at_two, cancel=token)
    partial = info.value.partial
    assert isinstance(partial, SearchResult) and partial.cancelled and partial.iterations == 2
    # nothing evaluated after the cancel: it is checked before the next poll / fit
    assert len(counted.points) == at_cancel["evaluations"]
    assert partial.cost == pytest.approx(min(counted.fn(p) for p in counted.points))


def test_cancel_in_direction_space_returns_the_point_in_x():
    d = np.array([[2.0, 0.0], [0.0, 0.5]])
    token = CancelToken()
    token.cancel()
    with pytest.raises(Cancelled) as info:
        cubic_fit_search(lambda x: float(x @ x), [1.0, 1.0], 0.1, tolerances=1e-3, directions=d, cancel=token)
    assert np.allclose(info.value.partial.x, [1.0, 1.0])
