"""Training losses (paper eq. L = 1 L_diff + 2 L_recon + 1 L_inter), each switchable.

- L_diff: || x0_hat - x0 ||^2 in normalised motion space (MDM-style x0 prediction).
- L_recon (contact-aware): for hands in contact (tau), the hand joints from forward kinematics of
  the predicted pose vs the truth, plus lambda_wrist * the wrist from O_m + kappa_hat vs the true
  wrist. ``contact_aware=False`` gives the ablation's simple L_recon (every frame, both hands).
- L_inter: sum_k w_k | d(J_hat_k, O) - d(J_k, O) |, w_k = tau exp(-alpha d(J_k, O)), d the signed
  distance to the object surface (SDF grid, differentiable).
Geometric terms are in metres (squared metres for L_recon).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .body import smplx_format as fmt
from .geometry import grid_sdf
from .representation import split_object_condition, unpack_motion

HAND_JOINTS = {
    0: (fmt.LEFT_WRIST,) + fmt.LEFT_HAND_JOINTS,
    1: (fmt.RIGHT_WRIST,) + fmt.RIGHT_HAND_JOINTS,
}


@dataclass(frozen=True)
class LossConfig:
    w_diff: float = 1.0
    w_recon: float = 2.0
    w_inter: float = 1.0
    lambda_wrist: float = 1.0
    alpha: float = 20.0  # 1/m: w_k halves every ~3.5 cm from the surface
    contact_aware: bool = True

    def __post_init__(self):
        for k in ("w_diff", "w_recon", "w_inter", "lambda_wrist", "alpha"):
            if getattr(self, k) < 0:
                raise ValueError(f"loss option {k} must be >= 0")


def posed_joints(body, motion: torch.Tensor, betas: torch.Tensor) -> torch.Tensor:
    """Un-normalised motion (B, T, D), betas (B, 10) -> world joints (B, T, 55, 3)."""
    u = unpack_motion(motion)
    return body(u["rotmats"], betas[:, None, :], u["transl"]).joints


def object_sdf(points: torch.Tensor, obj: torch.Tensor, sdf) -> torch.Tensor:
    """Signed distance of world points (B, T, K, 3) to the posed object. obj: un-normalised W
    (B, T, 12); sdf: (values (B, R, R, R), lo (B, 3), hi (B, 3)) one grid per batch item."""
    B, T, K, _ = points.shape
    o = split_object_condition(obj)
    local = torch.einsum("btji,btkj->btki", o["rotmats"], points - o["transl"][:, :, None, :])
    values, lo, hi = sdf
    return grid_sdf(values, lo, hi, local.reshape(B, T * K, 3)).reshape(B, T, K)


def diffgrasp_losses(x0_hat_n: torch.Tensor, x0_n: torch.Tensor, batch: dict, stats, body, sdf,
                     cfg: LossConfig) -> dict[str, torch.Tensor]:
    """x0_hat_n, x0_n: normalised motion (B, T, D). batch: 'obj' (un-normalised W, B, T, 12),
    'betas' (B, 10), 'contact' (B, T, 2) in {0, 1}, optional 'joints' (B, T, 55, 3) truth.
    Returns each term and 'total'."""
    out = {"diff": ((x0_hat_n - x0_n) ** 2).mean()}
    zero = x0_hat_n.new_zeros(())
    need_geo = cfg.w_recon > 0 or cfg.w_inter > 0
    if need_geo:
        x0_hat = stats.denorm_motion(x0_hat_n)
        J_hat = posed_joints(body, x0_hat, batch["betas"])
        J = batch["joints"] if "joints" in batch else posed_joints(body, stats.denorm_motion(x0_n), batch["betas"])
        tau = batch["contact"].to(x0_hat.dtype)  # (B, T, 2)
        centroid = batch["obj"][..., 0:3]
        kappa_hat = unpack_motion(x0_hat)["kappa"]  # (B, T, 2, 3)
    recon, inter = zero, zero
    if cfg.w_recon > 0:
        mask = tau if cfg.contact_aware else torch.ones_like(tau)
        terms = []
        for h, ids in HAND_JOINTS.items():
            ids = list(ids)
            e_j = ((J_hat[:, :, ids] - J[:, :, ids]) ** 2).sum(-1).mean(-1)  # (B, T)
            e_w = ((centroid + kappa_hat[:, :, h] - J[:, :, ids[0]]) ** 2).sum(-1)
            terms.append(mask[..., h] * (e_j + cfg.lambda_wrist * e_w))
        recon = torch.stack(terms, -1).sum() / mask.sum().clamp_min(1.0)
    if cfg.w_inter > 0:
        ids = list(HAND_JOINTS[0]) + list(HAND_JOINTS[1])
        d_hat = object_sdf(J_hat[:, :, ids], batch["obj"], sdf)
        d = object_sdf(J[:, :, ids], batch["obj"], sdf)
        side = torch.cat([tau[..., :1].expand(-1, -1, 16), tau[..., 1:].expand(-1, -1, 16)], -1)
        w = side * torch.exp(-cfg.alpha * d.clamp_min(0))
        inter = (w * (d_hat - d).abs()).sum() / side.sum().clamp_min(1.0)
    out["recon"], out["inter"] = recon, inter
    out["total"] = cfg.w_diff * out["diff"] + cfg.w_recon * recon + cfg.w_inter * inter
    return out
