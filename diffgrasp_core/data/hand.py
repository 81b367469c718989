"""Grasp synthesis on an object's SDF: place the wrist, pre-shape, close the fingers.

A grasp is the wrist's pose in the object frame (``R_ow``, ``t_ow``: wrist-local points, in the
body's canonical axes with the wrist joint at the origin, -> object frame) plus the 15 finger
rotations of that hand (axis-angle). Closing: curl every finger in
one batch of candidate angles, find each segment's first contact (signed distance < 1.5 mm),
freeze that joint and those nearer the palm, let outer joints keep curling; a segment already
touching freezes at once."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..body import smplx_format as fmt
from ..body.model import BodyModel
from ..body.poses import finger_flexion_axis
from ..geometry import SDFGrid
from ..rotations import rotation_about as _rot

FINGERS = ("index", "middle", "pinky", "ring", "thumb")  # SMPL-X order within a hand
LIMITS = {"index": (1.45, 1.75, 1.2), "middle": (1.45, 1.75, 1.2), "ring": (1.45, 1.75, 1.2),
          "pinky": (1.45, 1.75, 1.2), "thumb": (1.0, 0.9, 1.1)}
RELAXED = (0.84, 1.08, 0.6)
PRE_SHAPE = np.array([0.15, 0.15, 0.1] * 4 + [-0.2, 0.1, 0.1])  # the open hand of an approach, thumb out
CONTACT = 0.0015
THUMB1 = 12  # the thumb's first joint among the 15
DIAGONAL_TILT = (-1.0, -0.5)  # rad: the diagonal power grip's roll (``synthesize_grasp``'s tilt)
OPPOSED_THUMB = 0.8  # rad: its thumb spread wide in the palm's plane for a wide object (``opposed_thumb``)


def _side_sign(side: str) -> float:
    return 1.0 if side == "left" else -1.0


def rest_frame(side: str) -> np.ndarray:
    """Columns: finger direction f, palm normal n, thumb direction t in the canonical body frame."""
    return np.stack([[_side_sign(side), 0, 0], [0, -1.0, 0], [0, 0, 1.0]], 1)


def joint_axes(side: str) -> np.ndarray:
    """(15, 3) flexion axes of the hand's joints in SMPL-X order; the thumb's first joint also
    swings under the palm (opposition about the hand's long axis)."""
    axes = []
    for finger in FINGERS:
        a = finger_flexion_axis(side, finger)
        for k in range(3):
            if finger == "thumb" and k == 0:
                opp = np.array([1.0, 0, 0])
                v = opp + 0.6 * a
                axes.append(v / np.linalg.norm(v))
            else:
                axes.append(a)
    return np.array(axes)


@dataclass
class Grasp:
    side: str
    R_ow: np.ndarray  # (3, 3)
    t_ow: np.ndarray  # (3,)
    fingers: np.ndarray  # (15, 3) axis-angle
    kind: str
    penetration: float  # m, deepest hand vertex inside
    contacts: int  # finger segments (incl. palm) touching


class HandGeometry:
    """The hand of one body (side, betas): vertices in the wrist-local frame for finger poses."""

    def __init__(self, body: BodyModel, betas: np.ndarray, side: str):
        self.body, self.side = body, side
        self.betas = torch.as_tensor(np.asarray(betas, np.float32))[None]
        self.ids = body.vertex_set(f"{side}_hand")
        self.wrist = fmt.LEFT_WRIST if side == "left" else fmt.RIGHT_WRIST
        self.joints = list(fmt.LEFT_HAND_JOINTS if side == "left" else fmt.RIGHT_HAND_JOINTS)
        J = body.rest_joints(self.betas)[0]
        self.wrist_rest = J[self.wrist]
        w = body.weights[self.ids][:, [self.wrist] + self.joints]
        self.segment = w.argmax(1).numpy()  # 0 = palm (wrist), 1..15 = finger joints in order
        self.axes = torch.as_tensor(joint_axes(side), dtype=torch.float32)
        rest = self.local(torch.zeros(1, 15))[0].numpy()
        palm = rest[self.segment == 0]
        palm_side = palm[palm[:, 1] < np.median(palm[:, 1])]
        self.palm_centre = palm_side.mean(0)  # on the palm's surface, wrist-local
        self.rest_local = rest

    thumb_opp = None  # the thumb's opposition (``opposed``): None for the flat hand's thumb

    def opposed(self, rotvec) -> "HandGeometry":
        """This hand with its thumb's first joint turned by ``rotvec`` (wrist-local rotation
        vector, rad) before it flexes (``flex_aa``): the same geometry, a thumb that can wrap
        round a wide object from the side opposite the fingers."""
        import copy

        h = copy.copy(self)
        h.thumb_opp = None if rotvec is None or not np.any(rotvec) else np.asarray(rotvec, np.float64)
        return h

    def flex_aa(self, angles) -> torch.Tensor:
        """(..., 15) flexion angles -> (..., 15, 3) finger axis-angles (``thumb_opp`` included)."""
        a = torch.as_tensor(angles, dtype=torch.float32)
        aa = a[..., None] * self.axes
        if self.thumb_opp is not None:
            from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle

            opp = axis_angle_to_matrix(torch.as_tensor(self.thumb_opp, dtype=torch.float32))
            aa = aa.clone()
            aa[..., THUMB1, :] = matrix_to_axis_angle(opp @ axis_angle_to_matrix(aa[..., THUMB1, :]))
        return aa

    def local(self, angles: torch.Tensor) -> torch.Tensor:
        """(K, 15) flexion angles -> (K, n, 3) hand vertices, wrist-local."""
        return self.local_aa(self.flex_aa(angles))

    def local_aa(self, aa: torch.Tensor) -> torch.Tensor:
        """(K, 15, 3) finger axis-angles -> (K, n, 3) wrist-local hand vertices."""
        from ..rotations import axis_angle_to_matrix

        K = aa.shape[0]
        rm = torch.eye(3).expand(K, fmt.NUM_JOINTS, 3, 3).clone()
        rm[:, self.joints] = axis_angle_to_matrix(aa)
        with torch.no_grad():
            v = self.body(rm, self.betas.expand(K, -1), vertices=self.ids).vertices
        return v - self.wrist_rest


def _to_obj(local: torch.Tensor, R: np.ndarray, t: np.ndarray) -> torch.Tensor:
    return local @ torch.as_tensor(R, dtype=torch.float32).T + torch.as_tensor(t, dtype=torch.float32)


def _profile(c: torch.Tensor) -> torch.Tensor:
    """(K,) curl progress -> (K, 3) per-joint progress: the proximal joint leads, so segments
    meet the surface from the palm outward and the finger wraps (not just its tip)."""
    return torch.stack([(1.6 * c).clamp(0, 1), (1.6 * c - 0.3).clamp(0, 1), (1.6 * c - 0.6).clamp(0, 1)], -1)


def _dist(sdf: SDFGrid, pts: torch.Tensor, obstacle=None) -> np.ndarray:
    """Signed distance to the object, or to an obstacle (the other hand) where that is nearer."""
    d = sdf.query(pts).numpy()
    if obstacle is not None:
        d = np.minimum(d, obstacle(pts.reshape(-1, 3).numpy()).reshape(d.shape))
    return d


def close_fingers(hand: HandGeometry, sdf: SDFGrid, R: np.ndarray, t: np.ndarray, active_fingers=FINGERS,
                  start: np.ndarray | None = None, K: int = 32, rounds: int = 3, obstacle=None) -> np.ndarray:
    """(15,) flexion angles closing the active fingers onto the surface (see module doc); with an
    ``obstacle`` (points -> clearance), fingers also stop on it (the other hand in a hand-over)."""
    theta = np.zeros(15) if start is None else start.copy()
    lim = torch.as_tensor([LIMITS[f][k] for f in FINGERS for k in range(3)], dtype=torch.float32)
    active = np.array([f in active_fingers for f in FINGERS for _ in range(3)])
    seg_masks = [hand.segment == j + 1 for j in range(15)]

    def candidates(th0, act, c):
        prog = _profile(c).repeat(1, 5)  # (K, 15)
        return th0 + prog * (lim - th0) * torch.as_tensor(act, dtype=torch.float32)

    def first_touch(d, js):
        for k in range(d.shape[0]):
            touch = [j for j in js if (d[k, seg_masks[j]] < CONTACT).any()]
            if touch:
                return k, min(touch)
        return None

    for _ in range(rounds):
        if not active.any():
            break
        th0 = torch.as_tensor(theta, dtype=torch.float32)
        c = torch.linspace(0, 1, K)
        cand = candidates(th0, active, c)
        d = _dist(sdf, _to_obj(hand.local(cand), R, t), obstacle)  # (K, n)
        hits = {}
        for fi in range(5):
            js = [3 * fi + k for k in range(3)]
            if not active[js].any():
                continue
            h = first_touch(d, js)
            if h is None:
                theta[js] = cand[-1, js].numpy()
                active[js] = False
            elif h[0] == 0:
                for j in js:
                    active[j] = active[j] and j > h[1]
            else:
                hits[fi] = h
        if hits:  # refine each touching finger between the last free and the first touching step
            sub = torch.linspace(0, 1, 9)
            c_lo = torch.tensor([float(c[h[0] - 1]) for h in hits.values()])
            step = float(c[1] - c[0])
            fine_c = c_lo[None, :] + sub[:, None] * step  # (9, n_hits)
            fine = th0.expand(9, 15).clone()
            for col, fi in enumerate(hits):
                js = [3 * fi + k for k in range(3)]
                fine[:, js] = candidates(th0, active, fine_c[:, col])[:, js]
            dfine = _dist(sdf, _to_obj(hand.local(fine), R, t), obstacle)
            for col, (fi, (k, seg)) in enumerate(hits.items()):
                js = [3 * fi + k2 for k2 in range(3)]
                h2 = first_touch(dfine, js)
                kk = (h2[0] - 1) if h2 is not None and h2[0] > 0 else (8 if h2 is None else 0)
                theta[js] = fine[kk, js].numpy()
                seg = h2[1] if h2 is not None else seg
                for j in js:
                    active[j] = active[j] and j > seg
    return theta


def grasp_quality(hand: HandGeometry, sdf: SDFGrid, R, t, theta, obstacle=None) -> tuple[float, set, np.ndarray]:
    """(deepest penetration into the object or the obstacle, segments touching the object, d)."""
    pts = _to_obj(hand.local(torch.as_tensor(theta, dtype=torch.float32)[None]), R, t)[0]
    d = sdf.query(pts).numpy()
    pen = float(max(0.0, -d.min()))
    if obstacle is not None:
        pen = max(pen, float(max(0.0, -obstacle(pts.numpy()).min())))
    touching = {int(s) for s in np.unique(hand.segment[d < 0.002])}
    return pen, touching, d


def place_along_normal(hand: HandGeometry, sdf: SDFGrid, R: np.ndarray, target: np.ndarray, n: np.ndarray,
                       clearance: float = 0.001, theta: np.ndarray | None = None, obstacle=None) -> np.ndarray:
    """Wrist translation that puts the palm centre on the line ``target - s n`` with the hand
    (at ``theta``) clearing the surface by ``clearance`` at the closest point."""
    local = hand.local(torch.as_tensor(np.zeros(15) if theta is None else theta, dtype=torch.float32)[None])[0]
    local = local[torch.as_tensor(np.isin(hand.segment, (0, 13)))]  # palm + thenar (thumb base)
    rot_local = local @ torch.as_tensor(R, dtype=torch.float32).T
    pc = R @ hand.palm_centre
    s = torch.linspace(0.3, -0.1, 161)  # from 30 cm back to 10 cm through
    ts = torch.as_tensor(target - pc, dtype=torch.float32)[None] - s[:, None] * torch.as_tensor(n, dtype=torch.float32)
    d = _dist(sdf, rot_local[None] + ts[:, None], obstacle).min(1)
    ok = np.nonzero(d < clearance)[0]
    k = ok[0] if len(ok) else len(s) - 1
    # refine between the last clear and the first touching offset
    if 0 < k < len(s):
        lo, hi = float(s[k - 1]), float(s[k])
        for _ in range(12):
            mid = 0.5 * (lo + hi)
            tm = torch.as_tensor(target - pc - mid * n, dtype=torch.float32)
            dm = float(_dist(sdf, rot_local + tm, obstacle).min())
            lo, hi = (mid, hi) if dm > clearance else (lo, mid)
        return target - pc - lo * n
    return (ts[k]).numpy()


def frame_from(f: np.ndarray, n: np.ndarray, side: str) -> np.ndarray:
    """Rotation taking the rest hand frame to finger direction f and palm normal n (object frame)."""
    f = f / np.linalg.norm(f)
    n = n - (n @ f) * f
    n /= np.linalg.norm(n)
    t = np.cross(f, n) if side == "right" else np.cross(n, f)
    return np.stack([f, n, t], 1) @ rest_frame(side).T


def holds_alone(hand: HandGeometry, sdf: SDFGrid, pts: np.ndarray, d: np.ndarray) -> bool:
    """Does this one hand hold the object by the hold measure (``metrics.hold_frames``: two of its
    palmar parts press from opposing sides, or its palm carries it from below)? pts (n, 3) its
    vertices in the object frame (z up), d (n,) their signed distances."""
    from ..body.hand_parts import hand_parts
    from ..metrics import grid_normals, hand_holds_alone

    h = 0 if hand.side == "left" else 1
    return bool(hand_holds_alone(h, pts[None], d[None], hand_parts(hand.body), np.eye(3)[None], grid_normals(sdf))[0])


def opposed_thumb(side: str, angle: float) -> np.ndarray:
    """The wrist-local rotation vector (``HandGeometry.opposed``) that turns the thumb's first joint
    by ``angle`` (rad) about the palm normal: the thumb spread wider in the palm's plane, away from
    the index finger (radial abduction; mirrored for the left hand), so that as it flexes it closes
    round a wide object on the side opposite the fingers."""
    return np.array([0.0, -_side_sign(side) * angle, 0.0])


def synthesize_grasp(hand: HandGeometry, sdf: SDFGrid, extent: np.ndarray, kind: str, approach: np.ndarray,
                     rng: np.random.Generator, tries: int = 6, obstacle=None, height: tuple = (0.4, 0.65),
                     prefer_hold: bool = False, tilt: tuple = (-0.25, 0.45), thumb: float = 0.0,
                     hold_check=None) -> Grasp | None:
    """A grasp of ``kind`` ('power', 'top', 'pinch', 'press') for an object standing on z = 0
    with bounding-box ``extent`` (its frame centred in x, y), approached along the horizontal
    unit vector ``approach`` (from the body toward the object, object frame). ``prefer_hold``:
    of the candidates, one that holds by itself (``holds_alone``; not asked of 'press', whose two
    palms hold together) wins over one that only touches. ``tilt`` (rad): the range of the power
    grasp's roll about the palm normal (positive: fingers down; a diagonal grip, fingers up and the
    thumb round the front, with about -1.0 to -0.4). ``thumb`` (rad, power grasps): the thumb spread
    that much wider in the palm's plane before it closes (``opposed_thumb``), so that on a wide object
    it wraps round the side opposite the fingers (0.8 with the diagonal grip on a 10 cm can).
    ``hold_check``: (vertices (n, 3) in this function's frame, their signed distances (n,)) ->
    whether the hand holds, in place of ``holds_alone`` (a caller with exact normals)."""
    up = np.array([0, 0, 1.0])
    if thumb and kind == "power":
        hand = hand.opposed(opposed_thumb(hand.side, thumb))
    best = None
    for _ in range(tries):
        a = approach / np.linalg.norm(approach)
        a = _rot([0, 0, 1], rng.uniform(-0.35, 0.35)) @ a
        if kind in ("power",):
            f = a.copy()
            n = np.cross(up, f) if hand.side == "right" else np.cross(f, up)
            R = frame_from(f, n, hand.side)
            R = _rot(n, rng.uniform(*tilt) * (1 if hand.side == "right" else -1)) @ R  # fingers tilt down (> 0) or up
            h = np.clip(rng.uniform(*height) * extent[2], min(0.05, extent[2] * 0.5), max(extent[2] - 0.02, 0.01))
            n = R @ rest_frame(hand.side)[:, 1]
            fdir = R @ rest_frame(hand.side)[:, 0]
            # the palm's centre from 1.5 cm short of the axis to 2 cm past it: past it, the fingers
            # reach round the far side and the thumb the near one (opposition on a cylinder)
            target = np.array([0, 0, h]) - rng.uniform(-0.02, 0.015) * fdir
            active = FINGERS
        elif kind in ("top", "pinch"):
            f = a.copy()
            n = -up
            R = frame_from(f, n, hand.side)
            R = _rot(up, rng.uniform(-0.5, 0.5)) @ R
            fdir = R @ rest_frame(hand.side)[:, 0]
            target = np.array([0, 0, extent[2]]) - (0.03 if kind == "top" else 0.045) * fdir
            n = -up
            active = FINGERS if kind == "top" else ("index", "middle", "thumb")
        elif kind == "press":  # a large object held between two palms: palm on the side, fingers forward
            f = a.copy()
            side_dir = np.cross(up, f) if hand.side == "right" else np.cross(f, up)
            R = frame_from(_rot(side_dir, -0.3) @ f, side_dir, hand.side)
            n = side_dir
            target = np.array([0, 0, 0.55 * extent[2]])
            active = FINGERS
        else:
            raise ValueError(f"unknown grasp kind {kind!r}")
        pre = PRE_SHAPE.copy()
        # two palms on one object: a few mm of clearance absorb the second hand's IK error
        t = place_along_normal(hand, sdf, R, target, n, theta=pre, clearance=0.004 if kind == "press" else 0.001,
                               obstacle=obstacle)
        relaxed_start = pre.copy()
        if kind == "pinch":
            for fi, fname in enumerate(FINGERS):
                if fname in ("ring", "pinky"):
                    relaxed_start[3 * fi:3 * fi + 3] = RELAXED
        theta = close_fingers(hand, sdf, R, t, active_fingers=active, start=relaxed_start, obstacle=obstacle)
        pen, touching, d_hand = grasp_quality(hand, sdf, R, t, theta, obstacle)
        thumb = any(s in touching for s in (13, 14, 15))
        fingers_touching = len({(s - 1) // 3 for s in touching if 1 <= s <= 12})
        ok = pen <= 0.002 and (kind == "press" or (thumb and fingers_touching >= (1 if kind == "pinch" else 2)))
        held = False
        if ok and prefer_hold and kind != "press":
            pts = _to_obj(hand.local(torch.as_tensor(theta, dtype=torch.float32)[None]), R, t)[0].numpy()
            held = hold_check(pts, d_hand) if hold_check is not None else holds_alone(hand, sdf, pts, d_hand)
        score = (ok, held, len(touching) - pen * 1000)
        aa = theta[:, None] * joint_axes(hand.side)
        if hand.thumb_opp is not None:
            aa[THUMB1] = hand.flex_aa(theta)[THUMB1].double().numpy()
        g = Grasp(hand.side, R, t, aa, kind, pen, len(touching))
        if best is None or score > best[0]:
            best = (score, g)
        if ok and len(touching) >= 6 and (held or not prefer_hold or kind == "press"):
            break
    return best[1] if best and best[0][0] else None
