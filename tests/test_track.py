"""recon.track without images: chains from several seeds, predictors, the spline through seeds, retries,
bad frames, sequence flags (a fake ``register`` stands in for :func:`recon.register.register_frame`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.pose import Pose
from recon.progress import Cancelled, CancelToken
from recon.track import (
    SeedSpline, TrackingError, plan_chains, sequence_flags, track_from_seeds, track_sequence, tracking_options,
)


@dataclass
class _Result:
    poses: dict
    cost: float = 0.01
    iterations: int = 2
    flags: list = field(default_factory=list)
    std_jts: dict = field(default_factory=dict)
    centres_mm: dict = field(default_factory=dict)
    converged: bool = True
    seconds: float = 0.0


def _truth_pose(frame: float) -> Pose:
    """A smooth motion: 4 deg per frame about z, 2 mm per frame along x, 1 mm along y."""
    return Pose.from_rt(Rotation.from_euler("z", 4.0 * frame, degrees=True), [2.0 * frame, 1.0 * frame, 800.0])


def _recording_register(log, answer=lambda frame: {"femur": _truth_pose(frame)}, flags=None, cost=0.01):
    """Records (frame, start) and answers the truth of the frame (the 'views' are the frame number)."""
    def register(meshes, views, init, *, options=None, callback=None, cancel=None):
        if cancel is not None and cancel.cancelled:
            raise Cancelled("x", None)
        log.append((views, {n: p for n, p in init.items()}, options))
        return _Result(answer(views), cost=cost, flags=list((flags or {}).get((views, options), [])))
    return register


def test_plan_chains_gives_each_frame_to_its_nearest_seed_forward_then_backward():
    chains = plan_chains(range(10), [2, 7])
    assert chains == [(2, [2, 3, 4], [1, 0]), (7, [7, 8, 9], [6, 5])]
    # ties go to the earlier seed (tracked forward); a seed outside the frames is an anchor
    assert plan_chains(range(3, 8), [1, 9]) == [(1, [3, 4, 5], []), (9, [], [7, 6])]
    assert plan_chains([5], [5]) == [(5, [5], [])]
    with pytest.raises(ValueError, match="at least one seeded frame"):
        plan_chains(range(3), [])


def test_track_from_seeds_registers_each_seed_first_then_walks_outward_from_its_result():
    log = []
    seeds = {2: {"femur": _truth_pose(2.3)}, 7: {"femur": _truth_pose(6.8)}}
    res = track_from_seeds({"femur": None}, lambda f: f, range(10), seeds, register=_recording_register(log))
    assert sorted(res) == list(range(10))
    assert [v for v, _, _ in log] == [2, 3, 4, 1, 0, 7, 8, 9, 6, 5]
    starts = {v: s["femur"] for v, s, _ in log}
    assert starts[2].allclose(seeds[2]["femur"]) and starts[7].allclose(seeds[7]["femur"])
    # forward and backward chains both start from the seed frame's result, then from the previous result
    for frame, previous in ((3, 2), (1, 2), (0, 1), (8, 7), (6, 7), (5, 6)):
        assert starts[frame].allclose(_truth_pose(previous)), frame


def test_velocity_does_not_take_the_seed_correction_for_motion():
    log = []
    seeds = {5: {"femur": _truth_pose(5.5)}}     # the seed is off by half a frame's motion
    track_from_seeds({"femur": None}, lambda f: f, range(5, 9), seeds, register=_recording_register(log),
                     predict="velocity")
    starts = {v: s["femur"] for v, s, _ in log}
    assert starts[6].allclose(_truth_pose(5))            # one result so far: previous
    assert starts[7].allclose(_truth_pose(7), 1e-6, 1e-6)  # then constant velocity, exactly right here
    assert starts[8].allclose(_truth_pose(8), 1e-6, 1e-6)


def test_spline_predictor_starts_frames_between_seeds_on_the_spline():
    log = []
    seeds = {f: {"femur": _truth_pose(f)} for f in (0, 4, 8)}
    track_from_seeds({"femur": None}, lambda f: f, range(0, 11), seeds, register=_recording_register(log),
                     predict="spline")
    starts = {v: s["femur"] for v, s, _ in log}
    # the motion is a constant screw in rotation and linear in translation: the spline reproduces it
    for f in (1, 2, 3, 5, 6, 7):
        assert starts[f].allclose(_truth_pose(f), atol_mm=1e-6, atol_deg=1e-6), f
    assert starts[9].allclose(_truth_pose(8)) and starts[10].allclose(_truth_pose(9))   # outside: previous
    with pytest.raises(ValueError, match="at least two seeded frames"):
        track_from_seeds({"femur": None}, lambda f: f, range(3), {1: {"femur": _truth_pose(1)}},
                         register=_recording_register([]), predict="spline")


@settings(max_examples=30, deadline=None)
@given(st.lists(st.tuples(st.floats(-170, 170), st.floats(-80, 80), st.floats(-170, 170),
                          st.floats(-200, 200), st.floats(-200, 200), st.floats(500, 1200)), min_size=2, max_size=6),
       st.integers(1, 4))
def test_seed_spline_passes_through_every_seed(params, gap):
    seeds = {i * gap: {"femur": Pose.from_rt(Rotation.from_euler("ZXY", p[:3], degrees=True), p[3:])}
             for i, p in enumerate(params)}
    centre = np.array([3.0, -40.0, 12.0])
    spline = SeedSpline(seeds, {"femur": centre})
    for f, s in seeds.items():
        assert spline(f)["femur"].allclose(s["femur"], atol_mm=1e-6, atol_deg=1e-6)
    assert spline(-1) is None and spline(max(seeds) + 1) is None
    mid = spline(gap // 2 if gap > 1 else 0)
    assert mid is not None and np.all(np.isfinite(mid["femur"].matrix))


def test_a_flagged_frame_is_retried_with_the_fallback_and_the_lower_cost_kept():
    quick, full = tracking_options(), tracking_options(truncations_px=None)
    log = []

    def register(meshes, views, init, *, options=None, callback=None, cancel=None):
        log.append((views, options))
        if views == 1 and options is quick:
            return _Result({"femur": _truth_pose(0)}, cost=0.5, flags=["poor_fit"])
        return _Result({"femur": _truth_pose(views)}, cost=0.01)

    res = track_sequence({"femur": None}, lambda f: f, [0, 1, 2], {"femur": _truth_pose(0)}, options=quick,
                         fallback=full, register=register)
    assert [(v, o is full) for v, o in log] == [(0, False), (1, False), (1, True), (2, False)]
    assert res[1].cost == 0.01 and res[1].poses["femur"].allclose(_truth_pose(1))
    assert quick.starts == "single" and quick.truncations_px == (5.0,)


def test_a_frame_that_cannot_be_registered_names_the_frame_and_keeps_the_finished_ones():
    def register(meshes, views, init, *, options=None, callback=None, cancel=None):
        if views == 3:
            raise ValueError("camera 'cam1': the image has no usable edges")
        return _Result({"femur": _truth_pose(views)})

    with pytest.raises(TrackingError, match=r"^frame 3: camera 'cam1': the image has no usable edges") as info:
        track_from_seeds({"femur": None}, lambda f: f, range(6), {1: {"femur": _truth_pose(1)}}, register=register)
    assert info.value.frame == 3 and sorted(info.value.partial) == [1, 2]


def test_cancel_between_chains_keeps_every_finished_chain():
    token = CancelToken()

    def on_frame(frame, result):
        if frame == 0:
            token.cancel()

    with pytest.raises(Cancelled) as info:
        track_from_seeds({"femur": None}, lambda f: f, range(6), {1: {"femur": _truth_pose(1)}, 4: {"femur": _truth_pose(4)}},
                         register=_recording_register([]), on_frame=on_frame, cancel=token)
    assert sorted(info.value.partial) == [0, 1, 2]


# -- sequence flags --------------------------------------------------------------------------------
def _smooth_results(n=30, **changes):
    rng = np.random.default_rng(3)
    out = {}
    for f in range(n):
        cost = 0.01 + 0.0004 * f + rng.normal(0, 0.0005)          # a slow trend, not an outlier
        sd = {"x_mm": 0.02 + rng.normal(0, 0.001), "z_mm": 0.6 + rng.normal(0, 0.02), "z_rot_deg": 0.05}
        out[f] = _Result({"femur": _truth_pose(f)}, cost=cost, std_jts={"femur": sd},
                         centres_mm={"femur": [0.0, -20.0, 0.0]})
    for f, what in changes.items():
        f = int(f.lstrip("f"))
        if what == "jump":
            out[f].poses = {"femur": Pose.from_rt(out[f].poses["femur"].rotation,
                                                  out[f].poses["femur"].translation_mm + [0.0, 0.0, 8.0])}
        elif what == "cost":
            out[f].cost = 0.05
        elif what == "sd":
            out[f].std_jts["femur"]["z_mm"] = 3.0
    return out


def test_sequence_flags_smooth_motion_with_a_trend_is_clean():
    flags = sequence_flags(_smooth_results())
    assert flags.flags == {}, flags.details


def test_sequence_flags_find_a_jump_a_cost_outlier_and_an_uncertainty_outlier():
    flags = sequence_flags(_smooth_results(f12="jump", f20="cost", f25="sd", f0="jump"))
    assert flags.flags == {12: ["pose_jump"], 20: ["cost_outlier"], 25: ["uncertainty_outlier"], 0: ["pose_jump"]}, \
        flags.details
    assert "8.00 mm" in flags.details[12][0] and "femur sd z_mm" in flags.details[25][0]
    assert flags.thresholds["k"] == 4.0 and flags.thresholds["pose_jump"]["femur"]["mm"] == 3.0


def test_sequence_flags_see_a_sequence_that_went_wrong_as_a_whole_from_its_seed_costs():
    res = _smooth_results(8)
    for f in range(8):
        res[f].cost = 0.01 if f == 4 else 0.3
    assert sequence_flags(res).flags == {}                  # all alike: no running-median outlier
    flags = sequence_flags(res, seed_frames=[4])
    assert sorted(flags.flags) == [0, 1, 2, 3, 5, 6, 7] and all(v == ["cost_outlier"] for v in flags.flags.values())
