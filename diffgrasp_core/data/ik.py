"""Whole-body inverse kinematics over a whole clip at once (torch, Adam).

World: z-up, the body starts at the origin facing -y. Variables per frame: global orientation
(6D), root translation, the 21 body joints (axis-angle); hands, jaw and eyes are given. Terms:
wrist position/rotation targets (per frame weights), planted feet (ankle + foot joints and the
ankles' orientation), balance (pelvis over the feet), a per-axis prior toward a natural standing
pose (stiff collars, spine stiff in twist and side bend, loose shoulders/elbows/hips/knees),
hinge limits (elbows and knees bend one way), the head looking at a target, temporal smoothness.
With ``natural=True`` (the generator's version 4): the trunk kept from leaning back, the elbow
of a reaching or holding arm preferring a bend, the look term per frame (``IKTargets.look_w``,
free within 15 degrees: the eyes do the rest), the lips drawn to a target (``IKTargets.mouth``),
and the free arms following a per-frame stance (``IKTargets.stance``: hands at the sides, in
front, on the hips).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..body import smplx_format as fmt
from ..body.model import BodyModel
from ..rotations import axis_angle_to_matrix, matrix_to_rot6d, rot6d_to_matrix

J = fmt.JOINT_INDEX
X90 = torch.tensor([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # body y-up -> world z-up, facing -y


def standing_pose() -> torch.Tensor:
    """(21, 3) axis-angle of body joints 1..21: arms down by the sides, elbows a little bent."""
    p = torch.zeros(22, 3)
    p[J["left_shoulder"]] = torch.tensor([0.0, 0.0, -1.25])
    p[J["right_shoulder"]] = torch.tensor([0.0, 0.0, 1.25])
    p[J["left_elbow"]] = torch.tensor([0.0, -0.25, 0.0])
    p[J["right_elbow"]] = torch.tensor([0.0, 0.25, 0.0])
    return p[1:]


STANCES = {  # body joints' axis-angles of a relaxed stance, on top of standing_pose()
    "sides": {},
    "front": {"left_shoulder": (0.5, -0.55, -1.25), "right_shoulder": (0.5, 0.55, 1.25),
              "left_elbow": (0.0, -1.2, 0.0), "right_elbow": (0.0, 1.2, 0.0)},
    "hips": {"left_shoulder": (1.2, 0.0, -1.0), "right_shoulder": (1.2, 0.0, 1.0),
             "left_elbow": (0.0, -1.7, 0.0), "right_elbow": (0.0, 1.7, 0.0)},
}
MOUTH_HEAD = (0.0, -0.023, 0.106)  # the lips from the head joint, head frame (the free body's mean shape)


def stance_pose(name: str = "sides", jitter: np.ndarray | None = None) -> torch.Tensor:
    """(21, 3) a stance of ``STANCES`` (``jitter`` (21, 3) radians added)."""
    p = standing_pose()
    for k, v in STANCES[name].items():
        p[J[k] - 1] = torch.tensor(v)
    if jitter is not None:
        p = p + torch.as_tensor(jitter, dtype=torch.float32)
    return p


def _prior_weights() -> torch.Tensor:
    w = torch.full((22, 3), 1.0)
    for s in ("spine1", "spine2", "spine3"):
        w[J[s]] = torch.tensor([1.5, 12.0, 20.0])  # bend forward, little twist or side bend
    for s in ("left_collar", "right_collar"):
        w[J[s]] = 20.0
    w[J["neck"]] = 2.0
    w[J["head"]] = 2.0
    for s in ("left_shoulder", "right_shoulder", "left_elbow", "right_elbow"):
        w[J[s]] = 0.15
    for s in ("left_wrist", "right_wrist"):
        w[J[s]] = 0.8
    for s in ("left_hip", "right_hip", "left_knee", "right_knee"):
        w[J[s]] = 0.4
    for s in ("left_ankle", "right_ankle"):
        w[J[s]] = 1.0
    for s in ("left_foot", "right_foot"):
        w[J[s]] = 40.0  # toes stay flat on the floor
    return w[1:]


@dataclass
class IKTargets:
    wrist_pos: torch.Tensor  # (T, 2, 3) left, right
    wrist_rot: torch.Tensor  # (T, 2, 3, 3)
    wrist_w: torch.Tensor  # (T, 2) weight of the target (0 = free hand: relaxed prior)
    look: torch.Tensor  # (T, 3) point the head looks at
    hands: torch.Tensor  # (T, 30, 3) finger axis-angles (left 15, right 15)
    look_w: torch.Tensor | None = None  # (T,) weight of the look term (natural IK; default 0.2 everywhere)
    mouth: torch.Tensor | None = None  # (T, 3) where the lips should be (natural IK)
    mouth_w: torch.Tensor | None = None  # (T,) its weight (0 = no target)
    stance: torch.Tensor | None = None  # (T, 21, 3) the free arms' prior pose (natural IK)


@dataclass
class IKResult:
    poses: torch.Tensor  # (T, 55, 3) axis-angle
    transl: torch.Tensor  # (T, 3)
    wrist_err: torch.Tensor  # (T, 2) m, position error where targeted
    wrist_rot_err: torch.Tensor  # (T, 2) rad


def initial_stance(body: BodyModel, betas: torch.Tensor, pose: torch.Tensor | None = None):
    """Standing pose at the origin facing -y, feet on the floor, for betas (B, 10):
    (transl (B, 3), joints (B, 55, 3), wrist transforms (B, 2, 4, 4)); ``pose`` (21, 3) another
    stance's body joints (``stance_pose``)."""
    from ..rotations import axis_angle_to_matrix as a2m

    uniq, inv = torch.unique(betas, dim=0, return_inverse=True)  # (a clip's frames share betas)
    B = uniq.shape[0]
    rm = torch.eye(3).repeat(B, 55, 1, 1)
    rm[:, 0] = X90
    rm[:, 1:22] = a2m(standing_pose() if pose is None else pose)
    with torch.no_grad():
        out = body(rm, uniq, vertices="soles")
    transl = torch.zeros(B, 3)
    transl[:, 2] = -out.vertices[:, :, 2].min(1).values
    joints = out.joints + transl[:, None]
    A = out.transforms[:, [J["left_wrist"], J["right_wrist"]]].clone()
    A[:, :, :3, 3] = joints[:, [J["left_wrist"], J["right_wrist"]]]  # the wrist joints' world pose
    return transl[inv], joints[inv], A[inv]


def solve_ik(body: BodyModel, betas: torch.Tensor, tg: IKTargets, iters: int = 200, lr: float = 0.03,
             stoop: torch.Tensor | None = None, segment: torch.Tensor | None = None,
             init: IKResult | None = None, rot_weight: float = 1.0, natural: bool = False) -> IKResult:
    """betas (T, 10) per frame; several clips may be solved at once, concatenated along the
    frames, with ``segment`` (T,) naming each frame's clip (smoothness stops at boundaries).
    Every term is a plain sum over frames and Adam works per element, so a clip's solution does
    not depend on which clips share the batch;
    ``stoop`` (T,) bool starts those frames bent forward (low targets)."""
    T = tg.wrist_pos.shape[0]
    go0 = X90
    tr0, joints0, _ = initial_stance(body, betas)
    feet_ids = [J["left_ankle"], J["right_ankle"], J["left_foot"], J["right_foot"]]
    feet0 = joints0[:, feet_ids]  # (T, 4, 3)
    seg = torch.zeros(T, dtype=torch.long) if segment is None else segment
    same2 = ((seg[2:] == seg[1:-1]) & (seg[1:-1] == seg[:-2])).float()[:, None]
    prior = standing_pose()
    pw = _prior_weights()
    body_pose = prior.clone().repeat(T, 1, 1)
    if natural and tg.stance is not None:
        prior = tg.stance
        body_pose = tg.stance.clone()
    if natural:
        pw = pw.clone()
        pw[J["neck"] - 1] = torch.tensor([0.6, 0.6, 2.0])  # nod and turn freely, little side tilt
        pw[J["head"] - 1] = torch.tensor([0.6, 0.6, 2.0])
    look_w = tg.look_w if (natural and tg.look_w is not None) else torch.full((T,), 0.2)
    if stoop is not None and stoop.any():
        body_pose[stoop, J["spine1"] - 1, 0] = 0.3
        body_pose[stoop, J["spine2"] - 1, 0] = 0.15
        body_pose[stoop, J["left_knee"] - 1, 0] = 0.3
        body_pose[stoop, J["right_knee"] - 1, 0] = 0.3
    go6 = matrix_to_rot6d(go0).repeat(T, 1).clone()
    transl = tr0.clone()
    if init is not None:  # warm start (a refinement pass)
        body_pose = init.poses[:, 1:22].clone()
        go6 = matrix_to_rot6d(axis_angle_to_matrix(init.poses[:, 0])).clone()
        transl = init.transl.clone()
    body_pose.requires_grad_()
    go6.requires_grad_()
    transl.requires_grad_()
    opt = torch.optim.Adam([body_pose, go6, transl], lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, iters, eta_min=lr * 0.05)
    hands_rm = axis_angle_to_matrix(tg.hands)  # (T, 30, 3, 3)
    eye = torch.eye(3)
    wrist_ids = [J["left_wrist"], J["right_wrist"]]
    free = (1 - tg.wrist_w).clamp(0, 1)  # free hand: its arm follows the relaxed prior strongly
    arm_joints = {0: [J["left_shoulder"] - 1, J["left_elbow"] - 1, J["left_collar"] - 1],
                  1: [J["right_shoulder"] - 1, J["right_elbow"] - 1, J["right_collar"] - 1]}
    rest = body.rest_joints(betas)

    def forward():
        # the body's 22 joints only: jaw, eyes and fingers move no joint the losses look at
        rm = torch.cat([rot6d_to_matrix(go6)[:, None], axis_angle_to_matrix(body_pose)], 1)
        jts, A = body.forward_kinematics(rm, rest)
        return rm, jts + transl[:, None], A

    # the joints the losses read, gathered once per iteration (each separate index of the full
    # (T, 22, 4, 4) transforms costs a full-size zero-filled gradient in the backward pass)
    sel = wrist_ids + feet_ids + [J["left_ankle"], J["right_ankle"], 0, J["spine3"], J["head"]]
    ank0 = X90.expand(T, 2, 3, 3)
    mid = feet0[:, :, :2].mean(1)
    for it in range(iters):
        rm, jts_all, A_all = forward()
        jts, R = jts_all[:, sel], A_all[:, sel, :3, :3]
        wp, wr = jts[:, :2], R[:, :2]
        e_pos = ((wp - tg.wrist_pos) ** 2).sum(-1)
        e_rot = ((wr - tg.wrist_rot) ** 2).sum((-1, -2))
        loss = (tg.wrist_w * (1500 * e_pos + rot_weight * e_rot)).sum()
        loss = loss + 30000 * ((jts[:, 2:6] - feet0) ** 2).sum()
        loss = loss + 60 * ((R[:, 6:8] - ank0) ** 2).sum()
        # balance: pelvis (and chest) over the feet's midpoint, within a few cm
        for k, tol in ((8, 0.06), (9, 0.14), (10, 0.22)):
            off = (jts[:, k, :2] - mid).norm(dim=-1)
            loss = loss + 30 * ((off - tol).clamp_min(0) ** 2).sum()
        d = body_pose - prior
        loss = loss + 0.5 * (pw * d ** 2).sum()
        for h in (0, 1):
            loss = loss + 3.0 * (free[:, h, None, None] * d[:, arm_joints[h]] ** 2).sum()
        # hinges: elbows bend forward only (left: -y, right: +y), knees backward (+x)
        le, re_ = body_pose[:, J["left_elbow"] - 1], body_pose[:, J["right_elbow"] - 1]
        # (the forearm's twist about the bone, x, is pronation/supination: allowed within +-1.3 rad)
        loss = loss + 20 * ((le[:, 1].clamp_min(0)) ** 2 + (re_[:, 1].clamp_max(0)) ** 2 + le[:, 2] ** 2 + re_[:, 2] ** 2
                            + (le[:, 0].abs() - 1.3).clamp_min(0) ** 2 + (re_[:, 0].abs() - 1.3).clamp_min(0) ** 2).sum()
        for k in ("left_knee", "right_knee"):
            kn = body_pose[:, J[k] - 1]
            loss = loss + 20 * ((kn[:, 0].clamp_max(0)) ** 2 + kn[:, 1] ** 2 + kn[:, 2] ** 2).sum()
        # head looks at the target: the head's forward (+z of the body frame) toward it
        fwd = R[:, 10, :, 2]
        to = torch.nn.functional.normalize(tg.look - jts[:, 10], dim=-1)
        if natural:  # free within 15 degrees (the eyes take the rest)
            loss = loss + 20.0 * (look_w * (0.966 - (fwd * to).sum(-1)).clamp_min(0) ** 2).sum()
        else:
            loss = loss + (look_w * (1 - (fwd * to).sum(-1))).sum()
        if natural:
            # no backward lean (the body faces -y: +y is back), at most ~3 degrees
            loss = loss + 3000.0 * ((R[:, 9, :, 1][:, 1] - 0.05).clamp_min(0) ** 2).sum()
            # a reaching or holding arm bends its elbow (~70 degrees) rather than locking it straight
            for h, (ej, sgn) in enumerate(((J["left_elbow"] - 1, -1.0), (J["right_elbow"] - 1, 1.0))):
                flex = sgn * body_pose[:, ej, 1]
                loss = loss + 2.0 * ((tg.wrist_w[:, h] > 0) * (1.2 - flex).clamp_min(0) ** 2).sum()
            if tg.mouth is not None and tg.mouth_w is not None:
                lips = jts[:, 10] + R[:, 10] @ torch.tensor(MOUTH_HEAD)
                loss = loss + 1500.0 * (tg.mouth_w * ((lips - tg.mouth) ** 2).sum(-1)).sum()
        # the torso stays upright unless a low target asks for a stoop (no side lean)
        chest_up = R[:, 9, :, 1]
        pelvis_up = R[:, 8, :, 1]
        loss = loss + 20.0 * (chest_up[:, 0] ** 2 + chest_up[:, 1].clamp_min(0) ** 2 + 0.1 * (1 - chest_up[:, 2])).sum()
        loss = loss + 30.0 * (1 - pelvis_up[:, 2]).sum()
        # smoothness
        if T >= 3:
            acc = (body_pose[2:] - 2 * body_pose[1:-1] + body_pose[:-2]) * same2[:, :, None]
            loss = loss + 60 * (acc ** 2).sum()
            accr = (transl[2:] - 2 * transl[1:-1] + transl[:-2]) * same2
            loss = loss + 2000 * (accr ** 2).sum()
            acc6 = (go6[2:] - 2 * go6[1:-1] + go6[:-2]) * same2
            loss = loss + 60 * (acc6 ** 2).sum()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    with torch.no_grad():
        rm, jts, A = forward()
        rm = torch.cat([rm, eye.expand(T, 3, 3, 3), hands_rm], 1)
        wp = jts[:, wrist_ids]
        wr = A[:, wrist_ids, :3, :3]
        err = (wp - tg.wrist_pos).norm(dim=-1) * (tg.wrist_w > 0)
        cosang = ((torch.einsum("thij,thij->th", wr, tg.wrist_rot) - 1) / 2).clamp(-1, 1)
        rerr = torch.acos(cosang) * (tg.wrist_w > 0)
        from ..rotations import matrix_to_axis_angle

        poses = matrix_to_axis_angle(rm)
    return IKResult(poses.detach(), transl.detach(), err, rerr)
