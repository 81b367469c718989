"""The grasp lock: a held hand follows the object rigidly; nothing else changes."""
import math

import numpy as np
import pytest
import torch

from diffgrasp_core import grasp_lock
from diffgrasp_core.body import smplx_format as fmt
from diffgrasp_core.geometry import object_from_arrays
from diffgrasp_core.rotations import axis_angle_to_matrix


def test_segments_close_gaps_and_drop_short_runs():
    near = np.zeros(30, bool)
    near[2:4] = True  # 2 frames: too short
    near[8:14] = True
    near[16:20] = True  # a gap of 2 frames: closed
    near[25:29] = True  # a gap of 5: a new segment
    assert grasp_lock.segments(near, gap=2, min_len=3) == [(8, 19), (25, 28)]
    assert grasp_lock.segments(np.zeros(5, bool)) == []


@pytest.fixture(scope="module")
def scene():
    """A body holding its right hand forward, a small box that touches the hand and jitters
    against it (the hand does not follow: it slides over the box), after 6 frames far away."""
    import trimesh

    from diffgrasp_core.body.model import load_body_model
    from diffgrasp_core.data.ik import initial_stance

    body = load_body_model()
    T = 24
    transl, _, _ = initial_stance(body, torch.zeros(1, 10))
    rm = torch.eye(3).repeat(T, 55, 1, 1)
    rm[:, 0] = axis_angle_to_matrix(torch.tensor([math.pi / 2, 0, 0]))
    J = fmt.JOINT_INDEX
    rm[:, J["right_shoulder"]] = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 1.0]))
    rm[:, J["right_elbow"]] = axis_angle_to_matrix(torch.tensor([0.0, 0.9, 0.0]))
    tr = transl.reshape(1, 3).expand(T, 3).clone()
    m = trimesh.creation.box((0.06, 0.06, 0.1))
    g = object_from_arrays(m.vertices, m.faces)
    sdf = g.sdf_grid(48)
    hand = body.vertex_set("right_hand")
    with torch.no_grad():
        v = body(rm[:1], torch.zeros(1, 10), tr[:1], vertices=hand).vertices[0]
        wrist = body(rm[:1], torch.zeros(1, 10), tr[:1]).joints[0, fmt.RIGHT_WRIST]
    centre = v.mean(0)
    direction = (centre - wrist) / (centre - wrist).norm()

    def gap(s):  # the hand's distance to the box placed s metres beyond the hand's centre
        return float(sdf.query(v - (centre + s * direction)).min())

    lo, hi = 0.0, 0.3
    for _ in range(30):  # the box 3 mm from the hand
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if gap(mid) < 0.003 else (lo, mid)
    near = centre + hi * direction
    rng = np.random.default_rng(0)
    R = torch.eye(3).repeat(T, 1, 1)
    t = near.repeat(T, 1).clone()
    t[:6, 0] += 0.4  # far from both hands
    for k in range(6, T):
        R[k] = axis_angle_to_matrix(torch.as_tensor(rng.normal(0, 0.03, 3), dtype=torch.float32))
        t[k] += torch.as_tensor(rng.uniform(-0.003, 0.003, 3), dtype=torch.float32)
    ids = {0: body.vertex_set("left_hand")[::8], 1: hand[::8]}
    return body, rm, tr, R, t, sdf, ids


def _object_frame(body, rm, tr, R, t, ids):
    with torch.no_grad():
        v = body(rm, torch.zeros(1, 10), tr, vertices=ids).vertices
    return torch.einsum("tji,tkj->tki", R, v - t[:, None])


def test_lock_makes_the_hand_follow_the_object_and_changes_nothing_else(scene):
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids)
    assert lp.segments[0] == []
    (a, z, k), = lp.segments[1]
    assert a == 6 and z == 23 and a <= k <= z
    out, rep = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t, lp)
    assert rep["released_frames"] == [0, 0] and rep["residual_m"][1] < 1e-4
    hand = body.vertex_set("right_hand")
    full = lp.weight[:, 1] >= 1
    before = _object_frame(body, rm, tr, R, t, hand)[full]
    after = _object_frame(body, out, tr, R, t, hand)[full]
    assert float((before - before[0]).norm(dim=-1).max()) > 0.003  # it slid
    drift = (after - after[0]).norm(dim=-1)
    # it holds (the few wrist-seam vertices skinned partly to the forearm move a little with the
    # arm's new pose)
    slid = (before - before[0]).norm(dim=-1)
    assert float(drift.median()) < 1e-5 and float(drift.max()) < 3e-3
    assert float(torch.quantile(drift.flatten(), 0.95)) < 0.1 * float(torch.quantile(slid.flatten(), 0.95))
    # only the right arm (shoulder, elbow, wrist) and the right fingers changed
    J = fmt.JOINT_INDEX
    moved = {J["right_shoulder"], J["right_elbow"], fmt.RIGHT_WRIST, *fmt.RIGHT_HAND_JOINTS}
    keep = [j for j in range(55) if j not in moved]
    assert torch.equal(out[:, keep], rm[:, keep])
    untouched = lp.weight[:, 1] == 0
    assert untouched[:2].all() and torch.equal(out[untouched], rm[untouched])
    # rotations stay rotations
    eye = torch.eye(3).expand(out.shape)
    assert float((out @ out.transpose(-1, -2) - eye).abs().max()) < 1e-5
    # the plan carried to 30 fps locks every one of those frames too
    t15 = np.arange(len(rm)) / 15.0
    t30 = np.arange(2 * len(rm) - 1) / 30.0
    lp30 = lp.at(t15, t30)
    assert lp30.weight.shape == (len(t30), 2) and lp30.weight[-1, 1] == 1


def test_lock_lets_go_where_the_arm_cannot_reach(scene):
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids)
    t_far = t.clone()
    t_far[18:, 1] -= 0.8  # the object goes 80 cm away while the plan still holds it
    out, rep = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp)
    assert rep["released_frames"][1] >= 6
    assert rep["residual_m"][1] < 0.01  # where it still holds, it holds exactly
    # where it cannot reach, the arm keeps the model's own pose
    J = fmt.JOINT_INDEX
    assert torch.allclose(out[20:, J["right_elbow"]], rm[20:, J["right_elbow"]], atol=1e-6)


def test_depenetrate_moves_a_sunken_hand_out_along_the_surface_normal():
    import trimesh

    m = trimesh.creation.box((0.1, 0.1, 0.1))
    sdf = object_from_arrays(m.vertices, m.faces).sdf_grid(48)
    rng = np.random.default_rng(1)
    pts = torch.as_tensor(rng.uniform(-0.02, 0.02, (200, 3)), dtype=torch.float32)
    pts[:, 0] = pts[:, 0].abs() + 0.04  # a blob over the +x face, its deepest point 1 cm inside
    shift = grasp_lock.depenetrate(pts, sdf, allow=0.002)
    assert shift[0] > 0.006 and abs(shift[1]) < 0.003 and abs(shift[2]) < 0.003
    assert float(sdf.query(pts + torch.as_tensor(shift, dtype=torch.float32)).min()) > -0.003
    assert np.allclose(grasp_lock.depenetrate(pts + 0.1, sdf), 0)  # nothing inside: no shift


def test_unsink_moves_a_sunken_hand_out(scene):
    body, rm, tr, R, t, sdf, ids = scene
    hand = body.vertex_set("right_hand")

    def deepest(r, tt):
        with torch.no_grad():
            v = body(r, torch.zeros(1, 10), tr, vertices=hand).vertices
        return sdf.query(torch.einsum("tji,tkj->tki", R, v - tt[:, None])).min(1).values

    t_in = t.clone()
    with torch.no_grad():
        centre = body(rm[:1], torch.zeros(1, 10), tr[:1], vertices=hand).vertices[0].mean(0)
    t_in[6:] += 0.25 * (centre - t_in[6:]) / (centre - t_in[6:]).norm(dim=-1, keepdim=True) * 0.06  # 1.5 cm in
    assert float(deepest(rm, t_in)[6:].max()) < -0.006
    out, rep = grasp_lock.unsink(body, torch.zeros(10), rm, tr, R, t_in, sdf)
    assert rep["unsunk_frames"][1] >= 18 and rep["unsunk_frames"][0] == 0
    assert float(deepest(out, t_in)[6:].min()) > -0.004
    assert torch.equal(out[:4], rm[:4])
