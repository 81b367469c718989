"""Posture after sampling: the trunk upright, and the head taking part.

``upright``: where the chest leans back more than ``MAX_BACK_DEG`` (behind vertical, in the
pelvis's forward plane), the three spine joints tilt it forward by the excess, shared equally,
about the pelvis's left-right axis; where it leans to one side more than ``MAX_SIDE_DEG`` (in
the pelvis's left-right plane), likewise back toward vertical about its forward axis; run before the grasp lock's arm solve, so held hands still
reach their grasps (``grasp_lock.lock_result``).

``mouth.to_mouth`` (its own module): where the held object is brought to the lips, the spine,
neck and head meet its rim.

``look_at`` / ``look_pass``: the neck and head turn so the face points at the object while a
hand reaches for it or handles it (not while it is at the mouth).

``plant_feet`` / ``plant_pass``: a foot that stands (its ankle within ``PLANT_M`` of its lowest
height and slower than ``PLANT_SPEED``) stays where it stands: over each such run the ankle is
held at the run's middle position and the foot at its middle rotation, the leg reaching it by
two-bone IK (the knee bends about its hinge, the hip swings the leg), blended in and out over
``PLANT_RAMP`` frames. Only the hips, knees and ankles move (the pelvis does not).

Where to look: frames where the object moves or is held in the air, or a hand is within
``NEAR_M`` of it, widened ``LEAD_S`` earlier (gaze leads the hand) and ``TRAIL_S`` later; the
weight ramps in and out over ``RAMP_S`` (no snap). How: per frame, the minimal rotation taking
the head's forward direction toward the object's centre, less ``FREE_DEG`` (the eyes cover
that), scaled by the weight, shared by the neck (60%) and the head (40%), each kept within its
anatomical range (``body.joint_range``). Only the neck and head (and so the jaw and eyes) move:
no hand moves, no contact changes.
"""
from __future__ import annotations

import numpy as np
import torch

from .body import smplx_format as fmt
from .body.joint_range import BODY_LIMITS_DEG

J = fmt.JOINT_INDEX
MAX_BACK_DEG = 4.0
MAX_SIDE_DEG = 10.0  # a sideways lean the lock still adds where a held hand needs it (``grasp_lock.lean``)
SPINE = (J["spine1"], J["spine2"], J["spine3"])
NEAR_M = 0.12
LEAD_S = 0.35
TRAIL_S = 0.3
RAMP_S = 0.35
FREE_DEG = 12.0
SHARE = {"neck": 0.6, "head": 0.4}
PLANT_M = 0.015  # ankle height above its lowest that still stands
PLANT_SPEED = 0.3  # m/s: an ankle moving faster is stepping, not standing
PLANT_MIN = 3  # frames: a shorter stand is not held
PLANT_RAMP = 3  # frames of blend into and out of a held stand
LEGS = {"left": (J["left_hip"], J["left_knee"], J["left_ankle"], J["left_foot"]),
        "right": (J["right_hip"], J["right_knee"], J["right_ankle"], J["right_foot"])}


def attention_weights(need: np.ndarray, hand_dist: np.ndarray, fps: float) -> np.ndarray:
    """(T,) 0..1: how firmly the head looks at the object in each frame (see module doc);
    need (T,) bool frames that need a hand, hand_dist (T,) the nearest hand's distance (m)."""
    T = len(need)
    on = np.asarray(need, bool) | (np.asarray(hand_dist) < NEAR_M)
    if not on.any():
        return np.zeros(T)
    lead, trail = int(round(LEAD_S * fps)), int(round(TRAIL_S * fps))
    idx = np.flatnonzero(on)
    wide = np.zeros(T, bool)
    for a in idx:
        wide[max(0, a - lead):min(T, a + trail + 1)] = True
    k = max(1, int(round(RAMP_S * fps)))
    ker = np.ones(k) / k
    w = np.convolve(np.pad(wide.astype(float), (k, k), mode="edge"), ker, mode="same")[k:-k]
    return np.clip(w, 0.0, 1.0)


def _rodrigues(axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    """(T, 3) unit axes, (T,) angles -> (T, 3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis * ang[:, None]).as_matrix()


def _clamp_local(R: np.ndarray, name: str) -> np.ndarray:
    """(T, 3, 3) local rotations of joint ``name`` kept within its Euler-angle range."""
    from scipy.spatial.transform import Rotation

    lim = np.radians(np.array(BODY_LIMITS_DEG[name], float))
    e = Rotation.from_matrix(R).as_euler("XYZ")
    return Rotation.from_euler("XYZ", np.clip(e, lim[:, 0], lim[:, 1])).as_matrix()


def look_at(body, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, target: np.ndarray,
            weight: np.ndarray) -> torch.Tensor:
    """rotmats (T, 55, 3, 3) local (joint 0 in the world), transl (T, 3); target (T, 3) world
    points; weight (T,) 0..1 -> new rotmats with the neck and head turned toward the target."""
    weight = np.asarray(weight, float)
    if not (weight > 0).any():
        return rotmats
    out = rotmats.clone()
    with torch.no_grad():
        rest = body.rest_joints(torch.as_tensor(betas, dtype=rotmats.dtype).reshape(1, -1))[0]
        jts, A = body.forward_kinematics(rotmats[:, :22], rest[None, :22].expand(len(rotmats), -1, -1))
    G = A[:, :, :3, :3].double().numpy()  # (T, 22, 3, 3) world rotations
    head_pos = jts[:, J["head"]].double().numpy() + transl.double().numpy()
    fwd = G[:, J["head"], :, 2]
    d = np.asarray(target, float) - head_pos
    d /= np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-9)
    axis = np.cross(fwd, d)
    s = np.linalg.norm(axis, axis=-1)
    ang = np.arctan2(s, (fwd * d).sum(-1))
    axis = axis / np.maximum(s, 1e-9)[:, None]
    turn = np.maximum(ang - np.radians(FREE_DEG), 0.0) * weight  # (T,) the swing, world frame
    S_neck = _rodrigues(axis, SHARE["neck"] * turn)
    S_all = _rodrigues(axis, turn)
    P = G[:, J["spine3"]]
    N = np.einsum("tij,tjk->tik", S_neck, G[:, J["neck"]])
    neck = _clamp_local(np.einsum("tji,tjk->tik", P, N), "neck")
    N = np.einsum("tij,tjk->tik", P, neck)
    H = np.einsum("tij,tjk->tik", S_all, G[:, J["head"]])
    head = _clamp_local(np.einsum("tji,tjk->tik", N, H), "head")
    out[:, J["neck"]] = torch.as_tensor(neck, dtype=rotmats.dtype)
    out[:, J["head"]] = torch.as_tensor(head, dtype=rotmats.dtype)
    return out


def look_pass(scene, res, cancel=None) -> None:
    """Turn every candidate's head toward the object (``sampling.SampleResult``, 15 Hz, in place)."""
    from .guidance import check_cancel
    from .metrics import need_hand_frames
    from .mouth import mouth_weights

    R = scene.obj_rot.double().numpy()
    t = scene.obj_transl.double().numpy()
    need = need_hand_frames(R, t)
    centre = t + R @ np.asarray(scene.geom.centroid, float)
    for i in range(res.rotmats.shape[0]):
        check_cancel(cancel)
        weight = attention_weights(need, wrist_distance(scene, res, i), 15.0)
        # where it is at the mouth the head has met it (``to_mouth``): no turn to its centre there
        weight = weight * (1 - mouth_weights(scene.body, scene.betas, res.rotmats[i], res.transl[i], centre, 15.0))
        res.rotmats[i] = look_at(scene.body, scene.betas, res.rotmats[i], res.transl[i], centre, weight)


def wrist_distance(scene, res, i: int) -> np.ndarray:
    """(T,) the nearer wrist's distance from the object's surface (grid SDF, m) of candidate i."""
    R = scene.obj_rot.double().numpy()
    t = scene.obj_transl.double().numpy()
    rest = scene.body.rest_joints(scene.betas.reshape(1, -1).to(res.rotmats.dtype))[0]
    with torch.no_grad():
        jts, _ = scene.body.forward_kinematics(res.rotmats[i, :, :22], rest[None, :22].expand(scene.frames, -1, -1))
    w = (jts[:, [J["left_wrist"], J["right_wrist"]]] + res.transl[i][:, None]).double().numpy()  # (T, 2, 3)
    local = np.einsum("tji,tkj->tki", R, w - t[:, None])
    return scene.sdf.query(torch.as_tensor(local.reshape(-1, 3), dtype=torch.float32)).numpy().reshape(-1, 2).min(1)


def start_distance(scene, res, i: int) -> float:
    """The nearest hand vertex's distance from the object's surface at the first frame (grid SDF,
    m) of candidate i: what the eye sees, and ``naturalness`` reads as reach_start_cm."""
    ids = torch.cat([scene.body.vertex_set("left_hand"), scene.body.vertex_set("right_hand")])
    dt = scene.body.v_template.dtype
    with torch.no_grad():
        v = scene.body(res.rotmats[i, :1].to(dt), scene.betas.reshape(1, -1).to(dt), res.transl[i, :1].to(dt),
                       vertices=ids).vertices[0]
    local = (v.double() - scene.obj_transl[0].double()) @ scene.obj_rot[0].double()
    return float(scene.sdf.query(local.float()).min())


def reach_pass(scene, res, cancel=None) -> None:
    """``reach_in`` for every candidate (``sampling.SampleResult``, 15 Hz, in place); the frame
    each one's hands arrive in ``res.reached`` (0: no reach), before which the grasp lock holds
    neither hand."""
    from .guidance import check_cancel
    from .metrics import need_hand_frames

    need = need_hand_frames(scene.obj_rot.double().numpy(), scene.obj_transl.double().numpy())
    reached = []
    for i in range(res.rotmats.shape[0]):
        check_cancel(cancel)
        res.rotmats[i], end = reach_in(res.rotmats[i], need, start_distance(scene, res, i), 15.0)
        reached.append(end)
    res.reached = reached


def upright(rotmats: torch.Tensor, max_back_deg: float = MAX_BACK_DEG, max_side_deg: float = MAX_SIDE_DEG
            ) -> tuple[torch.Tensor, int]:
    """rotmats (T, 55, 3, 3) local (joint 0 in the world) -> (rotmats with no backward lean beyond
    ``max_back_deg`` and no sideways lean beyond ``max_side_deg``, the number of frames changed)."""
    from .naturalness import global_rotations, trunk_lean, trunk_side_lean

    R = rotmats.double().numpy().copy()
    pf = R[:, 0, :, 2].copy()
    pf[:, 2] = 0
    pf /= np.maximum(np.linalg.norm(pf, axis=-1, keepdims=True), 1e-9)
    lateral = np.cross(np.array([0.0, 0.0, 1.0]), pf)  # the pelvis's left; a positive turn about it tilts forward
    back = np.radians(np.maximum(trunk_lean(global_rotations(R[:, :22])) - max_back_deg, 0.0))
    _tilt_spine(R, lateral, back)
    side = trunk_side_lean(global_rotations(R[:, :22]))  # + = to the left; a positive turn about pf tilts right
    side = np.radians(np.sign(side) * np.maximum(np.abs(side) - max_side_deg, 0.0))
    _tilt_spine(R, pf, side)
    changed = (back > 0) | (side != 0)
    if not changed.any():
        return rotmats, 0
    out = rotmats.clone()
    sel = torch.as_tensor(changed)
    for j in SPINE:  # only the frames that lean change
        out[sel, j] = torch.as_tensor(R[changed, j], dtype=rotmats.dtype)
    return out, int(changed.sum())


def _tilt_spine(R: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> None:
    """Turn the chest by ``angle`` (T,) about the world ``axis`` (T, 3), shared equally by the
    three spine joints (each about its parent as already tilted by the joints below); in place."""
    from .naturalness import global_rotations

    if not (angle != 0).any():
        return
    step = _rodrigues(axis, angle / len(SPINE))  # world frame
    for j in SPINE:
        Gp = global_rotations(R[:, :j + 1])[:, fmt.PARENTS[j]]
        R[:, j] = np.einsum("tji,tjk,tkl,tlm->tim", Gp, step, Gp, R[:, j])


ARM_JOINTS = tuple(J[f"{s}_{k}"] for s in ("left", "right") for k in ("collar", "shoulder", "elbow", "wrist"))
REACH_S = 0.8  # a reach from the stance takes this long
START_NEAR_M = 0.10  # a hand this near the object at the first frame did not reach for it (``naturalness``' bar)
MIN_REACH_S = 0.35  # a quick reach; a rest shorter than this and ARRIVE_MIN_S leaves no time to reach
ARRIVE_S = 0.2  # the hands arrive this long before the object moves ...
ARRIVE_MIN_S = 0.1  # ... or, after a short rest, as little as this


def reach_in(rotmats: torch.Tensor, need: np.ndarray, start_dist: float, fps: float) -> tuple[torch.Tensor, int]:
    """A person starts from a stance and reaches. rotmats (T, 55, 3, 3); need (T,) frames that
    need a hand; start_dist the nearest hand vertex's distance from the object at the first frame
    (m, ``start_distance``). When a hand is already within ``START_NEAR_M`` of it and the object rests for at
    least ``MIN_REACH_S`` + ``ARRIVE_MIN_S`` first, the arms start in the relaxed stance
    (``data.ik.stance_pose``) and turn (``reach_from_stance``) into the sampled arms, which they
    meet ``ARRIVE_S`` (after a short rest down to ``ARRIVE_MIN_S``) before the object moves. Returns (rotmats, the frame they meet: 0 where nothing
    changes)."""
    if not need.any() or start_dist >= START_NEAR_M:
        return rotmats, 0
    rest = int(np.argmax(need))  # frames the object rests first
    # the hand arrives 0.2 s before the object moves; after a short rest as little as 0.1 s before
    lead = int(round(np.clip(rest / fps - MIN_REACH_S, ARRIVE_MIN_S, ARRIVE_S) * fps))
    end = rest - lead
    if end < int(round(MIN_REACH_S * fps)):
        return rotmats, 0
    return reach_from_stance(rotmats, end, fps), int(end)


def reach_from_stance(rotmats: torch.Tensor, end: int, fps: float) -> torch.Tensor:
    """The arms (``ARM_JOINTS``) and the spine in frames 0..end-1 replaced by a minimum-jerk turn
    of each joint's rotation from the relaxed stance (``data.ik.stance_pose``: the spine upright;
    held until the turn starts, at most ``REACH_S`` before ``end``) to its rotation at frame
    ``end``: the trunk leans in with the reach; nothing else changes. Run again after the grasp
    lock (``grasp_lock.lock_result``), the reach ends on the grip itself."""
    from .data.ik import stance_pose
    from .rotations import axis_angle_to_matrix

    start = max(0, end - int(round(REACH_S * fps)))
    stance = axis_angle_to_matrix(stance_pose("sides"))  # (21, 3, 3), joints 1..21
    out = rotmats.clone()
    u = np.clip((np.arange(end) - start) / max(end - start, 1), 0, 1)
    w = torch.as_tensor(u ** 3 * (10 - 15 * u + 6 * u ** 2))
    for j in ARM_JOINTS + SPINE:  # the trunk leans in with the reach, from upright
        q0 = _quats_of(stance[j - 1].expand(end, 3, 3))
        q1 = _quats_of(rotmats[end, j].expand(end, 3, 3))
        if (q1[0] * q0[0]).sum() < 0:
            q1 = -q1
        out[:end, j] = _slerp_rot(q0, q1, w).to(rotmats.dtype)
    return out


def _quats_of(R: torch.Tensor) -> torch.Tensor:
    from .rotations import matrix_to_quaternion

    return matrix_to_quaternion(R.double())


def _slerp_rot(q0: torch.Tensor, q1: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """(N, 4), (N, 4), (N,) -> (N, 3, 3): per-row slerp from q0 to q1 as signed."""
    from .rotations import quaternion_to_matrix

    d = (q0 * q1).sum(-1, keepdim=True).clamp(-1.0, 1.0)  # signs chosen by the caller
    th = torch.acos(d)
    s = torch.sin(th)
    w = w.double()[:, None]
    small = s < 1e-6
    a = torch.where(small, 1 - w, torch.sin((1 - w) * th) / s.clamp_min(1e-12))
    b = torch.where(small, w, torch.sin(w * th) / s.clamp_min(1e-12))
    return quaternion_to_matrix(a * q0 + b * q1)


def stand_runs(z: np.ndarray, xy: np.ndarray, fps: float) -> list[tuple[int, int]]:
    """[(first, last)] frames where a foot stands: ankle height within PLANT_M of its lowest, and
    its horizontal speed under PLANT_SPEED, for at least PLANT_MIN frames."""
    T = len(z)
    speed = np.zeros(T)
    if T > 1:
        v = np.linalg.norm(np.diff(xy, axis=0), axis=-1) * fps
        speed[1:] = v
        speed[:-1] = np.maximum(speed[:-1], v)
    ok = (z < z.min() + PLANT_M) & (speed < PLANT_SPEED)
    runs, t = [], 0
    while t < T:
        if ok[t]:
            e = t
            while e + 1 < T and ok[e + 1]:
                e += 1
            if e - t + 1 >= PLANT_MIN:
                runs.append((t, e))
            t = e + 1
        else:
            t += 1
    return runs


def plant_feet(body, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, fps: float
               ) -> tuple[torch.Tensor, dict]:
    """rotmats (T, 55, 3, 3) with standing feet held still (module doc). Returns rotmats and
    {"planted_frames": [left, right]}."""
    from .rotations import matrix_to_quaternion, quaternion_to_matrix, slerp

    dt = torch.float64
    rm = rotmats.to(dt).clone()
    T = rm.shape[0]
    bdt = body.v_template.dtype
    with torch.no_grad():
        out = body(rm.to(bdt), betas.reshape(1, -1).to(bdt), transl.to(bdt))
    G = out.transforms[..., :3, :3].to(dt)
    P = out.joints.to(dt)
    rest = body.rest_joints(betas.reshape(1, -1).to(bdt))[0].to(dt)
    report = {"planted_frames": [0, 0]}
    for k, (side, (hip, knee, ankle, _)) in enumerate(LEGS.items()):
        runs = stand_runs(P[:, ankle, 2].numpy(), P[:, ankle, :2].numpy(), fps)
        if not runs:
            continue
        w = np.zeros(T)
        goal_p = P[:, ankle].clone()
        goal_q = matrix_to_quaternion(G[:, ankle])
        for a, b in runs:
            m = (a + b) // 2
            lo, hi = max(0, a - PLANT_RAMP), min(T - 1, b + PLANT_RAMP)
            for t in range(lo, hi + 1):
                wt = 1.0 if a <= t <= b else 1.0 - (a - t if t < a else t - b) / (PLANT_RAMP + 1)
                if wt > w[t]:
                    w[t] = wt
                    goal_p[t] = P[t, ankle] + wt * (P[m, ankle] - P[t, ankle])
                    q0, q1 = matrix_to_quaternion(G[t, ankle]), matrix_to_quaternion(G[m, ankle])
                    q1 = torch.where((q0 * q1).sum() < 0, -q1, q1)
                    goal_q[t] = slerp(q0[None], q1[None], torch.tensor([[wt]], dtype=dt))[0]
        f = torch.as_tensor(np.flatnonzero(w > 0))
        report["planted_frames"][k] = int((w >= 1).sum())
        leg_ik(rm, G, P, rest, side, f, goal_p[f], quaternion_to_matrix(goal_q[f]))
    return rm.to(rotmats.dtype), report


def leg_ik(rm: torch.Tensor, G: torch.Tensor, P: torch.Tensor, rest: torch.Tensor, side: str, f: torch.Tensor,
           target: torch.Tensor, ankle_R: torch.Tensor) -> None:
    """Two-bone leg IK on frames ``f``, in place on local rotations ``rm`` (T, 55, 3, 3): the
    knee bends about its hinge (the thigh's x axis) so the hip-ankle distance matches, the hip
    swings the leg so the ankle lands on ``target`` (F, 3), the ankle turns to the global
    rotation ``ankle_R`` (F, 3, 3). ``G``/``P`` are the forward kinematics' global rotations and
    joint positions of ``rm`` (T, 55, ...); ``rest`` the rest joints. The pelvis does not move;
    a target beyond the straight leg is reached as far as it goes."""
    from .rotations import axis_angle_to_matrix, rot_between

    hip, knee, ankle, _ = LEGS[side]
    straight = float((rest[ankle] - rest[hip]).norm())  # hip-ankle distance with the knee at 0: no further
    Gp, Gh, Gk = G[f, J["pelvis"]], G[f, hip], G[f, knee]
    Ph, Pk, Pa = P[f, hip], P[f, knee], P[f, ankle]
    v, u = Ph - Pk, Pa - Pk
    la, lb = v.norm(dim=-1), u.norm(dim=-1)
    d = (target - Ph).norm(dim=-1).clamp(min=(la - lb).abs() + 1e-5,
                                         max=(la + lb).clamp(max=straight) * (1 - 1e-5))
    ang0 = torch.acos(((v * u).sum(-1) / (la * lb)).clamp(-1, 1))
    ang1 = torch.acos(((la ** 2 + lb ** 2 - d ** 2) / (2 * la * lb)).clamp(-1, 1))
    axis = Gh[:, :, 0]  # the knee's hinge: + bends the shin back
    Rb = axis_angle_to_matrix(axis * (ang0 - ang1)[:, None])
    Gk1 = Rb @ Gk
    Pa1 = Pk + torch.einsum("tij,tj->ti", Rb, u)
    Rs = rot_between(Pa1 - Ph, target - Ph)  # the hip swings the leg onto the target
    Gh2, Gk2 = Rs @ Gh, Rs @ Gk1
    rm[f, hip] = Gp.transpose(1, 2) @ Gh2
    rm[f, knee] = Gh2.transpose(1, 2) @ Gk2
    rm[f, ankle] = Gk2.transpose(1, 2) @ ankle_R.to(rm.dtype)


def plant_pass(scene, res, cancel=None) -> None:
    """``plant_feet`` for every candidate (``sampling.SampleResult``, 15 Hz, in place)."""
    from .guidance import check_cancel

    for i in range(res.rotmats.shape[0]):
        check_cancel(cancel)
        res.rotmats[i], _ = plant_feet(scene.body, scene.betas, res.rotmats[i], res.transl[i], 15.0)
