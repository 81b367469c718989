"""Grasp lock: a held hand moves rigidly with the object (no in-grasp sliding).

The network and guidance leave a held hand drifting over the object's surface from frame to
frame (docs/SAMPLING.md: 70-150 mm/s of in-grasp sliding against ~0 in the training data).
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
   they were. Where a target is beyond the arm's reach the lock lets go (``apply``).
4. **Un-sinking.** Frames not fully held where a hand still sinks into the object: the hand is
   moved out along the SDF's normal by the same arm IK (``unsink``).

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
from .body.model import BodyModel
from .data.clips import _slerp
from .guidance import check_cancel
from .rotations import axis_angle_to_matrix, matrix_to_quaternion, quaternion_to_matrix

J = fmt.JOINT_INDEX
CHAINS = {0: (J["left_collar"], J["left_shoulder"], J["left_elbow"], fmt.LEFT_WRIST),
          1: (J["right_collar"], J["right_shoulder"], J["right_elbow"], fmt.RIGHT_WRIST)}
FINGERS = {0: list(fmt.LEFT_HAND_JOINTS), 1: list(fmt.RIGHT_HAND_JOINTS)}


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


@dataclass
class LockPlan:
    """Per frame and hand: the lock weight (0 = the motion's own hand, 1 = the anchor) and the
    anchor (object-frame wrist rotation and position, finger rotations) of the nearest segment."""
    weight: np.ndarray  # (T, 2)
    rel_rot: np.ndarray  # (T, 2, 3, 3)
    rel_pos: np.ndarray  # (T, 2, 3)
    fingers: np.ndarray  # (T, 2, 15, 3, 3)
    segments: dict  # {hand: [(first, last, anchor frame)]}

    def at(self, src_t: np.ndarray, dst_t: np.ndarray) -> "LockPlan":
        """The plan at other times (seconds): weights linearly, anchors from the nearest frame."""
        w = np.stack([np.interp(dst_t, src_t, self.weight[:, h]) for h in (0, 1)], 1)
        near = np.clip(np.searchsorted(src_t, dst_t), 0, len(src_t) - 1)
        prev = np.clip(near - 1, 0, len(src_t) - 1)
        near = np.where(np.abs(src_t[prev] - dst_t) < np.abs(src_t[near] - dst_t), prev, near)
        return LockPlan(w, self.rel_rot[near], self.rel_pos[near], self.fingers[near], {})


def plan(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
         obj_transl: torch.Tensor, sdf, contact_ids: dict, on_m: float = 0.01, gap: int = 2, min_len: int = 3,
         ramp: int = 4, depen: bool = True) -> LockPlan:
    """The lock plan of one motion: rotmats (T, 55, 3, 3), transl (T, 3), the object's poses
    (T, 3, 3), (T, 3) and SDF grid (object frame); ``contact_ids`` {hand: vertex ids v_s}.
    ``depen``: an anchor hand that still sinks into the object is moved out (``depenetrate``)."""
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
        for h in (0, 1):
            ids = torch.cat([hand_sets[h], contact_ids[h]])
            out = body(rotmats.float(), b, transl.float(), vertices=ids)
            local = torch.einsum("tji,tkj->tki", Rt, out.vertices - tt[:, None])
            d = sdf.query(local)  # (T, n)
            nh = len(hand_sets[h])
            dmin = d[:, :nh].min(1).values.numpy()
            ss = segments(dmin < on_m, gap, min_len)
            if not ss:
                continue
            deepest = (-d[:, :nh].min(1).values).clamp_min(0).numpy()
            fit = d[:, nh:].abs().clamp_max(0.02).mean(1).numpy()
            score = 2 * deepest + fit
            rr, rp = _wrist_in_object(out, h, Rt, tt)
            ff = rotmats[:, FINGERS[h]].numpy()
            centres, shifts = [], []
            for a, z in ss:
                k = a + int(np.argmin(score[a:z + 1]))
                segs[h].append((a, z, k))
                centres.append(k)
                shifts.append(depenetrate(local[k, :nh], sdf) if depen else np.zeros(3))
            # every frame takes the anchor of its nearest segment; weights 1 inside, ramps outside
            frames = np.arange(T)
            dist = np.full((T, len(ss)), np.inf)
            for s, (a, z) in enumerate(ss):
                dist[:, s] = np.where(frames < a, a - frames, np.where(frames > z, frames - z, 0))
            nearest = dist.argmin(1)
            dn = dist[frames, nearest]
            weight[:, h] = np.clip(1 - dn / (ramp + 1), 0, 1)
            kk = np.asarray(centres)[nearest]
            rel_rot[:, h] = rr[kk]
            rel_pos[:, h] = rp[kk] + np.asarray(shifts)[nearest]
            fingers[:, h] = ff[kk]
    return LockPlan(weight, rel_rot, rel_pos, fingers, segs)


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


def _rot_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, 3), (N, 3) -> (N, 3, 3): the smallest rotation taking direction a onto direction b."""
    a = a / a.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    b = b / b.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    axis = torch.cross(a, b, dim=-1)
    s = axis.norm(dim=-1, keepdim=True)
    c = (a * b).sum(-1, keepdim=True)
    ang = torch.atan2(s, c)
    return axis_angle_to_matrix(axis / s.clamp_min(1e-12) * ang)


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
            q = _slerp(matrix_to_quaternion(Gw), matrix_to_quaternion(G_lock), wt[:, None])
            G_t = quaternion_to_matrix(q)
            # 1. the elbow bends so |shoulder -> wrist| = |shoulder -> target|
            v, u = Ps - Pe, Pw - Pe
            la, lb = v.norm(dim=-1), u.norm(dim=-1)
            dist = (P_t - Ps).norm(dim=-1).clamp(min=(la - lb).abs() + 1e-5, max=(la + lb) * (1 - 1e-5))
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
            Rs = _rot_between(Pw1 - Ps, P_t - Ps)
            Gs2 = Rs @ Gs
            Ge2 = Rs @ Ge1
            rm[f, s] = Gc.transpose(1, 2) @ Gs2
            rm[f, e] = Gs2.transpose(1, 2) @ Ge2
            # 3. the wrist takes the target rotation; the fingers the anchor's
            rm[f, w] = Ge2.transpose(1, 2) @ G_t
            F0 = matrix_to_quaternion(rm[f][:, FINGERS[h]])
            F1 = matrix_to_quaternion(torch.as_tensor(lp.fingers[f.numpy(), h], dtype=dt))
            rm[f[:, None], torch.as_tensor(FINGERS[h])[None]] = quaternion_to_matrix(_slerp(F0, F1, wt[:, None, None]))
            targets[h] = (f, P_t)
        if targets:
            Pn = fk(rm, transl).joints.to(dt)
            for h, (f, P_t) in targets.items():
                resid[f.numpy(), h] = (Pn[f, CHAINS[h][3]] - P_t).norm(dim=-1).numpy()
    return rm, resid


def apply(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
          obj_transl: torch.Tensor, lp: LockPlan, reach_tol: float = 0.01) -> tuple[torch.Tensor, dict]:
    """rotmats (T, 55, 3, 3) with the plan's hands locked, and a report. Where the arm cannot
    reach the locked wrist (the model left the body too far from where the object goes), the
    lock lets go gradually (full lock up to ``reach_tol`` of residual, none from twice that,
    smoothed over +-2 frames) and the hand keeps the model's own pose there, rather than being
    left short of the object with its grasp rotation (which pushes the fingers into it)."""
    w = np.asarray(lp.weight, dtype=np.float64)
    rm, resid = _apply(body, betas, rotmats, transl, obj_rot, obj_transl, w, lp)
    released = [0, 0]
    if (resid > reach_tol).any():
        keep = np.clip((2 * reach_tol - resid) / reach_tol, 0, 1)  # (T, 2)
        keep = minimum_filter1d(keep, 5, axis=0, mode="nearest")  # widen the release by 2 frames
        keep = uniform_filter1d(keep, 5, axis=0, mode="nearest")  # and fade it in and out
        w2 = w * keep
        released = [int(((w > 0) & (w2 < w - 1e-6))[:, h].sum()) for h in (0, 1)]
        rm, resid = _apply(body, betas, rotmats, transl, obj_rot, obj_transl, w2, lp)
        w = w2
    full = w >= 1 - 1e-9
    report = {"weight": w, "locked_frames": [int((w[:, h] > 0).sum()) for h in (0, 1)],
              "released_frames": released,
              "residual_m": [float(resid[full[:, h], h].max()) if full[:, h].any() else 0.0 for h in (0, 1)]}
    return rm.to(rotmats.dtype), report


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
    weight = np.zeros((T, 2))
    rel_rot = np.tile(np.eye(3), (T, 2, 1, 1))
    rel_pos = np.zeros((T, 2, 3))
    fingers = np.tile(np.eye(3), (T, 2, 15, 1, 1))
    with torch.no_grad():
        out = body(rotmats.to(bdt), b, transl.to(bdt), vertices=torch.cat([body.vertex_set("left_hand"),
                                                                            body.vertex_set("right_hand")]))
        local = torch.einsum("tji,tkj->tki", Rt, out.vertices - tt[:, None])
        d = sdf.query(local)
    nl = len(body.vertex_set("left_hand"))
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
        move = (np.linalg.norm(smooth, axis=1) > 1e-6) & (held[:, h] < 1 - 1e-9)
        weight[move, h] = 1.0
        rel_rot[:, h], rp = _wrist_in_object(out, h, Rt, tt)
        rel_pos[:, h] = rp + smooth
        fingers[:, h] = rotmats[:, FINGERS[h]].double().numpy()
    if not weight.any():
        return rotmats.clone(), {"unsunk_frames": [0, 0]}
    lp = LockPlan(weight, rel_rot, rel_pos, fingers, {})
    rm, _ = _apply(body, betas, rotmats, transl, obj_rot, obj_transl, weight, lp)
    return rm.to(rotmats.dtype), {"unsunk_frames": [int(weight[:, h].sum()) for h in (0, 1)]}


def lock(body: BodyModel, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
         obj_transl: torch.Tensor, sdf, lp: LockPlan) -> tuple[torch.Tensor, dict]:
    """``apply`` the plan, then ``unsink`` the frames it does not hold."""
    rm, rep = apply(body, betas, rotmats, transl, obj_rot, obj_transl, lp)
    rm, rep2 = unsink(body, betas, rm, transl, obj_rot, obj_transl, sdf, rep.pop("weight"))
    return rm, {**rep, **rep2}


def lock_result(scene, res, cancel=None) -> list[LockPlan]:
    """Lock every candidate of a sampling result (``sampling.SampleResult``, 15 Hz) in place;
    returns each candidate's plan (for the request's frames)."""
    plans = []
    for i in range(res.rotmats.shape[0]):
        check_cancel(cancel)
        lp = plan(scene.body, scene.betas, res.rotmats[i], res.transl[i], scene.obj_rot, scene.obj_transl, scene.sdf,
                  scene.hand_ids)
        res.rotmats[i], _ = lock(scene.body, scene.betas, res.rotmats[i], res.transl[i], scene.obj_rot,
                                 scene.obj_transl, scene.sdf, lp)
        plans.append(lp)
    return plans
