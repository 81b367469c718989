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

import re

import bpy
import numpy as np

from . import compat
from .scene_io import SceneError, metres_per_unit

BONE_PATH = re.compile(r'^pose\.bones\["(.+)"\]\.(rotation_quaternion|location)$')
ROT_TOL, LOC_TOL = 1e-3, 2e-4  # first-pass tolerances: quaternion component, metres
ROUNDS = 6  # rounds keying each joint's worst frame; then every over-bound frame and its neighbours


def _dense(fc, frames: np.ndarray) -> np.ndarray:
    """The curve's value on every frame (its keys where it has one on every frame)."""
    n = len(fc.keyframe_points)
    if n == len(frames):
        co = np.empty(2 * n, dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        if np.array_equal(np.round(co[0::2]), frames):
            return co[1::2].astype(np.float64)
    return np.array([fc.evaluate(float(f)) for f in frames])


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


class _Rig:
    """Forward kinematics of an armature's bones from rotation (quaternion) and location channels."""

    def __init__(self, rig):
        bones = rig.data.bones
        self.names = [b.name for b in bones]
        idx = {n: i for i, n in enumerate(self.names)}
        self.parents = [idx[b.parent.name] if b.parent else -1 for b in bones]
        B = np.stack([np.array(b.matrix_local, dtype=np.float64) for b in bones])
        self.rel = B.copy()  # parent rest^-1 @ rest (the root: its rest)
        for j, p in enumerate(self.parents):
            if p >= 0:
                self.rel[j] = np.linalg.inv(B[p]) @ B[j]
        self.world = np.array(rig.matrix_world, dtype=np.float64)
        depth = [len(self.chain(j)) for j in range(len(self.names))]
        self.order = sorted(range(len(self.names)), key=depth.__getitem__)  # parents before children

    def heads(self, quat: np.ndarray, loc: np.ndarray) -> np.ndarray:
        """quat (T, N, 4) w x y z, loc (T, N, 3) -> (T, N, 3) bone heads in the world."""
        T, N = quat.shape[:2]
        q = quat / np.maximum(np.linalg.norm(quat, axis=-1, keepdims=True), 1e-12)
        w, x, y, z = np.moveaxis(q, -1, 0)
        basis = np.zeros((T, N, 4, 4))
        basis[..., 0, 0] = 1 - 2 * (y * y + z * z)
        basis[..., 0, 1] = 2 * (x * y - w * z)
        basis[..., 0, 2] = 2 * (x * z + w * y)
        basis[..., 1, 0] = 2 * (x * y + w * z)
        basis[..., 1, 1] = 1 - 2 * (x * x + z * z)
        basis[..., 1, 2] = 2 * (y * z - w * x)
        basis[..., 2, 0] = 2 * (x * z - w * y)
        basis[..., 2, 1] = 2 * (y * z + w * x)
        basis[..., 2, 2] = 1 - 2 * (x * x + y * y)
        basis[..., :3, 3] = loc
        basis[..., 3, 3] = 1
        M = np.zeros_like(basis)
        for j in self.order:
            p = self.parents[j]
            M[:, j] = (self.rel[j] @ basis[:, j]) if p < 0 else M[:, p] @ self.rel[j] @ basis[:, j]
        return np.einsum("ij,tnj->tni", self.world[:3, :3], M[..., :3, 3]) + self.world[:3, 3]

    def chain(self, j: int) -> list[int]:
        out = []
        while j >= 0:
            out.append(j)
            j = self.parents[j]
        return out


def _channels(rig, action, frames):
    """[(fcurve, dense values, bone index or None, kind)] for every F-curve of the action."""
    fk = _Rig(rig)
    idx = {n: i for i, n in enumerate(fk.names)}
    out = []
    for fc in compat.all_fcurves(action):
        m = BONE_PATH.match(fc.data_path)
        bone = idx.get(m.group(1)) if m else None
        kind = m.group(2) if m and bone is not None else "other"
        if kind == "rotation_quaternion" and rig.pose.bones[fk.names[bone]].rotation_mode != "QUATERNION":
            kind = "other"
        stepped = len(fc.keyframe_points) > 0 and all(k.interpolation == "CONSTANT" for k in fc.keyframe_points)
        out.append((fc, _dense(fc, frames), bone, "stepped" if stepped else kind))
    return fk, out


def _pose(fk, chans, values, frames) -> tuple[np.ndarray, np.ndarray]:
    T, N = len(frames), len(fk.names)
    quat = np.zeros((T, N, 4))
    quat[..., 0] = 1.0
    loc = np.zeros((T, N, 3))
    for (fc, _, bone, kind), v in zip(chans, values):
        if kind == "rotation_quaternion":
            quat[:, bone, fc.array_index] = v
        elif kind == "location":
            loc[:, bone, fc.array_index] = v
    return quat, loc


def reduce_keys(context, rig, max_error_mm: float = 5.0, nla: bool = False) -> dict:
    """Replace ``rig``'s action (keyed on every frame) by a sparse Bezier one whose joints stay
    within ``max_error_mm`` of the exact ones on every frame. The exact action is kept in the file
    (fake user). ``nla``: place the reduced action as a strip on a new NLA track instead of as the
    active action. Returns {'keys_before', 'keys_after', 'max_error_mm', 'action', 'exact', 'rounds'}."""
    ad = rig.animation_data if rig is not None else None
    if rig is None or rig.type != "ARMATURE" or ad is None or ad.action is None:
        raise SceneError("select an armature with an action (the generated character) to reduce its keys")
    if not max_error_mm > 0:
        raise SceneError(f"the joint error bound must be above 0 mm (got {max_error_mm})")
    exact = ad.action
    lo, hi = (int(round(v)) for v in exact.frame_range)
    frames = np.arange(lo, hi + 1)
    unit = metres_per_unit(context.scene)  # metres per scene unit
    bound = max_error_mm / 1000.0 / unit
    fk, chans = _channels(rig, exact, frames)
    if not chans:
        raise SceneError(f"the action {exact.name!r} has no F-curves")
    keys_before = sum(len(c[0].keyframe_points) for c in chans)
    target = fk.heads(*_pose(fk, chans, [c[1] for c in chans], frames))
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
        err = np.linalg.norm(fk.heads(*_pose(fk, chans, vals, frames)) - target, axis=-1)  # (T, N) units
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
