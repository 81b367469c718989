"""The surface an object rests on, and hands kept above it.

While the object rests (still, before it is lifted or after it is put down) above the floor, it
stands on something: a table, a shelf. Its extent is not known, but near the object it surely
is there. A hand near the object whose vertices are below that plane goes through the table top:
the grasp lock's last pass lifts it out (straight up, by the same arm IK the lock uses), in the
frames the lock does not hold (the held frames' grasp is chosen clear of it: finger_closure).
"""
from __future__ import annotations

import numpy as np
import torch
from scipy.ndimage import maximum_filter1d, uniform_filter1d

from .metrics import moving_frames, need_hand_frames

REACH = 0.10  # m: the surface is known to be there within this of the object's footprint
ALLOW = 0.002  # m: how far below it a hand vertex may be
EASE = 3  # frames each side over which a lift is eased in and out (0.2 s at the sampler's 15 Hz)


def resting_planes(obj_rot: np.ndarray, obj_transl: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per frame, the height of the surface under a resting object (nan where it does not rest or
    rests on the floor) and its known extent (T, 2, 2): x, y lows and highs (the footprint grown
    by REACH). ``points``: the object's surface samples in its frame."""
    T = len(obj_transl)
    rest = ~need_hand_frames(obj_rot, obj_transl) & ~moving_frames(obj_rot, obj_transl)
    z0 = np.full(T, np.nan)
    box = np.zeros((T, 2, 2))
    for t in np.flatnonzero(rest):
        w = points @ obj_rot[t].T + obj_transl[t]
        z = float(w[:, 2].min())
        if z >= 0.005:
            z0[t] = z
            box[t] = [w[:, :2].min(0) - REACH, w[:, :2].max(0) + REACH]
    return z0, box


def lift_above(body, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
               obj_transl: torch.Tensor, sdf, points: np.ndarray, held: np.ndarray | None = None,
               planes: tuple | None = None) -> tuple[torch.Tensor, dict]:
    """Frames the lock does not hold fully (``held`` (T, 2) weights) where a hand near the resting
    object is below its surface by more than ALLOW: that hand is moved straight up until clear
    (the lift eased in and out over ``EASE`` frames each side, at least its own per frame), its rotation and fingers
    unchanged. ``planes``: ``resting_planes`` of these frames when already known (a part of a
    longer motion: rest is judged over the whole). Returns rotmats and the frames moved per hand."""
    from .grasp_lock import shift_hands

    R = obj_rot.double().numpy()
    tt = obj_transl.double().numpy()
    z0, box = resting_planes(R, tt, points) if planes is None else planes
    T = rotmats.shape[0]
    held = np.zeros((T, 2)) if held is None else held
    frames = np.flatnonzero(np.isfinite(z0))
    if len(frames) == 0:
        return rotmats.clone(), {"lifted_frames": [0, 0]}
    bdt = body.v_template.dtype
    b = betas.reshape(1, -1).to(bdt)
    sets = [body.vertex_set("left_hand"), body.vertex_set("right_hand")]
    with torch.no_grad():
        out = body(rotmats.to(bdt), b, transl.to(bdt), vertices=torch.cat(sets))
        local = torch.einsum("tji,tkj->tki", obj_rot.to(bdt), out.vertices - obj_transl.to(bdt)[:, None])
        d = sdf.query(local.float()).numpy()
    V = out.vertices.double().numpy()
    nl = len(sets[0])
    up = np.einsum("tji,j->ti", R, np.array([0.0, 0.0, 1.0]))  # world up in the object's frame
    shifts = {}
    for h, sl in ((0, slice(0, nl)), (1, slice(nl, None))):
        lift = np.zeros(T)
        for t in frames:
            if held[t, h] >= 1 - 1e-9:
                continue
            v = V[t, sl]
            near = np.all((v[:, :2] >= box[t, 0]) & (v[:, :2] <= box[t, 1]), axis=1) & (d[t, sl] < REACH)
            if near.any():
                depth = z0[t] - float(v[near, 2].min())
                if depth > ALLOW:
                    lift[t] = depth + ALLOW
        if lift.any():  # eased in and out over the frames around (a hand rises over the table as it comes)
            ease = uniform_filter1d(maximum_filter1d(lift, 2 * EASE + 1, mode="constant"), 2 * EASE + 1, mode="constant")
            shifts[h] = up * np.maximum(ease, lift)[:, None]
    rm, moved = shift_hands(body, betas, rotmats, transl, obj_rot, obj_transl, out, shifts, held)
    return rm, {"lifted_frames": moved}


def lift_clear(body, betas: torch.Tensor, rotmats: torch.Tensor, transl: torch.Tensor, obj_rot: torch.Tensor,
               obj_transl: torch.Tensor, sdf, points: np.ndarray, held: np.ndarray | None = None,
               planes: tuple | None = None, passes: int = 3) -> tuple[torch.Tensor, dict]:
    """``lift_above`` again while it lifts (at most ``passes``): a hand lifted nearer the object
    brings more of itself within the surface's known extent, and a fingertip that was outside it
    may still be below. Returns rotmats and the most frames lifted in one pass per hand."""
    lifted = [0, 0]
    for _ in range(passes):
        rotmats, rep = lift_above(body, betas, rotmats, transl, obj_rot, obj_transl, sdf, points, held, planes)
        if not any(rep["lifted_frames"]):
            break
        lifted = [max(a, b) for a, b in zip(lifted, rep["lifted_frames"])]
    return rotmats, {"lifted_frames": lifted}

