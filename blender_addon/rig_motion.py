# SPDX-License-Identifier: GPL-3.0-or-later
"""An armature's motion as arrays: each F-curve's value on every frame, and the bones' posed
matrices from their rotation and location channels by forward kinematics of the rig's own rest
pose (the same as Blender's evaluation for bones that inherit rotation and scale, without
constraints), without stepping through the frames."""
from __future__ import annotations

import re

import numpy as np

from . import compat

def motion_action(ob):
    """The action that animates ``ob``: its active action, else its first NLA strip's (Reduce Keys
    can place the motion as a strip); None if it has neither."""
    ad = ob.animation_data if ob is not None else None
    if ad is None:
        return None
    if ad.action is not None:
        return ad.action
    return next((st.action for tr in ad.nla_tracks for st in tr.strips if st.action is not None), None)


BONE_PATH = re.compile(r'^pose\.bones\["(.+)"\]\.(rotation_quaternion|location)$')


def dense_values(fc, frames: np.ndarray) -> np.ndarray:
    """The curve's value on every frame (its keys where it has one on every frame)."""
    n = len(fc.keyframe_points)
    if n == len(frames):
        co = np.empty(2 * n, dtype=np.float32)
        fc.keyframe_points.foreach_get("co", co)
        if np.array_equal(np.round(co[0::2]), frames):
            return co[1::2].astype(np.float64)
    return np.array([fc.evaluate(float(f)) for f in frames])


class ArmatureFK:
    """Forward kinematics of an armature's bones from rotation (quaternion) and location channels."""

    def __init__(self, rig):
        bones = rig.data.bones
        self.names = [b.name for b in bones]
        idx = {n: i for i, n in enumerate(self.names)}
        self.parents = [idx[b.parent.name] if b.parent else -1 for b in bones]
        self.B = B = np.stack([np.array(b.matrix_local, dtype=np.float64) for b in bones])  # rest, armature space
        self.rel = B.copy()  # parent rest^-1 @ rest (the root: its rest)
        for j, p in enumerate(self.parents):
            if p >= 0:
                self.rel[j] = np.linalg.inv(B[p]) @ B[j]
        self.world = np.array(rig.matrix_world, dtype=np.float64)
        depth = [len(self.chain(j)) for j in range(len(self.names))]
        self.order = sorted(range(len(self.names)), key=depth.__getitem__)  # parents before children

    def matrices(self, quat: np.ndarray, loc: np.ndarray) -> np.ndarray:
        """quat (T, N, 4) w x y z, loc (T, N, 3) (each bone's rotation and location channels)
        -> (T, N, 4, 4) posed bone matrices in the world."""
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
        return np.einsum("ij,tnjk->tnik", self.world, self.posed(basis))

    def posed(self, basis: np.ndarray) -> np.ndarray:
        """(T, N, 4, 4) local matrices (each bone's matrix_basis) -> posed matrices, armature space."""
        M = np.zeros_like(basis)
        for j in self.order:
            p = self.parents[j]
            M[:, j] = (self.rel[j] @ basis[:, j]) if p < 0 else M[:, p] @ self.rel[j] @ basis[:, j]
        return M

    def heads(self, quat: np.ndarray, loc: np.ndarray) -> np.ndarray:
        """(T, N, 3) bone heads in the world."""
        return self.matrices(quat, loc)[..., :3, 3]

    def chain(self, j: int) -> list[int]:
        out = []
        while j >= 0:
            out.append(j)
            j = self.parents[j]
        return out


def armature_channels(rig, action, frames):
    """[(fcurve, dense values, bone index or None, kind)] for every F-curve of the action."""
    fk = ArmatureFK(rig)
    idx = {n: i for i, n in enumerate(fk.names)}
    out = []
    for fc in compat.all_fcurves(action):
        m = BONE_PATH.match(fc.data_path)
        bone = idx.get(m.group(1)) if m else None
        kind = m.group(2) if m and bone is not None else "other"
        if kind == "rotation_quaternion" and rig.pose.bones[fk.names[bone]].rotation_mode != "QUATERNION":
            kind = "other"
        stepped = len(fc.keyframe_points) > 0 and all(k.interpolation == "CONSTANT" for k in fc.keyframe_points)
        out.append((fc, dense_values(fc, frames), bone, "stepped" if stepped else kind))
    return fk, out


def channel_pose(fk, chans, values, frames) -> tuple[np.ndarray, np.ndarray]:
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
