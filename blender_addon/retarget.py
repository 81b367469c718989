# SPDX-License-Identifier: GPL-3.0-or-later
"""Retarget a generated character's motion onto the user's own armature, keeping the hold.

1. **Bone map**: SMPL-X joint -> target bone, detected from the target's bone names (Rigify's
   metarig, Mixamo's with any ``prefix:``, the Unreal mannequin's), with the user's own entries
   (a JSON text: ``{"left_wrist": "hand.L", ...}``) over the detected ones.
2. **Rest poses**: each mapped bone is first turned, by the smallest rotation, to point where the
   source bone points in the source's rest pose (an A-pose rig is brought to the T-pose this
   way; its bone rolls are kept); a hand with mapped fingers is also turned about its own axis
   so its palm faces the source's palm (from the index and little fingers' roots).
3. **Rotations**: every frame, each mapped bone takes the source bone's world rotation change from
   its rest, applied to that reference; unmapped bones follow their parents. The root bone
   follows the source pelvis, raised or lowered by the difference of the two rest hip heights.
4. **Hands**: while a hand of the source holds (its contact channel, with ramps of a few frames
   around), the target's wrist is put where the source's is: where that is beyond the reach of
   the target's arm (a taller rig's higher shoulders), its spine leans toward it first (spread
   over its spine bones, smoothed over a few frames); then two-bone IK on the target's
   upper arm and forearm (the elbow bends to the distance, the shoulder swings the arm onto the
   target, keeping the elbow's swivel), the hand keeping its rotation: the target's hands are
   where the source's hands hold the object, whatever its arm lengths.
5. **Keys**: a new action on the target, a key on every frame of the source's action for each
   mapped bone (in the bone's own rotation mode) and the root's location, the contact channels
   as the rig's ``contact_left`` / ``contact_right`` properties; the rig's own action is kept in
   the file (fake user), never changed.
All poses are computed as arrays (forward kinematics of both rigs' rest poses); constraints on
the target's mapped bones (IK, Copy Rotation) would override the keys and are reported."""
from __future__ import annotations

import json

import bpy
import numpy as np

from . import compat
from .rig_motion import ArmatureFK, armature_channels, channel_pose, dense_values, motion_action
from .scene_io import MARK, SceneError

SIDES = {"left": ("L", "Left", "l"), "right": ("R", "Right", "r")}
FINGERS = ("thumb", "index", "middle", "ring", "pinky")


def _presets() -> dict[str, dict[str, str]]:
    meta = {"pelvis": "spine", "spine1": "spine.001", "spine2": "spine.002", "spine3": "spine.003",
            "neck": "spine.004", "head": "spine.006"}
    mixamo = {"pelvis": "Hips", "spine1": "Spine", "spine2": "Spine1", "spine3": "Spine2", "neck": "Neck",
              "head": "Head"}
    unreal = {"pelvis": "pelvis", "spine1": "spine_01", "spine2": "spine_02", "spine3": "spine_03",
              "neck": "neck_01", "head": "head"}
    for side, (m, mx, u) in SIDES.items():
        s = side
        meta.update({f"{s}_collar": f"shoulder.{m}", f"{s}_shoulder": f"upper_arm.{m}", f"{s}_elbow": f"forearm.{m}",
                     f"{s}_wrist": f"hand.{m}", f"{s}_hip": f"thigh.{m}", f"{s}_knee": f"shin.{m}",
                     f"{s}_ankle": f"foot.{m}", f"{s}_foot": f"toe.{m}"})
        mixamo.update({f"{s}_collar": f"{mx}Shoulder", f"{s}_shoulder": f"{mx}Arm", f"{s}_elbow": f"{mx}ForeArm",
                       f"{s}_wrist": f"{mx}Hand", f"{s}_hip": f"{mx}UpLeg", f"{s}_knee": f"{mx}Leg",
                       f"{s}_ankle": f"{mx}Foot", f"{s}_foot": f"{mx}ToeBase"})
        unreal.update({f"{s}_collar": f"clavicle_{u}", f"{s}_shoulder": f"upperarm_{u}", f"{s}_elbow": f"lowerarm_{u}",
                       f"{s}_wrist": f"hand_{u}", f"{s}_hip": f"thigh_{u}", f"{s}_knee": f"calf_{u}",
                       f"{s}_ankle": f"foot_{u}", f"{s}_foot": f"ball_{u}"})
        for f in FINGERS:
            for k in (1, 2, 3):
                meta[f"{s}_{f}{k}"] = f"{'thumb' if f == 'thumb' else 'f_' + f}.0{k}.{m}"
                mixamo[f"{s}_{f}{k}"] = f"{mx}Hand{f.capitalize()}{k}"
                unreal[f"{s}_{f}{k}"] = f"{f}_0{k}_{u}"
    return {"Rigify metarig": meta, "Mixamo": mixamo, "Unreal mannequin": unreal}


PRESETS = _presets()
HOLD_RAMP = 6  # frames over which a hand goes from its copied pose to the source's wrist
LEAN_ITERS = 6  # passes of the spine lean toward wrists beyond the arms' reach
REACH_SHARE = 0.98  # of the arm's length: the lean brings the shoulder this close
LEAN_SMOOTH = 5  # frames the lean is averaged over
REQUIRED = ("pelvis", "left_shoulder", "left_elbow", "left_wrist", "right_shoulder", "right_elbow", "right_wrist")


def _bare(name: str) -> str:
    return name.rsplit(":", 1)[-1]  # "mixamorig:Hips" -> "Hips"


def detect_map(target) -> tuple[str, dict[str, str]]:
    """(preset name, {SMPL-X joint: bone}) of the preset whose names the target's bones match
    best (a ``prefix:`` before a name is ignored); ("", {}) if none matches its required bones."""
    names = [b.name for b in target.data.bones]
    bare = {}
    for n in names:
        bare.setdefault(_bare(n), n)
    best = ("", {}, 0)
    for key, mp in PRESETS.items():
        found = {s: (t if t in names else bare.get(t)) for s, t in mp.items()}
        found = {s: t for s, t in found.items() if t}
        if all(r in found for r in REQUIRED) and len(found) > best[2]:
            best = (key, found, len(found))
    return best[0], best[1]


def read_map(text: str) -> dict[str, str]:
    """A user's bone map from JSON text ({SMPL-X joint: bone name})."""
    try:
        mp = json.loads(text)
    except json.JSONDecodeError as e:
        raise SceneError(f"the bone map is not valid JSON ({e.msg} at line {e.lineno}): write it as "
                         '{"left_wrist": "hand.L", ...}') from None
    if not isinstance(mp, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mp.items()):
        raise SceneError('the bone map must be a JSON object of names, e.g. {"left_wrist": "hand.L"}')
    return mp


def bone_map(source, target, user: dict[str, str] | None = None) -> tuple[str, dict[str, str]]:
    """The map to use: the detected preset with ``user`` entries over it, checked against both rigs."""
    if target is None or target.type != "ARMATURE":
        raise SceneError("choose the armature to retarget onto")
    if target == source or target.get(MARK):
        raise SceneError(f"'{target.name}' is a generated character: choose your own rig to retarget onto")
    preset, mp = detect_map(target)
    mp = dict(mp)
    if user:
        src_names = {b.name for b in source.data.bones}
        unknown = sorted(k for k in user if k not in src_names)
        if unknown:
            raise SceneError(f"the bone map names joints the character does not have: {', '.join(unknown[:6])} "
                             f"(use SMPL-X names: pelvis, left_wrist, right_index1, ...)")
        missing = sorted(v for v in user.values() if v and v not in target.data.bones)
        if missing:
            raise SceneError(f"the bone map names bones '{target.name}' does not have: {', '.join(missing[:6])}")
        mp.update(user)
        mp = {k: v for k, v in mp.items() if v}  # an empty name unmaps a joint
        preset = (preset + " + your map") if preset else "your map"
    lacking = [r for r in REQUIRED if r not in mp]
    if lacking:
        raise SceneError(f"'{target.name}': no bones found for {', '.join(lacking)} (its names match none of "
                         f"{', '.join(PRESETS)}): give a bone map for them")
    dup = {v for v in mp.values() if list(mp.values()).count(v) > 1}
    if dup:
        raise SceneError(f"the bone map gives one bone to several joints: {', '.join(sorted(dup))}")
    return preset, mp


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def rot_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., 3) x2 -> (..., 3, 3): the smallest rotation taking direction a onto direction b."""
    a, b = _unit(a), _unit(b)
    v = np.cross(a, b)
    c = np.sum(a * b, -1)[..., None, None]
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    R = np.eye(3) + K + K @ K / np.maximum(1 + c, 1e-9)
    opposite = (c[..., 0, 0] < -1 + 1e-9)
    if np.any(opposite):  # a half turn about any axis at right angles to a
        ax = _unit(np.cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0, 0], [0, 1.0, 0])))
        R = np.where(opposite[..., None, None], 2 * ax[..., :, None] * ax[..., None, :] - np.eye(3), R)
    return R


def _rotation_part(M: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4x4 -> (3x3 rotation, 3 scales) for a matrix without shear."""
    s = np.linalg.norm(M[:3, :3], axis=0)
    return M[:3, :3] / s, s


def _hip_height(names, heads, pelvis: str, feet: list[str]) -> float:
    """The pelvis's height above the lowest of the feet, in the rest pose (world)."""
    z = [heads[names.index(f)][2] for f in feet if f in names]
    return float(heads[names.index(pelvis)][2] - (min(z) if z else 0.0))


def _two_bone(Ps, Pe, Pw, target):
    """Rotations (T, 3, 3) for the upper arm (about its head Ps) and the forearm (about Pe, after
    the first) that bring the wrist Pw to ``target`` (as near as the arm reaches)."""
    v, u = Ps - Pe, Pw - Pe
    la, lb = np.linalg.norm(v, axis=-1), np.linalg.norm(u, axis=-1)
    d = np.clip(np.linalg.norm(target - Ps, axis=-1), np.abs(la - lb) + 1e-6, (la + lb) * (1 - 1e-6))
    cos0 = np.clip(np.sum(v * u, -1) / (la * lb), -1, 1)
    cos1 = np.clip((la ** 2 + lb ** 2 - d ** 2) / (2 * la * lb), -1, 1)
    n = np.cross(v, u)
    nn = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(nn > 1e-9, n / np.maximum(nn, 1e-12), [0.0, 0.0, 1.0])
    phi = np.arccos(cos1) - np.arccos(cos0)
    Rb = _axis_angle(n * phi[:, None])
    Pw1 = Pe + np.einsum("tij,tj->ti", Rb, u)
    Rs = rot_between(Pw1 - Ps, target - Ps)
    return Rs, Rb


def _axis_angle(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)[..., None, None]
    k = w / np.maximum(th[..., 0], 1e-12)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def _frame(y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """An orthonormal frame (3, 3) with columns (x', y, z) from a direction y and a side x."""
    y = _unit(y)
    x = _unit(x - (x @ y) * y)
    return np.stack([x, y, np.cross(x, y)], -1)


def retarget(context, source, target, user_map: dict[str, str] | None = None, hands: bool = True) -> dict:
    """Key ``target`` (the user's armature) with ``source``'s motion (a generated character), in a
    new action (the target's own action kept, unchanged). Returns a report (the map used, frames,
    the wrists' largest distance from the source's, mm)."""
    preset, mp = bone_map(source, target, user_map)
    context.view_layer.update()  # the rigs' world matrices as they are now
    src_action = motion_action(source)
    if src_action is None:
        raise SceneError(f"'{source.name}' has no action to retarget")
    lo, hi = (int(round(v)) for v in src_action.frame_range)
    frames = np.arange(lo, hi + 1)
    T = len(frames)
    # the source, posed on every frame (world)
    fk, chans = armature_channels(source, src_action, frames)
    Ms = fk.matrices(*channel_pose(fk, chans, [c[1] for c in chans], frames))  # (T, Ns, 4, 4)
    Bs = fk.B
    Ws = np.array(source.matrix_world, dtype=np.float64)
    Rs_rest = np.einsum("ij,njk->nik", _rotation_part(Ws)[0], Bs[:, :3, :3])
    Ps_rest = np.einsum("ij,nj->ni", Ws[:3, :3], Bs[:, :3, 3]) + Ws[:3, 3]
    Rs = Ms[..., :3, :3] / np.linalg.norm(Ms[..., :3, :3], axis=-2, keepdims=True)  # columns: no scale
    Ps = Ms[..., :3, 3]
    sidx = {n: i for i, n in enumerate(fk.names)}
    # the target's rest, and each mapped bone's reference turned onto the source's rest direction
    tg = ArmatureFK(target)
    tg.W = tg.world
    tg.W_rot = _rotation_part(tg.world)[0]
    tidx = {n: i for i, n in enumerate(tg.names)}
    Rt_rest = np.einsum("ij,njk->nik", tg.W_rot, tg.B[:, :3, :3])
    Pt_rest = np.einsum("ij,nj->ni", tg.W[:3, :3], tg.B[:, :3, 3]) + tg.W[:3, 3]
    ref = {}
    for sj, tb in mp.items():
        s, t = sidx[sj], tidx[tb]
        ref[t] = rot_between(Rt_rest[t][:, 1], Rs_rest[s][:, 1]) @ Rt_rest[t]
    for side in ("left", "right"):  # palms: also turn the hand about its axis onto the source's palm
        w, i1, p1 = mp.get(f"{side}_wrist"), mp.get(f"{side}_index1"), mp.get(f"{side}_pinky1")
        if w and i1 and p1:
            t = tidx[w]
            src_f = _frame(Rs_rest[sidx[f"{side}_wrist"]][:, 1],
                           Ps_rest[sidx[f"{side}_pinky1"]] - Ps_rest[sidx[f"{side}_index1"]])
            tgt_f = _frame(Rt_rest[t][:, 1], Pt_rest[tidx[p1]] - Pt_rest[tidx[i1]])
            ref[t] = src_f @ tgt_f.T @ Rt_rest[t]
    # desired world rotations of the mapped bones, every frame
    want = {t: np.einsum("tij,jk->tik", Rs[:, sidx[sj]] @ Rs_rest[sidx[sj]].T, ref[tidx[tb]])
            for sj, tb in mp.items() for t in [tidx[tb]]}
    # the root: the target's pelvis bone follows the source's pelvis, at the target's hip height
    feet_s = [n for n in ("left_ankle", "right_ankle") if n in sidx]
    feet_t = [mp[n] for n in ("left_ankle", "right_ankle") if n in mp]
    lift = (_hip_height(tg.names, Pt_rest, mp["pelvis"], feet_t) - _hip_height(fk.names, Ps_rest, "pelvis", feet_s))
    pel_t = tidx[mp["pelvis"]]
    root_pos = Ps[:, sidx["pelvis"]] + np.array([0.0, 0.0, lift])
    Winv = np.linalg.inv(tg.W)
    basis = np.tile(np.eye(4), (T, len(tg.names), 1, 1))

    def solve(j, M):
        """Basis of bone j from its desired world rotation, its parent's pose in M."""
        p = tg.parents[j]
        Ra = np.einsum("ij,tjk->tik", tg.W_rot.T, want[j])  # armature space
        Mp = M[:, p] if p >= 0 else np.tile(np.eye(4), (T, 1, 1))
        A = Mp @ tg.rel[j]
        out = np.tile(np.eye(4), (T, 1, 1))
        out[:, :3, :3] = np.einsum("tji,tjk->tik", A[:, :3, :3] / np.linalg.norm(A[:, :3, :3], axis=1, keepdims=True),
                                   Ra)
        if j == pel_t:  # the root also moves
            pa = np.einsum("ij,tj->ti", Winv[:3, :3], root_pos) + Winv[:3, 3]
            Ainv = np.linalg.inv(A)
            out[:, :3, 3] = np.einsum("tij,tj->ti", Ainv[:, :3, :3], pa) + Ainv[:, :3, 3]
        return out

    M = np.zeros_like(basis)
    for j in tg.order:
        if j in want:
            basis[:, j] = solve(j, M)
        p = tg.parents[j]
        M[:, j] = tg.rel[j] @ basis[:, j] if p < 0 else M[:, p] @ tg.rel[j] @ basis[:, j]
    to_w = lambda P: np.einsum("ij,tj->ti", tg.W[:3, :3], P) + tg.W[:3, 3]  # noqa: E731  (armature -> world)

    def pose_from(j0):
        """Re-solve bone j0 and everything below it (mapped bones take their wanted rotations)."""
        below = {j0}
        for j in tg.order:
            if j in below or tg.parents[j] in below:
                below.add(j)
                if j in want:
                    basis[:, j] = solve(j, M)
                p = tg.parents[j]
                M[:, j] = tg.rel[j] @ basis[:, j] if p < 0 else M[:, p] @ tg.rel[j] @ basis[:, j]

    arms = {side: [tidx[mp[f"{side}_{k}"]] for k in ("shoulder", "elbow", "wrist")] for side in ("left", "right")}
    hold = _hold_weights(src_action, frames)  # per side: 1 while the source's hand holds, ramps around
    reach = {side: float(np.linalg.norm(Pt_rest[e] - Pt_rest[a]) + np.linalg.norm(Pt_rest[w] - Pt_rest[e]))
             for side, (a, e, w) in arms.items()}
    spine = [tidx[mp[n]] for n in ("spine1", "spine2", "spine3") if n in mp]
    leaned = 0
    if hands and spine:  # a rig whose arms cannot reach the source's wrists leans its spine toward them
        for _ in range(LEAN_ITERS):
            base = to_w(M[:, spine[0], :3, 3])
            shift, n = np.zeros((T, 3)), np.zeros((T, 1))
            for side, (a, e, w) in arms.items():
                Pa, Pw = to_w(M[:, a, :3, 3]), to_w(M[:, w, :3, 3])
                goal = Pw + hold[side][:, None] * (Ps[:, sidx[f"{side}_wrist"]] - Pw)
                gap = goal - Pa
                dist = np.linalg.norm(gap, axis=-1, keepdims=True)
                over = np.clip(dist - reach[side] * REACH_SHARE, 0, None)
                shift += gap / np.maximum(dist, 1e-9) * over
                n += over > 0
            if not n.any():
                break
            lever = to_w(np.mean([M[:, arms[s][0], :3, 3] for s in arms], axis=0)) - base
            turn = _smooth(_log(rot_between(lever, lever + shift / np.maximum(n, 1))), LEAN_SMOOTH)
            leaned = max(leaned, int((np.linalg.norm(turn, axis=-1) > 1e-4).sum()))
            step = _axis_angle(turn / len(spine))
            acc = np.tile(np.eye(3), (T, 1, 1))
            for j in spine:
                acc = acc @ step
                want[j] = acc @ want[j]
            pose_from(spine[0])
    # the hands where the source's hands are
    wrist_err = {}
    if hands:
        for side in ("left", "right"):
            a, e, w = arms[side]
            Pa, Pe, Pw = to_w(M[:, a, :3, 3]), to_w(M[:, e, :3, 3]), to_w(M[:, w, :3, 3])
            goal = Pw + hold[side][:, None] * (Ps[:, sidx[f"{side}_wrist"]] - Pw)
            R_sh, R_el = _two_bone(Pa, Pe, Pw, goal)
            want[a] = np.einsum("tij,tjk->tik", R_sh, np.einsum("ij,tjk->tik", tg.W_rot, M[:, a, :3, :3]
                                                                / np.linalg.norm(M[:, a, :3, :3], axis=1, keepdims=True)))
            want[e] = np.einsum("tij,tjk->tik", R_sh @ R_el, np.einsum("ij,tjk->tik", tg.W_rot, M[:, e, :3, :3]
                                                                       / np.linalg.norm(M[:, e, :3, :3], axis=1,
                                                                                        keepdims=True)))
            pose_from(a)  # the arm re-solved; the hand keeps its rotation, the fingers follow
            held = hold[side] >= 1 - 1e-9
            wrist_err[side] = float(np.linalg.norm(to_w(M[:, w, :3, 3]) - goal, axis=-1)[held].max() * 1000
                                    if held.any() else 0.0)
    _write(target, source, src_action, frames, basis, tg, set(want) | {pel_t}, pel_t)
    blocked = sorted({tg.names[j] for j in want for c in target.pose.bones[tg.names[j]].constraints if c.enabled
                      and c.influence > 0})
    return {"preset": preset, "bones": len(mp), "frames": T, "wrist_err_mm": wrist_err, "leaned_frames": leaned,
            "constrained_bones": blocked, "action": target.animation_data.action.name}


def _hold_weights(action, frames: np.ndarray) -> dict[str, np.ndarray]:
    """Per side (T,): 1 on the frames the source's ``contact_<side>`` channel is on, falling to 0
    over HOLD_RAMP frames either side (a free hand keeps the copied rotations)."""
    out = {"left": np.zeros(len(frames)), "right": np.zeros(len(frames))}
    for fc in compat.all_fcurves(action):
        for side in out:
            if fc.data_path == f'["contact_{side}"]':
                on = np.flatnonzero(dense_values(fc, frames) > 0.5)
                if len(on):
                    d = np.min(np.abs(np.arange(len(frames))[:, None] - on[None]), axis=1)
                    out[side] = np.clip(1 - d / (HOLD_RAMP + 1), 0, 1)
    return out


def _log(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotations -> (..., 3) axis * angle (angles below pi)."""
    c = np.clip((np.trace(R, axis1=-2, axis2=-1) - 1) / 2, -1, 1)
    th = np.arccos(c)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return v * (th / np.maximum(2 * np.sin(th), 1e-9))[..., None]


def _smooth(x: np.ndarray, n: int) -> np.ndarray:
    """(T, k) averaged over n frames (edges repeated)."""
    if len(x) < 2 or n < 2:
        return x
    pad = np.concatenate([np.repeat(x[:1], n // 2, 0), x, np.repeat(x[-1:], n // 2, 0)])
    ker = np.ones(n) / n
    return np.stack([np.convolve(pad[:, i], ker, mode="valid")[:len(x)] for i in range(x.shape[1])], -1)


def _write(target, source, src_action, frames, basis, tg, keyed: set, root: int) -> None:
    from mathutils import Matrix, Quaternion

    T = len(frames)
    ad = target.animation_data
    if ad is not None and ad.action is not None:
        ad.action.use_fake_user = True  # the rig's own animation stays in the file, unchanged
    channels = []
    for j in sorted(keyed):
        name = tg.names[j]
        pb = target.pose.bones[name]
        mode = pb.rotation_mode
        q = np.array([tuple(Matrix(basis[t, j, :3, :3].tolist()).to_quaternion()) for t in range(T)])
        for t in range(1, T):
            if np.dot(q[t], q[t - 1]) < 0:
                q[t] = -q[t]
        if mode == "QUATERNION":
            channels += [(f'pose.bones["{name}"].rotation_quaternion', i, q[:, i], name) for i in range(4)]
        elif mode == "AXIS_ANGLE":
            aa = np.array([(lambda a: (a[1], *a[0]))(Quaternion(tuple(v)).to_axis_angle()) for v in q])
            channels += [(f'pose.bones["{name}"].rotation_axis_angle', i, aa[:, i], name) for i in range(4)]
        else:
            eul, prev = [], None
            for v in q:
                e = Quaternion(tuple(v)).to_euler(mode, prev) if prev is not None else Quaternion(tuple(v)).to_euler(mode)
                eul.append(tuple(e))
                prev = e
            eul = np.array(eul)
            channels += [(f'pose.bones["{name}"].rotation_euler', i, eul[:, i], name) for i in range(3)]
        if j == root:
            channels += [(f'pose.bones["{name}"].location', i, basis[:, j, i, 3], name) for i in range(3)]
    constant = set()
    for fc in compat.all_fcurves(src_action):
        if fc.data_path in ('["contact_left"]', '["contact_right"]'):
            prop = fc.data_path[2:-2]
            if prop not in target:
                target[prop] = 0.0
            channels.append((fc.data_path, 0, dense_values(fc, frames), "Contact"))
            constant.add(fc.data_path)
    action = bpy.data.actions.new(f"{target.name}_{source.name}")
    compat.write_channels(target, action, frames.astype(np.float64), channels, constant=constant)
