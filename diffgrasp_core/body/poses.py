"""A few named poses for pictures and tests, as (55, 3) axis-angle in SMPL-X conventions.

SMPL-X hand convention (rest = flat T-pose, palms down): a finger flexes toward the palm by a
rotation about the local z axis, negative on the left hand (fingers along +x) and positive on
the right (fingers along -x); the thumb, which lies at 45 degrees in the palm plane, flexes
about the axis thumb_direction x palm_normal.
"""
from __future__ import annotations

import numpy as np

from . import smplx_format as fmt

PALM_NORMAL = np.array([0.0, -1.0, 0.0])


def side_sign(side: str) -> float:
    return 1.0 if side == "left" else -1.0


def finger_flexion_axis(side: str, finger: str) -> np.ndarray:
    """Unit axis (canonical frame) about which a positive angle bends the finger into the palm."""
    sx = side_sign(side)
    if finger == "thumb":
        t = np.array([sx, -0.2, 1.0])
        a = np.cross(t / np.linalg.norm(t), PALM_NORMAL)
        return a / np.linalg.norm(a)
    return np.array([0.0, 0.0, -sx])


def zero_pose() -> np.ndarray:
    return np.zeros((fmt.NUM_JOINTS, 3))


def curl_hand(pose: np.ndarray, side: str, amount: float = 1.0) -> np.ndarray:
    """Curl every finger of one hand toward a fist (amount 1 = closed fist)."""
    pose = pose.copy()
    angles = {"index": (1.45, 1.6, 1.1), "middle": (1.45, 1.6, 1.1), "ring": (1.45, 1.6, 1.1),
              "pinky": (1.45, 1.6, 1.1), "thumb": (0.4, 0.7, 0.8)}
    for finger, a3 in angles.items():
        axis = finger_flexion_axis(side, finger)
        for k, a in enumerate(a3, 1):
            pose[fmt.JOINT_INDEX[f"{side}_{finger}{k}"]] = axis * a * amount
    return pose


def reach_pose() -> np.ndarray:
    """Right arm reaching forward and down, a slight stoop, left arm relaxed at the side."""
    p = zero_pose()
    J = fmt.JOINT_INDEX
    p[J["spine1"]] = [0.25, 0, 0]  # bend forward (rotation about +x tilts the torso toward +z)
    p[J["spine2"]] = [0.1, 0, 0]
    p[J["right_shoulder"]] = [0, 0.9, 0.35]  # arm swings forward and a bit down
    p[J["right_elbow"]] = [0, 0.5, 0]
    p[J["left_shoulder"]] = [0, 0, -1.2]  # left arm down along the body
    p[J["left_elbow"]] = [0, -0.2, 0]
    p[J["left_knee"]] = [0.15, 0, 0]
    p[J["right_knee"]] = [0.15, 0, 0]
    p[J["left_hip"]] = [-0.1, 0, 0]
    p[J["right_hip"]] = [-0.1, 0, 0]
    return curl_hand(curl_hand(p, "right", 0.5), "left", 0.3)


def fists_pose() -> np.ndarray:
    return curl_hand(curl_hand(zero_pose(), "left"), "right")
