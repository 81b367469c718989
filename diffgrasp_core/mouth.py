"""To the mouth: where the held object is brought to the lips (``mouth_weights``: near them, at
their height, not at an ear, kept there a moment), the spine, neck and head bend so the lips meet
its rim (``naturalness.rim_points``), the head first (``to_mouth``). Run on the locked motion; the
arms are then solved again from the bent trunk (``grasp_lock.lock_result``)."""
from __future__ import annotations

import numpy as np
import torch

from .body import smplx_format as fmt
from .posture import SPINE, _clamp_local

J = fmt.JOINT_INDEX
MOUTH_RAMP_M = 0.10  # m: the object fully at the mouth this much nearer than ``naturalness.MOUTH_NEAR_M``
MOUTH_DWELL_S = 0.3  # s: kept at the mouth at least this long (passing the face is not drinking)
LIP_GAP_M = 0.012  # m: the lips stop this far from the object's surface (on the rim, not in it)
MOUTH_MAX_RAD = {"spine": 0.15, "neck": 0.35, "head": 0.30}  # per axis, per joint
MOUTH_JOINTS = SPINE + (J["neck"], J["head"])
MOUTH_SPINE_COST = 4.0  # a spine joint's bend costs this many times the neck's or the head's: the head goes first


def mouth_weights(body, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, centre: np.ndarray,
                  fps: float) -> np.ndarray:
    """(T,) 0..1: how fully the object is brought to the mouth (its centre within MOUTH_NEAR_M of
    the lips, within MOUTH_BAND_M of their height and not at an ear, ``naturalness``: a phone held
    to the ear is not; for at least ``MOUTH_DWELL_S``: one passing the face is not), eased in
    and out over 0.3 s."""
    from scipy.ndimage import gaussian_filter1d

    from .metrics import _runs
    from .naturalness import MOUTH_BAND_M, MOUTH_NEAR_M, away_from_ears

    dt = body.v_template.dtype
    with torch.no_grad():
        m, jts, A = _posed_head(body, betas, rotmats.to(dt), transl.to(dt))
    mouth, jts, glob = m.double().numpy(), jts.double().numpy(), A[..., :3, :3].double().numpy()
    d = np.linalg.norm(np.asarray(centre) - mouth, axis=-1)
    level = np.clip((MOUTH_BAND_M - np.abs(np.asarray(centre)[:, 2] - mouth[:, 2])) / (0.5 * MOUTH_BAND_M), 0, 1)
    w = np.clip((MOUTH_NEAR_M - d) / MOUTH_RAMP_M, 0, 1) * level * away_from_ears(centre, jts, glob)
    dwell = max(1, int(round(MOUTH_DWELL_S * fps)))
    for a, b in _runs(w > 0):  # brought there and kept a moment, not passing the face on its way elsewhere
        if not any(z - y + 1 >= dwell for y, z in _runs(w[a:b + 1] > 0.5)):
            w[a:b + 1] = 0.0
    if not (w > 0).any():
        return w
    return np.clip(gaussian_filter1d(w, 0.1 * fps, mode="nearest") * 1.5, 0, 1) * (gaussian_filter1d(w, 0.1 * fps) > 0.02)


def _mouth_and_chest(body, betas, rotmats, transl):
    """(mouth (T, 3), chest (T, 3)) world points (numpy) of a posed body (the lips as
    ``naturalness.mouth_points``; the chest the spine3 joint). Differentiable when called with
    gradients on: ``_mouth_torch``."""
    m, c = _mouth_torch(body, betas, rotmats, transl)
    return m.double().numpy(), c.double().numpy()


def _mouth_torch(body, betas, rotmats, transl):
    mouth, joints, _ = _posed_head(body, betas, rotmats, transl)
    return mouth, joints[:, J["spine3"]]


def _posed_head(body, betas, rotmats, transl):
    """One forward kinematics of the body joints -> (the lips (T, 3), world joints (T, 22, 3), world
    transforms (T, 22, 4, 4)), differentiable."""
    from .naturalness import MOUTH_OFFSET

    b = torch.as_tensor(betas).reshape(1, -1).to(rotmats.dtype)
    rest = body.rest_joints(b.to(body.v_template.dtype))[0].to(rotmats.dtype)
    n = fmt.NUM_BODY_JOINTS + 1
    joints, A = body.forward_kinematics(rotmats[:, :n], rest[None, :n].expand(len(rotmats), -1, -1))
    eyes = rest[[J["left_eye_smplhf"], J["right_eye_smplhf"]]].mean(0)
    off = eyes - rest[J["head"]] + torch.as_tensor(MOUTH_OFFSET, dtype=rotmats.dtype)
    joints = joints + torch.as_tensor(transl).to(rotmats.dtype)[:, None]
    return joints[:, J["head"]] + A[:, J["head"], :3, :3] @ off, joints, A


def to_mouth(body, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
             obj_transl: torch.Tensor, sdf, centre: np.ndarray, fps: float = 15.0, iters: int = 30,
             rim: np.ndarray | None = None) -> tuple[torch.Tensor, int]:
    """Where the object is brought to the mouth (``mouth_weights``), the body meets it: the three
    spine joints, the neck and the head bend (each at most ``MOUTH_MAX_RAD`` per axis, within
    its anatomical range) as little and as smoothly as brings the lips to ``LIP_GAP_M`` from the
    object's rim (``rim``, object-frame points, e.g. ``naturalness.rim_points``; without it its nearest
    surface, by the SDF), never into it, the neck and head first (a spine joint's bend costs
    ``MOUTH_SPINE_COST`` times more). Run on the locked motion; the lock then solves the arms again
    from the bent trunk (``grasp_lock.lock_result``). Returns (rotmats, frames changed); nothing
    changes elsewhere."""
    w = mouth_weights(body, betas, rotmats, transl, centre, fps)
    if not (w > 0).any():
        return rotmats, 0
    with torch.inference_mode(False), torch.enable_grad():
        dt = torch.float64
        sel = np.flatnonzero(w > 0)
        sl = slice(int(sel[0]), int(sel[-1]) + 1)
        sub = rotmats[sl].to(dt).clone()
        W = torch.as_tensor(w[sl], dtype=dt)
        tr = transl[sl].to(dt)
        Ro, to = obj_rot[sl].to(dt), obj_transl[sl].to(dt)
        sd = sdf.to(dt)
        lim = torch.as_tensor([MOUTH_MAX_RAD["spine"]] * 3 + [MOUTH_MAX_RAD["neck"], MOUTH_MAX_RAD["head"]],
                              dtype=dt)[None, :, None]
        base = sub[:, list(MOUTH_JOINTS)]
        reg = torch.as_tensor([MOUTH_SPINE_COST] * 3 + [1.0, 1.0], dtype=dt)[None, :, None]  # the head first
        theta = torch.zeros(len(sub), len(MOUTH_JOINTS), 3, dtype=dt, requires_grad=True)
        from .rotations import axis_angle_to_matrix

        def bent(th):
            r = sub.clone()
            r[:, list(MOUTH_JOINTS)] = base @ axis_angle_to_matrix(lim * torch.tanh(th / lim) * W[:, None, None])
            return r

        rim_t = None if rim is None or not len(rim) else torch.as_tensor(np.asarray(rim), dtype=dt)

        def gap(r):  # (the lips' distance to where they meet it, their SDF)
            mouth, _ = _mouth_torch(body, betas, r, tr)
            local = torch.einsum("tji,tj->ti", Ro, mouth - to)
            d = sd.query(local)
            if rim_t is None:
                return d, d
            return (local[:, None] - rim_t[None]).norm(dim=-1).min(1).values, d

        opt = torch.optim.LBFGS([theta], lr=1.0, max_iter=iters, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            g, d = gap(bent(theta))
            g = (g - LIP_GAP_M).clamp_min(0)
            into = (0.5 * LIP_GAP_M - d).clamp_min(0)  # not through it
            loss = (W * (g / 0.01).pow(2)).sum() + 10 * (W * (into / 0.01).pow(2)).sum() \
                + 0.05 * (reg * (theta / 0.1).pow(2)).sum() + 20.0 * ((theta[1:] - theta[:-1]) / 0.1).pow(2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            r = bent(theta.detach())
    R = r.numpy()
    for j in MOUTH_JOINTS:
        R[:, j] = _clamp_local(R[:, j], fmt.JOINT_NAMES[j])
    out = rotmats.clone()
    out[sl] = torch.as_tensor(R, dtype=rotmats.dtype)
    return out, len(sel)
