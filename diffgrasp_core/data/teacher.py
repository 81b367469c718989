"""The "teacher" baseline: the synthetic generator itself, given only an object trajectory.

The generator makes its clips from object-motion programs it chose; here it is handed a test
clip's object motion instead and must find the body on its own, with another random stream
(seed) and the test body: which hand(s) (from the object's side and size), a grasp synthesised
on the object's SDF at the frame the object starts moving, the approach / hold / release timing
from when the object moves, and the same whole-clip IK. The object keeps its given trajectory
(the generator's own clips instead re-derive the object from the reached wrist), so the IK's
wrist error shows as the teacher's sliding and contact error. One grasp per hand per clip:
an object that moves, rests and moves again is held throughout.
"""
from __future__ import annotations

import numpy as np
import torch

from ..body.model import BodyModel
from ..geometry import SDFGrid
from ..representation import CanonicalFrame
from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle
from .hand import HandGeometry, synthesize_grasp
from .ik import IKTargets, initial_stance, solve_ik
from .synth import FPS, J, choose_hand, hand_targets

LARGE = 0.30  # m: objects this wide are carried with both hands (the generator's large boxes)


def _moving(R: np.ndarray, t: np.ndarray, tol_m: float = 1e-3, tol_rad: float = 0.01) -> np.ndarray:
    dt = np.linalg.norm(np.diff(t, axis=0), axis=1)
    rel = np.einsum("tji,tjk->tik", R[:-1], R[1:])
    ang = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
    step = (dt > tol_m) | (ang > tol_rad)
    m = np.zeros(len(t), bool)
    m[:-1] |= step
    m[1:] |= step
    return m


def teacher_motion(body: BodyModel, betas: np.ndarray, geom, sdf, obj_rot: np.ndarray, obj_transl: np.ndarray,
                   start: tuple, seed: int = 0, ik_iters: int = 150) -> dict:
    """Object poses (T, 3, 3), (T, 3) at 15 Hz in the world, the body's start (x, y, heading)
    -> {"poses" (T, 55, 3) axis-angle, "transl" (T, 3), "hands", "held" (T,) bool}. ``sdf`` is
    the object's SDF grid (object frame); ``geom`` its ObjectGeometry (base at z = 0)."""
    rng = np.random.default_rng([seed, 7919])
    T = len(obj_rot)
    bt = torch.as_tensor(np.asarray(betas, np.float32))[None]
    _, joints0, wrist0 = initial_stance(body, bt)
    joints0 = joints0[0].numpy()
    pel = joints0[J["pelvis"], :2]
    # the object into the generator's frame (body at the origin facing -y)
    cf = CanonicalFrame.placement(*start)
    R = cf.rotations(torch.as_tensor(obj_rot, dtype=torch.float32)).numpy().astype(np.float64)
    t = cf.points(torch.as_tensor(obj_transl, dtype=torch.float32)).numpy().astype(np.float64)
    t[:, :2] += pel
    P = np.tile(np.eye(4), (T, 1, 1))
    P[:, :3, :3], P[:, :3, 3] = R, t
    times = np.arange(T) / FPS
    mv = _moving(R, t)
    if not mv.any():
        raise ValueError("the object never moves: nothing for the teacher to grasp")
    on = max(0, int(np.argmax(mv)) - 1)
    off = min(T - 1, int(T - 1 - np.argmax(mv[::-1])) + 1)
    held = np.zeros(T, bool)
    held[on:off + 1] = True
    extent = np.ptp(geom.vertices, 0)
    # grasps are synthesised in a frame with the bounding box centred in x, y and its base at
    # z = 0 (the catalogue's convention); any other mesh frame is shifted there and back
    lo_v, hi_v = geom.vertices.min(0), geom.vertices.max(0)
    o = np.array([(lo_v[0] + hi_v[0]) / 2, (lo_v[1] + hi_v[1]) / 2, lo_v[2]])
    o_t = torch.as_tensor(o, dtype=sdf.lo.dtype)
    gsdf = SDFGrid(sdf.values, sdf.lo - o_t, sdf.hi - o_t)
    c_on = P[on, :3, :3] @ geom.centroid + P[on, :3, 3]
    large = extent[:2].max() >= LARGE
    if large:
        hands = ("left", "right")
    else:
        hands = choose_hand(c_on[0] - pel[0], rng)
    ref_sh = {"left": joints0[J["left_shoulder"]], "right": joints0[J["right_shoulder"]]}
    grasps = {}
    for h in hands:
        if large:
            kind, a_world = "press", np.array([0, -1.0, 0])
        else:
            kind = "top" if extent[2] < 0.045 else ("power" if rng.random() < 0.8 else "top")
            a_world = np.array([c_on[0] - ref_sh[h][0], c_on[1] - ref_sh[h][1], 0.0])
        a_obj = P[on, :3, :3].T @ (a_world / max(np.linalg.norm(a_world), 1e-6))
        hand = HandGeometry(body, betas, h)
        gr = None
        for k in [kind] + ([] if large else [x for x in ("power", "top", "pinch") if x != kind]):
            gr = synthesize_grasp(hand, gsdf, extent, k, a_obj, rng, tries=10)
            if gr is not None:
                break
        if gr is None:
            raise ValueError(f"the teacher found no grasp for the {h} hand")
        gr.t_ow = gr.t_ow + o
        grasps[h] = gr
    t_grasp, t_release = times[on], times[off]
    reach = rng.uniform(0.7, 1.2)
    idle0 = max(0.0, t_grasp - reach)
    timing = {h: (max(idle0 + 1e-3, t_grasp - 0.3), t_grasp, t_release, rng.uniform(0.7, 1.1)) for h in hands}
    held_h = {h: held.copy() for h in hands}
    wpos, wrot, ww, hands_aa = hand_targets(times, P, grasps, timing, held_h, wrist0, hands[-1], idle0, rng)
    look = torch.as_tensor(P[:, :3, 3] + P[:, :3, :3] @ geom.centroid, dtype=torch.float32)
    height = float(joints0[J["head"], 2]) + 0.1
    tg = IKTargets(wpos, wrot, ww, look, torch.as_tensor(hands_aa, dtype=torch.float32))
    low = torch.as_tensor(wpos[:, :, 2].min(1).values < 0.8 * height / 1.7)
    res = solve_ik(body, bt.expand(T, -1), tg, stoop=low, segment=torch.zeros(T, dtype=torch.long), iters=ik_iters)
    # back to the world
    J0 = body.rest_joints(bt)[0]
    rm = axis_angle_to_matrix(res.poses)
    tr = res.transl.clone()
    tr[:, :2] -= torch.as_tensor(pel, dtype=torch.float32)
    go, trw = cf.inverse().body(rm[:, 0], tr, J0[0])
    poses = res.poses.clone()
    poses[:, 0] = matrix_to_axis_angle(go)
    return {"poses": poses.numpy(), "transl": trw.numpy(), "hands": hands, "held": held}
