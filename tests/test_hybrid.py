"""recon.hybrid (the KPCA paper's hybrid energy) and recon.energy (scalar energies, register_energy).

Synthetic frames of the population's mean knee at 60 deg flexion (tests/_energy_helpers.py):
flat-shaded (Fregly's image set 3: edges exactly on the outline) for the shape of each score,
attenuated for registration; two boxes for the neighbour mask.
"""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from _energy_helpers import inplane_errors, knee_scene, moved, perturbed
from recon.camera import Camera
from recon.costs import BoneState, CostWeights, FrameCost, frame_evidence
from recon.energy import EnergySum, EnergyValue, FrameCostEnergy, projection_roi, register_energy
from recon.hybrid import CondyleCollision, HybridEnergy, HybridWeights, hybrid_view
from recon.mesh import SurfaceMesh
from recon.pose import Pose, pose_distance
from recon.progress import Cancelled, CancelToken, ProgressLog
from recon.render import silhouette_mask

pytestmark = pytest.mark.network  # the bone population


@pytest.fixture(scope="module")
def flat(population):
    return knee_scene(population, views=2, flat=True)


@pytest.fixture(scope="module")
def flat_views(flat):
    return [hybrid_view(im, c) for im, c in zip(flat.images, flat.cameras)]


@pytest.fixture(scope="module")
def attenuated(population):
    sc = knee_scene(population, views=1)
    return sc, hybrid_view(sc.images[0], sc.cameras[0])


def _articular_centre(scene):
    return scene.knee.femur.vertices[scene.knee.femur_articular].mean(axis=0)


# -- the scores ----------------------------------------------------------------------------------
@pytest.mark.parametrize("n_views, dofs", [(1, (0, 1, 2, 3, 4)), (2, (0, 1, 2, 3, 4, 5))])
def test_each_score_is_best_at_the_true_pose_and_worsens_along_every_dof(flat, flat_views, n_views, dofs):
    """Single-plane: every DOF but depth (nearly invisible in one view); biplane: all six."""
    energy = HybridEnergy([flat.femur], flat_views[:n_views])
    truth = flat.truth[0]
    best = energy.evaluate([truth])
    # scores as costs: lower is better
    signs = {"E_e": -1.0, "E_r": -1.0, "E_h": 1.0}  # scores as costs: lower is better
    for dof in dofs:
        for amount in (-2.0, -1.0, -0.5, 0.5, 1.0, 2.0):  # deg or mm
            v = energy.evaluate([moved(truth, flat.femur, dof, amount)])
            for k, s in signs.items():
                assert s * v.scores[k] > s * best.scores[k], (k, dof, amount)
            assert v.total > best.total, (dof, amount)
    assert set(best.terms) == {"edge", "region", "homogeneity"}
    assert best.total == pytest.approx(sum(best.terms.values()))
    w = energy.weights
    assert best.terms["edge"] == pytest.approx(w.edge * (1 - best.scores["E_e"]))
    assert best.terms["homogeneity"] == pytest.approx(w.homogeneity * best.scores["E_h"])
    assert best.scores["E_e"] > 0.85 and best.scores["E_r"] > 0.85 and best.scores["E_h"] < 0.05


def test_the_papers_homogeneity_form_is_available_and_coarser_stages_widen_the_windows(flat, flat_views):
    paper = HybridEnergy([flat.femur], flat_views[:1], homogeneity="paper")
    v = paper.evaluate(flat.truth[:1])
    assert 0.0 <= v.scores["E_h"] < 0.05  # two flat levels: ~0 deviation on each side at the truth
    coarse = paper.with_scale(2.0)
    assert coarse.region_sigma_px == 2 * paper.region_sigma_px and coarse.homogeneity == "paper"
    # a coarse stage still sees a 6 px offset that the fine edge score barely does
    off = [moved(flat.truth[0], flat.femur, 3, 2.0)]
    assert coarse.evaluate(off).scores["E_e"] > paper.evaluate(off).scores["E_e"]


# -- the neighbour mask u(x) ---------------------------------------------------------------------
def _box(size, centre, name):
    m = trimesh.creation.box(size)
    m.apply_translation(centre)
    return SurfaceMesh(np.asarray(m.vertices), np.asarray(m.faces), name=name)


def test_the_neighbour_mask_leaves_out_the_other_bones_pixels():
    cam = Camera(width=200, height=160, fx=2000.0, fy=2000.0, cx=99.5, cy=79.5, name="cam1")
    a = _box((40, 24, 20), (0, 0, 0), "a")
    b = _box((20, 40, 20), (0, 0, 0), "b")
    pa = Pose.from_rt(np.eye(3), [0.0, 0.0, 800.0])
    pb = Pose.from_rt(np.eye(3), [16.0, 4.0, 760.0])  # in front of a, covering its right end
    union = silhouette_mask(a, pa, cam) | silhouette_mask(b, pb, cam)
    image = np.where(union, 80, 200).astype(np.uint8)  # flat: a's edge under b does not show
    view = hybrid_view(image, cam, mask_collimation=False, border_px=2)
    states = [BoneState(pa), BoneState(pb)]
    masked = HybridEnergy([a, b], [view]).evaluate(states).scores
    plain = HybridEnergy([a, b], [view], neighbour_mask=False).evaluate(states).scores
    # with u(x) the outline and pixels of each box inside the other's projection (where the flat
    # union image shows no edge) are left out: the rest matches the image as well as a box alone
    # on its own image does (E_e 0.9: Canny's half-pixel step position against the 1.5 px tolerance)
    alone = HybridEnergy([a], [hybrid_view(np.where(silhouette_mask(a, pa, cam), 80, 200).astype(np.uint8), cam,
                                           mask_collimation=False, border_px=2)]).evaluate(states[:1]).scores
    for box in ("a", "b"):
        assert masked[f"E_e/{box}/cam1"] == pytest.approx(alone["E_e"], abs=0.03)
        assert masked[f"E_r/{box}/cam1"] > 0.95
        assert masked[f"E_e/{box}/cam1"] > plain[f"E_e/{box}/cam1"] + 0.1
        assert masked[f"E_r/{box}/cam1"] > plain[f"E_r/{box}/cam1"] + 0.1
    # E_h is not masked (eq. 14)
    assert masked["E_h/a/cam1"] == pytest.approx(plain["E_h/a/cam1"])


@settings(max_examples=30, deadline=None)
@given(t=st.tuples(*[st.floats(-60.0, 60.0)] * 2, st.floats(500.0, 900.0)), r=st.tuples(*[st.floats(-180.0, 180.0)] * 3),
       margin=st.integers(0, 12))
def test_projection_roi_holds_the_whole_silhouette(t, r, margin):
    cam = Camera(width=200, height=160, fx=1500.0, fy=1500.0, cx=99.5, cy=79.5, name="cam1")
    box = _box((40, 24, 20), (5, -3, 2), "a")
    pose = Pose.from_jt_euler312(*t, *r)
    roi = projection_roi(box, BoneState(pose), cam, margin)
    mask = silhouette_mask(box, pose, cam)
    inside = np.zeros_like(mask)
    if not roi.empty:
        inside[roi.slices] = True
    assert not (mask & ~inside).any()
    assert 0 <= roi.x0 and 0 <= roi.y0 and roi.x0 + roi.width <= cam.width and roi.y0 + roi.height <= cam.height


# -- collision (eq. 18, Algorithm 2) --------------------------------------------------------------
def _along_tibia(scene, femur_state, mm):
    """The femur moved by ``mm`` along the tibia's long axis (world frame)."""
    axis = scene.truth[1].pose.rotation @ scene.knee.long_axis
    p = femur_state.pose
    return BoneState(Pose.from_rt(p.rotation, p.translation_mm + mm * axis))


def test_collision_is_zero_for_the_seated_knee_and_set_when_the_femur_is_pushed_into_the_tibia(flat):
    col = CondyleCollision.from_knee(flat.knee, tibia=flat.shank)
    graded = CondyleCollision.from_knee(flat.knee, tibia=flat.shank, graded=True)
    fem, tib = flat.truth
    seated = col.test(fem, tib)
    assert not seated.collided and seated.n_colliding == 0 and seated.n_tested > 50
    assert col.score(fem, tib)[0] == 0.0
    gap = flat.knee.cartilage_gap_mm
    pushed = _along_tibia(flat, fem, -(gap + 2.0))  # 2 mm through the plateau
    hit = col.test(pushed, tib)
    assert hit.collided and hit.n_colliding > 0
    assert 1.0 < hit.max_depth_mm < 4.0
    assert col.score(pushed, tib)[0] == 1.0  # C * H, C = 1
    deeper = _along_tibia(flat, fem, -(gap + 4.0))
    assert graded.score(deeper, tib)[0] > graded.score(pushed, tib)[0] > 1.0
    # lifted: no collision; the test compares heights above the tibia's bottom plane
    assert not col.test(_along_tibia(flat, fem, 5.0), tib).collided
    # Algorithm 2 only tests condyle vertices over the plateau: moved far aside and down, none is tested
    aside = BoneState(Pose.from_rt(pushed.pose.rotation, pushed.pose.translation_mm + [0.0, 0.0, 150.0]))
    far = col.test(aside, tib)
    assert far.n_tested == 0 and not far.collided


@settings(max_examples=25, deadline=None)
@given(t=st.tuples(*[st.floats(-300.0, 300.0)] * 3), r=st.tuples(*[st.floats(-180.0, 180.0)] * 3),
       push=st.sampled_from([-6.0, -7.0, 2.0]))
def test_collision_test_does_not_depend_on_where_the_knee_is(flat, t, r, push):
    """Algorithm 2 compares heights in the tibia's frame: moving the whole knee changes nothing."""
    col = CondyleCollision.from_knee(flat.knee, tibia=flat.shank)
    fem = _along_tibia(flat, flat.truth[0], push)
    tib = flat.truth[1]
    g = Pose.from_jt_euler312(*t, *r)
    a = col.test(fem, tib)
    b = col.test(BoneState(g @ fem.pose), BoneState(g @ tib.pose))
    assert (a.collided, a.n_tested, a.n_colliding) == (b.collided, b.n_tested, b.n_colliding)
    assert a.max_depth_mm == pytest.approx(b.max_depth_mm, abs=1e-6)
    assert a.collided == (push < 0)


def test_collision_term_of_the_hybrid_energy(flat, flat_views):
    col = CondyleCollision.from_knee(flat.knee, tibia=flat.shank)
    energy = HybridEnergy(flat.meshes, flat_views[:1], collision=col)
    seated = energy.evaluate(flat.truth)
    assert seated.terms["collision"] == 0.0 and seated.scores["collided"] == 0.0
    pushed = energy.evaluate([_along_tibia(flat, flat.truth[0], -8.0), flat.truth[1]])
    assert pushed.terms["collision"] == energy.weights.collision
    assert pushed.total > seated.total + energy.weights.collision - 1.0
    # the collision score alone as an energy
    assert col.evaluate(flat.truth).total == 0.0
    with pytest.raises(ValueError, match="same two meshes"):
        HybridEnergy([flat.femur, flat.knee.tibia], flat_views[:1], collision=col)


# -- registration ------------------------------------------------------------------------------
def test_pattern_search_with_the_hybrid_energy_recovers_a_perturbed_pose(attenuated):
    scene, view = attenuated
    energy = HybridEnergy([scene.femur], [view])
    rng = np.random.default_rng(0)
    centre = _articular_centre(scene)
    truth = scene.truth[0].pose
    for _ in range(1):  # more starts: fluorokin bench energy
        start = perturbed(scene.truth[0], scene.femur, rng, mm=2.0, deg=3.0)
        log = ProgressLog()
        res = register_energy([energy.with_scale(2.0), energy], [start], method="pattern", callback=log)
        dx, dy, dz, drz = inplane_errors(res.pose, truth, centre)
        e0 = inplane_errors(start.pose, truth, centre)
        print(f"hybrid: start {e0[0]:+.2f} {e0[1]:+.2f} mm {e0[3]:+.2f} deg -> {dx:+.2f} {dy:+.2f} mm "
              f"{drz:+.2f} deg (depth {dz:+.1f} mm), {res.evaluations} evaluations, {res.seconds:.1f} s")
        assert abs(dx) < 1.0 and abs(dy) < 1.0 and abs(drz) < 1.0
        assert res.cost < energy.evaluate([start]).total
        assert res.terms.keys() == {"edge", "region", "homogeneity"}
        # one progress report per iteration, all stages counted, with the cost terms
        assert len(log) == res.iterations > 3
        assert [p.iteration for p in log.reports] == list(range(1, len(log) + 1))
        assert set(log.reports[-1].terms) == {"edge", "region", "homogeneity"}
        assert log.reports[-1].cost == pytest.approx(res.cost)


def test_biplane_registration_with_the_hybrid_energy_finds_all_six_dofs(population):
    scene = knee_scene(population, views=2)  # attenuated, two views 75 deg apart
    views = [hybrid_view(im, c) for im, c in zip(scene.images, scene.cameras)]
    energy = HybridEnergy([scene.femur], views)
    start = perturbed(scene.truth[0], scene.femur, np.random.default_rng(5), mm=2.0, deg=3.0)
    res = register_energy([energy.with_scale(2.0), energy], [start], method="pattern")
    d = res.pose.apply(_articular_centre(scene)[None])[0] - scene.truth[0].pose.apply(_articular_centre(scene)[None])[0]
    _, rot_deg = pose_distance(res.pose, scene.truth[0].pose)
    print(f"hybrid biplane: {np.round(d, 2)} mm, {rot_deg:.2f} deg, {res.evaluations} evaluations, {res.seconds:.1f} s")
    assert np.all(np.abs(d) < 0.5) and rot_deg < 1.0


def test_cancel_stops_within_one_iteration_with_the_best_pose_so_far(attenuated):
    scene, view = attenuated
    energy = HybridEnergy([scene.femur], [view])
    start = perturbed(scene.truth[0], scene.femur, np.random.default_rng(3))
    token = CancelToken()
    log = ProgressLog()

    def cb(p):
        log(p)
        if len(log) == 2:
            token.cancel()

    with pytest.raises(Cancelled) as exc:
        register_energy(energy, [start], names=["femur"], callback=cb, cancel=token)
    assert len(log) == 2
    partial = exc.value.partial
    assert partial.cancelled and partial.cost == pytest.approx(log.reports[-1].cost)
    assert partial.pose.allclose(log.reports[-1].poses["femur"])


def test_edge_cost_plus_collision_score_registers_two_bones_without_collision(attenuated):
    """A weighted sum of the existing edge FrameCost and the KPCA collision score (eq. 18)."""
    scene, view = attenuated
    ev = frame_evidence(scene.images[0], scene.cameras[0])
    edge = FrameCostEnergy(FrameCost(scene.meshes, [ev], 10.0, contour="outer", polarity=1, edge_offset_px=0.5,
                                     weights=CostWeights(collision=0.0)))
    col = CondyleCollision.from_knee(scene.knee, tibia=scene.shank, graded=True)
    energy = EnergySum([("edge", 1.0, edge), ("collision", 1.0, col)])
    fem, tib = scene.truth
    names = ["femur", "tibia"]
    # from a perturbed, collision-free start: both bones in place, still collision-free
    jt = fem.pose.as_jt_euler312() + [1.0, 0.0, 0.0, 1.5, 0.0, 0.0]  # +1 mm x, +1.5 deg about the line of sight
    start = [_along_tibia(scene, BoneState(Pose.from_jt_euler312(*jt)), 1.0), moved(tib, scene.shank, 4, -1.0)]
    res = register_energy(energy, start, method="pattern", names=names)
    assert not col.test(*res.states).collided and res.terms["collision.collision"] == 0.0
    assert set(res.terms) == {"edge.edge", "collision.collision"} and set(res.poses) == set(names)
    for name, point in (("femur", _articular_centre(scene)), ("tibia", np.zeros(3))):  # tibia: plateau centre
        dx, dy, _, drz = inplane_errors(res.poses[name], (fem if name == "femur" else tib).pose, point)
        assert abs(dx) < 1.0 and abs(dy) < 1.0 and abs(drz) < 1.0, (name, dx, dy, drz)
    # from a start with the femur 1.5 mm through the plateau, the collision term pushes it out
    pushed = [_along_tibia(scene, fem, -(scene.knee.cartilage_gap_mm + 1.5)), tib]
    assert col.test(*pushed).collided
    assert energy.evaluate(pushed).terms["collision.collision"] > 1.0
    res = register_energy(energy, pushed, method="pattern", names=names, max_evaluations=600)
    assert not col.test(*res.states).collided


# -- bad input ---------------------------------------------------------------------------------
def test_bad_input_is_refused_clearly(flat, flat_views):
    cam = flat.cameras[0]
    with pytest.raises(ValueError, match=r"camera 'cam1': the image is 100x50 px but the calibration is for 320x240"):
        hybrid_view(np.zeros((50, 100), np.uint8), cam)
    with pytest.raises(ValueError, match="one or two bones"):
        HybridEnergy([flat.femur] * 3, flat_views[:1])
    energy = HybridEnergy([flat.femur], flat_views[:1])
    with pytest.raises(ValueError, match="expected 1 bone states, got 2"):
        energy.evaluate(flat.truth)
    with pytest.raises(ValueError, match="hybrid weight 'edge'"):
        HybridWeights(edge=-1.0)
    with pytest.raises(ValueError, match="condyle vertex list"):
        CondyleCollision(flat.femur, flat.shank, [0, 10 ** 7, 2], [0, 1, 2])
    with pytest.raises(ValueError, match="unknown method"):
        register_energy(energy, flat.truth[:1], method="newton")
    with pytest.raises(ValueError, match="steps must be positive"):
        register_energy(energy, flat.truth[:1], steps=(1, 2))
    with pytest.raises(ValueError, match="no initial pose for femur"):
        register_energy(energy, {"tibia": flat.truth[1]}, names=["femur"])
    assert isinstance(energy.evaluate(flat.truth[:1]), EnergyValue)
    # a model entirely outside the field of view gets the worst value of every image term, no error
    p = flat.truth[0].pose
    away = energy.evaluate([BoneState(Pose.from_rt(p.rotation, p.translation_mm + [2000.0, 0.0, 0.0]))])
    w = energy.weights
    assert away.total == pytest.approx(w.edge + w.region + w.homogeneity)


def test_energy_benchmark_writes_a_report_and_a_table(tmp_path, population, capsys):
    import json

    from viewer.cli import main

    out = tmp_path / "bench-energy.json"
    assert main(["bench", "energy", "--runs", "2", "--starts", "1", "--width", "128", "--height", "96",
                 "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert set(report["results"]) == {f"{e} {b}" for e in ("hybrid", "drr", "edge") for b in ("femur", "femur+tibia")}
    assert all(r["median_ms"] > 0 and r["target_ms"] is None for r in report["results"].values())
    assert set(report["accuracy"]) == {"hybrid", "drr", "edge"}
    assert report["accuracy"]["drr"]["x_mm"]["median"] >= 0
    table = capsys.readouterr().out
    assert "hybrid femur+tibia" in table and "registration from 1 starts" in table
    assert main(["bench", "energy", "--starts", "0", "--out", str(tmp_path / "no.json")]) == 2
    assert "--starts must be at least 1" in capsys.readouterr().err and not (tmp_path / "no.json").exists()

