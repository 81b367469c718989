"""Synthetic whole-body grasp clips: ``python -m diffgrasp_core synth --out DIR --clips N --seed S``.

One clip = an object resting on a table, a body (one of 10 fixed subjects) reaching for it,
grasping it (SDF-closed fingers, the wrist fixed in the object's frame while held), moving it by
a program (lift and place, carry, to the mouth, inspect, shake, pour; two hands for large
objects; hand-over, switch of hands, or release and regrasp by the same hand), putting it back,
releasing and retreating; whole-body IK over all frames; a quality
gate on plausibility metrics. Clips are deterministic per (seed, index), written one file each
(resumable: existing clips are skipped), in parallel over processes.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..body import smplx_format as fmt
from ..body.model import BodyModel, load_body_model
from ..geometry import cached_sdf, object_from_arrays
from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle
from ..rotations import rotation_about as _rot
from .clips import Clip, write_objects_json
from .hand import RELAXED, FINGERS, HandGeometry, joint_axes, rest_frame, synthesize_grasp
from .ik import MOUTH_HEAD, IKTargets, initial_stance, solve_ik, stance_pose
from .objects import HELD_OUT, HOLLOW, catalogue, catalogue_mesh, grasp_mesh

GENERATOR_VERSION = 4  # 2: the same-hand "regrasp" program; 3: hand-over grasps also from the sides, two-hand IK pass only for two-hand clips; 4: stances, gaze leading the hand, upright trunk and bent elbows, the rim at the lips, grasps that hold preferred, reaches around the object
STANCE_SHARES = {"sides": 0.5, "front": 0.3, "hips": 0.2}
FPS = 15.0
N_SUBJECTS = 10
TEST_SUBJECTS = ("s9", "s10")
PROGRAMS = ("lift_place", "carry", "to_mouth", "inspect", "shake", "pour")
HANDOVER_SHARE = 0.15
SWITCH_SHARE = 0.12
REGRASP_SHARE = 0.12  # put down, let go, take it again with the same hand
# brought to the mouth (drunk from, eaten, brushed with); anything else is looked at instead
MOUTH_OBJECTS = ("bottle", "can_tall", "toothbrush", "ycb_005_tomato_soup_can", "ycb_011_banana", "ycb_012_strawberry",
                 "ycb_013_apple", "ycb_014_lemon", "ycb_015_peach", "ycb_016_pear", "ycb_017_orange", "ycb_018_plum",
                 "ycb_025_mug", "ycb_030_fork", "ycb_031_spoon", "ycb_065-c_cups", "ycb_065-f_cups", "ycb_065-j_cups")
J = fmt.JOINT_INDEX


def subject_betas(i: int) -> np.ndarray:
    """Fixed body shapes of subjects s1..s10 (index 0..9)."""
    return (np.random.default_rng(20250101).standard_normal((N_SUBJECTS, 10)) * 0.8)[i].astype(np.float32)


# --- small pose helpers (4x4, numpy) ---
def _T(R, t):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, t
    return M




def _minjerk(u):
    u = np.clip(u, 0, 1)
    return u**3 * (10 - 15 * u + 6 * u**2)


def _slerp_R(R0, R1, w):
    from scipy.spatial.transform import Rotation, Slerp

    s = Slerp([0, 1], Rotation.from_matrix(np.stack([R0, R1])))
    return s(np.clip(w, 0, 1)).as_matrix()


def interpolate_keys(keys: list[tuple[float, np.ndarray]], times: np.ndarray) -> np.ndarray:
    """Keyframes [(t, 4x4)] -> (len(times), 4, 4), min-jerk between successive keys (one slerp
    per pair of keys, not per frame)."""
    times = np.asarray(times, dtype=float)
    tk = np.array([t for t, _ in keys])
    out = np.zeros((len(times), 4, 4))
    first, last = times <= tk[0], times >= tk[-1]
    out[first] = keys[0][1]
    out[last & ~first] = keys[-1][1]
    seg = np.clip(np.searchsorted(tk, times, side="right") - 1, 0, len(keys) - 2)
    mid = ~first & ~last
    for k in np.unique(seg[mid]):
        m = mid & (seg == k)
        (ta, A), (tb, B) = keys[k], keys[k + 1]
        w = _minjerk((times[m] - ta) / max(tb - ta, 1e-9))
        out[m, :3, :3] = _slerp_R(A[:3, :3], B[:3, :3], w)
        out[m, :3, 3] = A[:3, 3] * (1 - w[:, None]) + B[:3, 3] * w[:, None]
        out[m, 3, 3] = 1.0
    return out


@dataclass
class Scene:
    object_id: str
    grasp_class: str
    table_h: float
    P0: np.ndarray  # object pose on the table at the start
    hands: tuple  # ('right',) / ('left',) / ('left', 'right')


def choose_hand(x0: float, rng) -> tuple:
    """The hand for a one-hand grasp from the object's x in the body's frame (facing -y, so -x is
    the body's right): the nearer hand, either (60% right) within 6 cm of the midline."""
    return ("right",) if x0 < -0.06 else ("left",) if x0 > 0.06 else (("right",) if rng.random() < 0.6 else ("left",))


def _program_keys(rng, program: str, P0: np.ndarray, t0: float, ref: dict, hand: str,
                  off: np.ndarray) -> tuple[list, float, np.ndarray | None]:
    """Held-phase keyframes from P0 (on the table, at time t0) back to a pose on the table.
    Targets are chosen for the wrist (comfortably in front of the body) and turned into object
    positions with ``off`` = object origin - wrist at the pick-up.
    Returns (keys, end time, {"shake": its parameters, "mouth": (from, to, lips target)})."""
    keys = [(t0, P0)]
    t = t0 + rng.uniform(0.15, 0.3)
    keys.append((t, P0))  # settle the grasp
    R0, c0 = P0[:3, :3], P0[:3, 3]
    sx = -1.0 if hand == "right" else 1.0  # the body's right is -x
    chest = np.array([ref["chest"][0] + sx * 0.12, ref["chest"][1] - rng.uniform(0.25, 0.35),
                      ref["chest"][2] - rng.uniform(0.05, 0.2)]) + off
    lift = c0 + np.array([0, 0, rng.uniform(0.12, 0.3)])

    def go(pos, R=None, dur=(0.6, 1.1)):
        nonlocal t
        t += rng.uniform(*dur)
        keys.append((t, _T(R0 if R is None else R, pos)))

    def hold(dur=(0.2, 0.8)):
        nonlocal t
        t += rng.uniform(*dur)
        keys.append((t, keys[-1][1]))

    extra: dict = {}
    if program == "lift_place":
        go(lift)
        hold()
    elif program == "carry":
        for _ in range(rng.integers(1, 4)):
            p = np.array([ref["shoulder"][hand][0] + rng.uniform(-0.25, 0.2) * -sx, rng.uniform(-0.5, -0.3),
                          rng.uniform(0.85, 1.4)]) + off
            go(p, _rot([0, 0, 1], rng.uniform(-0.5, 0.5)) @ R0, dur=(0.7, 1.3))
            hold((0.1, 0.5))
    elif program == "to_mouth":
        # tilted toward the face (the body faces -y), the rim's edge nearest the face brought 4-6
        # cm in front of the resting lips: the head comes forward to meet it
        Rm = _rot([1, 0, 0], -rng.uniform(0.35, 0.8)) @ R0
        v = ref["verts"] @ Rm.T
        rim = v[np.argmax(v[:, 2] + 0.5 * v[:, 1])]
        meet = ref["lips"] + np.array([sx * 0.01, -rng.uniform(0.04, 0.06), 0.0])
        go(chest)
        go(meet - rim, Rm)
        t_at = t
        hold((0.5, 1.0))
        extra["mouth"] = (t_at, t, meet)
        go(chest)
    elif program == "inspect":
        go(chest)
        for _ in range(rng.integers(2, 4)):
            ax = rng.standard_normal(3)
            go(chest + rng.uniform(-0.05, 0.05, 3), _rot(ax, rng.uniform(0.4, 1.0)) @ R0, dur=(0.6, 1.0))
        go(chest, R0)
    elif program == "shake":
        go(chest)
        t_s = t
        dur = rng.uniform(1.0, 2.0)
        hold((dur, dur))
        freq = rng.uniform(2.0, 4.0)
        amp = rng.uniform(0.025, 0.05)
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        extra["shake"] = (t_s, t_s + dur, freq, amp, d)
    elif program == "pour":
        go(chest + np.array([0, -0.05, 0.05]))
        ax = np.array([0, 1.0, 0]) if rng.random() < 0.5 else np.array([1.0, 0, 0])
        go(chest + np.array([0, -0.05, 0.1]), _rot(ax, sx * rng.uniform(1.0, 1.6)) @ R0, dur=(0.7, 1.1))
        hold((0.5, 1.0))
        go(chest + np.array([0, -0.05, 0.05]), R0)
    elif program == "two_hand_carry":  # lift, carry sideways or up, never into the body
        go(c0 + np.array([0, 0.0, rng.uniform(0.08, 0.2)]))
        go(c0 + np.array([rng.uniform(-0.2, 0.2), rng.uniform(-0.08, 0.0), rng.uniform(0.08, 0.25)]),
           _rot([0, 0, 1], rng.uniform(-0.25, 0.25)) @ R0, dur=(0.8, 1.4))
        hold()
    else:
        raise ValueError(program)
    # put it back on the table, shifted a little
    place = c0 + np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.06, 0.06), 0])
    Rp = _rot([0, 0, 1], rng.uniform(-0.4, 0.4)) @ R0
    go(place + np.array([0, 0, 0.06]), Rp)
    go(place, Rp, dur=(0.4, 0.6))
    return keys, t, extra


def _handover_keys(rng, P0: np.ndarray, t0: float, ref: dict, first: str, off: np.ndarray):
    """Pick up with the first hand, bring it in front of the chest, hold it there while the other
    hand takes it, and let the other hand put it down on its own side of the table.
    Returns (keys, time the second hand grasps, end time, the hand-over pose)."""
    R0, c0 = P0[:3, :3], P0[:3, 3]
    keys = [(t0, P0)]
    t = t0 + rng.uniform(0.15, 0.3)
    keys.append((t, P0))
    hp = np.array([ref["chest"][0], ref["chest"][1] - rng.uniform(0.33, 0.42), ref["chest"][2] - rng.uniform(0.05, 0.2)]) + off
    H = _T(_rot([0, 0, 1], rng.uniform(-0.3, 0.3)) @ R0, hp)
    t += rng.uniform(0.8, 1.2)
    keys.append((t, H))
    t_b = t + rng.uniform(0.35, 0.55)
    t = t_b + rng.uniform(0.6, 0.8)  # both hold, then the first lets go
    keys.append((t, H))
    place = np.array([-c0[0] + rng.uniform(-0.05, 0.05), c0[1] + rng.uniform(-0.05, 0.05), c0[2]])
    Rp = _rot([0, 0, 1], rng.uniform(-0.3, 0.3)) @ H[:3, :3]
    t += rng.uniform(0.7, 1.1)
    keys.append((t, _T(Rp, place + np.array([0, 0, 0.06]))))
    t += rng.uniform(0.4, 0.6)
    keys.append((t, _T(Rp, place)))
    return keys, t_b, t, H


def _retake_keys(rng, P0: np.ndarray, t0: float, other_hand: bool):
    """Lift, put it down and let go; a hand takes it there again, lifts it and puts it down.
    ``other_hand`` (the "switch" program): put down nearer the middle, the other hand arrives as
    the first leaves and puts it down on its own side. Otherwise ("regrasp"): put down nearby,
    turned a little; the same hand backs off, waits and takes it again, and puts it down nearby.
    Returns (keys, the release, the second grasp, end time, the put-down pose)."""
    R0, c0 = P0[:3, :3], P0[:3, 3]
    keys = [(t0, P0)]
    t = t0 + rng.uniform(0.15, 0.3)
    keys.append((t, P0))
    t += rng.uniform(0.6, 1.0)
    keys.append((t, _T(R0, c0 + np.array([0, 0, rng.uniform(0.1, 0.25)]))))
    if other_hand:
        mid = np.array([c0[0] * rng.uniform(0.0, 0.4), c0[1] + rng.uniform(-0.05, 0.05), c0[2]])
    else:
        mid = c0 + np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.06, 0.06), 0])
    turn = 0.5 if other_hand else 0.6
    Rm = _rot([0, 0, 1], rng.uniform(-turn, turn)) @ R0
    t += rng.uniform(0.7, 1.1)
    keys.append((t, _T(Rm, mid + np.array([0, 0, 0.06]))))
    t += rng.uniform(0.4, 0.6)
    M = _T(Rm, mid)
    keys.append((t, M))
    t_release = t + rng.uniform(0.1, 0.2)
    t_again = t_release + (rng.uniform(0.5, 0.9) if other_hand else rng.uniform(0.9, 1.5))
    t = t_again + rng.uniform(0.15, 0.3)
    keys.append((t, M))
    t += rng.uniform(0.6, 1.0)
    keys.append((t, _T(Rm, mid + np.array([0, 0, rng.uniform(0.1, 0.25)]))))
    if other_hand:
        place = np.array([-c0[0] + rng.uniform(-0.05, 0.05), c0[1] + rng.uniform(-0.05, 0.05), c0[2]])
    else:
        place = c0 + np.array([rng.uniform(-0.12, 0.12), rng.uniform(-0.06, 0.06), 0])
    Rp = _rot([0, 0, 1], rng.uniform(-0.4, 0.4)) @ Rm
    t += rng.uniform(0.7, 1.1)
    keys.append((t, _T(Rp, place + np.array([0, 0, 0.06]))))
    t += rng.uniform(0.4, 0.6)
    keys.append((t, _T(Rp, place)))
    return keys, t_release, t_again, t, M


def intervals(timing_h) -> list[tuple]:
    """A hand's timing: one (t_pre, t_grasp, t_release, retreat) or a list of them (the same hand
    grasping again); returned as a list."""
    return list(timing_h) if isinstance(timing_h, list) else [tuple(timing_h)]


def held_mask(times: np.ndarray, timing_h) -> np.ndarray:
    """Frames a hand holds the object: inside any of its grasp intervals."""
    m = np.zeros(len(times), bool)
    for _, tg_, tr, _ in intervals(timing_h):
        m |= (times >= tg_) & (times <= tr)
    return m


def _second_grasp(body, betas, second, prim, first, H, ref, sdf, extent, grasp_class, rng):
    """The receiving hand's grasp in a hand-over: from the side the first palm leaves free (or
    over the top), its fingers stopping on the first hand as on the object (no overlap)."""
    from scipy.spatial import cKDTree

    hand_a = HandGeometry(body, betas, first)
    va = hand_a.local_aa(torch.as_tensor(prim.fingers, dtype=torch.float32)[None])[0].numpy() @ prim.R_ow.T + prim.t_ow
    tree = cKDTree(va)
    # clearance to the first hand's skin; only ever compared with mm thresholds, so the search
    # stops at 3 cm (points farther away read 3 cm), which makes the query several times cheaper
    obstacle = lambda p: np.minimum(tree.query(p, distance_upper_bound=0.03)[0], 0.03) - 0.004  # noqa: E731
    hand_b = HandGeometry(body, betas, second)
    n_a = prim.R_ow @ np.array([0, -1.0, 0])  # the first palm's normal, object frame
    sh = ref["shoulder"][second]
    a_sh = H[:3, :3].T @ np.array([H[0, 3] - sh[0], H[1, 3] - sh[1], 0.0])  # from the second shoulder
    a_obj = np.array([-n_a[0], -n_a[1], 0.0])
    if np.linalg.norm(a_obj) < 0.3:  # the first hand is on top: come from the second shoulder
        a_obj = a_sh.copy()
    a_obj /= np.linalg.norm(a_obj)
    # the side opposite the first palm is where its fingers wrap: if that fails, the two sides
    # at right angles to it, the one facing the receiving shoulder first
    sides = sorted((_rot([0, 0, 1], s) @ a_obj for s in (np.pi / 2, -np.pi / 2)), key=lambda a: -float(a @ a_sh))
    kind = "top" if (grasp_class == "flat" or extent[2] < 0.045) else ("pinch" if grasp_class == "pinch" else "power")
    for a in [a_obj] + sides:
        for kk in (kind, "top"):
            g = synthesize_grasp(hand_b, sdf, extent, kk, a, rng, tries=4, obstacle=obstacle, height=(0.6, 0.85))
            if g is not None:
                return g
    return None


def _object_from_wrists(out, sl, ctx):
    """(T, 4, 4) object poses implied by the reached wrists: the first hand while it holds, then
    the other (hand-over); the programmed pose where nobody holds."""
    P = ctx["P"].copy()
    order = [ctx["first"]] + [h for h in ctx["grasps"] if h != ctx["first"]]
    taken = np.zeros(ctx["T"], bool)
    for h in order:
        jid = J["left_wrist"] if h == "left" else J["right_wrist"]
        W = out.transforms[sl, jid].numpy().copy()
        W[:, :3, 3] = out.joints[sl, jid].numpy()
        m = ctx["held_h"][h] & ~taken
        gr = ctx["grasps"][h]
        P[m] = W[m] @ np.linalg.inv(_T(gr.R_ow, gr.t_ow))
        taken |= m
    return P


def make_clips(indices, seed: int, body: BodyModel, objects: dict, geoms: dict,
               ik_iters: int = 150, grasp_sdfs: dict | None = None) -> list[tuple[Clip | None, dict]]:
    """Several clips with one batched IK (clips concatenated along the frame axis: the IK's
    cost is nearly flat in the number of frames on this CPU)."""
    prepared = [prepare_clip(i, seed, body, objects, geoms, grasp_sdfs) for i in indices]
    live = [k for k, (ctx, _) in enumerate(prepared) if ctx is not None]
    out = [(None, info) for _, info in prepared]
    if not live:
        return out
    cat = lambda name: torch.cat([getattr(prepared[k][0]["tg"], name) for k in live])  # noqa: E731
    tg = IKTargets(cat("wrist_pos"), cat("wrist_rot"), cat("wrist_w"), cat("look"), cat("hands"), cat("look_w"),
                   cat("mouth"), cat("mouth_w"), cat("stance"))
    betas = torch.cat([prepared[k][0]["bt"].expand(prepared[k][0]["T"], -1) for k in live])
    stoop = torch.cat([prepared[k][0]["low"] for k in live])
    segment = torch.cat([torch.full((prepared[k][0]["T"],), k) for k in live])
    res = solve_ik(body, betas, tg, stoop=stoop, segment=segment, iters=ik_iters, natural=True)
    res = _refine_two_handed(body, betas, tg, res, segment, [prepared[k][0] for k in live])
    start = 0
    for k in live:
        ctx, info = prepared[k]
        sl = slice(start, start + ctx["T"])
        start += ctx["T"]
        part = type(res)(res.poses[sl], res.transl[sl], res.wrist_err[sl], res.wrist_rot_err[sl])
        out[k] = finish_clip(ctx, part, body, info)
    return out


def _refine_two_handed(body, betas, tg, res, segment, ctxs):
    """Two hands on one object (large objects; the hand-over): after the first IK the object
    follows one hand, so the other hand's own IK error would read as sliding. A short
    warm-started pass aims the second wrist at the pose its grasp asks for on that object."""
    if not any(len(c["grasps"]) == 2 and (c["held_h"]["left"] & c["held_h"]["right"]).any() for c in ctxs):
        return res
    rm = axis_angle_to_matrix(res.poses)
    with torch.no_grad():
        out = body(rm, betas, res.transl)
    wpos, wrot = tg.wrist_pos.clone(), tg.wrist_rot.clone()
    refined = torch.zeros(len(betas), dtype=torch.bool)  # frames of the clips this pass is for
    start = 0
    for c in ctxs:
        sl = slice(start, start + c["T"])
        start += c["T"]
        if len(c["grasps"]) != 2:
            continue
        both = c["held_h"]["left"] & c["held_h"]["right"]
        if not both.any():  # a switch through the table: never two hands at once
            continue
        refined[sl] = True
        P = _object_from_wrists(out, sl, c)
        second = [h for h in c["grasps"] if h != c["first"]][0]
        si, fi = (0, 1) if second == "left" else (1, 0)
        gs = c["grasps"][second]
        W2 = P @ _T(gs.R_ow, gs.t_ow)
        idx = torch.arange(sl.start, sl.stop)[torch.as_tensor(both)]
        wpos[idx, si] = torch.as_tensor(W2[both, :3, 3], dtype=torch.float32)
        wrot[idx, si] = torch.as_tensor(W2[both, :3, :3], dtype=torch.float32)
        fj = J["left_wrist"] if fi == 0 else J["right_wrist"]
        wpos[idx, fi] = out.joints[idx, fj]
        wrot[idx, fi] = out.transforms[idx, fj, :3, :3]
    tg2 = IKTargets(wpos, wrot, tg.wrist_w * 3, tg.look, tg.hands, tg.look_w, tg.mouth, tg.mouth_w, tg.stance)
    res2 = solve_ik(body, betas, tg2, iters=60, lr=0.005, segment=segment, init=res, rot_weight=60.0, natural=True)
    # the other clips of the batch keep the first pass (a clip must not depend on its batch)
    pick = lambda a, b: torch.where(refined.reshape(-1, *[1] * (a.dim() - 1)), b, a)  # noqa: E731
    return type(res)(pick(res.poses, res2.poses), pick(res.transl, res2.transl), pick(res.wrist_err, res2.wrist_err),
                     pick(res.wrist_rot_err, res2.wrist_rot_err))


CLEAR_M = 0.09  # a reaching wrist passes no nearer the object than this (the fingers reach ~9 cm past it)


def _clear_path(A: np.ndarray, B: np.ndarray, P_obj: np.ndarray, sdf, outward: np.ndarray,
                finger: np.ndarray) -> np.ndarray | None:
    """A via pose (4, 4) for a wrist going from A to B (both 4x4, world) around a resting object
    (pose P_obj, grid ``sdf``) when the straight path, or the fingers ``finger`` (world offset
    from the wrist to the fingertips) along it, come nearer than ``CLEAR_M``: the point of the
    path nearest the object pushed out along ``outward`` (world, horizontal) and up until it
    clears; None when the straight path clears."""
    if sdf is None:
        return None

    def clearance(p):  # (N, 3) wrist points -> (N,) the nearer of the wrist and the fingertips
        q = np.concatenate([p, p + 0.5 * finger, p + finger])
        d = sdf.query(torch.as_tensor((q - P_obj[:3, 3]) @ P_obj[:3, :3], dtype=torch.float32)).numpy()
        return d.reshape(3, -1).min(0)

    u = np.linspace(0.0, 0.8, 9)[:, None]  # the last fifth is the final approach, meant to come near
    pts = A[:3, 3] * (1 - u) + B[:3, 3] * u
    d = clearance(pts)
    if d.min() >= CLEAR_M:
        return None
    k = int(np.argmin(d))
    out = outward / max(np.linalg.norm(outward), 1e-9)
    for push in np.linspace(0.05, 0.4, 8):
        via = pts[k] + push * out + np.array([0.0, 0.0, 0.5 * push])
        if clearance(via[None])[0] >= CLEAR_M:
            break
    V = B.copy()
    V[:3, 3] = via
    return V


def _turn_early(Wt: np.ndarray, times: np.ndarray, t0: float, t1: float, R0: np.ndarray, R1: np.ndarray,
                lead: bool) -> None:
    """In place: between t0 and t1 the wrist's rotation goes from R0 to R1 within the first 60% of
    the time (``lead``) or the last 60% (otherwise); positions are left as they are."""
    m = (times > t0) & (times < t1)
    if not m.any():
        return
    u = (times[m] - t0) / max(t1 - t0, 1e-9)
    w = _minjerk(u / 0.6) if lead else _minjerk((u - 0.4) / 0.6)
    Wt[m, :3, :3] = _slerp_R(R0, R1, w)


def hand_targets(times: np.ndarray, P: np.ndarray, grasps: dict, timing: dict, held_h: dict, wrist0: torch.Tensor,
                 first: str, idle0: float, rng, sdf=None):
    """IK targets of both hands over a clip: wrist positions/rotations (T, 2, 3) / (T, 2, 3, 3),
    weights (T, 2) and finger poses (T, 30, 3). A hand with a grasp rests, reaches (through a
    pre-grasp pose 8 cm back), holds the object-frame grasp on the object poses P (T, 4, 4),
    releases and retreats by ``timing[hand]`` = (t_pre, t_grasp, t_release, retreat) or a list of
    them (the same hand grasping again: between two it backs off to the pre-grasp pose); its
    fingers open, close over 0.2 s at the grasp, open at the release and relax. A hand without
    one hangs relaxed."""
    T = len(times)
    wpos = torch.zeros(T, 2, 3)
    wrot = torch.eye(3).repeat(T, 2, 1, 1)
    ww = torch.zeros(T, 2)
    hands_aa = np.zeros((T, 30, 3))
    for hi, side in enumerate(("left", "right")):
        axes = joint_axes(side)
        relaxed = np.array([RELAXED[k] for _ in FINGERS for k in range(3)]) * rng.uniform(0.5, 0.9)
        relaxed[12:] = np.array([0.2, 0.2, 0.2])
        hands_aa[:, 15 * hi:15 * hi + 15] = relaxed[:, None] * axes
        if side not in grasps:
            continue
        gr = grasps[side]
        ivs = intervals(timing[side])
        t_pre, t_grasp_h = ivs[0][:2]
        t_release_h, retreat = ivs[-1][2], ivs[-1][3]
        hh = held_h[side]
        G = _T(gr.R_ow, gr.t_ow)
        W_hold = P @ G  # (T, 4, 4) wrist in the world while held
        n_obj = gr.R_ow @ np.array([0, -1.0, 0])
        back = _T(np.eye(3), -0.08 * n_obj + np.array([0, 0, 0.03]))  # pre-grasp: 8 cm back, 3 cm up
        on_off = []
        for _, tg_, tr, _ in ivs:
            m = (times >= tg_) & (times <= tr)
            on_off.append((int(np.argmax(m)), int(len(m) - 1 - np.argmax(m[::-1]))))
        f_on, f_off = on_off[0][0], on_off[-1][1]
        rest_w = wrist0[0, hi].numpy()
        idle_h = idle0 if side == first else max(idle0, t_pre - 1.0)
        k_app = [(idle_h, rest_w), (t_pre, P[f_on] @ back @ G), (t_grasp_h, W_hold[f_on])]
        k_ret = [(t_release_h, W_hold[f_off]), (t_release_h + 0.3, P[f_off] @ back @ G), (t_release_h + retreat, rest_w)]
        # around the object, not through it (a stance in front of the body can put it in the way)
        fdir = 0.16 * rest_frame(side)[:, 0]  # wrist to the fingertips of an open hand, wrist frame
        out_on = (P[f_on][:3, :3] @ (-n_obj)) * np.array([1.0, 1.0, 0.0])
        via = _clear_path(rest_w, k_app[1][1], P[f_on], sdf, out_on, k_app[1][1][:3, :3] @ fdir)
        if via is not None:
            k_app.insert(1, (idle_h + 0.6 * (t_pre - idle_h), via))
        out_off = (P[f_off][:3, :3] @ (-n_obj)) * np.array([1.0, 1.0, 0.0])
        via = _clear_path(rest_w, k_ret[1][1], P[f_off], sdf, out_off, k_ret[1][1][:3, :3] @ fdir)
        if via is not None:
            k_ret.insert(2, (t_release_h + 0.3 + 0.4 * (retreat - 0.3), via))
        Wt = np.zeros((T, 4, 4))
        app = times < t_grasp_h
        ret = times > t_release_h
        Wt[app] = interpolate_keys(k_app, times[app])
        # the hand turns to its grasp orientation early in the reach, while still clear of the
        # object (turning on the way in sweeps the fingers through it), and back late in the retreat
        _turn_early(Wt, times, idle_h, k_app[-2][0], rest_w[:3, :3], k_app[-2][1][:3, :3], lead=True)
        for k in range(len(ivs) - 1):  # between two grasps: back off, wait, come back
            tr, (tp2, tg2) = ivs[k][2], ivs[k + 1][:2]
            a, b = on_off[k][1], on_off[k + 1][0]
            gap = (times > tr) & (times < tg2)
            Wt[gap] = interpolate_keys([(tr, W_hold[a]), (tr + 0.3, P[a] @ back @ G), (tp2, P[b] @ back @ G),
                                        (tg2, W_hold[b])], times[gap])
        Wt[hh] = W_hold[hh]
        Wt[ret] = interpolate_keys(k_ret, times[ret])
        _turn_early(Wt, times, k_ret[-2][0], t_release_h + retreat, k_ret[1][1][:3, :3], rest_w[:3, :3], lead=False)
        wpos[:, hi] = torch.as_tensor(Wt[:, :3, 3], dtype=torch.float32)
        wrot[:, hi] = torch.as_tensor(Wt[:, :3, :3], dtype=torch.float32)
        wgt = np.ones(T)
        wgt[hh] = 4.0  # held: the object will follow the reached wrist, so keep it on target
        wgt[times < idle_h] = 0
        wgt[times > t_release_h + retreat] = 0
        ww[:, hi] = torch.as_tensor(wgt, dtype=torch.float32)
        # fingers: open while reaching, close over 0.2 s at each grasp, open at each release,
        # relax after the last
        open_ = np.array([0.15, 0.15, 0.1] * 4 + [-0.2, 0.1, 0.1])
        grasp_th = np.linalg.norm(gr.fingers, axis=1) * np.sign((gr.fingers * axes).sum(1))
        th = np.zeros((T, 15))
        for f, tt in enumerate(times):
            k = max((i for i, iv in enumerate(ivs) if tt >= iv[1] - 0.2), default=None)
            if tt < t_pre:
                w = _minjerk((tt - idle_h) / max(t_pre - idle_h, 1e-6))
                th[f] = relaxed * (1 - w) + open_ * w
            elif k is None:
                th[f] = open_
            elif tt <= ivs[k][2]:
                w = _minjerk((tt - (ivs[k][1] - 0.2)) / 0.2)
                th[f] = open_ * (1 - w) + grasp_th * w
            elif k < len(ivs) - 1:  # let go, the next grasp comes
                w = _minjerk((tt - ivs[k][2]) / 0.25)
                th[f] = grasp_th * (1 - w) + open_ * w
            else:
                w = _minjerk((tt - t_release_h) / 0.25)
                w2 = _minjerk((tt - t_release_h - 0.25) / max(retreat - 0.25, 1e-6))
                th[f] = (grasp_th * (1 - w) + open_ * w) * (1 - w2) + relaxed * w2
        hands_aa[:, 15 * hi:15 * hi + 15] = th[:, :, None] * axes
    return wpos, wrot, ww, hands_aa


def gaze_targets(times: np.ndarray, C: np.ndarray, timing: dict, joints0: np.ndarray, idle0: float, rng):
    """Where the head looks (T, 3) and how firmly (T,): ahead and a little down at first, turning
    to the object's centre (C (T, 4, 4): its pose, translation the centre) 0.2-0.4 s before the
    first hand moves, following it while handled, back ahead after the last release."""
    head = joints0[J["head"]]
    ahead = head + np.array([0.0, -2.0, -0.6])
    t_on = max(0.0, idle0 - rng.uniform(0.2, 0.4))  # the first hand leaves the stance at idle0
    t_last = max(iv[2] for v in timing.values() for iv in intervals(v)) + rng.uniform(0.3, 0.6)
    w = _minjerk((times - t_on) / 0.35) * (1 - _minjerk((times - t_last) / 0.6))
    look = ahead[None] * (1 - w[:, None]) + C[:, :3, 3] * w[:, None]
    return look, 0.3 + 0.7 * w


def prepare_clip(index: int, seed: int, body: BodyModel, objects: dict, geoms: dict,
                 grasp_sdfs: dict | None = None) -> tuple[dict | None, dict]:
    """Everything before the IK: scene, grasps, object trajectory, wrist targets."""
    rng = np.random.default_rng([seed, index])
    info: dict = {"index": index}
    oids = sorted(objects)
    oid = oids[rng.integers(len(oids))]
    obj = objects[oid]
    g = geoms[oid]
    sub = int(rng.integers(N_SUBJECTS))
    betas = subject_betas(sub)
    bt = torch.as_tensor(betas)[None]
    names = list(STANCE_SHARES)
    stance_name = names[rng.choice(len(names), p=list(STANCE_SHARES.values()))]
    jitter = np.zeros((21, 3))
    arm = [J[f"{s}_{k}"] - 1 for s in ("left", "right") for k in ("shoulder", "elbow")]
    jitter[arm] = rng.normal(0, 0.06, (len(arm), 3))
    stance = stance_pose(stance_name, jitter)
    tr0, joints0, wrist0 = initial_stance(body, bt, stance)
    joints0 = joints0[0].numpy()
    height = float(joints0[J["head"], 2]) + 0.1
    mh = np.asarray(MOUTH_HEAD)
    ref = {"chest": joints0[J["spine3"]], "lips": joints0[J["head"]] + np.array([mh[0], -mh[2], mh[1]]),
           "shoulder": {"left": joints0[J["left_shoulder"]], "right": joints0[J["right_shoulder"]]},
           "verts": np.asarray(g.vertices, np.float64)}
    table_h = float(rng.uniform(0.68, 0.95)) * height / 1.7
    extent = np.ptp(g.vertices, 0)
    large = obj.grasp == "large"
    x0 = rng.uniform(-0.22, 0.22) if not large else rng.uniform(-0.05, 0.05)
    y0 = -rng.uniform(0.38, 0.55) - (0.12 if large else 0.0) - extent[:2].max() * 0.3
    yaw = rng.uniform(-np.pi, np.pi) if not large else rng.uniform(-0.3, 0.3)
    P0 = _T(_rot([0, 0, 1], yaw), [x0, y0, table_h])
    if large:
        hands = ("left", "right")
        program = "two_hand_carry"
    else:
        hands = choose_hand(x0, rng)
        program = PROGRAMS[rng.integers(len(PROGRAMS))]
        if program == "to_mouth" and oid not in MOUTH_OBJECTS:
            program = "inspect"
        u = rng.random()
        if extent.max() >= 0.15 and u < HANDOVER_SHARE:  # two hands fit on long objects only
            program = "handover"  # picked up by one hand, passed to the other, put down by it
            hands = (hands[0], "left" if hands[0] == "right" else "right")
        elif u > 1 - SWITCH_SHARE:
            program = "switch"  # put down and released by one hand, picked up again by the other
            hands = (hands[0], "left" if hands[0] == "right" else "right")
        elif u > 1 - SWITCH_SHARE - REGRASP_SHARE:
            program = "regrasp"  # put down, released and taken again by the same hand
    info.update(object=oid, subject=f"s{sub + 1}", hands=list(hands), program=program, table_h=table_h,
                stance=stance_name)

    # grasps in the object frame
    sdf = g.sdf_grid(64)
    gsdf = (grasp_sdfs or {}).get(oid, sdf)  # plugged cavity for open containers
    grasps = {}
    for h in (hands[:1] if program in ("handover", "switch") else hands):
        hand = HandGeometry(body, betas, h)
        sh = ref["shoulder"][h]
        a_world = np.array([P0[0, 3] - sh[0], P0[1, 3] - sh[1], 0.0])
        a_obj = P0[:3, :3].T @ (a_world / np.linalg.norm(a_world))
        if large:
            kind = "press"
            a_obj = P0[:3, :3].T @ np.array([0, -1.0, 0])  # straight ahead: palms on the left and right sides
        elif obj.grasp == "flat" or extent[2] < 0.045:
            kind = "top"
        elif obj.grasp == "pinch":
            kind = "pinch"
        else:
            kind = "power" if rng.random() < 0.8 else "top"
        gr = synthesize_grasp(hand, gsdf, extent, kind, a_obj, rng, tries=10, prefer_hold=True)
        if gr is None:
            info["reject"] = "grasp"
            return None, info
        grasps[h] = gr

    # timeline: per hand (t_pre, t_grasp, t_release, retreat)
    idle0 = rng.uniform(0.4, 0.8)
    reach = rng.uniform(0.7, 1.2)
    t_grasp = idle0 + reach
    first = hands[0] if program in ("handover", "switch") else hands[-1]  # the hand the object follows first
    prim = grasps[first]
    off = P0[:3, 3] - (P0 @ _T(prim.R_ow, prim.t_ow))[:3, 3]
    off[2] = 0.0 if large else off[2]
    timing = {}
    extra: dict = {}
    if program == "handover":
        keys, t_b, t_place, H = _handover_keys(rng, P0, t_grasp, ref, first, off)
        second = hands[1]
        gb = _second_grasp(body, betas, second, prim, first, H, ref, gsdf, extent, obj.grasp, rng)
        if gb is None:
            info["reject"] = "handover grasp"
            return None, info
        grasps[second] = gb
        t_release = t_place + rng.uniform(0.1, 0.25)
        timing[first] = (t_grasp - 0.3, t_grasp, t_b + rng.uniform(0.3, 0.5), rng.uniform(0.7, 1.0))
        timing[second] = (t_b - 0.3, t_b, t_release, rng.uniform(0.7, 1.1))
    elif program == "switch":
        keys, t_a_release, t_b, t_place, M = _retake_keys(rng, P0, t_grasp, other_hand=True)
        second = hands[1]
        hand_b = HandGeometry(body, betas, second)
        sh = ref["shoulder"][second]
        a_obj = M[:3, :3].T @ np.array([M[0, 3] - sh[0], M[1, 3] - sh[1], 0.0])
        kind = "top" if (obj.grasp == "flat" or extent[2] < 0.045) else ("pinch" if obj.grasp == "pinch" else "power")
        gb = synthesize_grasp(hand_b, gsdf, extent, kind, a_obj / np.linalg.norm(a_obj), rng, tries=10,
                              prefer_hold=True)
        if gb is None:
            info["reject"] = "grasp"
            return None, info
        grasps[second] = gb
        t_release = t_place + rng.uniform(0.1, 0.25)
        timing[first] = (t_grasp - 0.3, t_grasp, t_a_release, rng.uniform(0.7, 1.0))
        timing[second] = (t_b - 0.3, t_b, t_release, rng.uniform(0.7, 1.1))
    elif program == "regrasp":
        keys, t_let_go, t_again, t_place, _ = _retake_keys(rng, P0, t_grasp, other_hand=False)
        t_release = t_place + rng.uniform(0.1, 0.25)
        timing[first] = [(t_grasp - 0.3, t_grasp, t_let_go, 0.0), (t_again - 0.3, t_again, t_release, rng.uniform(0.7, 1.1))]
    else:
        keys, t_place, extra = _program_keys(rng, program, P0, t_grasp, ref, first, off)
        t_release = t_place + rng.uniform(0.1, 0.25)
        retreat = rng.uniform(0.7, 1.1)
        for h in hands:
            timing[h] = (t_grasp - 0.3, t_grasp, t_release, retreat)
    info["grasp"] = {h: {"kind": gr.kind, "contacts": gr.contacts, "pen_mm": gr.penetration * 1000} for h, gr in grasps.items()}
    t_end = max(iv[2] + iv[3] for iv in (intervals(v)[-1] for v in timing.values())) + rng.uniform(0.2, 0.5)
    if t_end > 12.0:
        info["reject"] = "too long"
        return None, info
    times = np.arange(int(np.floor(t_end * FPS)) + 1) / FPS
    T = len(times)
    P = interpolate_keys(keys, times)
    if "shake" in extra:
        ts, te, freq, amp, d = extra["shake"]
        m = (times > ts) & (times < te)
        env = np.sin(np.pi * (times[m] - ts) / (te - ts)) ** 2
        P[m, :3, 3] += (amp * env * np.sin(2 * np.pi * freq * (times[m] - ts)))[:, None] * d
    held_h = {h: held_mask(times, v) for h, v in timing.items()}
    held = np.any(np.stack(list(held_h.values())), 0)

    wpos, wrot, ww, hands_aa = hand_targets(times, P, grasps, timing, held_h, wrist0, first, idle0, rng, sdf=sdf)
    look, look_w = gaze_targets(times, P @ _T(np.eye(3), g.centroid), timing, joints0, idle0, rng)
    mouth, mouth_w = torch.zeros(T, 3), torch.zeros(T)
    if "mouth" in extra:  # the lips meet the rim while it is there
        ta, tb, meet = extra["mouth"]
        at = (times >= ta - 0.1) & (times <= tb + 0.1)
        mouth[at] = torch.as_tensor(meet, dtype=torch.float32)
        mouth_w[at] = 1.0
    tg = IKTargets(wpos, wrot, ww, torch.as_tensor(look, dtype=torch.float32),
                   torch.as_tensor(hands_aa, dtype=torch.float32), look_w=torch.as_tensor(look_w, dtype=torch.float32),
                   mouth=mouth, mouth_w=mouth_w, stance=stance.expand(T, -1, -1).clone())
    low = torch.as_tensor(wpos[:, :, 2].min(1).values < 0.8 * height / 1.7)
    ctx = dict(T=T, tg=tg, low=low, bt=bt, held=held, held_h=held_h, first=first, grasps=grasps, hands=hands, P=P,
               sdf=sdf, sub=sub,
               betas=betas, oid=oid, program=program, table_h=table_h, rng=rng, ww=ww, seed=seed, index=index)
    return ctx, info


def finish_clip(ctx: dict, res, body: BodyModel, info: dict) -> tuple[Clip | None, dict]:
    """After the IK: gate, object re-derived from the reached wrist, world placement."""
    T, held, grasps, hands, P, sdf, rng = (ctx[k] for k in ("T", "held", "grasps", "hands", "P", "sdf", "rng"))
    bt, betas, oid, program, table_h, ww = (ctx[k] for k in ("bt", "betas", "oid", "program", "table_h", "ww"))
    seed, index, sub = ctx["seed"], ctx["index"], ctx["sub"]
    err = res.wrist_err.numpy()
    info["wrist_err_mm"] = float(err.max() * 1000)
    info["wrist_err_held_mm"] = float(err[held].max() * 1000)
    info["wrist_err_mean_mm"] = float(err[ww.numpy() > 0].mean() * 1000)
    info["wrist_err_onset_mm"] = float(max(err[held][:2].max(), err[held][-2:].max()) * 1000)
    info["wrist_rot_err_deg"] = float(np.degrees(res.wrist_rot_err.numpy().max()))
    info["worst_frame"] = int(err.max(1).argmax())
    info["frames"] = T
    if err[held].max() > 0.02 or err.max() > 0.05:
        info["reject"] = f"ik (wrist error {err.max() * 1000:.0f} mm)"
        return None, info

    # the object follows the reached wrist while held (no sliding by construction)
    rm = axis_angle_to_matrix(res.poses)
    with torch.no_grad():  # frames share one shape: skinned as one matrix product
        o = body(rm[None], bt[None], res.transl[None], vertices="all")
        out = type(o)(o.joints[0], o.vertices[0], o.transforms[0])
    P_final = _object_from_wrists(out, slice(0, T), ctx)
    obj_rot, obj_tr = P_final[:, :3, :3], P_final[:, :3, 3]

    # quality gate on the grid SDF (fast) of the object
    V = out.vertices.numpy()
    clip_info = gate(body, V, out.joints.numpy(), obj_rot, obj_tr, sdf, ctx["held_h"], grasps)
    contact = clip_info.pop("contact_labels")
    clip_info.update(posture_gate(res.poses.numpy(), held))
    if clip_info.get("posture_reject"):
        r = clip_info.pop("posture_reject")
        clip_info["reject"] = ", ".join(x for x in (clip_info.get("reject"), r) if x)
    info.update(clip_info)
    if clip_info.get("reject"):
        info["reject"] = clip_info["reject"]
        return None, info

    # a random world placement (the loader puts windows in the canonical frame)
    heading = rng.uniform(-np.pi, np.pi)
    Rz = _rot([0, 0, 1], heading)
    d = np.array([*rng.uniform(-2, 2, 2), 0.0])
    J0 = body.rest_joints(bt)[0, 0].numpy()
    go = Rz[None] @ rm[:, 0].numpy()
    transl = (res.transl.numpy() + J0) @ Rz.T + d - J0
    poses = res.poses.numpy().copy()
    poses[:, 0] = matrix_to_axis_angle(torch.as_tensor(go, dtype=torch.float32)).numpy()
    clip = Clip(f"c{seed:03d}_{index:06d}", oid, f"s{sub + 1}", "neutral", betas, FPS, transl.astype(np.float32),
                poses.astype(np.float32), (Rz[None] @ obj_rot).astype(np.float32),
                (obj_tr @ Rz.T + d).astype(np.float32), contact,
                extra={"program": program, "hands": "+".join(hands), "table_h": table_h,
                       "generator_version": GENERATOR_VERSION})
    return clip, info


LEAN_BACK_MAX_DEG = 8.0
PEN_MAX_MM = 10.0  # no hand vertex deeper in any frame (a reach through the object is rejected)
JOINT_EXCESS_MAX_DEG = 5.0


def posture_gate(poses: np.ndarray, held: np.ndarray) -> dict:
    """The trunk's backward lean while holding (95th percentile, degrees) and the body joints'
    largest excess over their range (``body.joint_range``; wrists reported, not gated)."""
    from ..body.joint_range import body_excess
    from ..naturalness import global_rotations, trunk_lean

    lean = trunk_lean(global_rotations(poses[:, :22]))
    ex = body_excess(poses)
    res = {"lean_back_deg": float(np.percentile(lean[held], 95)) if held.any() else 0.0,
           "joint_excess_deg": float(ex[:, :-2].max()), "wrist_out_of_range_pct": float((ex[:, -2:] > 0).mean() * 100)}
    why = []
    if res["lean_back_deg"] > LEAN_BACK_MAX_DEG:
        why.append("leans back")
    if res["joint_excess_deg"] > JOINT_EXCESS_MAX_DEG:
        why.append("joint range")
    if why:
        res["posture_reject"] = ", ".join(why)
    return res


def gate(body: BodyModel, V, joints, obj_rot, obj_tr, sdf, held_h, grasps) -> dict:
    """Plausibility checks on the grid SDF; thresholds from the data issue's targets."""
    T = V.shape[0]
    res: dict = {}
    local = lambda pts: np.einsum("tji,tkj->tki", obj_rot, pts - obj_tr[:, None])  # noqa: E731
    q = lambda p: sdf.query(torch.as_tensor(p, dtype=torch.float32)).numpy()  # noqa: E731
    contact = np.zeros((T, 2), bool)
    deepest = 0.0
    pen = []
    slide = []
    for hi, side in enumerate(("left", "right")):
        ids = body.vertex_set(f"{side}_hand").numpy()
        lv = local(V[:, ids])
        d = q(lv)
        contact[:, hi] = d.min(1) < 0.01
        pen.append(np.maximum(-d.min(1), 0)[d.min(1) < 0.02])
        deepest = max(deepest, float(max(-d.min(), 0.0)))
        if side in grasps:
            both = held_h[side][1:] & held_h[side][:-1]
            touch = (d[1:] < 0.005) & (d[:-1] < 0.005) & both[:, None]
            if touch.any():
                slide.append((np.linalg.norm(lv[1:] - lv[:-1], axis=-1)[touch]))
    pen = np.concatenate(pen) if pen else np.zeros(1)
    pen = pen if len(pen) else np.zeros(1)
    res["pen_p95_mm"] = float(np.percentile(pen, 95) * 1000)
    res["pen_max_mm"] = deepest * 1000
    res["sliding_mm_s"] = float(np.concatenate(slide).mean() * 1000 * FPS) if slide else 0.0
    # body (not hands) vs object
    others = np.setdiff1d(np.arange(V.shape[1]), body.vertex_set("hands").numpy())[::7]
    db = q(local(V[:, others]))
    res["body_pen_mm"] = float(np.maximum(-db.min(1), 0).max() * 1000)
    # support: the object moves only when held
    moving = np.zeros(T, bool)
    moving[1:] = np.linalg.norm(np.diff(obj_tr, axis=0), axis=1) > 1e-4
    res["support"] = float(contact.any(1)[moving].mean()) if moving.any() else 1.0
    feet = joints[:, [7, 8, 10, 11]]
    low = feet[1:, :, 2] < 0.05
    fs = np.linalg.norm(np.diff(feet[:, :, :2], axis=0), axis=-1)[low]
    res["foot_skate_mm_s"] = float(fs.mean() * 1000 * FPS) if len(fs) else 0.0
    res["floor_pen_mm"] = float(np.maximum(-V[:, :, 2].min(1), 0).max() * 1000)
    res["contact_labels"] = contact
    reasons = []
    if res["pen_p95_mm"] > 3 or res["pen_max_mm"] > PEN_MAX_MM:
        reasons.append("hand penetration")
    if res["sliding_mm_s"] > 5:
        reasons.append("sliding")
    if res["support"] < 1.0:
        reasons.append("unsupported object")
    if res["foot_skate_mm_s"] > 10:
        reasons.append("foot skating")
    if res["floor_pen_mm"] > 10:
        reasons.append("floor penetration")
    if res["body_pen_mm"] > 15:
        reasons.append("body-object penetration")
    if reasons:
        res["reject"] = ", ".join(reasons)
    return res


# --- the command ---
_W: dict = {}


def _init_worker(out: str, object_ids: list[str]) -> None:
    """Per process: the body, the catalogue and each object's geometry, with SDF grids cached
    on disk next to the meshes (shared by processes and by resumed runs)."""
    torch.set_num_threads(1)
    cat = catalogue()
    _W["body"] = load_body_model()
    _W["objects"] = {o: cat[o] for o in object_ids}
    geoms, grasp_sdfs = {}, {}
    for o in object_ids:
        m = catalogue_mesh(o)
        geoms[o] = g = object_from_arrays(m.vertices, m.faces, o)
        cached_sdf(g, 64, file=Path(out) / "objects" / f"{o}.sdf64.npz")
        if o in HOLLOW:
            h = grasp_mesh(o)
            grasp_sdfs[o] = cached_sdf(object_from_arrays(h.vertices, h.faces, o), 64,
                                       file=Path(out) / "objects" / f"{o}.hull_sdf64.npz")
    _W["geoms"], _W["grasp_sdfs"] = geoms, grasp_sdfs


def _run_batch(args) -> list[dict]:
    out, seed, group = args
    t = time.time()
    made = make_clips(group, seed, _W["body"], _W["objects"], _W["geoms"], grasp_sdfs=_W["grasp_sdfs"])
    dt = (time.time() - t) / len(group)
    results = []
    with open(Path(out) / "logs" / f"{os.getpid()}.jsonl", "a") as f:
        for i, (clip, info) in zip(group, made):
            info["seconds"] = dt
            if clip is not None:
                clip.save(Path(out) / "clips" / f"c{seed:03d}_{i:06d}.npz")
            info.pop("grasp", None)
            f.write(json.dumps(info, default=float) + "\n")
            results.append(info)
    return results


def synth(out: str | Path, clips: int, seed: int = 0, workers: int = 2, objects: list[str] | None = None,
          batch: int = 8, progress=print) -> Path:
    """Generate clip attempts 0..clips-1 (kept clips are fewer: the gate rejects some). Attempts
    already made (kept or logged as rejected) are skipped, so rerunning resumes."""
    import multiprocessing as mp

    out = Path(out)
    (out / "clips").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    (out / "objects").mkdir(exist_ok=True)
    cat = catalogue()
    ids = objects or sorted(cat)
    unknown = [o for o in ids if o not in cat]
    if unknown:
        raise ValueError(f"unknown catalogue objects: {', '.join(unknown)}")
    reg = {}
    for o in ids:
        f = out / "objects" / f"{o}.ply"
        if not f.exists():
            catalogue_mesh(o).export(f)
        reg[o] = {"file": f"objects/{o}.ply", "source": cat[o].source, "license": cat[o].license, "grasp": cat[o].grasp}
    write_objects_json(out, reg)
    done_before = set()
    for f in (out / "logs").glob("*.jsonl"):
        done_before |= {json.loads(l)["index"] for l in f.read_text().splitlines() if l.strip()}
    todo = [i for i in range(clips) if i not in done_before and not (out / "clips" / f"c{seed:03d}_{i:06d}.npz").exists()]
    groups = [todo[k:k + batch] for k in range(0, len(todo), batch)]
    progress(f"[synth] {len(todo)} attempts to make ({clips - len(todo)} done before), {workers} processes")
    t0 = time.time()
    done = kept = 0
    tasks = [(str(out), seed, g) for g in groups]
    if workers <= 1:
        _init_worker(str(out), ids)
        it = map(_run_batch, tasks)
    else:
        pool = mp.get_context("fork").Pool(workers, initializer=_init_worker, initargs=(str(out), ids))
        it = pool.imap_unordered(_run_batch, tasks)
    for res in it:
        done += len(res)
        kept += sum(1 for r in res if "reject" not in r)
        rate = done / max(time.time() - t0, 1e-9) * 60
        eta = (len(todo) - done) / max(rate, 1e-9)
        progress(f"[synth] {done}/{len(todo)} attempts, {kept} kept, {rate:.1f}/min, ETA {eta:.0f} min")
    if workers > 1:
        pool.close()
        pool.join()
    write_manifest(out, seed)
    return out


def write_manifest(out: Path, seed: int) -> dict:
    """split.json (unseen objects, unseen subjects, train/val) and manifest.json with statistics."""
    from .clips import Clip

    logs = []
    for f in (out / "logs").glob("*.jsonl"):
        logs += [json.loads(l) for l in f.read_text().splitlines() if l.strip()]
    kept = {l["index"]: l for l in logs if "reject" not in l}
    files = sorted((out / "clips").glob("*.npz"))
    split = {"train": [], "val": [], "test_objects": [], "test_subjects": []}
    stats = {"programs": {}, "hands": {"one": 0, "two": 0}, "contact_frames": 0, "frames": 0}
    windows = 0
    for f in files:
        c = Clip.load(f)
        cid = c.clip_id
        if c.object_id in HELD_OUT:
            split["test_objects"].append(cid)
        elif c.subject in TEST_SUBJECTS:
            split["test_subjects"].append(cid)
        elif int(cid.split("_")[1]) % 20 == 0:
            split["val"].append(cid)
        else:
            split["train"].append(cid)
        p = str(c.extra.get("program", "?"))
        stats["programs"][p] = stats["programs"].get(p, 0) + 1
        stats["hands"]["two" if "+" in str(c.extra.get("hands", "")) else "one"] += 1
        stats["frames"] += c.frames
        windows += max(0, (c.frames - 30) // 15 + 1)
        stats["contact_frames"] += int(c.contact.any(1).sum()) if c.contact is not None else 0
    (out / "split.json").write_text(json.dumps(split))
    rejects = {}
    for l in logs:
        if "reject" in l:
            key = l["reject"].split(" (")[0]
            rejects[key] = rejects.get(key, 0) + 1
    metric_keys = ("pen_p95_mm", "sliding_mm_s", "support", "foot_skate_mm_s", "floor_pen_mm", "body_pen_mm", "wrist_err_mm",
                   "lean_back_deg", "joint_excess_deg", "wrist_out_of_range_pct", "seconds")
    dist = {}
    for k in metric_keys:
        v = np.array([l[k] for l in kept.values() if k in l], float)
        if len(v):
            dist[k] = {"mean": float(v.mean()), "p50": float(np.median(v)), "p95": float(np.percentile(v, 95)), "max": float(v.max())}
    manifest = {
        "generator_version": GENERATOR_VERSION, "seed": seed, "fps": FPS, "clips": len(files),
        "attempts": len(logs), "rejected": len(logs) - len(kept), "reject_reasons": rejects,
        "windows_30_stride_15": windows,
        "split_sizes": {k: len(v) for k, v in split.items()}, "statistics": stats,
        "contact_ratio": stats["contact_frames"] / max(stats["frames"], 1), "kept_metrics": dist,
        "held_out_objects": list(HELD_OUT), "test_subjects": list(TEST_SUBJECTS),
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return manifest
