"""Naturalness metrics (naturalness.py) and the anatomical joint table (body/joint_range.py) on
hand-made motions: a standing body whose joints are set by hand, an object resting then lifted."""
import numpy as np
import pytest
import torch

from diffgrasp_core.body import smplx_format as fmt
from diffgrasp_core.data.ik import X90, stance_pose
from diffgrasp_core.naturalness import (POP_RAD_S2, angular_acceleration, global_rotations, mouth_points,
                                        naturalness_metrics)
from diffgrasp_core.rotations import matrix_to_axis_angle

J = fmt.JOINT_INDEX
T = 40


@pytest.fixture(scope="module")
def body():
    from diffgrasp_core.body.model import load_body_model

    return load_body_model()


@pytest.fixture(scope="module")
def cube():
    import trimesh

    from diffgrasp_core.geometry import object_from_arrays

    m = trimesh.creation.box((0.06, 0.06, 0.06))
    return object_from_arrays(m.vertices, m.faces, "cube")


def _standing(T=T):
    """(T, 55, 3) poses of a relaxed stance facing -y."""
    p = np.zeros((T, 55, 3))
    p[:, 0] = matrix_to_axis_angle(X90).numpy()
    p[:, 1:22] = stance_pose("sides").numpy()
    return p


def _geometry(body, poses, cube, obj_pos):
    from diffgrasp_core.api import motion_geometry
    from diffgrasp_core.geometry import cached_sdf

    R = np.repeat(np.eye(3)[None], len(poses), 0)
    trans = np.zeros((len(poses), 3))
    trans[:, 2] = 1.2
    return motion_geometry(body, poses, trans, np.zeros(10), cube, R, np.asarray(obj_pos, float), cached_sdf(cube))


def _rest_then_lift(start=(0.0, -0.45, 1.0), rest=15):
    t = np.arange(T)
    pos = np.tile(np.asarray(start, float), (T, 1))
    pos[rest:, 2] += 0.01 * (t[rest:] - rest)
    return pos


def test_reach_start_and_gaze(body, cube):
    poses = _standing()
    m = _geometry(body, poses, cube, _rest_then_lift())
    out = naturalness_metrics(m)
    assert out["reach_start_cm"] > 10  # the hands hang at the sides, the object rests in front
    assert out["gaze_deg"] > 35  # the head looks ahead, not down at the object
    # nod the head toward the object (it lies ahead and below): the gaze angle drops
    nod = poses.copy()
    nod[:, J["neck"], 0] = 0.45
    nod[:, J["head"], 0] = 0.35
    out2 = naturalness_metrics(_geometry(body, nod, cube, _rest_then_lift()))
    assert out2["gaze_deg"] < out["gaze_deg"] - 25
    # an object that never rests first has no reach-in
    assert np.isnan(naturalness_metrics(_geometry(body, poses, cube, _rest_then_lift(rest=0)))["reach_start_cm"])


def _in_hand(body, poses, cube):
    """The object at the right hand's vertices (touching), rising 2 mm a frame: held while it moves."""
    m = _geometry(body, poses, cube, _rest_then_lift())
    c = m.vertices[:, m.hand_ids[1]].mean(1)
    return c + np.arange(len(c))[:, None] * np.array([0.0, 0.0, 0.002])


def test_lean_back_sign_and_size(body, cube):
    poses = _standing()
    base = naturalness_metrics(_geometry(body, poses, cube, _in_hand(body, poses, cube)))
    assert abs(base["lean_back_deg"]) < 4
    back = poses.copy()
    back[:, J["spine1"], 0] = -np.radians(20)  # x- = the trunk tilts backward
    out = naturalness_metrics(_geometry(body, back, cube, _in_hand(body, back, cube)))
    assert 15 < out["lean_back_deg"] < 25
    fwd = poses.copy()
    fwd[:, J["spine1"], 0] = np.radians(20)
    assert naturalness_metrics(_geometry(body, fwd, cube, _in_hand(body, fwd, cube)))["lean_back_deg"] < -15


def test_joint_table(body, cube):
    from diffgrasp_core.body.joint_range import BODY_LIMITS_DEG, body_excess

    for name in ("sides", "front", "hips"):  # every stance is within the table
        p = np.zeros((1, 55, 3))
        p[0, 1:22] = stance_pose(name).numpy()
        assert body_excess(p).max() == 0, name
    p = _standing(2)
    p[1, J["left_knee"], 0] = -0.6  # the knee bent forward: impossible
    p[1, J["right_elbow"], 1] = -0.8  # the elbow bent backward
    ex = body_excess(p)
    names = list(BODY_LIMITS_DEG)
    assert ex[0].max() == 0
    assert ex[1, names.index("left_knee")] > 25 and ex[1, names.index("right_elbow")] > 15
    m = _geometry(body, np.repeat(p[1:], T, 0), cube, _rest_then_lift())
    out = naturalness_metrics(m)
    assert out["joint_out_of_range_pct"] > 0 and out["joint_excess_max_deg"] > 25


def test_pops_and_angular_acceleration():
    p = _standing()
    t = np.arange(T) / 15.0
    p[:, J["right_elbow"], 1] = 0.3 + 0.5 * np.sin(t)  # smooth
    acc = angular_acceleration(p, 15.0)
    assert acc.max() < 5
    p[20:, J["right_elbow"], 1] += 1.0  # a 57-degree snap within one frame
    acc = angular_acceleration(p, 15.0)
    assert acc.max() > POP_RAD_S2


def test_elbow_mouth_and_steps(body, cube):
    poses = _standing()
    m = _geometry(body, poses, cube, _rest_then_lift())
    G = global_rotations(poses)
    lips = mouth_points(m.joints, G)
    head = m.joints[:, J["head"]]
    # the lips sit in front of and below the head joint
    assert np.all((lips - head)[:, 1] < -0.07) and np.all((lips - head)[:, 2] < 0)
    # an object held with its top edge at the lips: the mouth metric (lips to rim) reads ~1-3 cm
    half = float(cube.vertices[:, 2].max())
    at_mouth = lips + np.array([0.0, -half - 0.01, -half + 0.005])
    out = naturalness_metrics(_geometry(body, poses, cube, at_mouth))
    assert 0.5 < out["mouth_cm"] < 3.0
    # the same object held at lip height 30 cm before the face: it reads ~30 cm, not its closest pass
    ahead = lips + np.array([0.0, -0.30, 0.0])
    ahead[:5] = lips[:5] + np.array([0.0, -half - 0.01, -half + 0.005])  # (passing the lips for a moment)
    far = naturalness_metrics(_geometry(body, poses, cube, ahead))["mouth_cm"]
    assert far > 25
    assert np.isnan(naturalness_metrics(m)["mouth_cm"])  # never near the head
    at_ear = lips + np.array([0.10, 0.04, 0.03])  # beside the head: at the ear, not the mouth
    assert np.isnan(naturalness_metrics(_geometry(body, poses, cube, at_ear))["mouth_cm"])
    # feet: one lift of the left foot -> one step; planted feet do not skate
    lift = poses.copy()
    lift[15:25, J["left_hip"], 0] = -0.5
    lift[15:25, J["left_knee"], 0] = 1.0
    out = naturalness_metrics(_geometry(body, lift, cube, _rest_then_lift()))
    assert out["steps"] == 1 and out["foot_skate_planted_mm_s"] < 1
    assert naturalness_metrics(m)["steps"] == 0


def test_posture_gate_rejects_a_backward_lean():
    from diffgrasp_core.data.synth import posture_gate

    p = _standing()
    held = np.ones(T, bool)
    assert "posture_reject" not in posture_gate(p, held)
    p[:, J["spine1"], 0] = -np.radians(15)
    assert posture_gate(p, held)["posture_reject"] == "leans back"


def test_upright_removes_only_a_backward_lean():
    from diffgrasp_core.naturalness import global_rotations, trunk_lean
    from diffgrasp_core.posture import MAX_BACK_DEG, upright
    from diffgrasp_core.rotations import axis_angle_to_matrix

    p = _standing(6)
    p[:3, J["spine1"], 0] = -np.radians(20)  # leaning back
    p[3:, J["spine1"], 0] = np.radians(15)  # bending forward
    rm = axis_angle_to_matrix(torch.as_tensor(p))
    out, n = upright(rm)
    lean = trunk_lean(global_rotations(out.numpy()))
    assert n == 3 and np.allclose(lean[:3], MAX_BACK_DEG, atol=0.05)
    assert torch.equal(out[3:], rm[3:])  # a forward bend is left alone
    assert torch.equal(out[:, J["left_shoulder"]:], rm[:, J["left_shoulder"]:])  # only the spine joints change


def test_upright_brings_a_sideways_lean_back_to_the_cap_either_side():
    from diffgrasp_core.naturalness import global_rotations, trunk_lean, trunk_side_lean
    from diffgrasp_core.posture import MAX_SIDE_DEG, upright
    from diffgrasp_core.rotations import axis_angle_to_matrix

    p = _standing(6)
    p[:2, J["spine1"], 2] = np.radians(30)  # bent to one side
    p[2:4, J["spine2"], 2] = -np.radians(25)  # to the other
    p[4:, J["spine1"], 2] = np.radians(6)  # a little: left alone
    rm = axis_angle_to_matrix(torch.as_tensor(p))
    side0 = trunk_side_lean(global_rotations(rm.numpy()))
    assert (np.abs(side0[:4]) > 20).all() and np.sign(side0[0]) != np.sign(side0[2])
    out, n = upright(rm)
    G = global_rotations(out.numpy())
    side = trunk_side_lean(G)
    assert n == 4 and np.allclose(np.abs(side[:4]), MAX_SIDE_DEG, atol=0.05)
    assert (np.sign(side[:4]) == np.sign(side0[:4])).all()  # toward vertical, not past it
    assert np.abs(trunk_lean(G)[:4]).max() < 1.0  # no forward or backward tilt added
    assert torch.equal(out[4:], rm[4:])
    assert torch.equal(out[:, J["left_shoulder"]:], rm[:, J["left_shoulder"]:])


def test_look_at_turns_the_head_and_nothing_else(body):
    from diffgrasp_core.posture import FREE_DEG, attention_weights, look_at
    from diffgrasp_core.rotations import axis_angle_to_matrix

    p = _standing(4)
    rm = axis_angle_to_matrix(torch.as_tensor(p, dtype=torch.float32))
    transl = torch.zeros(4, 3)
    with torch.no_grad():
        j0 = body(rm, torch.zeros(1, 10), transl).joints
    target = (j0[:, J["head"]] + torch.tensor([0.15, -0.45, -0.55])).numpy()  # ahead, a little right, below
    out = look_at(body, torch.zeros(10), rm, transl, target, np.ones(4))
    with torch.no_grad():
        o = body(out, torch.zeros(1, 10), transl)
    fwd = o.transforms[:, J["head"], :3, 2].numpy()
    d = target - o.joints[:, J["head"]].numpy()
    ang = np.degrees(np.arccos((fwd * d).sum(-1) / np.linalg.norm(d, axis=-1)))
    assert np.all(ang < FREE_DEG + 8)  # within the eyes' share (and the joints' range)
    hands = [J["left_wrist"], J["right_wrist"], J["spine3"]]
    assert torch.allclose(o.joints[:, hands], j0[:, hands], atol=1e-6)
    changed = (out - rm).abs().sum((-1, -2)).amax(0) > 1e-6
    assert set(np.flatnonzero(changed.numpy())) <= {J["neck"], J["head"]}
    # attention: ramps in before the first frame that needs a hand, out after the last
    need = np.zeros(40, bool)
    need[15:25] = True
    w = attention_weights(need, np.ones(40), 15.0)
    assert w[0] == 0 and w[20] == 1 and w[-1] == 0 and 0 < w[11] < 1 and np.all(np.abs(np.diff(w)) < 0.35)


def test_reach_in_starts_from_the_stance():
    from diffgrasp_core.data.ik import stance_pose
    from diffgrasp_core.posture import ARM_JOINTS, reach_in
    from diffgrasp_core.rotations import axis_angle_to_matrix

    T = 40
    p = _standing(T)
    p[:, J["right_shoulder"]] = [0.0, 1.0, 0.4]  # the arm out at the object from the first frame
    p[:, J["right_elbow"]] = [0.0, 0.6, 0.0]
    rm = axis_angle_to_matrix(torch.as_tensor(p))
    need = np.zeros(T, bool)
    need[20:] = True  # rests 20 frames (1.3 s), then moves
    from diffgrasp_core.posture import SPINE, reach_from_stance

    out, n = reach_in(rm, need, 0.05, 15.0)
    stance = axis_angle_to_matrix(stance_pose("sides").double())
    assert n == 17  # arrives 0.2 s (3 frames) before the object moves
    assert torch.allclose(out[0, J["right_shoulder"]], stance[J["right_shoulder"] - 1], atol=1e-6)
    assert torch.allclose(out[17:], rm[17:])  # from the arrival on, the sampled motion
    changed = (out - rm).abs().sum((-1, -2)).amax(0) > 1e-9
    assert set(np.flatnonzero(changed.numpy())) <= set(ARM_JOINTS + SPINE)
    # a trunk bent toward the object at the arrival starts upright and leans in with the reach
    bent = p.copy()
    bent[:, J["spine2"], 0] = 0.4
    rm_b = axis_angle_to_matrix(torch.as_tensor(bent))
    out_b, _ = reach_in(rm_b, need, 0.05, 15.0)
    assert torch.allclose(out_b[0, J["spine2"]], torch.eye(3, dtype=out_b.dtype), atol=1e-6)
    assert torch.allclose(out_b[17:], rm_b[17:])
    # far hands, or no time to reach: nothing changes
    assert reach_in(rm, need, 0.3, 15.0)[1] == 0
    quick = np.zeros(T, bool)
    quick[8:] = True  # rests 0.53 s: a quick reach of 0.33 s
    assert reach_in(rm, quick, 0.05, 15.0)[1] == 5
    short = np.zeros(T, bool)
    short[6:] = True  # rests 0.4 s: no time to reach
    assert reach_in(rm, short, 0.05, 15.0)[1] == 0
    # the reach goes to the arm's pose at the arrival, whatever the arm did before it (run again
    # after the grasp lock, it ends on the grip): speeds rise and fall once, no second push
    wobble = p.copy()
    wobble[:17, J["right_shoulder"], 2] += 0.5 * np.sin(np.arange(17))
    rm2 = axis_angle_to_matrix(torch.as_tensor(wobble))
    out2 = reach_from_stance(rm2, 17, 15.0)
    assert torch.allclose(out2, out)
    ang = [float(torch.linalg.matrix_norm(out2[k + 1, J["right_shoulder"]] - out2[k, J["right_shoulder"]]))
           for k in range(17)]
    peak = int(np.argmax(ang))
    assert 0 < peak < 16 and all(np.diff(ang[:peak + 1]) >= -1e-9) and all(np.diff(ang[peak:]) <= 1e-9)


def test_plant_feet_holds_a_standing_foot_and_lets_a_step_go(body):
    """The pelvis sways 6 cm sideways and the legs follow it (the feet skate); the left foot also
    lifts for a step mid-clip. After plant_feet: while a foot stands its ankle stays within
    a millimetre, the lifted foot is left as it was, the pelvis and everything above the hips
    unchanged, the knees never straighten past zero."""
    from diffgrasp_core.body.joint_range import BODY_LIMITS_DEG, body_excess
    from diffgrasp_core.posture import plant_feet
    from diffgrasp_core.rotations import axis_angle_to_matrix

    n = 30
    p = _standing(n)
    rm = axis_angle_to_matrix(torch.as_tensor(p, dtype=torch.float32))
    transl = torch.zeros(n, 3)
    transl[:, 0] = 0.06 * torch.sin(torch.linspace(0, 3.1416, n))  # sideways sway: the feet slide with it
    lift = torch.zeros(n)
    lift[9:21] = torch.tensor([0.2, 0.4, 0.6, 0.8, 0.8, 0.8, 0.8, 0.8, 0.8, 0.6, 0.4, 0.2])  # a step: the left foot lifts
    rm[:, J["left_hip"]] = axis_angle_to_matrix(torch.stack([-lift, 0 * lift, 0 * lift], -1)) @ rm[:, J["left_hip"]]
    rm[:, J["left_knee"]] = axis_angle_to_matrix(torch.stack([2 * lift, 0 * lift, 0 * lift], -1)) @ rm[:, J["left_knee"]]
    with torch.no_grad():
        j0 = body(rm, torch.zeros(1, 10), transl).joints
    out, rep = plant_feet(body, torch.zeros(10), rm, transl, 15.0)
    with torch.no_grad():
        j1 = body(out, torch.zeros(1, 10), transl).joints
    ra = J["right_ankle"]
    assert float((j0[:, ra, 0].max() - j0[:, ra, 0].min())) > 0.05  # it skated with the pelvis
    assert float((j1[3:-3, ra, :2] - j1[15, ra, :2]).norm(dim=-1).max()) < 1e-3  # now it stands
    la = J["left_ankle"]
    assert torch.allclose(j1[13:17, la], j0[13:17, la], atol=1e-6)  # the step is not held (beyond the blend)
    assert float((j1[1:8, la, :2] - j1[4, la, :2]).norm(dim=-1).max()) < 1e-3  # before it, the foot stood
    assert rep["planted_frames"][1] >= n - 2 and 0 < rep["planted_frames"][0] < n - 6
    legs = [J[f"{s}_{k}"] for s in ("left", "right") for k in ("hip", "knee", "ankle")]
    others = [j for j in range(55) if j not in legs]
    assert torch.equal(out[:, others], rm[:, others])
    knees = [list(BODY_LIMITS_DEG).index(k) for k in ("left_knee", "right_knee")]
    assert body_excess(matrix_to_axis_angle(out).numpy())[:, knees].max() < 1.0


def _cup_near_mouth(body, offset, frames=30):
    """A standing body (facing -y) and an 8 cm cup whose centre sits ``offset`` (3,) from the
    lips in frames 10..19 and 60 cm in front of the chest elsewhere: (rotmats, transl, R, t,
    centre, sdf)."""
    import trimesh

    from diffgrasp_core.geometry import cached_sdf, object_from_arrays
    from diffgrasp_core.mouth import _mouth_and_chest
    from diffgrasp_core.rotations import axis_angle_to_matrix

    rm = axis_angle_to_matrix(torch.as_tensor(_standing(frames), dtype=torch.float32))
    transl = torch.zeros(frames, 3)
    mouth, chest = _mouth_and_chest(body, torch.zeros(10), rm, transl)
    t = chest + [0.0, -0.6, -0.2]
    t[10:20] = mouth[10:20] + np.asarray(offset)
    # eased into and out of the near place over 5 frames each side
    for k, f in enumerate(range(5, 10)):
        t[f] = t[4] + (k + 1) / 6 * (t[10] - t[4])
    for k, f in enumerate(range(20, 25)):
        t[f] = t[19] + (k + 1) / 6 * (t[25] - t[19])
    cup = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32)
    sdf = cached_sdf(object_from_arrays(cup.vertices, cup.faces, "cup"))
    R = torch.eye(3).expand(frames, 3, 3)
    return rm, transl, R, torch.as_tensor(t, dtype=torch.float32), t, sdf


def test_to_mouth_brings_the_lips_to_the_rim_and_only_there(body):
    from diffgrasp_core.body.joint_range import BODY_LIMITS_DEG, joint_excess
    from diffgrasp_core.mouth import LIP_GAP_M, MOUTH_JOINTS, _mouth_and_chest, mouth_weights, to_mouth

    rm, transl, R, t, centre, sdf = _cup_near_mouth(body, [0.0, -0.18, -0.04])  # 18 cm ahead, a little low
    before = sdf.query(torch.as_tensor(_mouth_and_chest(body, torch.zeros(10), rm, transl)[0] - centre,
                                       dtype=torch.float32)).numpy()
    assert before[12] > 0.1
    out, n = to_mouth(body, torch.zeros(10), rm, transl, R, t, sdf, centre)
    assert n > 0
    mouth, _ = _mouth_and_chest(body, torch.zeros(10), out, transl)
    gap = sdf.query(torch.as_tensor(mouth - centre, dtype=torch.float32)).numpy()
    assert gap[10:20].min() < LIP_GAP_M + 0.02  # the lips at the rim
    assert gap[10:20].min() > 0.0  # not through it
    w = mouth_weights(body, torch.zeros(10), rm, transl, centre, 15.0)
    far = w == 0
    assert far[:3].all() and far[-3:].all()
    assert torch.equal(out[torch.as_tensor(far)], rm[torch.as_tensor(far)])  # elsewhere nothing moves
    changed = (out - rm).abs().sum((-1, -2)).amax(0) > 1e-6
    assert set(np.flatnonzero(changed.numpy())) <= set(MOUTH_JOINTS)
    for j in MOUTH_JOINTS:
        assert joint_excess(fmt.JOINT_NAMES[j], out[:, j].double().numpy()).max() < 0.5
    assert np.abs(np.diff(out[:, J["spine2"]].double().numpy(), axis=0)).max() < 0.1  # smooth, no snap
    # toward its rim (the top 1.5 cm of the cup as it stands): the lips at the rim, not its side
    import trimesh

    from diffgrasp_core.naturalness import rim_points

    pts = trimesh.creation.cylinder(radius=0.04, height=0.1, sections=32).sample(2000, seed=0)
    rim = rim_points(np.asarray(pts), np.eye(3))
    assert len(rim) and rim[:, 2].min() > 0.05 - 0.016
    out3, n3 = to_mouth(body, torch.zeros(10), rm, transl, R, t, sdf, centre, rim=rim)
    mouth3, _ = _mouth_and_chest(body, torch.zeros(10), out3, transl)
    local = mouth3[10:20] - centre[10:20]
    to_rim = np.linalg.norm(local[:, None] - rim[None], axis=-1).min(1)
    assert to_rim.min() < LIP_GAP_M + 0.02
    assert sdf.query(torch.as_tensor(local, dtype=torch.float32)).numpy().min() > 0.0
    # held at the ear (beside the head, a little behind the lips): not brought to the mouth
    rm4, transl4, R4, t4, centre4, sdf4 = _cup_near_mouth(body, [0.09, 0.03, 0.04])
    out4, n4 = to_mouth(body, torch.zeros(10), rm4, transl4, R4, t4, sdf4, centre4)
    assert n4 == 0 and torch.equal(out4, rm4)
    # an object 60 cm away all along is not at the mouth: nothing changes
    rm2, transl2, R2, t2, centre2, sdf2 = _cup_near_mouth(body, [0.0, -0.6, 0.0])
    out2, n2 = to_mouth(body, torch.zeros(10), rm2, transl2, R2, t2, sdf2, centre2)
    assert n2 == 0 and torch.equal(out2, rm2)
