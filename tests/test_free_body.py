"""The free body's SMPL-X conventions, checked by geometry (no golden numbers)."""
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from diffgrasp_core import rotations as R
from diffgrasp_core.body import poses
from diffgrasp_core.body import smplx_format as fmt

from .conftest import FREE_BODY, need

J = fmt.JOINT_INDEX


def _pose(body, aa, betas=None):
    b = torch.zeros(10, dtype=torch.float64) if betas is None else betas
    with torch.no_grad():  # batch of one
        return body(R.axis_angle_to_matrix(torch.as_tensor(aa, dtype=torch.float64))[None], b[None], vertices="all")


def test_file_has_every_key_smplx_needs_and_loads_with_smplx():
    smplx = need("smplx")
    npz = np.load(FREE_BODY)
    for k in fmt.REQUIRED_KEYS + fmt.SMPLX_EXTRA_KEYS:
        assert k in npz.files, k
    V = npz["v_template"].shape[0]
    assert npz["J_regressor"].shape == (55, V) and npz["weights"].shape == (V, 55)
    assert npz["shapedirs"].shape[:2] == (V, 3) and npz["shapedirs"].shape[2] >= 20
    assert npz["posedirs"].shape == (V, 3, 486)
    assert np.allclose(npz["weights"].sum(1), 1, atol=1e-5)
    assert np.allclose(npz["J_regressor"].sum(1), 1, atol=1e-5)
    sm = smplx.create(str(FREE_BODY.parents[1]), model_type="smplx", use_pca=False, flat_hand_mean=True)
    out = sm()
    assert out.vertices.shape == (1, V, 3) and out.joints.shape[1] >= 55 + 21


def test_size_frame_and_facing(body64):
    v = body64.v_template.numpy()
    j = body64.J_template.numpy()
    height = v[:, 1].max() - v[:, 1].min()
    assert 1.6 < height < 1.8
    assert np.abs(j[J["pelvis"]]).max() < 0.02  # pelvis at the origin, as in SMPL-X
    assert j[J["head"], 1] > j[J["pelvis"], 1] > j[J["left_knee"], 1] > j[J["left_ankle"], 1]  # y up
    assert j[J["left_hip"], 0] > 0 and j[J["left_wrist"], 0] > 0.6 and j[J["right_wrist"], 0] < -0.6  # left on +x
    nose = v[fmt.SMPLX_EXTRA_VERTEX_IDS["nose"]]
    assert nose[2] > j[J["head"], 2] + 0.05  # facing +z
    assert v[fmt.SMPLX_EXTRA_VERTEX_IDS["LBigToe"], 2] > j[J["left_ankle"], 2] > v[fmt.SMPLX_EXTRA_VERTEX_IDS["LHeel"], 2]


def test_t_pose_arms_straight_and_horizontal_fingers_straight(body64):
    j = body64.J_template.numpy()
    v = body64.v_template.numpy()
    height = v[:, 1].max() - v[:, 1].min()
    span = v[:, 0].max() - v[:, 0].min()
    assert 0.95 < span / height < 1.1  # T-pose: arm span ~ height
    for side, sx in (("left", 1), ("right", -1)):
        chain = [J[f"{side}_shoulder"], J[f"{side}_elbow"], J[f"{side}_wrist"], J[f"{side}_middle1"],
                 J[f"{side}_middle2"], J[f"{side}_middle3"]]
        for a, b in zip(chain[:-1], chain[1:]):
            d = (j[b] - j[a]) / np.linalg.norm(j[b] - j[a])
            assert d[0] * sx > 0.97, (side, fmt.JOINT_NAMES[a], d)  # along +-x: straight and level
        for finger in ("index", "middle", "ring", "pinky"):
            ids = [J[f"{side}_{finger}{k}"] for k in (1, 2, 3)]
            d1, d2 = j[ids[1]] - j[ids[0]], j[ids[2]] - j[ids[1]]
            cos = d1 @ d2 / np.linalg.norm(d1) / np.linalg.norm(d2)
            assert cos > 0.999 and abs(d1[1]) / np.linalg.norm(d1) < 0.02  # straight, level
        # thumb at ~45 degrees between the fingers' direction and forward (+z)
        t = j[J[f"{side}_thumb3"]] - j[J[f"{side}_thumb1"]]
        ang = np.degrees(np.arctan2(t[2], t[0] * sx))
        assert 30 < ang < 60
        # index on the front (+z) side of pinky: with fingers along +-x, that is palms down
        assert j[J[f"{side}_index1"], 2] > j[J[f"{side}_pinky1"], 2]


def test_palms_down_and_finger_flexion_about_z_curls_into_the_palm(body64):
    rest = _pose(body64, poses.zero_pose())
    ids = fmt.SMPLX_EXTRA_VERTEX_IDS
    for side, s, zsign in (("left", "l", -1.0), ("right", "r", 1.0)):
        hand = body64.vertex_set(f"{side}_hand").numpy()
        wrist = rest.joints[0, J[f"{side}_wrist"]].numpy()
        for finger in fmt.FINGERS:
            tip_id = ids[f"{s}{finger}"]
            for k in (1, 2, 3):
                p = poses.zero_pose()
                if finger == "thumb":
                    p[J[f"{side}_thumb{k}"]] = poses.finger_flexion_axis(side, "thumb") * 0.6
                else:
                    p[J[f"{side}_{finger}{k}"]] = np.array([0, 0, zsign * 0.6])  # SMPL-X: about local z
                    assert np.allclose(poses.finger_flexion_axis(side, finger), [0, 0, zsign])
                out = _pose(body64, p)
                dy = out.vertices[0, tip_id, 1] - rest.vertices[0, tip_id, 1]
                assert dy < -0.005, (side, finger, k, float(dy))  # toward the palm = down
        # palm down: the palm-side vertices of the flat hand face -y on average
        normals = _vertex_normals(rest.vertices[0].numpy(), body64.faces.numpy())
        palm = hand[rest.vertices[0, hand, 1].numpy() < wrist[1] - 0.01]
        assert normals[palm, 1].mean() < -0.5


def _vertex_normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vn = np.zeros_like(v)
    for k in range(3):
        np.add.at(vn, f[:, k], n)
    return vn / (np.linalg.norm(vn, axis=1, keepdims=True) + 1e-12)


def test_fist_closes_every_fingertip_toward_the_palm(body64):
    rest, fist = _pose(body64, poses.zero_pose()), _pose(body64, poses.fists_pose())
    for side, s in (("left", "l"), ("right", "r")):
        for finger in ("index", "middle", "ring", "pinky"):
            tip = fmt.SMPLX_EXTRA_VERTEX_IDS[f"{s}{finger}"]
            base = J[f"{side}_{finger}1"]
            d_rest = (rest.vertices[0, tip] - rest.joints[0, base]).norm()
            d_fist = (fist.vertices[0, tip] - fist.joints[0, base]).norm()
            assert d_fist < 0.6 * d_rest, (side, finger)  # the finger folds back on itself
            assert fist.vertices[0, tip, 1] < fist.joints[0, base, 1]  # under the knuckle


def test_feet_flat_at_the_sole(body64):
    v = body64.v_template.numpy()
    floor = v[:, 1].min()
    for side, P in (("left", "L"), ("right", "R")):
        sole = body64.vertex_set(f"{side}_sole").numpy()
        heel = v[fmt.SMPLX_EXTRA_VERTEX_IDS[f"{P}Heel"]]
        ball = body64.J_template.numpy()[J[f"{side}_foot"]]
        assert heel[1] - floor < 0.01
        # the sole touches the floor both under the heel and under the ball of the foot
        near = sole[np.abs(v[sole, 2] - ball[2]) < 0.02]
        assert v[near, 1].min() - floor < 0.01
        assert v[sole, 2].max() - v[sole, 2].min() > 0.15  # a long contact patch, not a point


def test_mirror_symmetry(body64):
    v = body64.v_template.numpy()
    mirrored = v * np.array([-1, 1, 1])
    d, _ = cKDTree(v).query(mirrored)
    assert np.percentile(d, 99) < 0.003 and d.max() < 0.01
    j = body64.J_template.numpy()
    for i, name in enumerate(fmt.JOINT_NAMES):
        if name.startswith("left_"):
            r = J["right_" + name[5:]]
            assert np.abs(j[i] * [-1, 1, 1] - j[r]).max() < 0.002, name
        elif not name.startswith("right_"):
            assert abs(j[i, 0]) < 0.002, name


def test_extra_joints_land_where_named(body64):
    v = body64.v_template.numpy()
    j = body64.J_template.numpy()
    ids = fmt.SMPLX_EXTRA_VERTEX_IDS
    assert v[ids["leye"], 0] > 0 > v[ids["reye"], 0] and v[ids["leye"], 2] > j[J["head"], 2]
    assert abs(v[ids["leye"], 1] - j[J["left_eye_smplhf"], 1]) < 0.02
    assert v[ids["lear"], 0] > v[ids["leye"], 0] and v[ids["rear"], 0] < v[ids["reye"], 0]
    assert v[ids["nose"], 1] < v[ids["leye"], 1] and abs(v[ids["nose"], 0]) < 0.01
    for side, s in (("left", "l"), ("right", "r")):
        for finger in fmt.FINGERS:
            tip, last, first = v[ids[s + finger]], j[J[f"{side}_{finger}3"]], j[J[f"{side}_{finger}1"]]
            assert np.linalg.norm(tip - first) > np.linalg.norm(last - first) + 0.01, (side, finger)
            assert np.linalg.norm(tip - last) < 0.04
    for P in "LR":
        assert v[ids[f"{P}BigToe"], 2] > v[ids[f"{P}Heel"], 2] + 0.2
        assert abs(v[ids[f"{P}BigToe"], 0]) < abs(v[ids[f"{P}SmallToe"], 0])  # big toe on the inside


def test_betas_change_the_body_plausibly(body64):
    zero = poses.zero_pose()
    heights = []
    for b0 in (-2.0, 0.0, 2.0):
        b = torch.zeros(10, dtype=torch.float64)
        b[0] = b0
        v = _pose(body64, zero, b).vertices[0]
        heights.append(float(v[:, 1].max() - v[:, 1].min()))
    assert heights[0] < heights[1] < heights[2]
    assert heights[2] - heights[0] > 0.2 and heights[0] > 1.35 and heights[2] < 2.05
    base = _pose(body64, zero).vertices[0]
    for k in range(10):
        b = torch.zeros(10, dtype=torch.float64)
        b[k] = 2.0
        v = _pose(body64, zero, b).vertices[0]
        d = (v - base).norm(dim=-1)
        assert 0.003 < float(d.max()) < 0.35, k  # every beta does something, none explodes
        # feet stay on a common floor height within a few cm of each other (shape, not pose)
        assert abs(float(v[body64.vertex_set("left_sole"), 1].min() - v[body64.vertex_set("right_sole"), 1].min())) < 0.003


def test_vertex_sets_from_skin_weights(body64):
    v = body64.v_template.numpy()
    for side, sx in (("left", 1), ("right", -1)):
        hand = body64.vertex_set(f"{side}_hand").numpy()
        assert 800 < len(hand) < 3000
        assert (v[hand, 0] * sx > 0.6).all()
        sole = body64.vertex_set(f"{side}_sole").numpy()
        assert len(sole) > 50 and (v[sole, 1] < v[:, 1].min() + 0.016).all()
        assert (v[sole, 0] * sx > 0).all()
    assert len(np.intersect1d(body64.vertex_set("left_hand").numpy(), body64.vertex_set("right_hand").numpy())) == 0
