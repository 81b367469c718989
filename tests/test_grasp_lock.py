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
    # (support=0: the fixture's object jumps 40 cm between frames 5 and 6, which would read as
    # a moving object to hold at frame 5)
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, shape_frames=0)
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


def test_a_hand_short_of_its_target_on_the_way_in_lets_go_of_no_held_frame(scene):
    """Only a held wrist that cannot be reached lets go: where the ramp-in's blended target is out
    of reach (the object far away until the hold begins) the held frames stay held in full (the
    release, widened and faded, took the hold's first frames with it)."""
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, shape_frames=0)
    (a, z, _), = lp.segments[1]
    assert a == 6 and 0 < lp.weight[a - 1, 1] < 1
    t_far = t.clone()
    t_far[:a, 1] -= 0.9  # 90 cm away in the ramp's frames
    out, rep = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp, lean_torso=False)
    assert (rep["weight"][a:, 1] == 1).all() and rep["released_frames"] == [0, 0]
    assert rep["residual_m"][1] < 0.01
    hand = body.vertex_set("right_hand")
    with torch.no_grad():
        v = body(out[a:a + 3], torch.zeros(1, 10), tr[a:a + 3], vertices=hand).vertices
    local = torch.einsum("tji,tkj->tki", R[a:a + 3], v - t_far[a:a + 3, None])
    assert float(sdf.query(local).min(1).values.max()) < 0.01  # on the object from the hold's first frame


def test_the_body_leans_in_as_the_hand_comes_where_the_ramp_is_out_of_reach(scene):
    """The ramp onto a hold leans the torso by its weight: where the blended target is beyond the
    arm (the object farther until the hold begins) the trunk bends toward it and the wrist comes
    nearer its target than with the arm alone (only held frames leaned before: the arm went straight)."""
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, shape_frames=0)
    (a, z, _), = lp.segments[1]
    t_far = t.clone()
    t_far[:a, 1] -= 0.35
    arm, rep_arm = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp, lean_torso=False)
    out, rep = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp)
    ramp = (lp.weight[:, 1] > 0) & (lp.weight[:, 1] < 1)
    assert rep["leaned_frames"] > 0
    spine = [fmt.JOINT_INDEX[j] for j in ("spine1", "spine2", "spine3")]
    assert float((out[ramp][:, spine] - rm[ramp][:, spine]).abs().max()) > 1e-3

    def wrist_gap(m):  # the wrist's distance from its blended target in the ramp's frames
        _, resid = grasp_lock._apply(body, torch.zeros(10), m, tr, R, t_far, np.where(ramp[:, None], lp.weight, 0.0), lp)
        return resid[ramp, 1]

    assert wrist_gap(out[:, :, :, :]).max() < wrist_gap(arm).max()


def test_locking_again_with_the_held_frames_only_leaves_the_ramps_as_locked(scene):
    """The output frames are locked again with ``held_only``: the held frames are pinned exactly,
    the ramps stay as the first lock made them (with the whole plan they were taken nearer the grip a
    second time, the blend applied twice)."""
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0)
    once, _ = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t, lp)
    again, rep = grasp_lock.apply(body, torch.zeros(10), once, tr, R, t, lp.held_only())
    twice, _ = grasp_lock.apply(body, torch.zeros(10), once, tr, R, t, lp)
    ramp = (lp.weight[:, 1] > 0) & (lp.weight[:, 1] < 1)
    held = lp.weight[:, 1] >= 1
    assert ramp.any() and held.any() and lp.held_only().opening is None
    assert torch.allclose(again[ramp], once[ramp].to(again.dtype), atol=1e-9)
    assert float((twice[ramp] - once[ramp].to(twice.dtype)).abs().max()) > 1e-3
    assert rep["residual_m"][1] < 1e-4  # the held frames exactly on the grip
    assert torch.allclose(again[held], once[held].to(again.dtype), atol=1e-4)


@pytest.fixture(scope="module")
def box_sdf():
    """A 10 cm cube's SDF grid, centred at the origin."""
    import trimesh

    m = trimesh.creation.box((0.1, 0.1, 0.1))
    return object_from_arrays(m.vertices, m.faces).sdf_grid(48)


def test_depenetrate_moves_a_sunken_hand_out_along_the_surface_normal(box_sdf):
    sdf = box_sdf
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


def test_settle_brings_a_hovering_hand_onto_the_surface(box_sdf):
    sdf = box_sdf
    rng = np.random.default_rng(2)
    pts = torch.as_tensor(rng.uniform(-0.02, 0.02, (200, 3)), dtype=torch.float32)
    pts[:, 0] = pts[:, 0].abs() + 0.056  # a blob over the +x face, its nearest point 6 mm away
    assert float(sdf.query(pts).min()) > 0.005
    shift = grasp_lock.settle(pts, sdf, gap=0.001, allow=0.002)
    assert -0.0065 < shift[0] < -0.003 and abs(shift[1]) < 0.002 and abs(shift[2]) < 0.002
    d = float(sdf.query(pts + torch.as_tensor(shift, dtype=torch.float32)).min())
    assert -0.002 <= d < 0.002  # touching, not sunk
    # touching already, or too far to be a hold (more than max_shift): left where it is
    assert np.allclose(grasp_lock.settle(pts + torch.tensor([-0.0055, 0, 0]), sdf), 0, atol=1e-4)
    far = grasp_lock.settle(pts + torch.tensor([0.05, 0, 0]), sdf, max_shift=0.01)
    assert np.linalg.norm(far) <= 0.01 + 1e-6


def test_extend_to_support_gives_an_unheld_moving_object_to_the_hand_next_to_it():
    T = 40
    near = np.zeros((T, 2), bool)
    need = np.zeros(T, bool)
    near[5:11, 1] = True  # the right hand lets go at frame 10 ...
    need[5:16] = True  # ... but the object moves on until 15
    out = grasp_lock.extend_to_support(near, need, max_frames=15)
    assert out[5:16, 1].all() and not out[16:, 1].any() and not out[:, 0].any()
    assert grasp_lock.extend_to_support(near, need, max_frames=3)[5:14, 1].all()
    assert not grasp_lock.extend_to_support(near, need, max_frames=3)[14, 1]
    # a hand-over with a gap: the receiving hand takes its second half, the releasing one all of it
    near = np.zeros((T, 2), bool)
    near[0:6, 0] = True
    near[12:20, 1] = True
    need = np.zeros(T, bool)
    need[0:20] = True
    out = grasp_lock.extend_to_support(near, need)
    assert out[0:12, 0].all() and not out[12:, 0].any()
    assert out[9:20, 1].all() and not out[:9, 1].any()
    # a gap inside one hand's hold is joined; a still object is never forced
    near = np.zeros((T, 2), bool)
    near[0:6, 1] = near[9:14, 1] = True
    need = np.zeros(T, bool)
    need[0:14] = True
    assert grasp_lock.extend_to_support(near, need)[0:14, 1].all()
    need[:] = False
    assert np.array_equal(grasp_lock.extend_to_support(near, need), near)


def test_plan_holds_on_while_the_object_still_moves(scene):
    body, rm, tr, R, t, sdf, ids = scene
    hand = body.vertex_set("right_hand")
    with torch.no_grad():
        centre = body(rm[:1], torch.zeros(1, 10), tr[:1], vertices=hand).vertices[0].mean(0)
    t2 = t.clone()
    away = (t2[18] - centre) / (t2[18] - centre).norm()
    t2[18:] += 0.02 * away  # the moving box drifts 2 cm beyond the hand: the hand "let go" early
    lp0 = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t2, sdf, ids, support=0)
    assert [(a, z) for a, z, _ in lp0.segments[1]] == [(6, 17)]
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t2, sdf, ids)
    (a, z, k), = lp.segments[1]
    assert a <= 6 and z == 23 and 6 <= k <= 17  # the anchor is a frame where the hand was on it
    out, rep = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t2, lp)
    with torch.no_grad():
        v = body(out, torch.zeros(1, 10), tr, vertices=hand).vertices
    d = sdf.query(torch.einsum("tji,tkj->tki", R, v - t2[:, None])).min(1).values
    assert float(d[18:].max()) < 0.004  # held to the end


def test_lock_leans_the_torso_where_the_arm_alone_cannot_reach(scene):
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, shape_frames=0)
    J = fmt.JOINT_INDEX
    with torch.no_grad():
        P = body(rm, torch.zeros(1, 10), tr).joints
    rest = body.rest_joints(torch.zeros(1, 10))[0]
    arm = float((rest[J["right_elbow"]] - rest[J["right_shoulder"]]).norm()
                + (rest[fmt.RIGHT_WRIST] - rest[J["right_elbow"]]).norm())
    sh, wr = P[12, J["right_shoulder"]], P[12, fmt.RIGHT_WRIST]
    d = (wr - sh) / (wr - sh).norm()
    beyond = arm - float((wr - sh).norm()) + 0.05  # 5 cm beyond the straight arm
    t_far = t.clone()
    t_far[12:] += beyond * d
    out0, rep0 = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp, lean_torso=False)
    assert rep0["released_frames"][1] >= 10 and rep0["leaned_frames"] == 0  # the arm alone lets go
    out, rep = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp)
    assert rep["released_frames"] == [0, 0] and rep["residual_m"][1] < 0.01  # the body reaches
    assert rep["leaned_frames"] >= 12
    # the hand holds the object where it went
    hand = body.vertex_set("right_hand")
    full = lp.weight[:, 1] >= 1
    after = _object_frame(body, out, tr, R, t_far, hand)[full]
    assert float((after - after[0]).norm(dim=-1).median()) < 2e-3
    # only the spine, the collars, the right arm and the right fingers moved; the pelvis, legs and feet did not
    moved = {J["spine1"], J["spine2"], J["spine3"], J["left_collar"], J["right_collar"], J["right_shoulder"],
             J["right_elbow"], fmt.RIGHT_WRIST, *fmt.RIGHT_HAND_JOINTS}
    keep = [j for j in range(55) if j not in moved]
    assert torch.equal(out[:, keep], rm[:, keep])
    # each leaning rotation is small (at most 0.35 rad per axis), and none where nothing is held
    ang = (torch.einsum("tjii->tj", rm[:, [J["spine1"], J["spine2"], J["spine3"]]].transpose(-1, -2)
                        @ out[:, [J["spine1"], J["spine2"], J["spine3"]]]).clamp(-1, 3) - 1) / 2
    assert float(torch.arccos(ang.clamp(-1, 1)).max()) < 0.61
    assert torch.equal(out[:2], rm[:2])


def test_lean_works_inside_inference_mode(scene):
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, shape_frames=0)
    t_far = t.clone()
    t_far[12:, 1] -= 0.12  # beyond the arm's reach: the torso must lean
    out, rep = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp)
    with torch.inference_mode():
        out2, rep2 = grasp_lock.apply(body, torch.zeros(10), rm, tr, R, t_far, lp)
    assert rep["leaned_frames"] > 0 and rep2["leaned_frames"] == rep["leaned_frames"]
    assert torch.allclose(out, out2)


def test_the_hand_opens_before_a_hold_and_after_it_only_the_fingers_move():
    T = 40
    w = grasp_lock.opening_weights(T, {0: [], 1: [(15, 24, 20)]}, ramp=4, shape_frames=5)
    assert (w[:, 0] == 0).all()
    assert (w[:5, 1] == 0).all() and (w[35:, 1] == 0).all()  # beyond ramp + shape frames: untouched
    assert (w[11:15, 1] == 1).all() and (w[25:29, 1] == 1).all()  # under the ramps: fully open
    assert (np.diff(w[5:12, 1]) >= 0).all() and (np.diff(w[28:36, 1]) <= 0).all()  # eases in and out
    rm = torch.eye(3, dtype=torch.float64).repeat(T, 55, 1, 1)
    rm[:, list(fmt.RIGHT_HAND_JOINTS)] = axis_angle_to_matrix(torch.tensor([0.0, 0.0, 1.2], dtype=torch.float64))
    out = grasp_lock._open_fingers(rm, w)
    other = [j for j in range(55) if j not in fmt.RIGHT_HAND_JOINTS]
    assert torch.equal(out[:, other], rm[:, other])
    assert torch.equal(out[:5], rm[:5])
    opened = torch.as_tensor(grasp_lock.open_hand_rotmats("right"))
    assert torch.allclose(out[12][list(fmt.RIGHT_HAND_JOINTS)], opened, atol=1e-6)


def test_no_hand_is_held_before_the_reach_arrives(scene):
    """``not_before`` (the frame the hands arrive from a stance, ``posture.reach_in``): the hold
    starts there, its ramp onto the grip ends there, nothing is pulled onto the grip earlier."""
    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, shape_frames=0, not_before=12)
    (a, z, k), = lp.segments[1]
    assert a == 12 and z == 23 and a <= k <= z
    w = lp.weight[:, 1]
    assert (w[:8] == 0).all() and (w[12:] == 1).all()
    assert ((w[8:12] > 0) & (w[8:12] < 1)).all() and (np.diff(w[8:13]) > 0).all()  # the ramp, rising to the arrival
    assert (lp.weight[:, 0] == 0).all()


def _box_on_a_table_by_the_hand(scene, dx: float, dz: float):
    """A 6 cm box resting still beside the fixture's right hand, ``dx`` to its side, on a table
    ``dz`` above the hand's lowest vertex: (body, rm, tr, hand ids, lowest z, R, t, sdf, geometry)."""
    import trimesh

    from diffgrasp_core.geometry import object_from_arrays

    body, rm, tr = scene[0], scene[1], scene[2]
    T = rm.shape[0]
    hand = body.vertex_set("right_hand")
    with torch.no_grad():
        v = body(rm, torch.zeros(1, 10), tr, vertices=hand).vertices
    low = float(v[0, :, 2].min())
    box = trimesh.creation.box((0.06, 0.06, 0.06))
    box.apply_translation([0, 0, 0.03])  # base at its origin
    g = object_from_arrays(box.vertices, box.faces, "box")
    P = v[0].double().mean(0).numpy()
    R = torch.eye(3, dtype=torch.float64).repeat(T, 1, 1)
    t = torch.zeros(T, 3, dtype=torch.float64)
    t[:] = torch.as_tensor([P[0] + dx, P[1], low + dz])
    return body, rm, tr, hand, low, R, t, g.sdf_grid(48), g


def test_a_hand_through_the_table_a_resting_object_stands_on_is_lifted_out(scene):
    """The box rests still (no hand needed) on a table whose top is just above the hand's lowest
    vertex: the hand is lifted until clear; nothing else moves; a box on the floor changes nothing."""
    from diffgrasp_core.resting_surface import ALLOW, lift_above

    # beside the hand, standing 2 cm above its lowest point
    body, rm, tr, hand, low, R, t, sdf, g = _box_on_a_table_by_the_hand(scene, 0.05, 0.02)
    T = rm.shape[0]
    out, rep = lift_above(body, torch.zeros(10), rm, tr, R.float(), t.float(), sdf, g.surface_points)
    assert rep["lifted_frames"][1] == T and rep["lifted_frames"][0] == 0
    with torch.no_grad():
        v2 = body(out, torch.zeros(1, 10), tr, vertices=hand).vertices
    assert float(v2[:, :, 2].min()) > low + 0.02 - ALLOW - 5e-4
    J = fmt.JOINT_INDEX
    moved = {J["right_shoulder"], J["right_elbow"], fmt.RIGHT_WRIST}
    assert torch.equal(out[:, [j for j in range(55) if j not in moved]], rm[:, [j for j in range(55) if j not in moved]])
    t[:, 2] = 0.0  # on the floor: nothing to do
    out, rep = lift_above(body, torch.zeros(10), rm, tr, R.float(), t.float(), sdf, g.surface_points)
    assert rep["lifted_frames"] == [0, 0] and torch.equal(out, rm)


def test_a_hand_at_a_resting_object_with_no_grip_clear_of_the_table_is_not_held(scene):
    """A segment where the object only rests (needs no hand) and the closure finds no grip clear
    of the surface it stands on is not held: the hand keeps its own motion, which the surface pass
    lifts clear of the table (held, it kept a grip 3 cm through the table top). Where a grip is
    found (or the object moves) the segment is held as before."""
    from diffgrasp_core.resting_surface import lift_clear

    body, rm, tr, hand, low, R, t, sdf, g = _box_on_a_table_by_the_hand(scene, 0.05, 0.02)
    ids = scene[6]
    nothing = lambda h, a, z, k, rel_rot, rel_pos, fingers, other, wrist=None: None  # noqa: E731
    keep = lambda h, a, z, k, rel_rot, rel_pos, fingers, other, wrist=None: "keep"  # noqa: E731
    kept = grasp_lock.plan(body, torch.zeros(10), rm, tr, R.float(), t.float(), sdf, ids, support=0, close=keep)
    assert kept.segments[1] and kept.weight[:, 1].max() == 1.0
    free = grasp_lock.plan(body, torch.zeros(10), rm, tr, R.float(), t.float(), sdf, ids, support=0, close=nothing)
    assert free.segments[1] == [] and free.weight[:, 1].max() == 0.0
    out, rep = lift_clear(body, torch.zeros(10), rm, tr, R.float(), t.float(), sdf, g.surface_points, free.weight)
    assert rep["lifted_frames"][1] == rm.shape[0]  # the free hand is lifted out of the table
    t2 = t.clone()
    t2[10:, 2] += torch.linspace(0.0, 0.2, len(t2) - 10, dtype=t2.dtype)  # lifted: it needs a hand
    held = grasp_lock.plan(body, torch.zeros(10), rm, tr, R.float(), t2.float(), sdf, ids, support=0, close=nothing)
    assert held.segments[1]  # the plain anchor, as before


def test_a_hand_lifted_nearer_the_object_is_lifted_again_until_clear(scene):
    """A table 6 cm above the hand's lowest vertex, the box 9 cm beside the hand: one lift brings
    fingertips that were beyond the table's known extent into it, still below its top (one pass
    leaves them ~1 cm under); ``lift_clear`` lifts again until the whole hand is above."""
    from diffgrasp_core.resting_surface import ALLOW, lift_clear

    body, rm, tr, hand, low, R, t, sdf, g = _box_on_a_table_by_the_hand(scene, 0.09, 0.06)
    out, rep = lift_clear(body, torch.zeros(10), rm, tr, R.float(), t.float(), sdf, g.surface_points)
    assert rep["lifted_frames"][1] == rm.shape[0]
    with torch.no_grad():
        v2 = body(out, torch.zeros(1, 10), tr, vertices=hand).vertices
    assert float(v2[:, :, 2].min()) > low + 0.06 - ALLOW - 5e-4


def test_a_closer_may_keep_the_hand_and_narrow_the_held_frames(scene):
    """The plan's ``close`` callback: "keep" leaves the plan as without it; ("span", f, g) holds the
    same anchor only in frames f..g (the ramps around them); None keeps the plain anchor."""
    body, rm, tr, R, t, sdf, ids = scene
    calls = []

    def keep(h, a, z, k, rel_rot, rel_pos, fingers, other, wrist=None):
        calls.append((h, a, z))
        return "keep"

    def span(h, a, z, k, rel_rot, rel_pos, fingers, other, wrist=None):
        return ("span", 12, 16)

    base = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0)
    kept = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, close=keep)
    assert calls and calls[0][0] == 1
    assert np.array_equal(kept.weight, base.weight) and np.allclose(kept.rel_pos, base.rel_pos)
    narrow = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, close=span)
    w = narrow.weight[:, 1]
    assert (w[12:17] == 1).all() and w[7] == 0 and (0 < w[8:12]).all() and (w[8:12] < 1).all()  # a 4-frame ramp
    assert (0 < w[17:21]).all() and (w[17:21] < 1).all() and w[21] == 0

    def moved(h, a, z, k, rel_rot, rel_pos, fingers, other, wrist=None):  # a new hand: 1 cm up, fingers as they were
        return rel_rot, rel_pos + np.array([0.0, 0.0, 0.01]), fingers

    up = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, close=moved)
    full = up.weight[:, 1] == 1
    assert np.allclose(up.rel_pos[full, 1] - base.rel_pos[full, 1], [0, 0, 0.01])


def test_the_releasing_hand_holds_on_until_the_receiving_hand_has_closed():
    T = 40
    held = np.zeros((T, 2), bool)
    held[0:20, 0] = True  # the left hand lets go at 19 ...
    held[18:40, 1] = True  # ... two frames after the right hand took it
    need = np.ones(T, bool)
    out = grasp_lock.overlap_handovers(held, need, settle=6)
    assert out[0:25, 0].all() and not out[25:, 0].any()  # until the right has held 6 frames (18 + 6)
    assert np.array_equal(out[:, 1], held[:, 1])
    need[20:] = False  # released where nothing needs a hand (put down): unchanged
    assert np.array_equal(grasp_lock.overlap_handovers(held, need, settle=6), held)


def test_the_lock_in_parts_matches_the_lock_whole_and_stops_on_cancel(scene):
    """A long motion is locked in parts with context either side (bounded memory, cancel between
    parts): the same result as one solve, to a fraction of a millimetre, and Cancelled when the
    event is set."""
    import threading

    from diffgrasp_core.guidance import Cancelled

    body, rm, tr, R, t, sdf, ids = scene
    lp = grasp_lock.plan(body, torch.zeros(10), rm, tr, R, t, sdf, ids, support=0, shape_frames=0)
    whole, rep_w = grasp_lock.lock(body, torch.zeros(10), rm, tr, R, t, sdf, lp, chunk=1000)
    grasp_lock.LOCK_MARGIN, keep = 4, grasp_lock.LOCK_MARGIN
    try:
        parts, rep_p = grasp_lock.lock(body, torch.zeros(10), rm, tr, R, t, sdf, lp, chunk=6)
        ev = threading.Event()
        ev.set()
        with pytest.raises(Cancelled):
            grasp_lock.lock(body, torch.zeros(10), rm, tr, R, t, sdf, lp, chunk=6, cancel=ev)
    finally:
        grasp_lock.LOCK_MARGIN = keep
    hand = body.vertex_set("right_hand")
    a = _object_frame(body, whole, tr, R, t, hand)
    b = _object_frame(body, parts, tr, R, t, hand)
    assert float((a - b).norm(dim=-1).max()) < 5e-4
    assert rep_p["released"].shape == rep_w["released"].shape


def test_swivel_brings_a_bent_wrist_back_and_leaves_the_hand_where_it_was():
    """An arm whose wrist is flexed about 100 degrees (past its 80): the elbow swings about the
    shoulder-wrist line, the wrist's excess shrinks, the hand (palm and fingers)
    stays where it was to a tenth of a millimetre and the elbow keeps its bend; an arm within
    its range is left exactly as it is."""
    from diffgrasp_core.body.joint_range import wrist_excess

    T = 12
    body, betas, transl, rm = _bent_right_arm(T)
    J = fmt.JOINT_INDEX
    rm[:, 0] = axis_angle_to_matrix(torch.tensor([math.pi / 2, 0, 0], dtype=torch.float32))
    flex = torch.linspace(1.7, 1.8, T, dtype=torch.float32)  # 97-103 degrees, right hand: +z
    rm[:, fmt.RIGHT_WRIST] = axis_angle_to_matrix(torch.stack([0 * flex, 0 * flex, flex], -1))
    before = wrist_excess(rm.numpy(), "right")
    assert before.min() > 15
    out, rep = grasp_lock.swivel_arms(body, betas, rm, transl)
    after = wrist_excess(out.numpy(), "right")
    assert after.max() < before.min() - 10 and rep["swivel_frames"][1] == T and rep["swivel_frames"][0] == 0
    ids = body.vertex_set("right_hand")
    v0 = body(rm, betas, transl, vertices=ids).vertices
    v1 = body(out, betas, transl, vertices=ids).vertices
    o0 = body(rm, betas, transl)
    o1 = body(out, betas, transl)
    w = fmt.RIGHT_WRIST
    assert torch.allclose(o0.joints[:, w], o1.joints[:, w], atol=1e-5)  # the wrist stays
    assert torch.allclose(o0.transforms[:, w, :3, :3], o1.transforms[:, w, :3, :3], atol=1e-5)  # so does the hand
    fingers = list(fmt.RIGHT_HAND_JOINTS)
    assert (o0.joints[:, fingers] - o1.joints[:, fingers]).norm(dim=-1).max() < 1e-4
    assert torch.equal(out[:, J["right_elbow"]], rm[:, J["right_elbow"]])  # the bend as it was
    assert (v0 - v1).norm(dim=-1).median() < 1e-4  # all but the wrist crease, skinned to the forearm
    # within range: untouched
    ok = rm.clone()
    ok[:, fmt.RIGHT_WRIST] = torch.eye(3, dtype=torch.float32)
    same, rep2 = grasp_lock.swivel_arms(body, betas, ok, transl)
    assert torch.equal(same, ok) and rep2["swivel_frames"] == [0, 0]


def test_pronation_turns_a_sideways_wrist_into_flexion_and_leaves_the_hand_where_it_was():
    """A right wrist deviated 40 degrees to the ulnar side (past its 30): the forearm turns about
    its bone and the wrist comes within range, the hand (wrist, rotation, fingers) and the elbow's
    position stay where they were, the forearm's total twist is unchanged; an arm within range is
    left exactly as it is."""
    from diffgrasp_core.body.joint_range import joint_excess, wrist_angles, wrist_excess

    T = 10
    body, betas, transl, rm = _bent_right_arm(T)
    J = fmt.JOINT_INDEX
    dev = torch.linspace(-0.68, -0.72, T, dtype=torch.float32)  # about -40 degrees: ulnar
    rm[:, fmt.RIGHT_WRIST] = axis_angle_to_matrix(torch.stack([0 * dev, dev, 0 * dev], -1))
    before = wrist_excess(rm.numpy(), "right")
    assert before.min() > 8
    out, rep = grasp_lock.pronate_forearms(body, betas, rm)
    assert wrist_excess(out.numpy(), "right").max() == 0.0
    assert rep["pronate_frames"] == [0, T] and 10 < rep["pronate_max_deg"][1] <= grasp_lock.PRONATE_MAX_DEG
    assert joint_excess("right_elbow", out[:, J["right_elbow"]].numpy()).max() == 0.0
    o0, o1 = body(rm, betas, transl), body(out, betas, transl)
    for j in (J["right_elbow"], fmt.RIGHT_WRIST, *fmt.RIGHT_HAND_JOINTS):
        assert (o0.joints[:, j] - o1.joints[:, j]).norm(dim=-1).max() < 1e-5
    assert torch.allclose(o0.transforms[:, fmt.RIGHT_WRIST, :3, :3], o1.transforms[:, fmt.RIGHT_WRIST, :3, :3], atol=1e-5)
    tw0, tw1 = wrist_angles(rm.numpy(), "right")["twist"], wrist_angles(out.numpy(), "right")["twist"]
    assert np.abs(tw0 - tw1).max() < 1.0
    ok = rm.clone()
    ok[:, fmt.RIGHT_WRIST] = torch.eye(3, dtype=torch.float32)
    same, rep2 = grasp_lock.pronate_forearms(body, betas, ok)
    assert torch.equal(same, ok) and rep2["pronate_frames"] == [0, 0]


def _bent_right_arm(T: int):
    """The free body standing, its right arm raised forward with the elbow bent (T frames):
    body, betas, transl, rotmats (T, 55, 3, 3)."""
    from diffgrasp_core.body.model import load_body_model
    from diffgrasp_core.data.ik import initial_stance

    body = load_body_model()
    betas = torch.zeros(1, 10, dtype=torch.float32)
    transl, _, _ = initial_stance(body, betas)
    J = fmt.JOINT_INDEX
    rm = torch.eye(3, dtype=torch.float32).repeat(T, 55, 1, 1)
    rm[:, J["right_shoulder"]] = axis_angle_to_matrix(torch.tensor([0.0, 0.3, 1.0], dtype=torch.float32))
    rm[:, J["right_elbow"]] = axis_angle_to_matrix(torch.tensor([0.0, 1.2, 0.0], dtype=torch.float32))
    return body, betas, transl, rm


def test_soft_reach_keeps_the_elbow_from_snapping_near_a_straight_arm():
    """``soft_reach``: a target nearer than SOFT_REACH_M short of the straight arm is solved as it
    is; beyond, the solved distance rises smoothly and never reaches the straight arm, so the
    elbow's bend changes by a bounded amount per millimetre of target (a hard IK's bend changes
    without bound there), and the wrist falls short by at most SOFT_REACH_M / e at full reach."""
    la, lb = torch.tensor(0.28, dtype=torch.float64), torch.tensor(0.25, dtype=torch.float64)
    L = la + lb
    d = torch.linspace(float(L) - 0.05, float(L) + 0.03, 801, dtype=torch.float64)
    soft = grasp_lock.soft_reach(d, L)
    near = d <= L - grasp_lock.SOFT_REACH_M
    assert torch.equal(soft[near], d[near])
    assert bool((soft < L).all()) and bool((soft[1:] >= soft[:-1]).all())
    assert float(L - grasp_lock.soft_reach(L[None], L)[0]) <= grasp_lock.SOFT_REACH_M / math.e + 1e-9

    def bend(x):
        x = x.clamp(max=float(L) * (1 - 1e-9))
        return torch.rad2deg(math.pi - torch.acos(((la ** 2 + lb ** 2 - x ** 2) / (2 * la * lb)).clamp(-1, 1)))

    step_mm = float(d[1] - d[0]) * 1000
    soft_rate = (bend(soft)[1:] - bend(soft)[:-1]).abs().max() / step_mm
    hard_rate = (bend(d)[1:] - bend(d)[:-1]).abs().max() / step_mm
    assert soft_rate < 2.0 and hard_rate > 10.0  # degrees of bend per millimetre of target
