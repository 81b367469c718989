"""The walking body: a world motion carried along a ``locomotion.CarrierPath`` made to walk it.

``walk_legs`` replaces the legs by walking ones: each foot of the plan's footsteps planted flat
where it lands and still until it lifts, the swing lifted clear of the floor (a min-jerk move,
lifted by sin^2), by the posture step's two-bone leg IK (``posture.leg_ik``).

``walk_upper`` then, while the feet step (blended in and out over ``locomotion.BLEND_S``):
- an arm whose hand is free (its wrist farther than ``FREE_M`` from the object's surface, over
  ``FREE_RAMP_M`` more fully) swings against the legs: the shoulder turns about the body's
  left-right axis by ``SWING_GAIN`` times the fore-aft offset of the other foot from its own
  (forward as the opposite foot leads), at most ``SWING_MAX``, and the elbow bends by
  ``ELBOW_BEND`` (a walking arm is not straight);
- the head looks where the body goes: at a point ``LOOK_AHEAD_M`` ahead of the pelvis on its
  heading and ``LOOK_HEIGHT_M`` above the floor, turning in the last ``PUT_DOWN_S`` of a walk to
  where the object will be put down (its place at the walk's end); ``posture.look_at`` turns the
  neck and head from where they look (at the object) within their ranges.
The hands that hold keep their poses (only a free arm moves), so every hold is kept.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .locomotion import BLEND_S, LIFT_M, CarrierPath, _smoothstep, foot_places

FREE_M = 0.10  # m: a wrist farther than this from the object's surface is free to swing
FREE_RAMP_M = 0.08  # m: ... fully free this much farther
SWING_GAIN = 0.7  # rad of shoulder swing per metre of the feet's fore-aft offset (about 20 degrees at 0.5 m steps)
SWING_MAX = 0.45  # rad
ELBOW_BEND = 0.35  # rad: the free elbow's extra bend while walking
LOOK_AHEAD_M = 2.5  # m: the head looks at the floor this far ahead while walking ...
LOOK_HEIGHT_M = 0.4  # m: ... at this height (about 20 degrees below the horizon)
PUT_DOWN_S = 1.0  # s: before a walk ends the head turns to where the object is put down
SMOOTH_S = 0.15  # s: the free weights' smoothing
ARMS = {"left": ("left_collar", "left_shoulder", "left_elbow", "left_wrist"),
        "right": ("right_collar", "right_shoulder", "right_elbow", "right_wrist")}


def walk_legs(body, betas: np.ndarray, poses: np.ndarray, trans: np.ndarray, path: CarrierPath,
              times: np.ndarray) -> tuple[np.ndarray, dict]:
    """The legs of a world motion (poses (T, 55, 3) axis-angle, trans (T, 3) at ``times``, from
    ``CarrierPath.body_to_world``) walk the path's steps: each foot lands flat where its standing
    place (the sampler's own standing ankle, carried along the path) is at the step's aim, stays
    there until it lifts, and swings between, lifted up to LIFT_M; the hips, knees and ankles by
    ``posture.leg_ik``, the pelvis as it is, the legs untouched before the first step and after
    the last landing. Returns (poses, {"steps": n, "stride_m": mean length of a foot's move})."""
    from .posture import LEGS, leg_ik
    from .rotations import matrix_to_axis_angle, matrix_to_quaternion, quaternion_to_matrix, slerp

    T = len(times)
    if not path.steps or T < 2:
        return poses, {"steps": 0, "stride_m": 0.0}
    rm, G, P = _posed(body, betas, poses, trans)
    rest = body.rest_joints(torch.as_tensor(betas, dtype=body.v_template.dtype).reshape(1, -1))[0].double()
    ankles = [LEGS[s][2] for s in LEGS]
    # the sampler's standing feet in the carrier frame, then where they stand without the drop
    Rd, od = path.frame(times, with_drop=True)
    R0, o0 = path.frame(times, with_drop=False)
    Rt = np.transpose(Rd, (0, 2, 1))
    feet_w = P[:, ankles].numpy()
    feet_c = np.einsum("tij,tfj->tfi", Rt, feet_w - od[:, None])
    places = np.einsum("tij,tfj->tfi", R0, feet_c) + o0[:, None]
    if path.stance is not None:  # mid-walk the feet land under the hips; at a walk's ends where the sampler's stand
        nominal = foot_places(path, path.stance, times)
        nominal[..., 2] = places[..., 2]
        w = np.zeros(T)
        for ta, tb in path.stretches:
            w = np.maximum(w, np.clip(np.minimum(times - ta, tb - times) / BLEND_S, 0, 1))
        places = places + _smoothstep(w)[:, None, None] * (nominal - places)
    rots = G[:, ankles].numpy()  # the drop is a translation: rotations are the world ones
    goal_p, goal_R = places.copy(), rots.copy()
    active = np.zeros((T, 2), bool)

    def idx(x):
        return int(np.clip(np.searchsorted(times, x), 0, T - 1))

    strides = []
    bounds = [ta for ta, _ in path.stretches[1:]] + [math.inf]
    for (ta, tb), nxt in zip(path.stretches, bounds):
        for f in (0, 1):
            steps = sorted((s for s in path.steps if s.foot == f and ta <= s.lift < nxt), key=lambda s: s.lift)
            # from the stretch's start each foot stands where it is until it lifts, then lands
            i_cur = idx(ta)
            start = i_cur
            p_cur, R_cur = places[i_cur, f].copy(), rots[i_cur, f].copy()
            for s in steps:
                j0, j1 = idx(s.lift), idx(s.land)
                goal_p[i_cur:j0, f], goal_R[i_cur:j0, f] = p_cur, R_cur
                ia = idx(s.aim)
                p_new, R_new = places[ia, f].copy(), rots[ia, f].copy()
                if j1 > j0:
                    tau = (times[j0:j1] - s.lift) / max(s.land - s.lift, 1e-6)
                    w = _smoothstep(tau)
                    dist = float(np.linalg.norm((p_new - p_cur)[:2]))
                    goal_p[j0:j1, f] = p_cur + w[:, None] * (p_new - p_cur)
                    goal_p[j0:j1, f, 2] += min(LIFT_M, 0.03 + 0.5 * dist) * np.sin(np.pi * tau) ** 2
                    q0 = matrix_to_quaternion(torch.as_tensor(R_cur)[None]).expand(j1 - j0, 4)
                    q1 = matrix_to_quaternion(torch.as_tensor(R_new)[None]).expand(j1 - j0, 4)
                    q1 = torch.where((q0 * q1).sum(-1, keepdim=True) < 0, -q1, q1)
                    goal_R[j0:j1, f] = quaternion_to_matrix(slerp(q0, q1, torch.as_tensor(w)[:, None])).numpy()
                strides.append(float(np.linalg.norm((p_new - p_cur)[:2])))
                p_cur, R_cur, i_cur = p_new, R_new, j1
            # stand on the last landing until the sampler's own foot is back under it
            end = min(T, idx(nxt) if nxt < math.inf else T)
            for i in range(max(i_cur, idx(tb)), end):
                if np.linalg.norm(places[i, f] - p_cur) <= 0.01:
                    end = i
                    break
            goal_p[i_cur:end, f], goal_R[i_cur:end, f] = p_cur, R_cur
            active[start:end, f] = True
    for f, side in enumerate(LEGS):
        sel = np.flatnonzero(active[:, f])
        if len(sel):
            leg_ik(rm, G, P, rest, side, torch.as_tensor(sel), torch.as_tensor(goal_p[sel, f]),
                   torch.as_tensor(goal_R[sel, f]))
    poses = poses.copy()
    poses[:] = matrix_to_axis_angle(rm).numpy()
    return poses, {"steps": len(path.steps), "stride_m": float(np.mean(strides)) if strides else 0.0}


def walking_weight(path: CarrierPath, times: np.ndarray) -> np.ndarray:
    """(T,) 0..1: how fully the body walks at ``times`` (1 inside a stepping stretch, eased in and
    out over BLEND_S at its ends)."""
    w = np.zeros(len(times))
    for ta, tb in path.stretches:
        w = np.maximum(w, np.clip(np.minimum(times - ta, tb - times) / BLEND_S, 0, 1))
    return _smoothstep(w)


def walk_upper(body, betas: np.ndarray, poses: np.ndarray, trans: np.ndarray, path: CarrierPath,
               times: np.ndarray, obj_rot: np.ndarray, obj_transl: np.ndarray, sdf) -> tuple[np.ndarray, dict]:
    """Free arms swing and the head looks ahead while the feet step (module doc). poses (T, 55, 3)
    axis-angle and trans (T, 3) of the world motion after ``walk_legs``; the object's world poses
    (T, 3, 3), (T, 3) at ``times`` and its SDF (object frame). Returns (poses, {"swing_deg":
    [left, right] largest shoulder swing, "look_ahead_frames": frames looking ahead})."""
    from .body import smplx_format as fmt
    from .posture import _rodrigues, look_at
    from .rotations import matrix_to_axis_angle

    J = fmt.JOINT_INDEX
    T = len(times)
    report = {"swing_deg": [0.0, 0.0], "look_ahead_frames": 0}
    ww = walking_weight(path, times)
    if T < 2 or not (ww > 0).any():
        return poses, report
    rm, G, P = _posed(body, betas, poses, trans)
    G, P = G.numpy(), P.numpy()
    bdt = body.v_template.dtype
    fps = 1.0 / max(float(np.median(np.diff(times))), 1e-6)
    _, heading, _ = path.sample(times)
    fwd = np.stack([np.cos(heading), np.sin(heading), np.zeros(T)], 1)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    lead = ((P[:, J["right_ankle"]] - P[:, J["left_ankle"]]) * fwd).sum(1)  # > 0: the right foot leads
    from scipy.ndimage import gaussian_filter1d

    rm_np = rm.numpy().copy()
    for k, (side, names) in enumerate(ARMS.items()):
        collar, shoulder, elbow, wrist = (J[n] for n in names)
        loc = np.einsum("tji,tj->ti", obj_rot, P[:, wrist] - obj_transl)
        with torch.no_grad():
            d = sdf.query(torch.as_tensor(loc, dtype=sdf.lo.dtype)[:, None])[:, 0].double().numpy()
        free = np.clip((d - FREE_M) / FREE_RAMP_M, 0, 1)
        free = np.clip(gaussian_filter1d(free, SMOOTH_S * fps, mode="nearest"), 0, 1) * ww
        if not (free > 1e-3).any():
            continue
        # the arm swings forward as the opposite foot leads
        theta = np.clip(SWING_GAIN * (lead if side == "left" else -lead), -SWING_MAX, SWING_MAX) * free
        S = _rodrigues(right, theta)
        Gs = np.einsum("tij,tjk->tik", S, G[:, shoulder])
        rm_np[:, shoulder] = np.einsum("tji,tjk->tik", G[:, collar], Gs)
        bend = (-1.0 if side == "left" else 1.0) * ELBOW_BEND * free  # the elbow flexes about its y (left -, right +)
        rm_np[:, elbow] = np.einsum("tij,tjk->tik", _rodrigues(np.tile([0.0, 1.0, 0.0], (T, 1)), bend), rm_np[:, elbow])
        report["swing_deg"][k] = float(np.degrees(np.abs(theta).max()))
    # the head: ahead along the heading, then at the put-down place
    target = np.c_[P[:, 0, :2] + LOOK_AHEAD_M * fwd[:, :2], np.full(T, LOOK_HEIGHT_M)]
    for ta, tb in path.stretches:
        i = int(np.clip(np.searchsorted(times, tb), 0, T - 1))
        u = _smoothstep((times - (tb - PUT_DOWN_S)) / PUT_DOWN_S)[:, None]
        sel = (times >= ta) & (times <= tb + BLEND_S)
        target[sel] = ((1 - u) * target + u * obj_transl[i])[sel]
    looked = look_at(body, betas, torch.as_tensor(rm_np, dtype=bdt), torch.as_tensor(trans, dtype=bdt), target, ww)
    for j in (J["neck"], J["head"]):  # only these turn: the rest keeps its double precision
        rm_np[:, j] = looked[:, j].double().numpy()
    report["look_ahead_frames"] = int((ww >= 0.99).sum())
    poses = poses.copy()
    poses[:] = matrix_to_axis_angle(torch.as_tensor(rm_np)).numpy()
    return poses, report


def _posed(body, betas, poses: np.ndarray, trans: np.ndarray):
    """(local rotations (T, 55, 3, 3), world rotations (T, 55, 3, 3), joints (T, 55, 3)), float64
    tensors, of a motion given as axis-angle poses (T, 55, 3) and trans (T, 3)."""
    from .rotations import axis_angle_to_matrix

    rm = axis_angle_to_matrix(torch.as_tensor(poses, dtype=torch.float64))
    bdt = body.v_template.dtype
    with torch.no_grad():
        out = body(rm.to(bdt), torch.as_tensor(betas, dtype=bdt).reshape(1, -1), torch.as_tensor(trans, dtype=bdt))
    return rm, out.transforms[..., :3, :3].double(), out.joints.double()
