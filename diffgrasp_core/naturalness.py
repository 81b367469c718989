"""Does the body move like a person handling a thing? Metrics an animator checks by eye.

Inputs: a ``metrics.MotionGeometry`` with ``poses`` (T, 55, 3) axis-angle, at its fps; world
z-up. Definitions:
- reach_start_cm: when the object rests first (at least ``REST_FIRST_S`` before it needs a
  hand), the distance of the nearest hand vertex to its surface at the first frame (NaN when
  it does not rest first). A person starts from a stance and reaches: >= 10 cm.
- reach_peak_frac: in the reach of the first hand to touch (from when its wrist starts moving,
  10% of its peak speed, to its first contact), when the wrist is fastest, as a share of the
  reach (a bell-shaped, minimum-jerk reach peaks near 0.5; a hand that jumps at the end near 1).
- gaze_deg: median angle between the head's forward direction and the direction from the head
  to the object's centre over the frames a hand is near it (10 cm) or it moves.
- lean_back_deg: 95th percentile, over the frames a hand holds it, of the trunk's backward lean
  (the chest's up axis against vertical, in the pelvis's forward plane; + = backward).
- lean_side_deg: the same for the sideways lean, either side (in the pelvis's left-right plane).
- joint_out_of_range_pct / joint_excess_max_deg: body joints beyond ``body.joint_range``'s
  anatomical table (wrists by their own flexion/deviation/twist), share of (frame, joint) pairs
  and the largest excess.
- pops: frames where some body joint's angular acceleration exceeds ``POP_RAD_S2`` (a joint
  snapping to a new angle within a frame or two); ang_acc_p99 its 99th percentile (rad/s^2).
- elbow_flex_deg: median elbow flexion (0 = straight) of the hands in contact while the object
  is within 45 cm of the chest.
- mouth_cm: over the frames the object is brought to the mouth (its centre within
  ``MOUTH_NEAR_M`` of the lips and ``MOUTH_BAND_M`` of their height, not at an ear,
  ``away_from_ears``), the median distance from
  the lips to its rim (``rim_points``: its top as it stands at the first frame); NaN when it
  never is. The lips are a point from the eyes and the head's pose.
- pops_upper_body: the same, over the trunk, neck, head and arms only (a stepping knee bends
  faster than the standing data's threshold; walking legs are judged by the walking metrics);
- steps, stride_m, foot_skate_planted_mm_s, pelvis_travel_m: ``metrics.walking_metrics``.
"""
from __future__ import annotations

import numpy as np

from .body import smplx_format as fmt
from .metrics import LEG_JOINTS, MotionGeometry, need_hand_frames, walking_metrics

J = fmt.JOINT_INDEX
REST_FIRST_S = 0.3
NEAR_M = 0.10
POP_RAD_S2 = 50.0  # rad/s^2: 2.5x the largest in 100 ground-truth clips (19.6; docs/EVALUATION.md)
MOUTH_NEAR_M = 0.45  # m: the object's centre this near the lips and at their height: brought to the mouth
MOUTH_BAND_M = 0.15  # m: "at their height": the centre at most this far above or below the lips
RIM_BAND_M = 0.015  # m: a rim is the object's surface this near its top
EAR_OFFSETS = np.array([[0.075, 0.02, -0.01], [-0.075, 0.02, -0.01]])  # ears from the head joint, head frame (x left)
EAR_NEAR_M = 0.10  # m: an object's centre this near an ear is held to the ear, not the mouth
EAR_RAMP_M = 0.04
MOUTH_OFFSET = np.array([0.0, -0.065, 0.03])  # lips from the eyes' midpoint, head frame (y up, z forward)


def global_rotations(poses: np.ndarray) -> np.ndarray:
    """(T, J, 3) local axis-angle or (T, J, 3, 3) local rotations -> (T, J, 3, 3) world rotations."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, np.float64)
    T = len(poses)
    if poses.shape[-2:] == (3, 3):
        local = poses
    else:
        local = Rotation.from_rotvec(poses.reshape(-1, 3)).as_matrix().reshape(T, -1, 3, 3)
    glob = np.empty_like(local)
    for j, p in enumerate(fmt.PARENTS[:local.shape[1]]):
        glob[:, j] = local[:, j] if p < 0 else glob[:, p] @ local[:, j]
    return glob


def trunk_lean(glob: np.ndarray) -> np.ndarray:
    """(T,) degrees the chest leans back (+) or forward (-): its up axis against vertical, in the
    pelvis's forward plane; glob (T, >= 10, 3, 3) world rotations (``global_rotations``)."""
    up = glob[:, J["spine3"], :, 1]
    pf = glob[:, 0, :, 2].copy()
    pf[:, 2] = 0
    pf /= np.maximum(np.linalg.norm(pf, axis=-1, keepdims=True), 1e-9)
    return np.degrees(np.arctan2(-(up * pf).sum(-1), up[:, 2]))


def trunk_side_lean(glob: np.ndarray) -> np.ndarray:
    """(T,) degrees the chest leans to the body's left (+) or right (-): its up axis against
    vertical, in the pelvis's left-right plane; glob as ``trunk_lean``."""
    up = glob[:, J["spine3"], :, 1]
    pf = glob[:, 0, :, 2].copy()
    pf[:, 2] = 0
    pf /= np.maximum(np.linalg.norm(pf, axis=-1, keepdims=True), 1e-9)
    left = np.cross(np.array([0.0, 0.0, 1.0]), pf)
    return np.degrees(np.arctan2((up * left).sum(-1), up[:, 2]))


def rim_points(surface_points: np.ndarray, obj_rot0: np.ndarray) -> np.ndarray:
    """(N, 3) object-frame surface points -> those within ``RIM_BAND_M`` of the object's top as it
    stands at the first frame (``obj_rot0`` (3, 3), object to world): a cup's rim, where the
    lips meet it."""
    h = np.asarray(surface_points) @ np.asarray(obj_rot0)[2]
    return np.asarray(surface_points)[h >= h.max() - RIM_BAND_M]


def away_from_ears(centre: np.ndarray, joints: np.ndarray, glob: np.ndarray) -> np.ndarray:
    """(T,) 0..1: 0 where the object's centre is within ``EAR_NEAR_M`` of an ear (a phone held to
    it), 1 from ``EAR_RAMP_M`` farther: an object brought to the head elsewhere is at the mouth."""
    ears = joints[:, J["head"], None] + np.einsum("tij,ej->tei", glob[:, J["head"]], EAR_OFFSETS)
    d = np.linalg.norm(np.asarray(centre)[:, None] - ears, axis=-1).min(1)
    return np.clip((d - EAR_NEAR_M) / EAR_RAMP_M, 0.0, 1.0)


def mouth_points(joints: np.ndarray, glob: np.ndarray) -> np.ndarray:
    """(T, 3) a point on the lips."""
    eyes = joints[:, [J["left_eye_smplhf"], J["right_eye_smplhf"]]].mean(1)
    return eyes + glob[:, J["head"]] @ MOUTH_OFFSET


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-9)
    b = b / np.maximum(np.linalg.norm(b, axis=-1, keepdims=True), 1e-9)
    return np.degrees(np.arccos(np.clip((a * b).sum(-1), -1, 1)))


def _runs(mask: np.ndarray) -> int:
    return int((mask[1:] & ~mask[:-1]).sum() + (1 if len(mask) and mask[0] else 0))


def angular_acceleration(poses: np.ndarray, fps: float) -> np.ndarray:
    """(T-2, 22) magnitude of each body joint's (and the root's) local angular acceleration, rad/s^2."""
    from scipy.spatial.transform import Rotation

    T = len(poses)
    if T < 3:
        return np.zeros((0, 22))
    R = Rotation.from_rotvec(np.asarray(poses[:, :22], np.float64).reshape(-1, 3))
    R = R.as_matrix().reshape(T, 22, 3, 3)
    rel = np.einsum("tjki,tjkl->tjil", R[:-1], R[1:])  # R_t^T R_t+1
    w = Rotation.from_matrix(rel.reshape(-1, 3, 3)).as_rotvec().reshape(T - 1, 22, 3) * fps
    return np.linalg.norm(np.diff(w, axis=0), axis=-1) * fps


def naturalness_metrics(m: MotionGeometry) -> dict[str, float]:
    """See the module doc. Needs ``m.poses``."""
    from .body.joint_range import body_excess

    if m.poses is None:
        raise ValueError("naturalness_metrics needs the motion's poses (MotionGeometry.poses)")
    T, fps = len(m.joints), m.fps
    jts = m.joints
    glob = global_rotations(m.poses)
    sds = m.hand_sdf()
    hand_d = np.stack([d.min(1) for d in sds], 1)  # (T, 2) nearest hand vertex to the surface
    need = need_hand_frames(m.obj_rot, m.obj_transl)
    contact = hand_d < 0.01
    out: dict[str, float] = {}

    # reach-in from a stance
    first_need = int(np.argmax(need)) if need.any() else T
    rests_first = first_need >= REST_FIRST_S * fps
    out["reach_start_cm"] = float(hand_d[0].min() * 100) if rests_first else float("nan")
    out["reach_peak_frac"] = float("nan")
    if contact.any():
        fc = int(np.argmax(contact.any(1)))
        h = int(np.argmax(contact[fc]))
        if rests_first and fc >= 4:
            wid = J["left_wrist"] if h == 0 else J["right_wrist"]
            v = np.linalg.norm(np.diff(jts[:fc + 1, wid], axis=0), axis=-1)
            s0 = int(np.argmax(v > 0.1 * v.max()))  # the reach starts when the wrist starts moving
            out["reach_peak_frac"] = float((np.argmax(v) - s0 + 0.5) / max(len(v) - s0, 1))

    # gaze
    centre = m.obj_transl + m.obj_rot @ m.obj.centroid
    head = jts[:, J["head"]]
    fwd = glob[:, J["head"], :, 2]
    attend = (hand_d.min(1) < NEAR_M) | need
    ang = _angle(fwd, centre - head)
    out["gaze_deg"] = float(np.median(ang[attend])) if attend.any() else float("nan")

    # trunk lean while holding
    lean = trunk_lean(glob)
    holding = contact.any(1) & need
    out["lean_back_deg"] = float(np.percentile(lean[holding], 95)) if holding.any() else float("nan")
    side = np.abs(trunk_side_lean(glob))
    out["lean_side_deg"] = float(np.percentile(side[holding], 95)) if holding.any() else float("nan")

    # joint range
    ex = body_excess(m.poses)  # (T, 21 + 2)
    out["joint_out_of_range_pct"] = float((ex > 0).mean() * 100)
    out["joint_excess_max_deg"] = float(ex.max(initial=0.0))

    # pops
    acc = angular_acceleration(m.poses, fps)
    out["pops"] = float((acc.max(1) > POP_RAD_S2).sum()) if len(acc) else 0.0
    upper = np.setdiff1d(np.arange(acc.shape[1]) if len(acc) else np.arange(22), LEG_JOINTS)
    out["pops_upper_body"] = float((acc[:, upper].max(1) > POP_RAD_S2).sum()) if len(acc) else 0.0
    out["ang_acc_p99"] = float(np.percentile(acc, 99)) if len(acc) else 0.0

    # elbow flexion near the body
    flex = []
    chest = jts[:, J["spine3"]]
    near_body = np.linalg.norm((centre - chest)[:, :2], axis=-1) < 0.45
    for h, s in enumerate(("left", "right")):
        sh, el, wr = (jts[:, J[f"{s}_{k}"]] for k in ("shoulder", "elbow", "wrist"))
        f = 180.0 - _angle(sh - el, wr - el)
        sel = contact[:, h] & near_body & need
        flex.append(f[sel])
    flex = np.concatenate(flex)
    out["elbow_flex_deg"] = float(np.median(flex)) if len(flex) else float("nan")

    # mouth
    mouth = mouth_points(jts, glob)
    at = (np.linalg.norm(centre - mouth, axis=-1) < MOUTH_NEAR_M) & (np.abs(centre[:, 2] - mouth[:, 2]) < MOUTH_BAND_M) \
        & (away_from_ears(centre, jts, glob) > 0.5)
    out["mouth_cm"] = float("nan")
    if at.any():
        rim = rim_points(m.obj.surface_points, m.obj_rot[0])
        local = np.einsum("tji,tj->ti", m.obj_rot[at], mouth[at] - m.obj_transl[at])
        d = np.linalg.norm(local[:, None] - rim[None], axis=-1).min(1)
        out["mouth_cm"] = float(np.median(d) * 100)

    # steps and planted feet
    out.update(walking_metrics(jts, fps, feet=((J["left_ankle"], J["left_foot"]), (J["right_ankle"], J["right_foot"]))))
    return out


NATURAL_KEYS = ("reach_start_cm", "reach_peak_frac", "gaze_deg", "lean_back_deg", "lean_side_deg",
                "joint_out_of_range_pct", "joint_excess_max_deg", "pops", "pops_upper_body", "ang_acc_p99", "elbow_flex_deg", "mouth_cm", "steps",
                "foot_skate_planted_mm_s", "stride_m", "pelvis_travel_m")
