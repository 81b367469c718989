# SPDX-License-Identifier: GPL-3.0-or-later
"""Editable keys: a generated action keyed on every frame becomes a sparse one an animator can
work with, within a stated joint-position error.

Each F-curve keeps the keys a line through its neighbours cannot replace (Ramer-Douglas-Peucker
with a small tolerance), keyed as Bezier with automatic clamped handles (smooth, never
overshooting a key). The result is then checked the way the eye sees it: every joint's position
on every frame, from the pose the reduced curves give (forward kinematics of the rig's own rest
pose), against the exact action; wherever a joint is further than the bound, the frame of the
largest error is keyed again on that joint's chain, and the check repeats. Stepped channels
(contacts) keep only their changes. The exact action is kept (with a fake user) and the reduced
one is assigned in its place, or placed as an NLA strip."""
from __future__ import annotations

import bpy
import numpy as np

from . import compat
from .rig_motion import armature_channels, channel_pose
from .scene_io import SceneError, metres_per_unit

ROT_TOL, LOC_TOL = 1e-3, 2e-4  # first-pass tolerances: quaternion component, metres
ROUNDS = 6  # rounds keying each joint's worst frame; then every over-bound frame and its neighbours


def rdp(values: np.ndarray, tol: float) -> np.ndarray:
    """(T,) -> sorted indices of the keys to keep: no dropped value further than ``tol`` from the
    line between the kept keys around it (first and last always kept)."""
    T = len(values)
    keep = np.zeros(T, bool)
    keep[[0, T - 1]] = True
    stack = [(0, T - 1)]
    x = np.arange(T, dtype=np.float64)
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        seg = slice(a + 1, b)
        line = values[a] + (values[b] - values[a]) * (x[seg] - a) / (b - a)
        dev = np.abs(values[seg] - line)
        k = int(np.argmax(dev))
        if dev[k] > tol:
            m = a + 1 + k
            keep[m] = True
            stack += [(a, m), (m, b)]
    return np.nonzero(keep)[0]


def _changes(values: np.ndarray) -> np.ndarray:
    """Indices where a stepped channel changes value (and the first)."""
    return np.concatenate([[0], np.nonzero(np.abs(np.diff(values)) > 1e-9)[0] + 1])


def reduce_keys(context, rig, max_error_mm: float = 5.0, nla: bool = False) -> dict:
    """Replace ``rig``'s action (keyed on every frame) by a sparse Bezier one whose joints stay
    within ``max_error_mm`` of the exact ones on every frame. The exact action is kept in the file
    (fake user). ``nla``: place the reduced action as a strip on a new NLA track instead of as the
    active action. Returns {'keys_before', 'keys_after', 'max_error_mm', 'action', 'exact', 'rounds'}."""
    ad = rig.animation_data if rig is not None else None
    if rig is None or rig.type != "ARMATURE" or ad is None or ad.action is None:
        raise SceneError("select an armature with an active action (the generated character) to reduce its keys "
                         "(a motion already placed as an NLA strip is reduced: pick its action again to redo it)")
    if not max_error_mm > 0:
        raise SceneError(f"the joint error bound must be above 0 mm (got {max_error_mm})")
    exact = ad.action
    lo, hi = (int(round(v)) for v in exact.frame_range)
    frames = np.arange(lo, hi + 1)
    unit = metres_per_unit(context.scene)  # metres per scene unit
    bound = max_error_mm / 1000.0 / unit
    fk, chans = armature_channels(rig, exact, frames)
    if not chans:
        raise SceneError(f"the action {exact.name!r} has no F-curves")
    keys_before = sum(len(c[0].keyframe_points) for c in chans)
    target = fk.heads(*channel_pose(fk, chans, [c[1] for c in chans], frames))
    keep = []
    for fc, v, bone, kind in chans:
        if kind == "stepped":
            keep.append(_changes(v))
        else:
            tol = ROT_TOL if kind == "rotation_quaternion" else (LOC_TOL / unit if kind == "location" else 1e-6)
            keep.append(rdp(v, tol))
    slot_name = getattr(getattr(ad, "action_slot", None), "name_display", None)
    reduced, rnd = None, 0
    while True:  # ends: keys only get added, and with every key kept each frame is exact
        if reduced is not None:
            bpy.data.actions.remove(reduced)
        reduced = bpy.data.actions.new(exact.name + "_keys")
        spec = [(fc.data_path, fc.array_index, frames[k], v[k], fc.group.name if fc.group else "Channels",
                 "CONSTANT" if kind == "stepped" else "BEZIER") for (fc, v, _, kind), k in zip(chans, keep)]
        compat.write_keys(rig, reduced, spec)
        new = {(fc.data_path, fc.array_index): fc for fc in compat.all_fcurves(reduced)}
        vals = [np.array([new[(fc.data_path, fc.array_index)].evaluate(float(f)) for f in frames])
                for fc, *_ in chans]
        err = np.linalg.norm(fk.heads(*channel_pose(fk, chans, vals, frames)) - target, axis=-1)  # (T, N) units
        bad = err > bound
        if not bad.any():
            break
        grew = False
        for j in np.nonzero(bad.any(0))[0]:  # key the joint's chain again where it is over the bound
            if rnd < ROUNDS:
                ts = np.array([int(np.argmax(err[:, j]))])
            else:
                ts = np.nonzero(bad[:, j])[0]
                ts = np.unique(np.clip(np.concatenate([ts - 1, ts, ts + 1]), 0, len(frames) - 1))
            chain = set(fk.chain(int(j)))
            for c, (fc, v, bone, kind) in enumerate(chans):
                if bone in chain and kind in ("rotation_quaternion", "location"):
                    n0 = len(keep[c])
                    keep[c] = np.union1d(keep[c], ts)
                    grew |= len(keep[c]) > n0
        if not grew:  # every key kept where it is off: cannot do better (a non-bone channel)
            break
        rnd += 1
    exact.use_fake_user = True
    if nla:
        ad.action = None
        track = ad.nla_tracks.new()
        track.name = "DiffGrasp"
        strip = track.strips.new(reduced.name, int(frames[0]), reduced)
        if hasattr(strip, "action_slot") and reduced.slots:
            strip.action_slot = reduced.slots[0]
    elif slot_name is not None and hasattr(ad, "action_slot") and reduced.slots:
        ad.action_slot = reduced.slots[0]
    keys_after = sum(len(fc.keyframe_points) for fc in compat.all_fcurves(reduced))
    return {"keys_before": keys_before, "keys_after": keys_after,
            "max_error_mm": float(err.max() * unit * 1000.0), "action": reduced.name, "exact": exact.name,
            "rounds": rnd}
