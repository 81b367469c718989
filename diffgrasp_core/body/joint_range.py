"""Anatomical range of the wrist and forearm, in the SMPL-X canonical frame (T-pose rest).

At rest the forearm and hand lie along x (the left hand's fingers toward +x, the right's toward
-x), the palm faces -y and the thumb side is +z. A wrist pose is read as:
  flexion (+) / extension (-): the fingers toward the palm's side (-y) / the back of the hand;
  radial (+) / ulnar (-) deviation: toward the thumb side (+z) / the little finger's;
  forearm twist: rotation about the forearm's axis, the elbow's and the wrist's together
  (pronation/supination is shared between the two joints in SMPL-X poses).
Generous bounds (degrees), from the ranges animators and clinicians use.
"""
from __future__ import annotations

import numpy as np

from . import smplx_format as fmt

WRIST_LIMITS_DEG = {"flexion": (-70.0, 80.0), "deviation": (-30.0, 20.0), "twist": (-80.0, 80.0)}
ELBOW = {"left": fmt.JOINT_INDEX["left_elbow"], "right": fmt.JOINT_INDEX["right_elbow"]}
WRIST = {"left": fmt.LEFT_WRIST, "right": fmt.RIGHT_WRIST}


def _twist(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) the twist angle (rad) of each rotation about ``axis`` (swing-twist)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # x, y, z, w
    proj = q[:, :3] @ axis
    return (2 * np.arctan2(proj, q[:, 3])).reshape(R.shape[:-2])


def wrist_angles(rotmats: np.ndarray, side: str) -> dict[str, np.ndarray]:
    """rotmats (T, 55, 3, 3) local joint rotations -> {"flexion", "deviation", "twist"} (T,)
    degrees of that hand (see module doc; twist wrapped to -180..180)."""
    d = np.array([1.0 if side == "left" else -1.0, 0.0, 0.0])  # the fingers' direction at rest
    Rw = np.asarray(rotmats)[:, WRIST[side]]
    Re = np.asarray(rotmats)[:, ELBOW[side]]
    dp = Rw @ d  # where the wrist points the fingers, in the forearm's frame
    along = dp @ d
    flex = np.degrees(np.arctan2(-dp[:, 1], along))
    dev = np.degrees(np.arctan2(dp[:, 2], along))
    tw = np.degrees(_twist(Rw, d) + _twist(Re, d))
    tw = (tw + 180.0) % 360.0 - 180.0
    return {"flexion": flex, "deviation": dev, "twist": tw}


def wrist_excess(rotmats: np.ndarray, side: str) -> np.ndarray:
    """(T,) degrees by which the hand's wrist/forearm is beyond its range (0 within it)."""
    a = wrist_angles(rotmats, side)
    out = np.zeros(len(a["flexion"]))
    for k, (lo, hi) in WRIST_LIMITS_DEG.items():
        out = np.maximum(out, np.maximum(a[k] - hi, lo - a[k]))
    return np.maximum(out, 0.0)
