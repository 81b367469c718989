"""Anatomical range of the wrist and forearm, in the SMPL-X canonical frame (T-pose rest).

At rest the forearm and hand lie along x (the left hand's fingers toward +x, the right's toward
-x), the palm faces -y and the thumb side is +z. A wrist pose is read as:
  flexion (+) / extension (-): the fingers toward the palm's side (-y) / the back of the hand;
  radial (+) / ulnar (-) deviation: toward the thumb side (+z) / the little finger's;
  forearm twist: rotation about the forearm's axis, the elbow's and the wrist's together
  (pronation/supination is shared between the two joints in SMPL-X poses).
Generous bounds (degrees), from the ranges animators and clinicians use.

Every other body joint (``BODY_LIMITS_DEG``) is read as intrinsic Euler angles of its local
rotation (x-y-z; the elbow y-x-z, the shoulder z-y-x: the largest motion first). SMPL-X's local axes at rest: x points to the body's left, y up, z forward. So
for the spine, neck, head, hips, knees and ankles x is flexion (forward bend, the thigh back,
the shin back, the toes down: +), y twist and z side bend; for the arms (along +-x at rest) y
swings the arm forward or back, z raises or lowers it and x twists it about itself; the elbow
bends about y (left -, right +).
"""
from __future__ import annotations

import numpy as np

from . import smplx_format as fmt

WRIST_LIMITS_DEG = {"flexion": (-70.0, 80.0), "deviation": (-30.0, 20.0), "twist": (-80.0, 80.0)}
ELBOW = {"left": fmt.JOINT_INDEX["left_elbow"], "right": fmt.JOINT_INDEX["right_elbow"]}
WRIST = {"left": fmt.LEFT_WRIST, "right": fmt.RIGHT_WRIST}


_BOTH = {
    "spine1": ((-30, 50), (-30, 30), (-30, 30)),
    "spine2": ((-25, 40), (-25, 25), (-25, 25)),
    "spine3": ((-25, 40), (-25, 25), (-25, 25)),
    "neck": ((-40, 50), (-60, 60), (-35, 35)),
    "head": ((-40, 40), (-50, 50), (-30, 30)),
}
_LEFT = {  # the right side mirrors y and z
    "hip": ((-125, 35), (-45, 45), (-35, 50)),
    "knee": ((-5, 150), (-30, 30), (-15, 15)),
    "ankle": ((-30, 55), (-35, 35), (-30, 30)),
    "foot": ((-45, 45), (-20, 20), (-20, 20)),
    "collar": ((-25, 25), (-35, 35), (-25, 35)),
    "shoulder": ((-100, 100), (-90, 45), (-100, 100)),
    "elbow": ((-100, 100), (-150, 10), (-20, 20)),
}


# Euler order per joint kind: its largest motion first, so that the middle angle (the one
# bounded by +-90 degrees) is a small one: the elbow bends about y, the arm hangs about z
_ORDER = {"elbow": "YXZ", "shoulder": "ZYX"}


def _mirror(lim):
    (x, (ylo, yhi), (zlo, zhi)) = lim
    return (x, (-yhi, -ylo), (-zhi, -zlo))


BODY_LIMITS_DEG: dict[str, tuple] = dict(_BOTH)
for _k, _v in _LEFT.items():
    BODY_LIMITS_DEG[f"left_{_k}"] = _v
    BODY_LIMITS_DEG[f"right_{_k}"] = _mirror(_v)


def _order(name: str) -> str:
    return _ORDER.get(name.split("_", 1)[-1], "XYZ")


def _euler_xyz(rot, order: str) -> np.ndarray:
    """A scipy ``Rotation`` (N) -> (N, 3) degrees of its intrinsic ``order`` Euler angles, put
    back in x, y, z slots."""
    ang = np.degrees(rot.as_euler(order))
    e = np.empty_like(ang)
    for slot, axis in enumerate(order):
        e[:, "XYZ".index(axis)] = ang[:, slot]
    return e


def _beyond(e: np.ndarray, lim: np.ndarray) -> np.ndarray:
    """Angles (..., 3) against limits (..., 3, 2) -> (...,) degrees beyond them (0 within)."""
    return np.maximum(np.maximum(e - lim[..., 1], lim[..., 0] - e).max(-1), 0.0)


def body_excess(poses: np.ndarray) -> np.ndarray:
    """poses (T, >=22, 3) local axis-angle -> (T, len(BODY_LIMITS_DEG) + 2) degrees beyond the
    range of each body joint of ``BODY_LIMITS_DEG`` (in its order) and of the two wrists (0 within)."""
    from scipy.spatial.transform import Rotation

    poses = np.asarray(poses, np.float64)
    T = len(poses)
    names = list(BODY_LIMITS_DEG)
    ids = [fmt.JOINT_INDEX[n] for n in names]
    e = np.zeros((T, len(ids), 3))
    for order in set(_order(n) for n in names):  # one scipy call per Euler order
        cols = [k for k, n in enumerate(names) if _order(n) == order]
        rot = Rotation.from_rotvec(poses[:, [ids[k] for k in cols]].reshape(-1, 3))
        e[:, cols] = _euler_xyz(rot, order).reshape(T, len(cols), 3)
    lim = np.array([BODY_LIMITS_DEG[n] for n in names], float)  # (J, 3, 2)
    R = Rotation.from_rotvec(poses[:, :22].reshape(-1, 3)).as_matrix().reshape(T, 22, 3, 3)
    wr = np.stack([wrist_excess(R, s) for s in ("left", "right")], 1)
    return np.concatenate([_beyond(e, lim[None]), wr], 1)


def joint_excess(name: str, R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) local rotations of the body joint ``name`` (a key of ``BODY_LIMITS_DEG``) ->
    (...,) degrees beyond its range (0 within it), read as ``body_excess`` reads it."""
    from scipy.spatial.transform import Rotation

    R = np.asarray(R, np.float64)
    e = _euler_xyz(Rotation.from_matrix(R.reshape(-1, 3, 3)), _order(name)).reshape(R.shape[:-2] + (3,))
    return _beyond(e, np.array(BODY_LIMITS_DEG[name], float))


def _twist(R: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (...,) the twist angle (rad) of each rotation about ``axis`` (swing-twist)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(R.reshape(-1, 3, 3)).as_quat()  # x, y, z, w
    proj = q[:, :3] @ axis
    return (2 * np.arctan2(proj, q[:, 3])).reshape(R.shape[:-2])


def wrist_angles(rotmats: np.ndarray, side: str) -> dict[str, np.ndarray]:
    """rotmats (T, 55, 3, 3) local joint rotations -> {"flexion", "deviation", "twist"} (T,)
    degrees of that hand (see module doc; twist wrapped to -180..180)."""
    R = np.asarray(rotmats)
    return forearm_angles(R[:, WRIST[side]], R[:, ELBOW[side]], side)


def forearm_angles(Rw: np.ndarray, Re: np.ndarray, side: str) -> dict[str, np.ndarray]:
    """The same from the wrist's and the elbow's local rotations (..., 3, 3) of that side."""
    d = np.array([1.0 if side == "left" else -1.0, 0.0, 0.0])  # the fingers' direction at rest
    dp = Rw @ d  # where the wrist points the fingers, in the forearm's frame
    along = dp @ d
    flex = np.degrees(np.arctan2(-dp[..., 1], along))
    # deviation as the fingers' latitude toward the thumb side: bounded by +-90 and independent of
    # flexion (an angle in the plane of the forearm would read 180 for a hand bent past 90)
    dev = np.degrees(np.arcsin(np.clip(dp[..., 2], -1.0, 1.0)))
    tw = np.degrees(_twist(Rw, d) + _twist(Re, d))
    tw = (tw + 180.0) % 360.0 - 180.0
    return {"flexion": flex, "deviation": dev, "twist": tw}


def excess(angles: dict[str, np.ndarray]) -> np.ndarray:
    """Degrees by which ``forearm_angles`` are beyond ``WRIST_LIMITS_DEG`` (0 within them)."""
    out = np.zeros(np.shape(angles["flexion"]))
    for k, (lo, hi) in WRIST_LIMITS_DEG.items():
        out = np.maximum(out, np.maximum(angles[k] - hi, lo - angles[k]))
    return np.maximum(out, 0.0)


def wrist_excess(rotmats: np.ndarray, side: str) -> np.ndarray:
    """(T,) degrees by which the hand's wrist/forearm is beyond its range (0 within it)."""
    return excess(wrist_angles(rotmats, side))
