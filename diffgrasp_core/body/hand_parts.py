"""The parts of a hand that can hold: the palmar side of the palm and of each finger.

Derived from the loaded body (never hard-coded vertex ids), so real SMPL-X files and the free
body get the same labels. Per hand vertex (in the order of ``body.vertex_set(f"{side}_hand")``):
  -1  holds nothing (the back of the hand and of the fingers, the wrist and forearm);
   0  palm (palmar side, distal to the wrist joint);
   1  thumb, 2 index, 3 middle, 4 ring, 5 little (palmar side of the segment: the side a flexing
      segment moves toward, ``flexion_axis x bone_direction``, from the rest mesh's normals).
"""
from __future__ import annotations

import numpy as np

from . import smplx_format as fmt
from .poses import PALM_NORMAL, finger_flexion_axis

PART_NAMES = ("palm", "thumb", "index", "middle", "ring", "little")
_FINGER_PART = {"thumb": 1, "index": 2, "middle": 3, "ring": 4, "pinky": 5}
# a vertex is palmar when its rest normal is within ~72 degrees of the segment's palmar direction
# (the thumb: ~95 degrees, its pad faces the fingers as much as the palm's side)
PALMAR_COS = {"palm": 0.3, "finger": 0.3, "thumb": -0.1}


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (V, 3) unit area-weighted vertex normals."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _mesh_outward(v: np.ndarray, f: np.ndarray) -> float:
    """+1 if the faces wind outward (positive enclosed volume), else -1."""
    vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum()
    return 1.0 if vol >= 0 else -1.0


def hand_part_labels(body, side: str) -> np.ndarray:
    """(n,) int labels of ``body.vertex_set(f"{side}_hand")`` (see module doc); cached on the body."""
    cache = body.__dict__.setdefault("_hand_part_labels", {})
    if side in cache:
        return cache[side]
    import torch

    ids = body.vertex_set(f"{side}_hand").cpu().numpy()
    v = body.v_template.detach().cpu().double().numpy()
    faces = body.faces.cpu().numpy()
    normals = vertex_normals(v, faces) * _mesh_outward(v, faces)
    J = body.rest_joints(torch.zeros(1, body.num_betas, dtype=body.v_template.dtype))[0].detach().cpu().double().numpy()
    wrist = fmt.LEFT_WRIST if side == "left" else fmt.RIGHT_WRIST
    joints = list(fmt.LEFT_HAND_JOINTS if side == "left" else fmt.RIGHT_HAND_JOINTS)
    w = body.weights.detach().cpu().numpy()[ids][:, [wrist] + joints]
    seg = w.argmax(1)  # 0 = wrist (palm), 1..15 = the hand's joints in SMPL-X order
    labels = np.full(len(ids), -1, np.int64)
    n = normals[ids]
    # palm: palmar side, beyond the wrist joint toward the fingers (not the forearm's end)
    along = np.array([1.0 if side == "left" else -1.0, 0.0, 0.0])
    palm = (seg == 0) & (n @ PALM_NORMAL > PALMAR_COS["palm"]) & ((v[ids] - J[wrist]) @ along > 0.01)
    labels[palm] = 0
    for fi, finger in enumerate(fmt.FINGERS):
        axis = finger_flexion_axis(side, finger)
        for k in range(3):
            j = joints[3 * fi + k]
            child = joints[3 * fi + k + 1] if k < 2 else None
            d = (J[child] - J[j]) if child is not None else (J[j] - J[joints[3 * fi + k - 1]])
            d = d / max(np.linalg.norm(d), 1e-12)
            palmar = np.cross(axis, d)
            palmar /= max(np.linalg.norm(palmar), 1e-12)
            cos = PALMAR_COS["thumb" if finger == "thumb" else "finger"]
            sel = (seg == 3 * fi + k + 1) & (n @ palmar > cos)
            labels[sel] = _FINGER_PART[finger]
    cache[side] = labels
    return labels


def hand_parts(body) -> tuple[np.ndarray, np.ndarray]:
    """(left labels, right labels), aligned with the hands' vertex sets."""
    return hand_part_labels(body, "left"), hand_part_labels(body, "right")
