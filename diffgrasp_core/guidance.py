"""Reconstruction guidance on the predicted clean motion x0 (paper section "Guidance").

Every term is a plain function of an un-normalised motion x0 (B, T, MOTION_DIM) in a window's
canonical frame (z-up, floor z = 0) and a ``GuidanceContext`` (body, betas, object poses, the
object's SDF grid, vertex subsets):

- G_GS, grasp stabilisation: hands in contact are found from the predicted wrist O_m + kappa
  (its signed distance to the object surface under ``contact_threshold``; the norm of kappa
  would grow with the object's size). Within a contact segment [i, j] the wrist keeps its pose
  in the object's frame: position target v'_k = R_k R_i^T (O_i + kappa_i - t_i) + t_k (the
  paper's equation, column vectors) for both the skinned wrist joint and O_k + kappa_k, and the
  wrist's global rotation G'_k = R_k R_i^T G_i. Optimises the upper body's rotations and kappa.
- G_HO, hand-object: penetration sum(relu(-sdf)) + lambda_ho * contact sum(tau |sdf|) over the
  subset v_s of hand vertices that touch objects most often in the training data; optimises the
  contact hand's finger and wrist rotations.
- G_Feet: sum relu(-z) over the soles and every vertex that goes below the floor; optimises the
  root translation.

``guide`` runs the terms (one after the other as the authors' release does, or in one combined
loop) with Adam on the selected dimensions only (gradients of all other dimensions and of
imposed frames are zeroed, so Adam leaves them exactly unchanged).
"""
from __future__ import annotations

import threading
from dataclasses import dataclass, field

import torch

from .body import smplx_format as fmt
from .body.model import BodyModel, BodyOutput
from .geometry import SDFGrid, grid_sdf
from .representation import KAPPA, MOTION_DIM, ROT, TRANSL, split_object_condition, unpack_motion

J = fmt.JOINT_INDEX
UPPER_BODY = ("spine1", "spine2", "spine3", "neck", "head", "left_collar", "right_collar", "left_shoulder",
              "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist")
HAND_PARAMS = {0: (fmt.LEFT_WRIST,) + fmt.LEFT_HAND_JOINTS, 1: (fmt.RIGHT_WRIST,) + fmt.RIGHT_HAND_JOINTS}


class Cancelled(RuntimeError):
    """The caller's cancel event was set; nothing was returned or written."""


def check_cancel(cancel: threading.Event | None) -> None:
    if cancel is not None and cancel.is_set():
        raise Cancelled("generation cancelled")


def joint_dims(joints) -> list[int]:
    """Motion-vector dimensions of the 6D rotations of ``joints``."""
    return [ROT.start + 6 * j + k for j in joints for k in range(6)]


def dim_mask(dims, device=None) -> torch.Tensor:
    m = torch.zeros(MOTION_DIM, device=device)
    m[list(dims)] = 1
    return m


GS_DIMS = joint_dims([J[n] for n in UPPER_BODY]) + list(range(KAPPA.start, KAPPA.stop))
FEET_DIMS = list(range(TRANSL.start, TRANSL.stop))
HO_DIMS = {h: joint_dims(ids) for h, ids in HAND_PARAMS.items()}
FINGER_DIMS = joint_dims(fmt.LEFT_HAND_JOINTS + fmt.RIGHT_HAND_JOINTS)
ARM_DIMS = {0: joint_dims([J["left_collar"], J["left_shoulder"], J["left_elbow"]]),
            1: joint_dims([J["right_collar"], J["right_shoulder"], J["right_elbow"]])}


@dataclass(frozen=True)
class GuidanceConfig:
    """One guidance optimisation. Rates are Adam's, on un-normalised parameters (6D rotation
    entries, metres)."""
    gs_iters: int = 100
    gs_lr: float = 1e-4
    ho_iters: int = 100
    ho_lr: float = 1e-4
    feet_iters: int = 50
    feet_lr: float = 1e-4
    lambda_ho: float = 1.0  # weight of the contact term against penetration in G_HO
    gs_rot_weight: float = 0.1  # wrist rotation vs position (m^2 per squared matrix entry)
    smooth_weight: float = 0.0  # second differences of the correction over time
    contact_threshold: float = 0.08  # m: wrist-to-surface distance that counts as a grasp
    contact_margin: float = 0.02  # m: G_HO's contact term pulls only vertices closer than this
    gs_anchor: str = "first"  # the wrist's object-frame pose held in a segment: at its first frame (paper) or its mean
    gs_root: bool = False  # G_GS may also move the root translation (the body shifts to reach; feet may skate)
    ho_arm: bool = False  # G_HO may also move the contact hand's arm (collar, shoulder, elbow), not only the hand
    gs_fingers: float = 0.0  # weight of holding the fingers' pose too within a contact segment (0: wrist only, paper)
    combined: bool = False  # one loop over all terms (fast) instead of three in sequence (release)
    use_gs: bool = True
    use_ho: bool = True
    use_feet: bool = True


@dataclass
class GuidanceContext:
    """Everything the terms need about one window batch (B candidates, T frames)."""
    body: BodyModel
    betas: torch.Tensor  # (B, 10)
    obj: torch.Tensor  # (B, T, 12) un-normalised W in the canonical frame
    sdf: SDFGrid  # the object's grid, object frame
    hand_ids: dict  # {0: LongTensor (K,), 1: ...} vertex subset v_s per hand
    sole_ids: torch.Tensor  # (S,)
    known: torch.Tensor | None = None  # (B, T) bool: imposed frames (never changed)
    pen_ids: dict | None = None  # {0: ids, 1: ids} hand-wide vertex subsample for G_HO's penetration term
    cancel: threading.Event | None = None
    _obj_split: dict = field(default=None, repr=False)

    @property
    def obj_rot(self) -> torch.Tensor:
        if self._obj_split is None:
            self._obj_split = split_object_condition(self.obj)
        return self._obj_split["rotmats"]

    @property
    def obj_transl(self) -> torch.Tensor:
        if self._obj_split is None:
            self._obj_split = split_object_condition(self.obj)
        return self._obj_split["transl"]

    def sdf_world(self, points: torch.Tensor) -> torch.Tensor:
        """World (canonical) points (B, T, K, 3) -> signed distance (B, T, K) to the posed object."""
        B, T, K, _ = points.shape
        local = torch.einsum("btji,btkj->btki", self.obj_rot, points - self.obj_transl[:, :, None, :])
        v = self.sdf.values[None].expand(B, *self.sdf.values.shape)
        lo, hi = self.sdf.lo[None].expand(B, 3), self.sdf.hi[None].expand(B, 3)
        return grid_sdf(v, lo, hi, local.reshape(B, T * K, 3)).reshape(B, T, K)


# --- contact at inference ---
def wrist_contact(x0: torch.Tensor, ctx: GuidanceContext, threshold: float) -> torch.Tensor:
    """(B, T, 2) bool: the predicted wrist O_m + kappa within ``threshold`` of the surface."""
    wrist = ctx.obj[..., None, 0:3] + unpack_motion(x0)["kappa"]  # (B, T, 2, 3)
    return ctx.sdf_world(wrist) < threshold


def segment_starts(contact: torch.Tensor) -> torch.Tensor:
    """contact (B, T, 2) bool -> (B, T, 2) long: for each contact frame, the first frame of its
    contact segment (the anchor i of [i, j]); -1 outside contact."""
    B, T, H = contact.shape
    idx = torch.arange(T, device=contact.device)[None, :, None].expand(B, T, H)
    start = contact & ~torch.cat([torch.zeros_like(contact[:, :1]), contact[:, :-1]], 1)
    marks = torch.where(start, idx, torch.full_like(idx, -1))
    anchor = torch.cummax(marks, 1).values
    return torch.where(contact, anchor, torch.full_like(anchor, -1))


# --- the terms ---
def _pose(ctx: GuidanceContext, x: torch.Tensor, vertex_ids: torch.Tensor | None = None):
    u = unpack_motion(x)
    out = ctx.body(u["rotmats"], ctx.betas[:, None, :], u["transl"], vertices=vertex_ids)
    return u, out


def gs_targets(x0: torch.Tensor, ctx: GuidanceContext, contact: torch.Tensor, anchor_mode: str = "first") -> dict:
    """Targets of G_GS from the (detached) x0: wrist positions v'_k (B, T, 2, 3), global wrist
    rotations G'_k (B, T, 2, 3, 3) and the weight (B, T, 2). ``anchor_mode`` "first": the pose at
    the segment's first frame is held (the paper's v'_k; weight 1 after it); "mean": the
    segment's mean object-frame wrist position and rotation (projected to a rotation) are held
    (weight 1 on the whole segment)."""
    if anchor_mode not in ("first", "mean"):
        raise ValueError(f"gs_anchor must be 'first' or 'mean', got {anchor_mode!r}")
    with torch.no_grad():
        u, out = _pose(ctx, x0)
        wrist = ctx.obj[..., None, 0:3] + u["kappa"]  # O_m + kappa
        G = out.transforms[:, :, [fmt.LEFT_WRIST, fmt.RIGHT_WRIST], :3, :3]
        R, t = ctx.obj_rot, ctx.obj_transl  # (B, T, 3, 3), (B, T, 3)
        anchor = segment_starts(contact)  # (B, T, 2)
        a = anchor.clamp_min(0)
        bidx = torch.arange(x0.shape[0], device=x0.device)[:, None, None]
        Ri = R[bidx, a]  # (B, T, 2, 3, 3) the object's rotation at each segment's anchor
        ti = t[bidx, a]
        wi = wrist[bidx, a, torch.arange(2, device=x0.device)]  # (B, T, 2, 3)
        Gi = G[bidx, a, torch.arange(2, device=x0.device)]
        local = torch.einsum("btkji,btkj->btki", Ri, wi - ti)  # R_i^T (w_i - t_i)
        target = torch.einsum("btij,btkj->btki", R, local) + t[:, :, None]
        Grel = Ri.transpose(-1, -2) @ Gi
        Gt = R[:, :, None] @ Grel
        F = torch.stack([u["rotmats"][:, :, list(fmt.LEFT_HAND_JOINTS)], u["rotmats"][:, :, list(fmt.RIGHT_HAND_JOINTS)]], 2)
        Ft = F[bidx, a, torch.arange(2, device=x0.device)]  # (B, T, 2, 15, 3, 3) the anchor frame's hand shape
        idx = torch.arange(x0.shape[1], device=x0.device)[None, :, None]
        weight = ((anchor >= 0) & (idx > anchor)).float()
        if anchor_mode == "mean":
            # object-frame wrist position/rotation per frame, averaged over each segment
            loc_k = torch.einsum("btji,btkj->btki", R, wrist - t[:, :, None])  # (B, T, 2, 3)
            rel_k = R[:, :, None].transpose(-1, -2) @ G  # (B, T, 2, 3, 3)
            B, T = x0.shape[:2]
            seg = torch.where(anchor >= 0, anchor, torch.full_like(anchor, T))  # segment id = its start
            onehot = torch.nn.functional.one_hot(seg, T + 1).float()  # (B, T, 2, T+1)
            cnt = onehot.sum(1).clamp_min(1)  # (B, 2, T+1)
            mean_loc = torch.einsum("btks,btki->bksi", onehot, loc_k) / cnt[..., None]
            mean_rel = torch.einsum("btks,btkij->bksij", onehot, rel_k) / cnt[..., None, None]
            U, _, Vh = torch.linalg.svd(mean_rel)
            mean_rel = U @ Vh
            mean_f = torch.einsum("btks,btkjxy->bksjxy", onehot, F) / cnt[..., None, None, None]
            U, _, Vh = torch.linalg.svd(mean_f)
            mean_f = U @ Vh
            b_ = torch.arange(B, device=x0.device)[:, None, None]
            h_ = torch.arange(2, device=x0.device)[None, None, :]
            loc = mean_loc[b_, h_, seg]  # (B, T, 2, 3)
            rel = mean_rel[b_, h_, seg]
            Ft = mean_f[b_, h_, seg]
            target = torch.einsum("btij,btkj->btki", R, loc) + t[:, :, None]
            Gt = R[:, :, None] @ rel
            weight = (anchor >= 0).float()
    return {"pos": target, "rot": Gt, "w": weight, "fingers": Ft}


def loss_gs(x: torch.Tensor, ctx: GuidanceContext, tg: dict, rot_weight: float, out=None,
            finger_weight: float = 0.0) -> torch.Tensor:
    u, out = (unpack_motion(x), out) if out is not None else _pose(ctx, x)
    wrist_fk = out.joints[:, :, [fmt.LEFT_WRIST, fmt.RIGHT_WRIST]]
    wrist_k = ctx.obj[..., None, 0:3] + u["kappa"]
    G = out.transforms[:, :, [fmt.LEFT_WRIST, fmt.RIGHT_WRIST], :3, :3]
    e = ((wrist_fk - tg["pos"]) ** 2).sum(-1) + ((wrist_k - tg["pos"]) ** 2).sum(-1) \
        + rot_weight * ((G - tg["rot"]) ** 2).sum((-1, -2))
    if finger_weight > 0:  # the hand keeps its shape too while it holds (our extension)
        F = torch.stack([u["rotmats"][:, :, list(fmt.LEFT_HAND_JOINTS)], u["rotmats"][:, :, list(fmt.RIGHT_HAND_JOINTS)]], 2)
        e = e + finger_weight * ((F - tg["fingers"]) ** 2).sum((-1, -2, -3))
    return (tg["w"] * e).sum() / tg["w"].sum().clamp_min(1.0)


def loss_ho(d: torch.Tensor, tau: torch.Tensor, lambda_ho: float, margin: float, k_contact: int | None = None,
            near: torch.Tensor | None = None) -> torch.Tensor:
    """d (B, T, K) signed distances of one hand's vertices, the first ``k_contact`` being v_s;
    tau (B, T) its contact; near (B, T) frames where the hand is close to the object ->
    penetration (every vertex, frames ``near``) + lambda_ho * contact (v_s vertices within
    ``margin`` pulled onto the surface, frames in contact)."""
    k = d.shape[-1] if k_contact is None else k_contact
    near = tau if near is None else near
    pen = torch.relu(-d).sum(-1)
    close = (d[..., :k] < margin).float()
    con = (close * d[..., :k].abs()).sum(-1)
    return (near * pen).sum() / near.sum().clamp_min(1.0) + lambda_ho * (tau * con).sum() / tau.sum().clamp_min(1.0)


def loss_feet(z: torch.Tensor) -> torch.Tensor:
    """z (B, T, K) heights of the feet vertices -> mean depth below the floor."""
    return torch.relu(-z).sum(-1).mean()


def below_floor_ids(ctx: GuidanceContext, x0: torch.Tensor) -> torch.Tensor:
    """The soles plus every vertex below z = 0 in some frame of x0 (G_Feet's vertex set)."""
    with torch.no_grad():
        _, out = _pose(ctx, x0, "all")
        below = (out.vertices[..., 2] < 0).flatten(0, 1).any(0).nonzero()[:, 0]
    return torch.unique(torch.cat([ctx.sole_ids, below]))


# --- the optimisation ---
def _optimise(x0: torch.Tensor, dims_mask: torch.Tensor, frame_mask: torch.Tensor, iters: int, lr: float,
              loss_fn, smooth_weight: float, cancel) -> torch.Tensor:
    if iters <= 0 or lr <= 0:
        return x0
    mask = frame_mask[..., None] * dims_mask  # (B, T, D)
    if mask.sum() == 0:
        return x0
    base = x0.detach()
    x = base.clone().requires_grad_(True)
    opt = torch.optim.Adam([x], lr=lr)
    for it in range(iters):
        if it % 10 == 0:
            check_cancel(cancel)
        opt.zero_grad(set_to_none=False)
        loss = loss_fn(x)
        if smooth_weight > 0 and x.shape[1] >= 3:
            delta = (x - base) * mask
            loss = loss + smooth_weight * ((delta[:, 2:] - 2 * delta[:, 1:-1] + delta[:, :-2]) ** 2).sum(-1).mean()
        if not loss.requires_grad:
            break
        loss.backward()
        x.grad.mul_(mask)
        opt.step()
    return x.detach()


def guide(x0: torch.Tensor, ctx: GuidanceContext, cfg: GuidanceConfig) -> tuple[torch.Tensor, dict]:
    """Guided x0 (B, T, D) from the model's x0 (un-normalised, canonical frame), and a report
    (contact found per hand, each term's loss before and after)."""
    x0 = x0.detach().float()
    B, T, _ = x0.shape
    dev = x0.device
    free = torch.ones(B, T, device=dev) if ctx.known is None else (~ctx.known).float()
    contact = wrist_contact(x0, ctx, cfg.contact_threshold)  # from the model's prediction, fixed
    tau = contact.float()
    report = {"contact_frames": tau.sum((0, 1)).tolist()}
    tg = gs_targets(x0, ctx, contact, cfg.gs_anchor) if cfg.use_gs else None
    feet_ids = below_floor_ids(ctx, x0) if cfg.use_feet else None
    # G_HO's vertices per hand: v_s first, then a hand-wide subsample for penetration
    ho_vids = {h: ctx.hand_ids[h] if ctx.pen_ids is None else torch.cat([ctx.hand_ids[h], ctx.pen_ids[h]])
               for h in (0, 1)}
    near = {}
    if cfg.use_ho:
        with torch.no_grad():
            _, o = _pose(ctx, x0, torch.cat([ho_vids[0], ho_vids[1]]))
            d0 = ctx.sdf_world(o.vertices)
            n0 = len(ho_vids[0])
            near = {0: (d0[..., :n0].min(-1).values < 0.03).float(), 1: (d0[..., n0:].min(-1).values < 0.03).float()}
    hands = [h for h in (0, 1) if cfg.use_ho and (bool(contact[..., h].any()) or bool(near[h].any()))]

    def ho_term(x, h, out=None, offset=0):
        if out is None:
            _, out = _pose(ctx, x, ho_vids[h])
            v = out.vertices
        else:
            v = out.vertices[:, :, offset:offset + len(ho_vids[h])]
        return loss_ho(ctx.sdf_world(v), tau[..., h], cfg.lambda_ho, cfg.contact_margin, len(ctx.hand_ids[h]),
                       torch.maximum(near[h], tau[..., h]))

    if cfg.combined:
        # one loop, one backward; each term's gradient reaches only its own parameters (as when
        # they run one after the other): term-specific views of x that stop the rest's gradient
        gs_dims = GS_DIMS + (FEET_DIMS if cfg.gs_root else []) + (FINGER_DIMS if cfg.gs_fingers > 0 else [])
        m_gs = dim_mask(gs_dims, dev) if tg is not None else None
        m_ft = dim_mask(FEET_DIMS, dev) if feet_ids is not None else None
        ho_dims = {d for h in hands for d in HO_DIMS[h] + (ARM_DIMS[h] if cfg.ho_arm else [])}
        m_ho = dim_mask(sorted(ho_dims), dev) if hands else None
        ho_ids = torch.cat([ho_vids[h] for h in hands]) if hands else None
        dims = torch.zeros(MOTION_DIM, device=dev)
        for m in (m_gs, m_ft, m_ho):
            if m is not None:
                dims = torch.maximum(dims, m)
        iters = max(cfg.gs_iters if tg is not None else 0, cfg.ho_iters if hands else 0,
                    cfg.feet_iters if feet_ids is not None else 0)
        lr = max(cfg.gs_lr, cfg.ho_lr, cfg.feet_lr)

        def view(x, m):
            return x.detach() + (x - x.detach()) * m

        # G_HO and G_Feet share one skinning pass: its rotations carry G_HO's gradient mask and the
        # translation is added afterwards, detached for G_HO's vertices and live (G_Feet's only
        # parameter) for the feet's; the soles do not depend on G_HO's hand and arm joints, so
        # each term still moves only its own parameters
        pass_ids = torch.cat(([ho_ids] if hands else []) + ([feet_ids] if feet_ids is not None else [])) \
            if (hands or feet_ids is not None) else None
        n_ho = len(ho_ids) if hands else 0
        m_rot = m_ho if hands else torch.zeros(MOTION_DIM, device=dev)

        def total(x):
            loss = x.new_zeros(())
            if tg is not None:
                loss = loss + loss_gs(view(x, m_gs), ctx, tg, cfg.gs_rot_weight, finger_weight=cfg.gs_fingers)
            if pass_ids is not None:
                u = unpack_motion(view(x, m_rot))
                out = ctx.body(u["rotmats"], ctx.betas[:, None, :], None, vertices=pass_ids)
                v = out.vertices
                if hands:
                    o = BodyOutput(out.joints, v[:, :, :n_ho] + u["transl"].detach()[:, :, None], out.transforms)
                    off = 0
                    for h in hands:
                        loss = loss + ho_term(x, h, o, off)
                        off += len(ho_vids[h])
                if feet_ids is not None:
                    tr = view(x, m_ft)[..., TRANSL]
                    loss = loss + loss_feet(v[:, :, n_ho:, 2] + tr[:, :, None, 2])
            return loss

        with torch.no_grad():
            report["before"] = float(total(x0))
        x = _optimise(x0, dims, free, iters, lr, total, cfg.smooth_weight, ctx.cancel)
        with torch.no_grad():
            report["after"] = float(total(x))
        return x, report

    x = x0

    def value(fn, y):
        with torch.no_grad():
            return float(fn(y))

    if tg is not None:
        fn = lambda y: loss_gs(y, ctx, tg, cfg.gs_rot_weight, finger_weight=cfg.gs_fingers)  # noqa: E731
        report["gs"] = [value(fn, x)]
        x = _optimise(x, dim_mask(GS_DIMS + (FINGER_DIMS if cfg.gs_fingers > 0 else []), dev), free, cfg.gs_iters, cfg.gs_lr, fn, cfg.smooth_weight, ctx.cancel)
        report["gs"].append(value(fn, x))
    if feet_ids is not None:
        fn = lambda y: loss_feet(_pose(ctx, y, feet_ids)[1].vertices[..., 2])  # noqa: E731
        report["feet"] = [value(fn, x)]
        x = _optimise(x, dim_mask(FEET_DIMS, dev), free, cfg.feet_iters, cfg.feet_lr, fn, cfg.smooth_weight, ctx.cancel)
        report["feet"].append(value(fn, x))
    for h in hands:
        fn = lambda y, h=h: ho_term(y, h)  # noqa: E731
        report[f"ho{h}"] = [value(fn, x)]
        dims = HO_DIMS[h] + (ARM_DIMS[h] if cfg.ho_arm else [])
        x = _optimise(x, dim_mask(dims, dev), free, cfg.ho_iters, cfg.ho_lr, fn, cfg.smooth_weight, ctx.cancel)
        report[f"ho{h}"].append(value(fn, x))
    return x, report
