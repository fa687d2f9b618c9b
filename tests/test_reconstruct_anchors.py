"""recon.reconstruct: per-bone edge offsets and the single-plane depth anchors (issue 4 item 3)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from recon.costs import BoneState, apply_step
from recon.mesh import SurfaceMesh
from recon.pose import Pose
from recon.reconstruct import ReconstructionOptions, _SequenceCost, template_model


def _box(name):
    v = np.array([[x, y, z] for x in (-20, 20) for y in (-30, 30) for z in (-10, 10)], float)
    f = np.array([[0, 1, 2], [1, 3, 2], [4, 6, 5], [5, 6, 7], [0, 4, 1], [1, 4, 5],
                  [2, 3, 6], [3, 7, 6], [0, 2, 4], [2, 6, 4], [1, 5, 3], [3, 5, 7]])
    return template_model(SurfaceMesh(v, f, name=name))


def test_edge_offsets_per_bone_and_their_checks():
    opts = ReconstructionOptions(edge_offset_px={"femur": 1.25, "tibia": 1.5})
    assert opts.edge_offsets_for(["tibia", "femur"]) == [1.5, 1.25]
    assert ReconstructionOptions(edge_offset_px=0.7).edge_offsets_for(["femur", "tibia"]) == [0.7, 0.7]
    with pytest.raises(ValueError, match="no offset for fibula"):
        opts.edge_offsets_for(["tibia", "fibula"])
    with pytest.raises(ValueError, match="edge_offset_px"):
        ReconstructionOptions(edge_offset_px={"femur": float("nan")})
    with pytest.raises(ValueError, match="edge_offset_px"):
        ReconstructionOptions(edge_offset_px="wide")
    with pytest.raises(ValueError, match="depth_anchor"):
        ReconstructionOptions(depth_anchor_sd_mm=0.0)
    with pytest.raises(ValueError, match="depth_anchor"):
        ReconstructionOptions(depth_anchor_weight=-1.0)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3), st.floats(-60, 60), st.floats(-60, 60),
       st.floats(600, 1100), st.integers(0, 1), st.floats(-30, 30))
def test_depth_anchor_residual_and_jacobian(rv, x, y, depth, bone, shift_mm):
    """The anchor residual is sqrt(w) (|p| - d) / sd of the anchored model point; its Jacobian is the
    derivative along recon.costs.apply_step's local pose steps about the cost's centres."""
    names = ["femur", "tibia"]
    opts = ReconstructionOptions(depth_anchor_sd_mm=2.0, depth_anchor_weight=1e-3)
    seq = _SequenceCost([_box(n) for n in names], {}, [0], opts, names)
    point = np.array([5.0, -8.0, 3.0])
    poses = {n: Pose.from_rt(Rotation.from_rotvec(rv).as_matrix() if i == bone else np.eye(3),
                             [x + 40 * i, y, depth]) for i, n in enumerate(names)}
    anchored = float(np.linalg.norm(poses[names[bone]].apply(point[None])[0])) + shift_mm
    seq.anchors[0] = [(bone, point, anchored)]
    cost = SimpleNamespace(n_per_bone=6, centres=[np.array([1.0, 2.0, -3.0]), np.array([-4.0, 0.5, 6.0])])
    r, j = seq._anchor_rows(0, poses, cost, True)
    scale = np.sqrt(1e-3) / 2.0
    assert r.shape == (1,) and r[0] == pytest.approx(-scale * shift_mm, abs=1e-9)
    assert j.shape == (1, 12) and not np.any(j[0, (1 - bone) * 6:(2 - bone) * 6])  # the other bone does not move it
    h = 1e-6
    for c in range(6):
        step = np.zeros(6)
        step[c] = h
        moved = dict(poses)
        moved[names[bone]] = apply_step(BoneState(poses[names[bone]]), step, cost.centres[bone]).pose
        r2, _ = seq._anchor_rows(0, moved, cost, False)
        assert (r2[0] - r[0]) / h == pytest.approx(j[0, bone * 6 + c], abs=1e-6)
    assert seq._anchor_rows(1, poses, cost, True)[0].shape == (0,)  # an unanchored frame has no rows
