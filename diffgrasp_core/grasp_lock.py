"""Grasp lock: a held hand moves rigidly with the object (no in-grasp sliding).

The network and guidance leave a held hand drifting over the object's surface from frame to
frame (docs/EVALUATION.md: 70-150 mm/s of in-grasp sliding against ~0 in the training data).
This stage, run on the sampled motion (our addition; the paper's release has none, so the
paper-faithful sampler skips it):

1. **Segments.** Per hand, the frames where it is within ``on_m`` of the object's surface
   (closing gaps of up to ``gap`` frames, dropping segments shorter than ``min_len``).
2. **Anchors.** Per segment, one frame's hand in the object's frame: the wrist's position and
   global rotation relative to the object and the 15 finger rotations. The anchor is the
   segment's frame with the least penetration and the tightest fit (score: 2 x deepest hand
   vertex inside + mean distance of the hand's contact vertices v_s to the surface, clipped at
   2 cm), so the pose that is held everywhere is the segment's best one.
3. **Lock.** In every frame of the segment the wrist target is the anchor carried by the object
   (R_k rel_R, R_k rel_p + t_k) and the fingers take the anchor's rotations; over ``ramp``
   frames before and after, the targets blend from the motion's own (position linearly,
   rotations by slerp). The arm reaches the target by analytic two-bone IK: the elbow bends so
   the shoulder-to-wrist distance matches, the shoulder swings the arm onto the target (the
   smallest rotation, which keeps the elbow's swivel), the wrist takes the target rotation.
   Only the shoulder, elbow, wrist and finger rotations of the locked hand change; the body,
   the other arm and every frame outside the segments and their ramps are left exactly as
   they were - except where a fully held target is beyond the arm's reach: there the torso
   first leans towards it (``lean``: the three spine joints and the collars, as little and as
   smoothly as brings the shoulder within reach; pelvis, legs and feet unchanged), and only
   where it still cannot reach does the lock let go (``apply``).
4. **Un-sinking.** Frames not fully held where a hand still sinks into the object: the hand is
   moved out along the SDF's normal by the same arm IK (``unsink``), again while it still sinks
   (at most 3 passes: one pass is a first-order step and can leave a deep hand part-way in).
5. **Wrist range.** Each elbow swings about its shoulder-wrist line where that brings a wrist
   bent or twisted past its anatomical range back towards it (``swivel_arms``); hands unchanged.

Works at any frame rate: the plan (weights and anchors per frame) is made at the model's
15 Hz and can be carried to the request's frames (``LockPlan.at``), where the lock runs again
so every output frame is exact.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from scipy.ndimage import minimum_filter1d, uniform_filter1d

from .body import smplx_format as fmt
from .body.hand_parts import hand_parts
from .body.model import BodyModel, BodyOutput
from .guidance import check_cancel
from .metrics import exact_near, grid_normals, hand_holds_alone, moving_frames, need_hand_frames
from .rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_matrix, rot_between, slerp

J = fmt.JOINT_INDEX
CHAINS = {0: (J["left_collar"], J["left_shoulder"], J["left_elbow"], fmt.LEFT_WRIST),
          1: (J["right_collar"], J["right_shoulder"], J["right_elbow"], fmt.RIGHT_WRIST)}
FINGERS = {0: list(fmt.LEFT_HAND_JOINTS), 1: list(fmt.RIGHT_HAND_JOINTS)}


LOCK_CHUNK = 300  # frames the lock solves at once (``lock``)
LOCK_MARGIN = 30  # frames of context either side of a part
PLAN_CHUNK = 1024  # frames the plan skins and measures at once


def segments(near: np.ndarray, gap: int = 2, min_len: int = 3) -> list[tuple[int, int]]:
    """near (T,) bool -> [(first, last)] inclusive frame ranges of contact, gaps of at most
    ``gap`` frames closed, segments shorter than ``min_len`` frames dropped."""
    idx = np.flatnonzero(near)
    if len(idx) == 0:
        return []
    out = []
    a = b = int(idx[0])
    for k in idx[1:]:
        k = int(k)
        if k - b - 1 <= gap:
            b = k
        else:
            out.append((a, b))
            a = b = k
    out.append((a, b))
    return [(a, b) for a, b in out if b - a + 1 >= min_len]


def extend_to_support(near: np.ndarray, need: np.ndarray, max_frames: int = 15) -> np.ndarray:
    """near (T, 2) bool (a hand on the object) -> the same with each run of frames where the object
    needs support and no hand is on it given to the hand(s) holding it just before or just after
    the run (the model let go too early or took it too late; an object does not move by
    itself): a run between two holds of one hand joins them; between a hold of each hand
    (a hand-over), the receiving hand takes its second half and the releasing hand holds on over
    all of it (it lets go only once the other hand holds); at most ``max_frames`` from each end."""
    out = near.copy()
    free = need & ~near.any(1)
    T = len(free)
    t = 0
    while t < T:
        if not free[t]:
            t += 1
            continue
        a = t
        while t < T and free[t]:
            t += 1
        b = t - 1  # the run a..b
        before = [h for h in (0, 1) if a > 0 and near[a - 1, h]]
        after = [h for h in (0, 1) if b + 1 < T and near[b + 1, h]]
        for h in set(before) | set(after):
            lo, hi = a, b
            if h in before and h not in after:  # the releasing hand holds on until the receiving one has it
                hi = min(b, a + max_frames - 1)
            elif h in after and h not in before:
                lo = max(a, b - max_frames + 1) if not before else max(a, (a + b) // 2 + 1, b - max_frames + 1)
            elif b - a + 1 > 2 * max_frames:  # both ends held by h but a long run: from each end
                out[a:a + max_frames, h] = True
                out[b - max_frames + 1:b + 1, h] = True
                continue
            out[lo:hi + 1, h] = True
    return out


def overlap_handovers(held: np.ndarray, need: np.ndarray, settle: int, max_frames: int = 15) -> np.ndarray:
    """held (T, 2) bool -> the same with the releasing hand of each hand-over holding on until the
    receiving hand has held the moving object for ``settle`` frames (its grip has closed): where one
    hand's hold ends while the object needs a hand and the other hand's hold began at most
    ``max_frames`` before (or begins right after), the first is extended to the second's start +
    ``settle`` (at most ``max_frames`` frames, never past the second's hold)."""
    out = held.copy()
    T = len(held)
    for h in (0, 1):
        o = 1 - h
        for a, z in segments(held[:, h], gap=0, min_len=1):
            if z + 1 >= T or not need[min(z + 1, T - 1)]:
                continue  # put down or released where nothing needs a hand: no hand-over
            if not held[z + 1, o] and not held[z, o]:
                continue
            start = z
            while start > 0 and held[start - 1, o]:
                start -= 1  # where the receiving hand's hold began
            if z - start > max_frames:
                continue  # both have held for long: the hand-over is already overlapped
            end = z + 1
            while end < T and held[end, o]:
                end += 1  # the receiving hold's end (exclusive)
            new_z = min(start + settle, end - 1, z + max_frames)
            out[z + 1:new_z + 1, h] = True
    return out


LEAN_REACH = 0.10  # m: how far beyond the arm's length the torso's lean (``lean``) may bring a held wrist
BRIDGE_FRAMES = 10  # at 15 Hz: a hand does not let go of an object it still holds for under 0.7 s


def bridge_gaps(held: np.ndarray, need: np.ndarray, max_gap: int = BRIDGE_FRAMES, both_share: float = 0.5) -> np.ndarray:
    """held (T, 2) bool -> the same with each hand's short let-gos filled: two holds of one hand
    separated by at most ``max_gap`` frames become one, as do any two of its holds inside one run
    of frames that need a hand (``need`` (T,)) in which both hands hold for more than
    ``both_share`` of it (an object carried with both hands stays in both)."""
    out = held.copy()
    runs = segments(need, gap=0, min_len=1)
    for h in (0, 1):
        segs = segments(held[:, h], gap=0, min_len=1)
        for (a1, z1), (a2, z2) in zip(segs, segs[1:]):
            g0, g1 = z1 + 1, a2 - 1
            bridge = g1 - g0 + 1 <= max_gap
            if not bridge:
                for a, z in runs:
                    if a <= g0 and g1 <= z:  # the gap lies inside one run that needs a hand
                        share = held[a:z + 1].mean(0)
                        bridge = bool((share > both_share).all())
                        break
            if bridge:
                out[g0:g1 + 1, h] = True
    return out


@dataclass
class LockPlan:
    """Per frame and hand: the lock weight (0 = the motion's own hand, 1 = the anchor) and the
    anchor (object-frame wrist rotation and position, finger rotations) of the nearest segment."""
    weight: np.ndarray  # (T, 2)
    rel_rot: np.ndarray  # (T, 2, 3, 3)
    rel_pos: np.ndarray  # (T, 2, 3)
    fingers: np.ndarray  # (T, 2, 15, 3, 3)
    segments: dict  # {hand: [(first, last, anchor frame)]}
    opening: np.ndarray | None = None  # (T, 2) weight of the open hand (pre-shape) in the motion's own fingers

    def at(self, src_t: np.ndarray, dst_t: np.ndarray) -> "LockPlan":
        """The plan at other times (seconds): weights linearly, anchors from the nearest frame."""
        w = np.stack([np.interp(dst_t, src_t, self.weight[:, h]) for h in (0, 1)], 1)
        op = None if self.opening is None else np.stack([np.interp(dst_t, src_t, self.opening[:, h]) for h in (0, 1)], 1)
        near = np.clip(np.searchsorted(src_t, dst_t), 0, len(src_t) - 1)
        prev = np.clip(near - 1, 0, len(src_t) - 1)
        near = np.where(np.abs(src_t[prev] - dst_t) < np.abs(src_t[near] - dst_t), prev, near)
        return LockPlan(w, self.rel_rot[near], self.rel_pos[near], self.fingers[near], {}, op)

    def held_only(self) -> "LockPlan":
        """The plan with only its fully held frames (weight 1) and no opening of the hands: for
        locking again a motion this plan has locked (its ramps and opening are in it already;
        applied twice, a ramp frame would be taken nearer the grip than planned)."""
        w = (self.weight >= 1 - 1e-9).astype(np.float64)
        return LockPlan(w, self.rel_rot, self.rel_pos, self.fingers, self.segments, None)

    def part(self, a: int, b: int) -> "LockPlan":
        """Frames a..b-1 of the plan (segments are not kept)."""
        return LockPlan(self.weight[a:b], self.rel_rot[a:b], self.rel_pos[a:b], self.fingers[a:b], {},
                        None if self.opening is None else self.opening[a:b])


def opening_weights(T: int, segs: dict, ramp: int, shape_frames: int) -> np.ndarray:
    """(T, 2) weight of the open hand around each hold: it rises over ``shape_frames`` before
    the lock's ramp-in (the hand opens as it approaches), stays 1 under the ramps (the fingers
    close from open onto the grasp, and open from it at release) and falls over ``shape_frames``
    after the ramp-out (the hand relaxes as it retreats). Smoothstep in and out."""
    out = np.zeros((T, 2))
    if shape_frames <= 0:
        return out
    f = np.arange(T, dtype=np.float64)
    for h, ss in segs.items():
        for a, z, _ in ss:
            up = np.clip((f - (a - ramp - shape_frames - 1)) / (shape_frames + 1), 0, 1)
            down = np.clip(((z + ramp + shape_frames + 1) - f) / (shape_frames + 1), 0, 1)
            w = np.minimum(up, down)
            out[:, h] = np.maximum(out[:, h], w * w * (3 - 2 * w))
    return out


def open_hand_rotmats(side: str) -> np.ndarray:
    """(15, 3, 3) finger rotations of the open pre-shape (the data generator's) of one hand."""
    from .data.hand import PRE_SHAPE, joint_axes

    return axis_angle_to_matrix(torch.as_tensor(PRE_SHAPE[:, None] * joint_axes(side))).numpy()


def _open_fingers(rotmats: torch.Tensor, opening: np.ndarray | None) -> torch.Tensor:
    """rotmats with each hand's fingers slerped toward the open pre-shape by ``opening`` (T, 2)."""
    if opening is None or not (opening > 0).any():
        return rotmats
    rm = rotmats.clone()
    for h, side in ((0, "left"), (1, "right")):
        f = np.flatnonzero(opening[:, h] > 0)
        if len(f) == 0:
            continue
        ft = torch.as_tensor(f)
        idx = torch.as_tensor(FINGERS[h])
        F0 = matrix_to_quaternion(rm[ft][:, idx])
        F1 = matrix_to_quaternion(torch.as_tensor(open_hand_rotmats(side), dtype=rm.dtype)).expand_as(F0)
        w = torch.as_tensor(opening[f, h], dtype=rm.dtype)[:, None, None]
        rm[ft[:, None], idx[None]] = quaternion_to_matrix(slerp(F0, F1, w))
    return rm


def plan(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
         obj_transl: torch.Tensor, sdf, contact_ids: dict, on_m: float = 0.01, gap: int = 2, min_len: int = 3,
         ramp: int = 4, depen: bool = True, settle_gap: float | None = 0.001, support: int = 15,
         close=None, shape_frames: int = 5, not_before: int = 0, arms: torch.Tensor | None = None) -> LockPlan:
    """The lock plan of one motion: rotmats (T, 55, 3, 3), transl (T, 3), the object's poses
    (T, 3, 3), (T, 3) and SDF grid (object frame); ``contact_ids`` {hand: vertex ids v_s}.
    ``depen``: an anchor hand that still sinks into the object is moved out (``depenetrate``);
    ``settle_gap``: one that hovers (nearest vertex farther than that) is moved onto the surface
    (``settle``; None: left hovering); ``support``: frames (at most, from each end) a hold is
    extended over where the object moves with no hand on it (``extend_to_support``; 0: not).
    ``close(h, first, last, anchor, rel_rot, rel_pos, fingers, other, wrist=)``
    (``finger_closure.plan_closer``) replaces each segment's anchor hand (fingers (15, 3, 3)) by a
    closed, holding one, (rel_rot, rel_pos, fingers), keeps it ("keep": it holds; ("span", f, g): it
    holds, but only frames f..g are held, e.g. those where the object is off the table the hand
    would go through; (rel_rot, rel_pos, fingers, ("span", f, g)): a new hand held in f..g only),
    or finds none that holds (None: the anchor is then the one chosen without preferring holding
    frames); ``wrist(rel_rot, rel_pos)`` gives the degrees per frame of the segment by which a wrist
    held there would be beyond its range (``_wrist_cost``); ``other`` is the other
    hand's object-frame vertices at the anchor frame where it is on the object all along, else None.
    ``not_before``: no hand is held before this frame (the hands reach from a stance until then:
    ``posture.reach_in``; the ramp onto the grip ends there). ``arms``: the rotmats the lock will
    solve the arms from (e.g. the trunk set upright), for ``wrist`` (default ``rotmats``)."""
    T = rotmats.shape[0]
    b = betas.reshape(1, -1).float()
    hand_sets = {0: body.vertex_set("left_hand"), 1: body.vertex_set("right_hand")}
    weight = np.zeros((T, 2))
    rel_rot = np.tile(np.eye(3), (T, 2, 1, 1))
    rel_pos = np.zeros((T, 2, 3))
    fingers = np.tile(np.eye(3), (T, 2, 15, 1, 1))
    segs = {0: [], 1: []}
    Rt = obj_rot.float()
    tt = obj_transl.float()
    with torch.no_grad():
        nf = (getattr(close, "normal_fn", None) or grid_normals(sdf)) if close is not None else None
        labels = hand_parts(body) if close is not None else None
        outs, near = {}, np.zeros((T, 2), bool)
        deep, fits, holding = np.zeros((T, 2)), np.zeros((T, 2)), (np.zeros((T, 2), bool) if close is not None else None)
        for h in (0, 1):
            ids = torch.cat([hand_sets[h], contact_ids[h]])
            nh = len(hand_sets[h])
            joints, transforms = [], []
            for s in range(0, T, PLAN_CHUNK):  # skinned and measured in parts: memory bounded for long motions
                e = min(T, s + PLAN_CHUNK)
                o = body(rotmats[s:e].float(), b, transl[s:e].float(), vertices=ids)
                joints.append(o.joints)
                transforms.append(o.transforms)
                loc = torch.einsum("tji,tkj->tki", Rt[s:e], o.vertices - tt[s:e, None])
                d = sdf.query(loc)  # (frames, n)
                near[s:e, h] = d[:, :nh].min(1).values.numpy() < on_m
                deep[s:e, h] = (-d[:, :nh].min(1).values).clamp_min(0).numpy()
                fits[s:e, h] = d[:, nh:].abs().clamp_max(0.02).mean(1).numpy()
                if holding is not None:  # frames where this hand alone holds (not with the other's help: an
                    # anchor taken in a hand-over would not hold once the other hand lets go)
                    dh, lh = d[:, :nh].numpy(), loc[:, :nh].numpy()
                    if getattr(close, "geom", None) is not None:
                        dh = exact_near(dh, lh, close.geom)
                    holding[s:e, h] = hand_holds_alone(h, lh, dh, labels, Rt[s:e].double().numpy(), nf)
            outs[h] = BodyOutput(joints=torch.cat(joints), vertices=None, transforms=torch.cat(transforms))

        arm_outs = outs
        if close is not None and arms is not None:  # the body the arms are solved from, for the wrist's range
            js, ts_ = [], []
            for s in range(0, T, PLAN_CHUNK):  # joints only (one vertex): the same for both hands
                o = body(arms[s:s + PLAN_CHUNK].float(), b, transl[s:s + PLAN_CHUNK].float(), vertices=hand_sets[0][:1])
                js.append(o.joints)
                ts_.append(o.transforms)
            arm_out = BodyOutput(joints=torch.cat(js), vertices=None, transforms=torch.cat(ts_))
            arm_outs = {0: arm_out, 1: arm_out}
            arm_rm = arms
        else:
            arm_rm = rotmats

        def hand_at(h: int, k: int) -> torch.Tensor:  # hand h's vertices (object frame) at frame k
            v = body(rotmats[k:k + 1].float(), b, transl[k:k + 1].float(), vertices=hand_sets[h]).vertices[0]
            return (v - tt[k]) @ Rt[k]

        held = near
        if support > 0:  # only a moving object needs a hand (a still one may rest on a higher surface)
            mv = moving_frames(Rt.double().numpy(), tt.double().numpy())
            held = bridge_gaps(overlap_handovers(extend_to_support(near, mv, support), mv, ramp + 2, support), mv)
        if not_before > 0:
            held = held.copy()
            held[:not_before] = False
        rest = body.rest_joints(b)[0]
        st = {}  # per hand with segments: its anchors (wrist rotation, position, fingers per segment)
        for h in (0, 1):
            out = outs[h]
            score0 = score = 2 * deep[:, h] + fits[:, h]
            if holding is not None:  # frames where this hand holds (alone) anchor first
                score = score + 1.0 * ~holding[:, h]
            rr, rp = _wrist_in_object(out, h, Rt, tt)
            ff = rotmats[:, FINGERS[h]].numpy()

            shift_at = {}  # anchor frame -> its shift (the reach check below re-segments)

            def anchors(mask, score=score):  # segments of the mask that hold the hand on the object somewhere, their anchors
                found = []
                for a, z in segments(mask, gap, min_len):
                    if not near[a:z + 1, h].any():
                        continue
                    k = a + int(np.argmin(np.where(near[a:z + 1, h], score[a:z + 1], np.inf)))
                    if k not in shift_at:
                        local = hand_at(h, k)
                        sh = depenetrate(local, sdf) if depen else np.zeros(3)
                        if settle_gap is not None:
                            sh = sh + settle(local + torch.as_tensor(sh, dtype=torch.float32), sdf,
                                             gap=settle_gap, max_shift=on_m)
                        shift_at[k] = sh
                    found.append((a, z, k, shift_at[k]))
                return found

            mask = held[:, h].copy()
            found = anchors(mask)
            if support > 0 and (mask & ~near[:, h]).any():
                # extended frames the arm cannot reach with the anchor's wrist, even leaning, are not held after all
                sh_j, el_j, wr_j = CHAINS[h][1:]
                arm = float((rest[el_j] - rest[sh_j]).norm() + (rest[wr_j] - rest[el_j]).norm())
                shoulder = out.joints[:, sh_j].double().numpy()
                for a, z, k, sh in found:
                    target = np.einsum("tij,j->ti", Rt[a:z + 1].double().numpy(), rp[k] + sh) + tt[a:z + 1].double().numpy()
                    far = np.linalg.norm(target - shoulder[a:z + 1], axis=1) > arm + LEAN_REACH
                    mask[a:z + 1] &= ~(far & ~near[a:z + 1, h])
                found = anchors(mask)
            if not found:
                continue
            segs[h] = [(a, z, k) for a, z, k, _ in found]
            st[h] = {"rot": np.stack([rr[k] for _, _, k, _ in found]),
                     "pos": np.stack([rp[k] + sh for _, _, k, sh in found]),
                     "fing": np.stack([ff[k] for _, _, k, _ in found]),
                     "plain": ({(a, z): (k, sh) for a, z, k, sh in anchors(mask, score0)}  # the anchors without the hold bonus
                               if close is not None else {}),
                     "rr": rr, "rp": rp, "ff": ff}
        if close is not None:
            done = _close_pairs(close, segs, st)
            # frames where the object needs no hand (it rests): a segment only of those is not held
            # where no grip clears the surface it rests on (below)
            idle = ~need_hand_frames(Rt.double().numpy(), tt.double().numpy())
            drop = set()
            for h in st:
                o = 1 - h
                for s_i, (a, z, k) in enumerate(segs[h]):
                    if (h, s_i) in done:
                        continue
                    # the other hand counts only where it holds all along (not in a hand-over)
                    both = near[k, o] and near[a:z + 1, o].mean() > 0.9
                    other = hand_at(o, k).double().numpy() if both else None
                    got = close(h, a, z, k, st[h]["rot"][s_i], st[h]["pos"][s_i], st[h]["fing"][s_i], other,
                                wrist=_wrist_cost(arm_outs[h], arm_rm, Rt, tt, h, a, z,
                                                  rest[CHAINS[h][3]] - rest[CHAINS[h][2]]))
                    if got is None and idle[a:z + 1].all():  # a hand at a resting object, no grip clear of its
                        # surface: not held (held, it sank through the table; free, it is lifted clear of it)
                        drop.add((h, s_i))
                    elif got is None and (a, z) in st[h]["plain"]:  # nothing holds there: the anchor the lock takes without closing
                        k0, sh0 = st[h]["plain"][(a, z)]
                        st[h]["rot"][s_i], st[h]["pos"][s_i], st[h]["fing"][s_i] = (st[h]["rr"][k0], st[h]["rp"][k0] + sh0,
                                                                                 st[h]["ff"][k0])
                        segs[h][s_i] = (a, z, k0)
                    elif isinstance(got, tuple) and isinstance(got[0], str):  # ("span", f, g): held as it is in f..g
                        a2, z2 = max(a, int(got[1])), min(z, int(got[2]))
                        segs[h][s_i] = (a2, z2, k) if a2 <= z2 else (a, z, k)
                    elif got is not None and not isinstance(got, str):
                        st[h]["rot"][s_i], st[h]["pos"][s_i], st[h]["fing"][s_i] = got[:3]
                        if len(got) == 4:  # a new hand, held only in frames f..g: (rot, pos, fingers, ("span", f, g))
                            a2, z2 = max(a, int(got[3][1])), min(z, int(got[3][2]))
                            segs[h][s_i] = (a2, z2, k) if a2 <= z2 else (a, z, k)
            for h in list(st):
                keep = [i for i in range(len(segs[h])) if (h, i) not in drop]
                if len(keep) < len(segs[h]):
                    segs[h] = [segs[h][i] for i in keep]
                    for key in ("rot", "pos", "fing"):
                        st[h][key] = st[h][key][keep]
                    if not keep:
                        del st[h]
        for h in st:
            ss = [(a, z) for a, z, _ in segs[h]]
            # every frame takes the anchor of its nearest segment; weights 1 inside, ramps outside
            frames = np.arange(T)
            dist = np.full((T, len(ss)), np.inf)
            for s_, (a, z) in enumerate(ss):
                dist[:, s_] = np.where(frames < a, a - frames, np.where(frames > z, frames - z, 0))
            nearest = dist.argmin(1)
            dn = dist[frames, nearest]
            weight[:, h] = np.clip(1 - dn / (ramp + 1), 0, 1)
            rel_rot[:, h] = st[h]["rot"][nearest]
            rel_pos[:, h] = st[h]["pos"][nearest]
            fingers[:, h] = st[h]["fing"][nearest]
    return LockPlan(weight, rel_rot, rel_pos, fingers, segs, opening_weights(T, segs, ramp, shape_frames))


PAIR_OVERLAP = 0.8  # a segment of each hand overlapping by this share of the longer: held together
MERGE_COVER = 0.6  # holds of one hand covering this share of one of the other's: merged into one


def _merge_partners(segs: dict, st: dict, h: int) -> None:
    """Hand h's segments that together overlap MERGE_COVER of one segment of the other hand
    become one (spanning them, with the anchor of the longest): the other hand holds all along,
    so h lets go only in gaps the lock would otherwise leave between its holds."""
    o = 1 - h
    for a0, z0, _ in segs[o]:
        inside = [i for i, (a, z, _) in enumerate(segs[h]) if min(z, z0) >= max(a, a0)]
        if len(inside) < 2:
            continue
        cover = sum(min(segs[h][i][1], z0) - max(segs[h][i][0], a0) + 1 for i in inside)
        if cover < MERGE_COVER * (z0 - a0 + 1):
            continue
        keep = max(inside, key=lambda i: segs[h][i][1] - segs[h][i][0])
        merged = (segs[h][inside[0]][0], segs[h][inside[-1]][1], segs[h][keep][2])
        if segs[h][keep][:2] in st[h]["plain"]:
            st[h]["plain"][merged[:2]] = st[h]["plain"][segs[h][keep][:2]]
        rows = [i for i in range(len(segs[h])) if i == keep or i not in inside]
        for key in ("rot", "pos", "fing"):
            st[h][key] = st[h][key][rows]
        segs[h] = [merged if i == keep else segs[h][i] for i in rows]


def _close_pairs(close, segs: dict, st: dict) -> set:
    """Two-handed holds closed together: for each segment of the left hand and one of the right
    that overlap by PAIR_OVERLAP of the longer (the hands hold together, not a hand-over or a
    second hand helping for a while),
    ``close.pair(first, last, left anchor, right anchor)`` (anchors (rot, pos, fingers)) may
    return "keep" (they hold together as they are), two new anchors, or None (each hand is then
    closed by itself). Updates ``st``; returns the (hand, segment) pairs settled."""
    done = set()
    if not hasattr(close, "pair") or 0 not in st or 1 not in st:
        return done
    for h in (1, 0):  # several holds of one hand inside one of the other's: one hold (both carry it)
        _merge_partners(segs, st, h)
    for i0, (a0, z0, _) in enumerate(segs[0]):
        for i1, (a1, z1, _) in enumerate(segs[1]):
            if (1, i1) in done:
                continue
            lap = min(z0, z1) - max(a0, a1) + 1
            if lap < PAIR_OVERLAP * max(z0 - a0 + 1, z1 - a1 + 1):  # both hold through most of both
                continue
            got = close.pair(min(a0, a1), max(z0, z1), *[(st[h]["rot"][i], st[h]["pos"][i], st[h]["fing"][i])
                                                          for h, i in ((0, i0), (1, i1))])
            if got is None:
                continue
            if not isinstance(got, str):
                for h, i, g in ((0, i0, got[0]), (1, i1, got[1])):
                    st[h]["rot"][i], st[h]["pos"][i], st[h]["fing"][i] = g
            done |= {(0, i0), (1, i1)}
            break
    return done


WRIST_SWINGS_DEG = (-45.0, -30.0, -15.0, 0.0, 15.0, 30.0, 45.0)  # elbow swings ``_wrist_cost`` allows (as ``swivel_arms``)
WRIST_TURNS_DEG = (-60.0, -30.0, 0.0, 30.0, 60.0)  # forearm turns it allows (as ``pronate_forearms``)


def _wrist_cost(out, rotmats: torch.Tensor, R: torch.Tensor, t: torch.Tensor, h: int, a: int, z: int,
                bone: torch.Tensor):
    """(rel_rot (..., 3, 3), rel_pos (..., 3)[, frames]) (a wrist pose in the object frame held over
    frames a..z; ``frames`` indices into them, default all) -> (..., frames) degrees by which hand
    h's wrist and forearm would be beyond their range (``body.joint_range``), frame by frame: the
    motion's arm solved onto that wrist as the lock's IK solves it (``_apply``), then the elbow
    swung about the shoulder-wrist line (``swivel_arms``) and the forearm turned about its bone
    (``pronate_forearms``: ``bone``, its direction in the elbow's frame) as those steps would, where
    that brings the wrist nearer its range. ``cost.frames``: the segment's length."""
    from .body.joint_range import excess, forearm_angles, joint_excess

    dt = torch.float64
    c, s, e, w = CHAINS[h]
    Gs, Ge = out.transforms[a:z + 1, s, :3, :3].to(dt), out.transforms[a:z + 1, e, :3, :3].to(dt)
    Ps, Pe, Pw = (out.joints[a:z + 1, j].to(dt) for j in (s, e, w))
    Ro, to = R[a:z + 1].to(dt), t[a:z + 1].to(dt)
    side = "left" if h == 0 else "right"
    v, u = Ps - Pe, Pw - Pe
    la, lb = v.norm(dim=-1), u.norm(dim=-1)
    n = torch.cross(v, u, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    cos0 = ((v * u).sum(-1) / (la * lb)).clamp(-1, 1)
    psi = torch.deg2rad(torch.as_tensor(WRIST_SWINGS_DEG, dtype=dt))
    u_b = (bone / bone.norm().clamp_min(1e-9)).to(dt)
    turns = [(float(d), axis_angle_to_matrix(u_b * np.radians(d)).numpy()) for d in WRIST_TURNS_DEG]

    def cost(rel_rot, rel_pos, frames=None) -> np.ndarray:  # frames: indices into the segment (default all)
        sel = slice(None) if frames is None else torch.as_tensor(np.asarray(frames))
        Ro_, to_, Ps_, Pe_, Gs_, Ge_ = Ro[sel], to[sel], Ps[sel], Pe[sel], Gs[sel], Ge[sel]
        la_, lb_, n_, cos0_, u_ = la[sel], lb[sel], n[sel], cos0[sel], u[sel]
        rel = torch.as_tensor(np.asarray(rel_rot), dtype=dt)
        pos = torch.as_tensor(np.asarray(rel_pos), dtype=dt)
        lead = rel.shape[:-2]
        rel, pos = rel.reshape(-1, 1, 3, 3), pos.reshape(-1, 1, 3)  # (C, 1, ...)
        G_h = Ro_ @ rel  # (C, n, 3, 3) the hand held so
        P_t = torch.einsum("tij,ctj->cti", Ro_, pos) + to_
        dist = (P_t - Ps_).norm(dim=-1).clamp(min=(la_ - lb_).abs() + 1e-5, max=(la_ + lb_) * (1 - 1e-5))
        cos1 = ((la_ ** 2 + lb_ ** 2 - dist ** 2) / (2 * la_ * lb_)).clamp(-1, 1)
        Rb = axis_angle_to_matrix(n_ * (torch.acos(cos1) - torch.acos(cos0_))[..., None])  # 1. the elbow bends
        Pw1 = Pe_ + torch.einsum("ctij,tj->cti", Rb, u_)
        Rs = rot_between((Pw1 - Ps_).reshape(-1, 3), (P_t - Ps_).reshape(-1, 3)).reshape(Rb.shape)  # 2. the shoulder
        Ge2 = Rs @ Rb @ Ge_
        Re2 = (Gs_.transpose(-1, -2) @ Rb @ Ge_).numpy()  # the elbow's local rotation (a swing keeps it)
        axis = (P_t - Ps_) / (P_t - Ps_).norm(dim=-1, keepdim=True).clamp_min(1e-9)
        Pe2 = Ps_ + torch.einsum("ctij,tj->cti", Rs, Pe_ - Ps_)  # the elbow after the IK
        best, best_cost = None, None
        elbow = {d: joint_excess(f"{side}_elbow", Re2 @ Rt) for d, Rt in turns}  # the elbow within its own range
        for p in psi:  # 3. the elbow swung about the shoulder-wrist line, scored as swivel_arms scores it
            Rk = axis_angle_to_matrix(axis * p)
            Wl = ((Rk @ Ge2).transpose(-1, -2) @ G_h).numpy()
            lift = ((Ps_ + torch.einsum("ctij,ctj->cti", Rk, Pe2 - Ps_))[..., 2] - Pe2[..., 2]).clamp_min(0).numpy()
            swing = SWIVEL_COST_DEG * abs(float(np.degrees(p))) + RAISE_COST_DEG * lift
            for d, Rt in turns:  # 4. the forearm turned about its bone
                ex = excess(forearm_angles(Rt.T @ Wl, Re2 @ Rt, side))
                c_ = ex + swing + elbow[d] + PRONATE_COST_DEG * abs(d)
                if best is None:
                    best, best_cost = ex, c_
                else:
                    take = c_ < best_cost
                    best, best_cost = np.where(take, ex, best), np.where(take, c_, best_cost)
        return best.reshape(lead + best.shape[-1:])

    cost.frames = z - a + 1
    return cost


def _wrist_in_object(out, h: int, R: torch.Tensor, t: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Hand h's wrist in the object's frame per frame, from a body output: its global rotation
    R^T G (T, 3, 3) and position R^T (P - t) (T, 3), float64 arrays."""
    G = out.transforms[:, CHAINS[h][3], :3, :3]
    P = out.joints[:, CHAINS[h][3]]
    return ((R.transpose(1, 2) @ G).double().numpy(),
            torch.einsum("tji,tj->ti", R, P - t).double().numpy())


def depenetrate(pts: torch.Tensor, sdf, allow: float = 0.002, iters: int = 4, max_shift: float = 0.03) -> np.ndarray:
    """The translation (3,) that moves a hand (its object-frame vertices (N, 3)) out of the
    object until no vertex is deeper than ``allow``: steps along the depth-weighted mean outward
    normal of the vertices inside (the SDF's gradient), at most ``max_shift`` in all. Batched:
    vertices (F, N, 3) -> shifts (F, 3), one per frame."""
    single = pts.dim() == 2
    p = pts.detach().float().reshape(-1, *pts.shape[-2:]).clone()
    shift = torch.zeros(p.shape[0], 3)
    active = torch.ones(p.shape[0], dtype=torch.bool)
    for _ in range(iters):
        with torch.enable_grad():  # (plan runs under no_grad)
            q = p.clone().requires_grad_(True)
            d = sdf.query(q)  # (F, N)
            inside = (d < -allow) & active[:, None]
            if not bool(inside.any()):
                break
            (g,) = torch.autograd.grad((d * inside.float() * (-d.detach())).sum(), q)
        n = g.sum(1)  # the depth-weighted sum of the SDF's gradients at the vertices inside: outward
        nn_ = n.norm(dim=-1, keepdim=True)
        go = inside.any(1) & (nn_[:, 0] > 1e-9)
        step = (-d.detach().min(1).values - allow).clamp_min(0)
        new = shift + torch.where(go[:, None], n / nn_.clamp_min(1e-12) * step[:, None], torch.zeros_like(n))
        over = new.norm(dim=-1, keepdim=True)
        new = new * torch.clamp(max_shift / over.clamp_min(1e-12), max=1.0)
        p = p + (new - shift)[:, None]
        shift = new
        active = go & (shift.norm(dim=-1) < max_shift - 1e-9)
    out = shift.numpy().astype(np.float64)
    return out[0] if single else out


def settle(pts: torch.Tensor, sdf, gap: float = 0.001, allow: float = 0.002, iters: int = 4,
           max_shift: float = 0.01, band: float = 0.005) -> np.ndarray:
    """The translation (3,) that brings a hovering hand (its object-frame vertices (N, 3)) onto
    the surface: while its nearest vertex is farther than ``gap``, a step toward the object along
    the inward normal at the vertices within ``band`` of the nearest one, by the remaining gap; a
    step that would sink any vertex deeper than ``allow`` is halved (twice) or not taken; at most
    ``max_shift`` in all. A hand already touching (or inside) is left as it is. Batched like
    ``depenetrate``: (F, N, 3) -> (F, 3)."""
    single = pts.dim() == 2
    p = pts.detach().float().reshape(-1, *pts.shape[-2:]).clone()
    shift = torch.zeros(p.shape[0], 3)
    active = torch.ones(p.shape[0], dtype=torch.bool)
    for _ in range(iters):
        with torch.enable_grad():
            q = p.clone().requires_grad_(True)
            d = sdf.query(q)  # (F, N)
            dmin = d.detach().min(1).values
            active = active & (dmin > gap)
            if not bool(active.any()):
                break
            near = (d.detach() < (dmin + band)[:, None]) & active[:, None]
            (g,) = torch.autograd.grad((d * near.float()).sum(), q)
        n = -g.sum(1)  # inward: toward the surface at the nearest vertices
        nn_ = n.norm(dim=-1, keepdim=True)
        active = active & (nn_[:, 0] > 1e-9)
        step = n / nn_.clamp_min(1e-12) * (dmin - gap).clamp_min(0)[:, None]
        step = torch.where(active[:, None], step, torch.zeros_like(step))
        room = (max_shift - shift.norm(dim=-1, keepdim=True)).clamp_min(0)
        step = step * torch.clamp(room / step.norm(dim=-1, keepdim=True).clamp_min(1e-12), max=1.0)
        taken = torch.zeros_like(step)
        for _half in range(3):  # the full step, half, quarter: the first that sinks no vertex too deep
            with torch.no_grad():
                deep = sdf.query(p + step[:, None]).min(1).values
            ok = (deep >= -allow) & (taken.norm(dim=-1) == 0)
            taken = torch.where(ok[:, None], step, taken)
            step = step * 0.5
        p = p + taken[:, None]
        shift = shift + taken
        active = active & (taken.norm(dim=-1) > 1e-6) & (shift.norm(dim=-1) < max_shift - 1e-9)
    out = shift.numpy().astype(np.float64)
    return out[0] if single else out


def _apply(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
           obj_transl: torch.Tensor, weight: np.ndarray, lp: LockPlan) -> tuple[torch.Tensor, np.ndarray]:
    """One pass of the lock with the given weights (T, 2): rotmats (float64) and the wrist's
    distance from its (blended) target per frame and hand (T, 2), m."""
    dt = torch.float64
    rm = rotmats.to(dt).clone()
    W = torch.as_tensor(weight, dtype=dt)
    resid = np.zeros(weight.shape)
    if not (W > 0).any():
        return rm, resid
    bdt = body.v_template.dtype  # the body's own precision (never converted: it is shared)
    b = betas.reshape(1, -1).to(bdt)
    fk = lambda r, tr: body(r.to(bdt), b, tr.to(bdt))  # noqa: E731
    Ro, to = obj_rot.to(dt), obj_transl.to(dt)
    with torch.no_grad():
        out = fk(rm, transl)
        G = out.transforms[..., :3, :3].to(dt)
        P = out.joints.to(dt)
        targets = {}
        for h in (0, 1):
            f = torch.nonzero(W[:, h] > 0)[:, 0]
            if len(f) == 0:
                continue
            c, s, e, w = CHAINS[h]
            wt = W[f, h]
            Rk, tk = Ro[f], to[f]
            rel_R = torch.as_tensor(lp.rel_rot[f.numpy(), h], dtype=dt)
            rel_p = torch.as_tensor(lp.rel_pos[f.numpy(), h], dtype=dt)
            G_lock = Rk @ rel_R
            P_lock = torch.einsum("tij,tj->ti", Rk, rel_p) + tk
            Gc, Gs, Ge, Gw = G[f, c], G[f, s], G[f, e], G[f, w]
            Ps, Pe, Pw = P[f, s], P[f, e], P[f, w]
            # blended targets
            P_t = Pw + wt[:, None] * (P_lock - Pw)
            q = slerp(matrix_to_quaternion(Gw), matrix_to_quaternion(G_lock), wt[:, None])
            G_t = quaternion_to_matrix(q)
            # 1. the elbow bends so |shoulder -> wrist| = |shoulder -> target|
            v, u = Ps - Pe, Pw - Pe
            la, lb = v.norm(dim=-1), u.norm(dim=-1)
            dist = soft_reach((P_t - Ps).norm(dim=-1), la + lb).clamp(min=(la - lb).abs() + 1e-5, max=(la + lb) * (1 - 1e-5))
            cos0 = ((v * u).sum(-1) / (la * lb)).clamp(-1, 1)
            cos1 = ((la ** 2 + lb ** 2 - dist ** 2) / (2 * la * lb)).clamp(-1, 1)
            n = torch.cross(v, u, dim=-1)
            nn_ = n.norm(dim=-1, keepdim=True)
            straight = nn_[:, 0] < 1e-6 * la * lb
            if straight.any():  # a straight arm: bend about the axis the other frames bend about
                n_loc = torch.einsum("tji,tj->ti", Gs, n / nn_.clamp_min(1e-12))
                ok = ~straight
                ref = n_loc[ok].mean(0) if ok.any() else torch.tensor([0.0, 0.0, 1.0], dtype=dt)
                n = torch.where(straight[:, None], torch.einsum("tij,j->ti", Gs, ref / ref.norm().clamp_min(1e-12)), n)
                nn_ = n.norm(dim=-1, keepdim=True)
            n = n / nn_.clamp_min(1e-12)
            phi = torch.acos(cos1) - torch.acos(cos0)
            Rb = axis_angle_to_matrix(n * phi[:, None])
            Ge1 = Rb @ Ge
            Pw1 = Pe + torch.einsum("tij,tj->ti", Rb, u)
            # 2. the shoulder swings the arm onto the target
            Rs = rot_between(Pw1 - Ps, P_t - Ps)
            Gs2 = Rs @ Gs
            Ge2 = Rs @ Ge1
            rm[f, s] = Gc.transpose(1, 2) @ Gs2
            rm[f, e] = Gs2.transpose(1, 2) @ Ge2
            # 3. the wrist takes the target rotation; the fingers the anchor's
            rm[f, w] = Ge2.transpose(1, 2) @ G_t
            F0 = matrix_to_quaternion(rm[f][:, FINGERS[h]])
            F1 = matrix_to_quaternion(torch.as_tensor(lp.fingers[f.numpy(), h], dtype=dt))
            rm[f[:, None], torch.as_tensor(FINGERS[h])[None]] = quaternion_to_matrix(slerp(F0, F1, wt[:, None, None]))
            targets[h] = (f, P_t)
        if targets:
            Pn = fk(rm, transl).joints.to(dt)
            for h, (f, P_t) in targets.items():
                resid[f.numpy(), h] = (Pn[f, CHAINS[h][3]] - P_t).norm(dim=-1).numpy()
    return rm, resid


SOFT_REACH_M = 0.015  # the last this much of an arm's reach is approached softly (``soft_reach``)


def soft_reach(dist: torch.Tensor, length: torch.Tensor) -> torch.Tensor:
    """The shoulder-to-wrist distance the arm IK solves for a target ``dist`` away, for an arm of
    ``length``: the target's own up to SOFT_REACH_M short of the straight arm, beyond that one
    that approaches the straight arm smoothly and never reaches it (soft IK). Near full extension
    the elbow's bend changes without bound for a millimetre of target: a torso that sways a
    centimetre snapped a straight-held arm between 1 and 30 degrees from one frame to the next.
    The wrist is then short of the target by at most SOFT_REACH_M / e at the straight arm's reach
    (5.5 mm); ``lean`` brings such targets within the soft zone where the torso can."""
    ds = length - SOFT_REACH_M
    soft = ds + SOFT_REACH_M * (1 - torch.exp(-(dist - ds) / SOFT_REACH_M))
    return torch.where(dist > ds, soft, dist)


SWIVEL_MAX_DEG = 45.0  # the farthest an elbow is swung about its shoulder-wrist line
SWIVEL_STEP_DEG = 5.0
SWIVEL_COST_DEG = 0.15  # per degree of swing: the model's own elbow is preferred where the wrist allows
RAISE_COST_DEG = 200.0  # per metre the swing raises the elbow (a lifted, "chicken-wing" elbow)


def swivel_arms(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor,
                window: int = 9) -> tuple[torch.Tensor, dict]:
    """Each arm swung about its shoulder-wrist line where that brings the wrist within its
    anatomical range (``body.joint_range``): a wrist bent sideways or twisted past what a forearm
    allows is, for most hand poses, an elbow in the wrong place. The hand's position and rotation
    and the fingers are unchanged (the wrist lies on the line), so every hold and contact is as it
    was; only the shoulder's and the wrist's local rotations change. Per frame, swings of up to
    ``SWIVEL_MAX_DEG`` are scored by the wrist's excess over its range, the swing itself and any
    lifting of the elbow; the scores are averaged over ``window`` frames before the best is taken
    and the chosen swing is smoothed again, so the elbow moves as smoothly as the arm did.
    Returns rotmats and {"swivel_frames": [left, right], "swivel_max_deg": [..]}."""
    from .body.joint_range import ELBOW, WRIST, excess, forearm_angles

    T = rotmats.shape[0]
    dt = torch.float64
    rm = rotmats.to(dt).clone()
    bdt = body.v_template.dtype
    with torch.no_grad():
        out = body(rm.to(bdt), betas.reshape(1, -1).to(bdt), transl.to(bdt))
    G = out.transforms[..., :3, :3].to(dt)
    P = out.joints.to(dt)
    psi = torch.deg2rad(torch.arange(-SWIVEL_MAX_DEG, SWIVEL_MAX_DEG + 1e-9, SWIVEL_STEP_DEG, dtype=dt))  # (K,)
    K = len(psi)
    report = {"swivel_frames": [0, 0], "swivel_max_deg": [0.0, 0.0]}
    for h, side in ((0, "left"), (1, "right")):
        c, s, e, w = CHAINS[h]
        axis = P[:, w] - P[:, s]
        axis = axis / axis.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        Rk = axis_angle_to_matrix(axis[None] * psi[:, None, None])  # (K, T, 3, 3)
        Ge_k = Rk @ G[None, :, e]
        Wl_k = Ge_k.transpose(-1, -2) @ G[None, :, w]  # the wrist's local rotation after each swing
        Re = rm[:, ELBOW[side]].numpy()
        ang = forearm_angles(Wl_k.numpy(), np.broadcast_to(Re, (K,) + Re.shape), side)
        over = excess(ang)  # (K, T) degrees
        if not (over[K // 2] > 0).any():
            continue  # within range all along as it is
        Pe_k = P[None, :, s] + torch.einsum("ktij,tj->kti", Rk, P[:, e] - P[:, s])
        lift = (Pe_k[..., 2] - P[None, :, e, 2]).clamp_min(0).numpy()
        cost = over + SWIVEL_COST_DEG * np.degrees(np.abs(psi.numpy()))[:, None] + RAISE_COST_DEG * lift
        cost = uniform_filter1d(cost, window, axis=1, mode="nearest")
        best = psi.numpy()[np.argmin(cost, axis=0)]
        best = uniform_filter1d(best, window, mode="nearest")
        if np.abs(best).max() < 1e-9:
            continue
        Rb = axis_angle_to_matrix(axis * torch.as_tensor(best, dtype=dt)[:, None])
        Gs2, Ge2 = Rb @ G[:, s], Rb @ G[:, e]
        rm[:, s] = G[:, c].transpose(1, 2) @ Gs2
        rm[:, w] = Ge2.transpose(1, 2) @ G[:, w]
        report["swivel_frames"][h] = int((np.abs(best) > 1e-6).sum())
        report["swivel_max_deg"][h] = float(np.degrees(np.abs(best).max()))
    return rm.to(rotmats.dtype), report


PRONATE_MAX_DEG = 60.0  # the most forearm twist moved between the wrist and the elbow
PRONATE_STEP_DEG = 2.5
PRONATE_COST_DEG = 0.01  # per degree moved: the model's own split is preferred where the wrist allows


def pronate_forearms(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, window: int = 9
                     ) -> tuple[torch.Tensor, dict]:
    """Each forearm turned about its own bone (pronation / supination) where that brings the wrist
    within its anatomical range (``body.joint_range``): a hand bent sideways past the little
    range of radial-ulnar deviation is, with the forearm turned, a hand bent in flexion, whose
    range is four times larger; that is how a person's wrist takes such a pose. The twist is
    moved from the wrist to the elbow joint (the elbow's rotation turns by tau about the
    elbow-to-wrist bone, the wrist's back by -tau), so the hand's position and rotation, the
    fingers and the elbow's bend are unchanged, and so is the forearm's total twist; only where
    the wrist's flexion and deviation are read from turns (the elbow kept within its own range). Per frame, turns of up to
    ``PRONATE_MAX_DEG`` are scored by the wrist's excess over its range and the turn itself;
    scores are averaged over ``window`` frames, the best taken and smoothed again.
    Returns rotmats and {"pronate_frames": [left, right], "pronate_max_deg": [..]}."""
    from .body.joint_range import ELBOW, WRIST, excess, forearm_angles, joint_excess

    dt = torch.float64
    rm = rotmats.to(dt).clone()
    bdt = body.v_template.dtype
    with torch.no_grad():
        J0 = body.rest_joints(betas.reshape(1, -1).to(bdt))[0].to(dt)
    tau = torch.deg2rad(torch.arange(-PRONATE_MAX_DEG, PRONATE_MAX_DEG + 1e-9, PRONATE_STEP_DEG, dtype=dt))  # (K,)
    K = len(tau)
    report = {"pronate_frames": [0, 0], "pronate_max_deg": [0.0, 0.0]}
    for h, side in ((0, "left"), (1, "right")):
        e, w = ELBOW[side], WRIST[side]
        u = J0[w] - J0[e]
        u = u / u.norm().clamp_min(1e-9)  # the forearm bone in the elbow's frame (rest frames are the world's)
        Rt = axis_angle_to_matrix(u[None] * tau[:, None])  # (K, 3, 3)
        Re_k = rm[None, :, e] @ Rt[:, None]  # (K, T, 3, 3)
        Rw_k = Rt.transpose(1, 2)[:, None] @ rm[None, :, w]
        over = excess(forearm_angles(Rw_k.numpy(), Re_k.numpy(), side))  # (K, T)
        if not (over[K // 2] > 0).any():
            continue
        over = over + joint_excess(f"{side}_elbow", Re_k.numpy())  # the elbow kept within its own range
        cost = over + PRONATE_COST_DEG * np.degrees(np.abs(tau.numpy()))[:, None]
        cost = uniform_filter1d(cost, window, axis=1, mode="nearest")
        best = uniform_filter1d(tau.numpy()[np.argmin(cost, axis=0)], window, mode="nearest")
        if np.abs(best).max() < 1e-9:
            continue
        Rb = axis_angle_to_matrix(u[None] * torch.as_tensor(best, dtype=dt)[:, None])  # (T, 3, 3)
        rm[:, e] = rm[:, e] @ Rb
        rm[:, w] = Rb.transpose(1, 2) @ rm[:, w]
        report["pronate_frames"][h] = int((np.abs(best) > 1e-6).sum())
        report["pronate_max_deg"][h] = float(np.degrees(np.abs(best).max()))
    return rm.to(rotmats.dtype), report


TORSO = (J["spine1"], J["spine2"], J["spine3"])


def lean(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
         obj_transl: torch.Tensor, weight: np.ndarray, lp: LockPlan, slack: float = SOFT_REACH_M, max_angle: float = 0.35,
         window: int = 10, iters: int = 25, tol: float = 0.005) -> tuple[torch.Tensor, int]:
    """Where a fully locked wrist's target is beyond its arm's reach (the model left the body too far
    from where the object goes), the torso leans towards it: small rotations of the three spine
    joints and both collars, as little and as smooth over time as brings every locked shoulder
    within reach (arm length less ``slack``; only where the target is beyond it by more than
    ``tol``) - the whole body reaches, not the arm alone. The
    pelvis, legs and feet do not move, nor does any frame farther than ``window`` frames from one
    out of reach by more than ``tol``. Solved for all frames at once (L-BFGS on the shoulders' forward kinematics,
    each rotation at most ``max_angle`` rad per axis). Returns rotmats (float64, a new tensor)
    and the number of frames that lean. Works inside a caller's
    ``no_grad`` or ``inference_mode`` (the solve needs gradients)."""
    with torch.inference_mode(False), torch.enable_grad():
        return _lean(body, betas.clone(), rotmats.to(torch.float64, copy=True), transl.clone(), obj_rot.clone(),
                     obj_transl.clone(), weight, lp, slack, max_angle, window, iters, tol)


def _lean(body, betas, rotmats, transl, obj_rot, obj_transl, weight, lp, slack, max_angle, window, iters, tol):
    dt = torch.float64
    rm = rotmats  # a float64 copy of the caller's (``lean``)
    W = torch.as_tensor(weight, dtype=dt)
    if not (W > 0).any():
        return rm, 0
    bdt = body.v_template.dtype
    b = betas.reshape(1, -1).to(bdt)
    n = fmt.NUM_BODY_JOINTS + 1
    rest = body.rest_joints(b)[0].to(dt)
    tr = transl.to(dt)
    Ro, to = obj_rot.to(dt), obj_transl.to(dt)
    with torch.no_grad():
        out = body(rm.to(bdt), b, tr.to(bdt))
        P = out.joints.to(dt)
    targets, reach, sh_ids = {}, {}, {}
    for h in (0, 1):
        _, s, e, w = CHAINS[h]
        rel_p = torch.as_tensor(lp.rel_pos[:, h], dtype=dt)
        P_lock = torch.einsum("tij,tj->ti", Ro, rel_p) + to
        targets[h] = P[:, w] + W[:, h, None] * (P_lock - P[:, w])
        reach[h] = float((rest[e] - rest[s]).norm() + (rest[w] - rest[e]).norm()) - slack
        sh_ids[h] = s

    # each frame's shortfall by its lock weight: held frames lean in full, the ramps onto and off a
    # hold by their weight (the body leans in as the hand comes; a ramp out of reach straightened the arm)
    def shortfall(r, sl=slice(None)):
        joints, _ = body.forward_kinematics(r[:, :n], rest)
        joints = joints + tr[sl, None]
        return torch.stack([((targets[h][sl] - joints[:, sh_ids[h]]).norm(dim=-1) - reach[h]).clamp_min(0)
                            * W[sl, h] for h in (0, 1)], 1)  # (frames, 2)

    with torch.no_grad():
        s0 = shortfall(rm)
    need = (s0 > tol).any(1).numpy()
    if not need.any():
        return rm, 0
    joints_ = list(TORSO) + [CHAINS[0][0], CHAINS[1][0]]
    # only frames within ``window`` of a shortfall may lean (the others stay exactly as they were);
    # solved on the span of those frames
    free_all = minimum_filter1d((~need).astype(np.uint8), 2 * window + 1, mode="nearest") == 0
    lo, hi = np.flatnonzero(free_all)[[0, -1]]
    sl = slice(int(lo), int(hi) + 1)
    free = torch.as_tensor(free_all[sl])
    sub = rm[sl]
    base = sub[:, joints_]
    theta = torch.zeros(len(sub), len(joints_), 3, dtype=dt, requires_grad=True)

    def leaned(th):
        aa = max_angle * torch.tanh(th / max_angle) * free[:, None, None]  # each component at most max_angle
        r = sub.clone()
        r[:, joints_] = base @ axis_angle_to_matrix(aa)
        return r

    opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        sf = shortfall(leaned(theta), sl)
        loss = (sf / 0.01).pow(2).sum() + 0.1 * (theta / 0.1).pow(2).sum() \
            + 10.0 * ((theta[1:] - theta[:-1]) / 0.1).pow(2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        rm[sl] = leaned(theta.detach())
    return rm, int((rm[sl][:, joints_] != base).flatten(1).any(1).sum())


def apply(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
          obj_transl: torch.Tensor, lp: LockPlan, reach_tol: float = 0.01, lean_torso: bool = True
          ) -> tuple[torch.Tensor, dict]:
    """rotmats (T, 55, 3, 3) with the plan's hands locked, and a report. Where the arm cannot
    reach the locked wrist (the model left the body too far from where the object goes), the
    torso first leans towards it (``lean``; ``lean_torso=False``: not); where it still cannot, the
    lock lets go gradually (full lock up to ``reach_tol`` of residual, none from twice that,
    smoothed over +-2 frames) and the hand keeps the model's own pose there, rather than being
    left short of the object with its grasp rotation (which pushes the fingers into it)."""
    w = np.asarray(lp.weight, dtype=np.float64)
    rotmats = rotmats_in = _open_fingers(rotmats, lp.opening)  # the hand opens before it closes on the object
    if lean_torso:
        rotmats, leaned = lean(body, betas, rotmats_in, transl, obj_rot, obj_transl, w, lp)
    else:
        leaned = 0
    rm, resid = _apply(body, betas, rotmats, transl, obj_rot, obj_transl, w, lp)
    released = [0, 0]
    released_mask = np.zeros(w.shape, bool)
    # only a held wrist that cannot be reached lets go: a hand on its way in (the ramp) that falls
    # short of its blended target lets go of nothing, and releasing it (widened and faded below)
    # took the first frames of the hold with it
    short = np.where(w >= 1 - 1e-9, resid, 0.0)
    if (short > reach_tol).any():
        keep = np.clip((2 * reach_tol - short) / reach_tol, 0, 1)  # (T, 2)
        keep = minimum_filter1d(keep, 5, axis=0, mode="nearest")  # widen the release by 2 frames
        keep = uniform_filter1d(keep, 5, axis=0, mode="nearest")  # and fade it in and out
        w2 = w * keep
        released_mask = (w > 0) & (w2 < w - 1e-6)
        released = [int(released_mask[:, h].sum()) for h in (0, 1)]
        if lean_torso and (released_mask & (w >= 1 - 1e-9)).any():  # no leaning towards a hold let go of
            rotmats, leaned = lean(body, betas, rotmats_in, transl, obj_rot, obj_transl, w2, lp)
        rm, resid = _apply(body, betas, rotmats, transl, obj_rot, obj_transl, w2, lp)
        w = w2
    full = w >= 1 - 1e-9
    report = {"weight": w, "locked_frames": [int((w[:, h] > 0).sum()) for h in (0, 1)], "leaned_frames": leaned,
              "released_frames": released, "released": released_mask,
              "residual_m": [float(resid[full[:, h], h].max()) if full[:, h].any() else 0.0 for h in (0, 1)]}
    return rm.to(rotmats_in.dtype), report


def unsink(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
           obj_transl: torch.Tensor, sdf, held: np.ndarray | None = None, allow: float = 0.002) -> tuple[torch.Tensor, dict]:
    """Frames the lock does not hold fully (``held`` (T, 2) weights; None: no frame is held)
    where a hand still sinks into the object deeper than ``allow``: the hand is moved out
    (``depenetrate``, per frame, the shifts averaged over +-2 frames so the hand does not jitter)
    by the same arm IK, its rotation and fingers unchanged. Returns rotmats and the frames moved."""
    T = rotmats.shape[0]
    held = np.zeros((T, 2)) if held is None else held
    bdt = body.v_template.dtype
    b = betas.reshape(1, -1).to(bdt)
    Rt, tt = obj_rot.to(bdt), obj_transl.to(bdt)
    with torch.no_grad():
        out = body(rotmats.to(bdt), b, transl.to(bdt), vertices=torch.cat([body.vertex_set("left_hand"),
                                                                            body.vertex_set("right_hand")]))
        local = torch.einsum("tji,tkj->tki", Rt, out.vertices - tt[:, None])
        d = sdf.query(local)
    nl = len(body.vertex_set("left_hand"))
    shifts = {}
    for h, sl in ((0, slice(0, nl)), (1, slice(nl, None))):
        frames = np.flatnonzero((d[:, sl].min(1).values.numpy() < -allow) & (held[:, h] < 1 - 1e-9))
        if len(frames) == 0:
            continue
        shift = np.zeros((T, 3))
        shift[frames] = depenetrate(local[frames, sl], sdf, allow=allow)
        smooth = uniform_filter1d(shift, 5, axis=0, mode="constant")
        # a sunken frame keeps at least its own shift (averaging must not leave it inside)
        smooth[frames] = np.where(np.linalg.norm(smooth[frames], axis=1, keepdims=True)
                                  < np.linalg.norm(shift[frames], axis=1, keepdims=True), shift[frames], smooth[frames])
        shifts[h] = smooth
    rm, moved = shift_hands(body, betas, rotmats, transl, obj_rot, obj_transl, out, shifts, held)
    return rm, {"unsunk_frames": moved}


def shift_hands(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor,
                obj_rot: torch.Tensor, obj_transl: torch.Tensor, out, shifts: dict, held: np.ndarray
                ) -> tuple[torch.Tensor, list]:
    """Move each hand h of ``shifts`` {h: (T, 3) object-frame shifts of its wrist} by the arm IK of
    the lock, its rotation and fingers as they are (``out``: the body's output for ``rotmats``), in
    the frames its shift is not zero and the lock does not hold it fully (``held`` (T, 2) weights).
    Returns rotmats and the frames moved per hand."""
    T = rotmats.shape[0]
    bdt = body.v_template.dtype
    weight = np.zeros((T, 2))
    rel_rot = np.tile(np.eye(3), (T, 2, 1, 1))
    rel_pos = np.zeros((T, 2, 3))
    fingers = np.tile(np.eye(3), (T, 2, 15, 1, 1))
    for h, shift in shifts.items():
        weight[(np.linalg.norm(shift, axis=1) > 1e-6) & (held[:, h] < 1 - 1e-9), h] = 1.0
        rel_rot[:, h], rp = _wrist_in_object(out, h, obj_rot.to(bdt), obj_transl.to(bdt))
        rel_pos[:, h] = rp + shift
        fingers[:, h] = rotmats[:, FINGERS[h]].double().numpy()
    if not weight.any():
        return rotmats.clone(), [0, 0]
    lp = LockPlan(weight, rel_rot, rel_pos, fingers, {})
    rm, _ = _apply(body, betas, rotmats, transl, obj_rot, obj_transl, weight, lp)
    return rm.to(rotmats.dtype), [int(weight[:, h].sum()) for h in (0, 1)]


def lock(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
         obj_transl: torch.Tensor, sdf, lp: LockPlan, lean: bool = True, unsink_passes: int = 3,
         surface_points: np.ndarray | None = None, cancel=None, chunk: int = LOCK_CHUNK) -> tuple[torch.Tensor, dict]:
    """``lock_part`` over the motion in parts of ``chunk`` frames (each with LOCK_MARGIN frames of
    context either side, which covers every temporal filter of the lock), so memory stays bounded
    and ``cancel`` is honoured between parts; the resting surface is judged over the whole motion."""
    T = rotmats.shape[0]
    if T <= chunk + LOCK_MARGIN:
        return lock_part(body, betas, rotmats, transl, obj_rot, obj_transl, sdf, lp, lean, unsink_passes,
                         surface_points)
    planes = None
    if surface_points is not None:
        from .resting_surface import resting_planes

        planes = resting_planes(obj_rot.double().numpy(), obj_transl.double().numpy(), np.asarray(surface_points))
    out = rotmats.clone()
    report: dict = {}
    for s in range(0, T, chunk):
        check_cancel(cancel)
        e = min(T, s + chunk)
        a, b = max(0, s - LOCK_MARGIN), min(T, e + LOCK_MARGIN)
        part = None if planes is None else (planes[0][a:b], planes[1][a:b])
        rm, rep = lock_part(body, betas, rotmats[a:b], transl[a:b], obj_rot[a:b], obj_transl[a:b], sdf, lp.part(a, b),
                            lean, unsink_passes, surface_points, planes=part)
        out[s:e] = rm[s - a:e - a].to(out.dtype)
        rep["released"] = rep["released"][s - a:e - a]
        for k, v in rep.items():
            if k not in report:
                report[k] = v
            elif k == "released":
                report[k] = np.concatenate([report[k], v])
            elif k in ("residual_m", "swivel_max_deg"):
                report[k] = [max(x, y) for x, y in zip(report[k], v)]
            elif isinstance(v, list):
                report[k] = [x + y for x, y in zip(report[k], v)]
            else:
                report[k] = report[k] + v
    return out, report


def lock_part(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
              obj_transl: torch.Tensor, sdf, lp: LockPlan, lean: bool = True, unsink_passes: int = 3,
              surface_points: np.ndarray | None = None, planes: tuple | None = None) -> tuple[torch.Tensor, dict]:
    """``apply`` the plan (``lean``: the torso may lean to reach), then ``unsink`` the frames it does
    not hold - again while a hand still sinks deeper than its tolerance (each pass is one
    first-order step out along the SDF's normal; at most ``unsink_passes``); with the object's
    ``surface_points``, lift hands out of the surface it rests on (``resting_surface.lift_clear``,
    at most ``unsink_passes``;
    ``planes``: its ``resting_planes`` for these frames, when judged over a longer motion); last
    swing the elbows where that brings a wrist within its range (``swivel_arms``), then turn the
    forearms where that does (``pronate_forearms``)."""
    rm, rep = apply(body, betas, rotmats, transl, obj_rot, obj_transl, lp, lean_torso=lean)
    w = rep.pop("weight")
    moved = [0, 0]
    for _ in range(unsink_passes):
        rm, rep2 = unsink(body, betas, rm, transl, obj_rot, obj_transl, sdf, w)
        if not any(rep2["unsunk_frames"]):
            break
        moved = [max(a, b) for a, b in zip(moved, rep2["unsunk_frames"])]
    lifted = [0, 0]
    if surface_points is not None:
        from .resting_surface import lift_clear

        rm, rep3 = lift_clear(body, betas, rm, transl, obj_rot, obj_transl, sdf, np.asarray(surface_points), w,
                              planes=planes, passes=unsink_passes)
        lifted = rep3["lifted_frames"]
    rm, rep4 = swivel_arms(body, betas, rm, transl)
    rm, rep5 = pronate_forearms(body, betas, rm)
    return rm, {**rep, "unsunk_frames": moved, "lifted_frames": lifted, **rep4, **rep5}


def lock_result(scene, res, cancel=None, settle_gap: float | None = 0.001, support: int = 15,
                lean: bool = True, close_fingers: bool = True, upright: bool = False) -> list[LockPlan]:
    """Lock every candidate of a sampling result (``sampling.SampleResult``, 15 Hz) in place;
    returns each candidate's plan (for the request's frames). ``close_fingers``: each held
    segment's hand is closed on the object with opposition first (``finger_closure``);
    ``upright``: after planning (on the motion as sampled), the trunk is set upright
    (``posture.upright``) before the arms are solved onto the grasps; where the locked hands then
    bring the object to the mouth, the trunk, neck and head meet its rim (``mouth.to_mouth``) and the
    arms are solved again from there."""
    plans = []
    closer = None
    if close_fingers:
        from .finger_closure import plan_closer

        closer = plan_closer(scene)
    for i in range(res.rotmats.shape[0]):
        check_cancel(cancel)
        arms = None
        if upright:
            from .posture import upright as set_upright

            arms, _ = set_upright(res.rotmats[i])
        lp = plan(scene.body, scene.betas, res.rotmats[i], res.transl[i], scene.obj_rot, scene.obj_transl, scene.sdf,
                  scene.hand_ids, settle_gap=settle_gap, support=support, close=closer,
                  not_before=res.reached[i] if i < len(res.reached) else 0, arms=arms)
        if upright:
            res.rotmats[i] = arms
        sampled = res.rotmats[i].clone()
        res.rotmats[i], _ = lock(scene.body, scene.betas, res.rotmats[i], res.transl[i], scene.obj_rot,
                                 scene.obj_transl, scene.sdf, lp, lean=lean, surface_points=scene.geom.surface_points,
                                 cancel=cancel)
        if upright:  # where the locked hands bring the object to the mouth, the head meets it, and the arms
            # are solved again onto the grasps from the trunk that bent (the lock's lean kept)
            from .naturalness import rim_points
            from .mouth import MOUTH_JOINTS, to_mouth

            centre = (scene.obj_transl.double() + scene.obj_rot.double() @ torch.as_tensor(
                np.asarray(scene.geom.centroid, np.float64))).numpy()
            rim = rim_points(scene.geom.surface_points, scene.obj_rot[0].double().numpy())
            bent, n = to_mouth(scene.body, scene.betas, res.rotmats[i], res.transl[i], scene.obj_rot,
                               scene.obj_transl, scene.sdf, centre, rim=rim)
            if n:
                check_cancel(cancel)
                trunk = list(MOUTH_JOINTS)
                sampled[:, trunk] = bent[:, trunk].to(sampled.dtype)
                res.rotmats[i], _ = lock(scene.body, scene.betas, sampled, res.transl[i], scene.obj_rot,
                                         scene.obj_transl, scene.sdf, lp, lean=lean,
                                         surface_points=scene.geom.surface_points, cancel=cancel)
        if i < len(res.reached) and res.reached[i] > 0:  # the reach from the stance ends on the grip
            from .posture import reach_from_stance

            res.rotmats[i] = reach_from_stance(res.rotmats[i], res.reached[i], 15.0)
        plans.append(lp)
    return plans
