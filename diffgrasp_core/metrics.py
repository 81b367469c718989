"""Metrics: the paper's eight (Table 1) and ground-truth-free plausibility metrics.

Inputs are plain arrays (numpy, metres, world z-up) of one motion:
  joints (T, 55, 3), vertices (T, V, 3) (full mesh), hand vertex ids per hand, the object's
  ObjectGeometry and its poses obj_rot (T, 3, 3), obj_transl (T, 3); fps.
Definitions (our reading of the paper where it is terse):
- hands_jpe / mpjpe / mpvpe (cm): mean Euclidean error of the 2 x 16 hand joints (wrist + 15
  finger joints) / all 55 joints / all vertices.
- foot_sliding (cm per frame): horizontal motion of the ankle and foot (toe) joints between
  frames while they are near the floor (ankles below 8 cm, toes below 4 cm), weighted by
  (2 - 2^(h / H)), summed and divided by all frames, averaged over the four joints (OMOMO's
  definition; one 5 cm threshold for all four would never count a standing ankle, 7.7 cm up on
  the free body).
- collision_pct / collision_depth (cm): share of (frame, hand vertex) pairs inside the object
  deeper than 5 mm, and the mean depth of those (0 if none; over several clips pooled over the
  colliding pairs, not a mean of per-clip means). The paper's "inside and the
  distance below 5 mm" is read as a 5 mm tolerance.
- contact_f1: per frame and hand, "in contact" = some hand vertex within 5 mm of the surface
  (signed distance < 5 mm), prediction vs ground truth; F1 over all (frame, hand) pairs of a
  clip (1 when neither has contact); over several clips, the mean of the clips' F1.
- contact_dist (cm): mean over the ground truth's contact (frame, hand) pairs of the predicted
  hand's smallest distance to the surface (0 when touching or inside).
Plausibility (no ground truth): hand penetration (mm, mean and 95th percentile of the deepest
hand vertex per frame and hand, over pairs near the object), support ratio, in-grasp sliding
(mm/s), foot skating (cm/frame, as above), floor penetration (mm), body-object penetration
(mm, non-hand vertices), jerk (m/s^3).
Holding (``hold_metrics``, with the hands' part labels): the support ratio only asks that some
hand vertex be near the object, which a fingertip on one side, a hook without the thumb or an
object resting on the back of the wrist all pass. The hold measure asks what a viewer asks: do
two palmar parts (palm, thumb, index, middle, ring, little, of one hand or of both) press from
opposing sides, or does a palm carry it from below? Held ratio over the frames that need a
hand, the longest unheld run, parts touching, and the same in two-hand and hand-over phases.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .body import smplx_format as fmt
from .geometry import ObjectGeometry

HAND_JOINT_IDS = [fmt.LEFT_WRIST, *fmt.LEFT_HAND_JOINTS, fmt.RIGHT_WRIST, *fmt.RIGHT_HAND_JOINTS]
FOOT_JOINT_IDS = [7, 8, 10, 11]
CONTACT_MM = 5.0


FRAME_CHUNK = 1024  # frames measured at once where a metric is per frame (a long motion's memory)


@dataclass
class MotionGeometry:
    """One motion's geometry for the metrics."""
    joints: np.ndarray  # (T, 55, 3)
    vertices: np.ndarray  # (T, V, 3)
    hand_ids: tuple  # (left ids, right ids) vertex indices
    obj: ObjectGeometry
    obj_rot: np.ndarray  # (T, 3, 3)
    obj_transl: np.ndarray  # (T, 3)
    fps: float = 15.0
    grid: object = None  # optional SDFGrid: exact distances are computed only where it reads < 3 cm
    hand_parts: tuple | None = None  # (left, right) part labels of hand_ids' vertices (body.hand_parts)
    poses: np.ndarray | None = None  # (T, 55, 3) axis-angle joint rotations (for the joint-range checks)
    cancel: object = None  # called (raises to stop) between chunks of exact distances
    floor_z: np.ndarray | None = None  # (T,) the lowest vertex's height, where ``vertices`` is not the whole mesh

    def sdf(self, local: np.ndarray) -> np.ndarray:
        """Signed distance of object-frame points (N, 3): exact (libigl) near the surface; where
        an SDF grid is attached and reads over 3 cm, its value (only thresholds <= 2 cm are used)."""
        if self.grid is None:
            return self.obj.exact_sdf(local, cancel=self.cancel)
        import torch

        d = self.grid.query(torch.as_tensor(local, dtype=torch.float32)).numpy().astype(np.float64)
        near = d < 0.03
        if near.any():
            sure = 1.5 * self.grid.cell_diagonal  # beyond this the grid's sign is the true one
            dn = d[near]
            sign = np.where(dn > sure, 1.0, np.where(dn < -sure, -1.0, 0.0))
            d[near] = self.obj.exact_sdf(local[near], sign=sign, cancel=self.cancel)
        return d

    def to_object(self, pts: np.ndarray, start: int = 0) -> np.ndarray:
        """World points (F, K, 3) of frames start..start+F-1 -> object frame."""
        sl = slice(start, start + len(pts))
        return np.einsum("tji,tkj->tki", self.obj_rot[sl], pts - self.obj_transl[sl, None])

    def hand_sdf(self) -> list[np.ndarray]:
        """Signed distance of each hand's vertices, [(T, nL), (T, nR)] (cached; measured in parts
        of FRAME_CHUNK frames)."""
        if not hasattr(self, "_hand_sdf"):
            out = []
            for ids in self.hand_ids:
                d = np.empty((len(self.vertices), len(ids)))
                for s in range(0, len(d), FRAME_CHUNK):
                    local = self.to_object(self.vertices[s:s + FRAME_CHUNK, ids], s)
                    d[s:s + FRAME_CHUNK] = self.sdf(local.reshape(-1, 3)).reshape(local.shape[:2])
                out.append(d)
            self._hand_sdf = out
        return self._hand_sdf


def _f1(pred: np.ndarray, true: np.ndarray) -> float:
    tp = float(np.sum(pred & true))
    fp = float(np.sum(pred & ~true))
    fn = float(np.sum(~pred & true))
    if tp + fp + fn == 0:
        return 1.0  # nothing to find and nothing claimed
    return 2 * tp / (2 * tp + fp + fn)


def contact_flags(m: MotionGeometry, mm: float = CONTACT_MM) -> np.ndarray:
    """(T, 2) bool: some hand vertex within ``mm`` of the surface."""
    return np.stack([d.min(1) < mm / 1000 for d in m.hand_sdf()], 1)


FOOT_HEIGHTS = np.array([0.08, 0.08, 0.04, 0.04])  # ankles, toes (OMOMO's H_ankle, H_toe), FOOT_JOINT_IDS' order


def foot_sliding(joints: np.ndarray) -> float:
    """cm per frame (see module doc)."""
    f = joints[:, FOOT_JOINT_IDS]
    if len(f) < 2:
        return 0.0
    h = f[:-1, :, 2]
    v = np.linalg.norm(f[1:, :, :2] - f[:-1, :, :2], axis=-1)
    w = np.where(h < FOOT_HEIGHTS, np.abs(2 - 2 ** (h / FOOT_HEIGHTS)), 0.0)
    return float((v * w).sum(0).mean() / len(f) * 100)


def paper_metrics(pred: MotionGeometry, true: MotionGeometry) -> dict[str, float]:
    """The eight metrics of the paper's Table 1 (units as there: cm, %, F1)."""
    out = {
        "hands_jpe": float(np.linalg.norm(pred.joints[:, HAND_JOINT_IDS] - true.joints[:, HAND_JOINT_IDS], axis=-1).mean() * 100),
        "mpjpe": float(np.linalg.norm(pred.joints - true.joints, axis=-1).mean() * 100),
        "mpvpe": float(np.linalg.norm(pred.vertices - true.vertices, axis=-1).mean() * 100),
        "foot_sliding": foot_sliding(pred.joints),
    }
    sd = np.concatenate(pred.hand_sdf(), 1)  # (T, n)
    coll = sd < -CONTACT_MM / 1000
    out["collision_pct"] = float(coll.mean() * 100)
    out["collision_depth"] = float((-sd[coll]).mean() * 100) if coll.any() else 0.0
    out["collision_count"] = int(coll.sum())  # for pooling the depth over clips (evaluation.mean_rows)
    out["collision_depth_total_cm"] = float((-sd[coll]).sum() * 100)
    pc, tc = contact_flags(pred), contact_flags(true)
    out["contact_f1"] = _f1(pc, tc)
    dmin = np.stack([np.maximum(d.min(1), 0) for d in pred.hand_sdf()], 1)  # (T, 2)
    out["contact_dist"] = float(dmin[tc].mean() * 100) if tc.any() else 0.0
    return out


def moving_frames(obj_rot: np.ndarray, obj_transl: np.ndarray) -> np.ndarray:
    """(T,) frames where the object moves (to or from the next frame: > 0.1 mm or any rotation)."""
    T = len(obj_transl)
    moving = np.zeros(T, bool)
    if T > 1:
        step = np.linalg.norm(np.diff(obj_transl, axis=0), axis=1) > 1e-4
        rel = np.einsum("tij,tkj->tik", obj_rot[1:], obj_rot[:-1])
        moving[1:] = step | (np.abs(np.einsum("tii->t", rel) - 3) > 1e-5)
        moving[:-1] |= moving[1:]
    return moving


def plausibility_metrics(m: MotionGeometry, body_ids_no_hands: np.ndarray | None = None,
                         support_mm: float = 15.0) -> dict[str, float]:
    """Ground-truth-free checks of one motion (see module doc)."""
    T = m.joints.shape[0]
    sds = m.hand_sdf()
    deepest = np.stack([np.maximum(-d.min(1), 0) for d in sds], 1) * 1000  # (T, 2) mm
    near = np.stack([d.min(1) < 0.02 for d in sds], 1)
    pen = deepest[near] if near.any() else np.zeros(1)
    # support: frames where the object moves or is above its rest height need a hand within support_mm
    c = m.obj_transl
    moving = moving_frames(m.obj_rot, c)
    rest_z = c[:, 2].min()
    lifted = c[:, 2] > rest_z + 0.01
    need = moving | lifted
    held = np.stack([d.min(1) < support_mm / 1000 for d in sds], 1).any(1)
    support = float(held[need].mean()) if need.any() else 1.0
    # in-grasp sliding: contact vertices' motion in the object frame between consecutive contact frames
    slides = []
    for ids, d in zip(m.hand_ids, sds):
        touch = d < CONTACT_MM / 1000
        for s in range(0, max(T - 1, 0), FRAME_CHUNK):  # frame pairs s..e: in parts of a long motion
            e = min(T - 1, s + FRAME_CHUNK)
            both = touch[s + 1:e + 1] & touch[s:e]
            if both.any():
                local = m.to_object(m.vertices[s:e + 1, ids], s)
                slides.append(np.linalg.norm(local[1:] - local[:-1], axis=-1)[both])
    sliding = float(np.concatenate(slides).mean() * 1000 * m.fps) if slides else 0.0
    low = m.vertices[:, :, 2].min(1) if m.floor_z is None else m.floor_z
    floor = float(np.maximum(-low, 0).mean() * 1000)
    body_pen = body_pen_max = 0.0
    if body_ids_no_hands is not None and len(body_ids_no_hands):
        depth = np.zeros(T)
        for s in range(0, T, FRAME_CHUNK):
            local = m.to_object(m.vertices[s:s + FRAME_CHUNK, body_ids_no_hands], s)
            depth[s:s + FRAME_CHUNK] = np.maximum(-m.sdf(local.reshape(-1, 3)).reshape(local.shape[:2]).min(1), 0)
        body_pen, body_pen_max = float(depth.mean() * 1000), float(depth.max() * 1000)
    jerk = 0.0
    if T >= 4:
        j3 = np.diff(m.joints, n=3, axis=0) * m.fps**3
        jerk = float(np.linalg.norm(j3, axis=-1).mean())
    out = {
        "hand_penetration_mean_mm": float(pen.mean()),
        "hand_penetration_p95_mm": float(np.percentile(pen, 95)),
        "support_ratio": support,
        "in_grasp_sliding_mm_s": sliding,
        "foot_skating": foot_sliding(m.joints),
        "floor_penetration_mm": floor,
        "body_object_penetration_mm": body_pen,
        "body_object_penetration_max_mm": body_pen_max,
        "jerk": jerk,
    }
    if m.hand_parts is not None:
        out.update(hold_metrics(m))
    return out


# --- holding: opposing palmar contacts, or a palm under the object ---
HOLD_CONTACT_M = 0.005  # a palmar vertex this near the surface (or inside) touches
OPPOSE_COS = -0.5  # two parts oppose when their contact normals are more than 120 degrees apart
# (a friction cone of ~30 degrees, friction coefficient ~0.58, at each: the antipodal condition)
SUPPORT_COS = 0.6  # a palm supports from below when its contact normal is within ~53 degrees of straight down
HELD_RATIO_OK = 0.9  # a candidate that holds in fewer of the frames that need a hand does not "hold"


def need_hand_frames(obj_rot: np.ndarray, obj_transl: np.ndarray, lift_m: float = 0.01) -> np.ndarray:
    """(T,) frames where a hand must hold the object: it moves (``moving_frames``), or it is
    still but above its lowest height between two moving spans (held in the air; a still object
    before the first or after the last movement rests on something, also on a higher shelf)."""
    moving = moving_frames(obj_rot, obj_transl)
    need = moving.copy()
    if moving.any():
        a, b = np.flatnonzero(moving)[[0, -1]]
        lifted = obj_transl[:, 2] > obj_transl[:, 2].min() + lift_m
        inner = np.zeros_like(moving)
        inner[a:b + 1] = True
        need |= lifted & inner
    return need


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """(T,) bool -> [(first, last)] inclusive runs of True."""
    idx = np.flatnonzero(np.diff(np.r_[0, mask.astype(np.int8), 0]))
    return [(int(a), int(b) - 1) for a, b in zip(idx[::2], idx[1::2])]


def hold_frames(sds, locals_, parts, obj_rot: np.ndarray, normal_fn, contact_m: float = HOLD_CONTACT_M) -> dict:
    """Per frame, whether the hands hold the object (see ``hold_metrics``).

    sds [(T, n_h)] signed distances of each hand's vertices, locals_ [(T, n_h, 3)] the same
    vertices in the object frame, parts [(n_h,)] their part labels (``body.hand_parts``; -1 holds
    nothing), obj_rot (T, 3, 3); ``normal_fn`` object-frame points (N, 3) -> outward unit surface
    normals (N, 3). Returns held (T,), touching (T, 2, 6) bool (hand, part), opposed (T,),
    supported (T,)."""
    T = obj_rot.shape[0]
    touching = np.zeros((T, 2, 6), bool)
    normals = np.zeros((T, 2, 6, 3))
    for h in range(2):
        lab = np.asarray(parts[h])
        c = (np.asarray(sds[h]) < contact_m) & (lab >= 0)[None]
        if not c.any():
            continue
        tt, vv = np.nonzero(c)
        nrm = normal_fn(np.asarray(locals_[h])[tt, vv])  # (N, 3) object frame
        nrm = np.einsum("nij,nj->ni", obj_rot[tt], nrm)  # world
        # a part's normal is that of the surface it presses on: the nearest vertices weigh most (a pad
        # on a phone's edge also comes within millimetres of its top face, which it does not press)
        wv = np.clip(1.0 - np.asarray(sds[h])[tt, vv] / contact_m, 0.05, 1.0)
        p = lab[vv]
        np.add.at(normals[:, h], (tt, p), nrm * wv[:, None])
        touching[tt, h, p] = True
    ln = np.linalg.norm(normals, axis=-1, keepdims=True)
    normals = np.where(ln > 1e-9, normals / np.maximum(ln, 1e-12), 0.0)
    flat = normals.reshape(T, 12, 3)
    tf = touching.reshape(T, 12)
    dots = np.einsum("tic,tjc->tij", flat, flat)
    pair = tf[:, :, None] & tf[:, None, :]
    opposed = ((dots < OPPOSE_COS) & pair).any((1, 2))
    supported = (touching[:, :, 0] & (normals[:, :, 0, 2] < -SUPPORT_COS)).any(1)
    return {"held": opposed | supported, "touching": touching, "opposed": opposed, "supported": supported}


def hand_holds_alone(h: int, locs: np.ndarray, sds: np.ndarray, parts, obj_rot: np.ndarray, normal_fn) -> np.ndarray:
    """(F,) frames where hand h (0 left, 1 right) holds the object by itself (``hold_frames``
    with the other hand nowhere): its object-frame vertices (F, n, 3), their signed distances
    (F, n), both hands' part labels ``parts``, obj_rot (F, 3, 3)."""
    F = len(obj_rot)
    sd = [np.ones((F, len(parts[o]))) for o in (0, 1)]
    loc = [np.zeros((F, len(parts[o]), 3)) for o in (0, 1)]
    sd[h], loc[h] = sds, locs
    return hold_frames(sd, loc, parts, obj_rot, normal_fn)["held"]


def hold_summary(hf: dict, need: np.ndarray) -> dict[str, float]:
    """The hold measure's numbers from ``hold_frames`` and the frames that need a hand (T,):
    - hold_ratio: share of those frames held (1 when none needs a hand);
    - hold_longest_unheld: the longest run of them not held (frames);
    - hold_parts: mean number of parts (of 12: palm and five fingers per hand) touching in them;
    - hold_two_hand_ratio: held share of those where both hands touch (palmar side);
    - hold_handover_ratio / hold_handovers: held share of the hand-over frames (from the last
      frame only one hand touches to the first only the other does) and their number."""
    held, touching = hf["held"], hf["touching"]
    out = {"hold_ratio": float(held[need].mean()) if need.any() else 1.0,
           "hold_longest_unheld": float(max([b - a + 1 for a, b in _runs(need & ~held)], default=0)),
           "hold_parts": float(touching[need].reshape(-1, 12).sum(1).mean()) if need.any() else 0.0}
    hands = touching.any(2)  # (T, 2)
    both = hands.all(1) & need
    out["hold_two_hand_ratio"] = float(held[both].mean()) if both.any() else 1.0
    only = np.where(hands[:, 0] & ~hands[:, 1], 0, np.where(hands[:, 1] & ~hands[:, 0], 1, -1))
    hand_over = np.zeros_like(need)
    last, count = None, 0
    for t in np.flatnonzero(only >= 0):
        if last is not None and only[t] != only[last]:
            hand_over[last:t + 1] = True
            count += 1
        last = t
    ho = hand_over & need
    out["hold_handover_ratio"] = float(held[ho].mean()) if ho.any() else 1.0
    out["hold_handovers"] = float(count)
    return out


def exact_near(d: np.ndarray, pts: np.ndarray, obj: ObjectGeometry, band: float = 0.01) -> np.ndarray:
    """Grid distances d (...,) of object-frame points pts (..., 3) with the exact distance where
    the grid reads within ``band`` of the surface (contact is decided in millimetres: a 64^3 grid
    over a thin object is centimetres coarse)."""
    out = np.array(d, dtype=np.float64, copy=True)
    near = out < band
    if near.any():
        out[near] = obj.exact_sdf(np.asarray(pts)[near])
    return out


def exact_normals(obj: ObjectGeometry):
    """A ``normal_fn`` for ``hold_frames``: the outward normal of the nearest triangle (libigl)."""
    v, f = obj.vertices, obj.faces
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-15)
    vol = np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum()
    fn *= 1.0 if vol >= 0 else -1.0  # meshes wound inward read the same

    def normal_fn(pts: np.ndarray) -> np.ndarray:
        import igl

        P = np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 3)
        if len(P) == 0:
            return np.zeros((0, 3))
        d, I, C, _ = igl.signed_distance(P, v, f, sign_type=igl.SIGNED_DISTANCE_TYPE_UNSIGNED)
        return fn[np.asarray(I, np.int64)]

    return normal_fn


def grid_normals(grid):
    """A ``normal_fn`` for ``hold_frames`` from an SDF grid's gradient (cheap, for ranking)."""
    import torch

    def normal_fn(pts: np.ndarray) -> np.ndarray:
        with torch.enable_grad():
            q = torch.as_tensor(np.asarray(pts, np.float32)).reshape(-1, 3).requires_grad_(True)
            (g,) = torch.autograd.grad(grid.query(q).sum(), q)
        g = g.numpy().astype(np.float64)
        return g / np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-12)

    return normal_fn


def hold_metrics(m: MotionGeometry) -> dict[str, float]:
    """The hold measure of one motion (needs ``m.hand_parts``): per frame and hand, the palmar
    contacts of the palm and each finger with the object's outward normal there; the object is
    held when two touching parts (of one hand or of both) press from opposing sides (normals more
    than 120 degrees apart) or a palm supports it from below; numbers as in ``hold_summary``,
    over the frames that need a hand (``need_hand_frames``)."""
    if m.hand_parts is None:
        raise ValueError("hold_metrics needs the hands' part labels (MotionGeometry.hand_parts)")
    sds, nf, parts = m.hand_sdf(), exact_normals(m.obj), []
    for s in range(0, len(m.vertices), FRAME_CHUNK):  # per frame: measured in parts of a long motion
        sl = slice(s, s + FRAME_CHUNK)
        parts.append(hold_frames([d[sl] for d in sds], [m.to_object(m.vertices[sl, ids], s) for ids in m.hand_ids],
                                 m.hand_parts, m.obj_rot[sl], nf))
    hf = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    need = need_hand_frames(m.obj_rot, m.obj_transl)
    out = hold_summary(hf, need)
    out["hands_through_surface_mm"] = resting_surface_depth(m)
    if m.poses is not None:
        out.update(wrist_range(m.poses))
    return out


def resting_surface_depth(m: MotionGeometry) -> float:
    """mm: the deepest a hand vertex near the object goes below the surface it rests on
    (``resting_surface.resting_planes``: the plane at its lowest point while it rests above the
    floor, known near its footprint; a hand hanging far below a table's edge is not through its top)."""
    from .resting_surface import REACH, resting_planes

    z0, box = resting_planes(m.obj_rot, m.obj_transl, m.obj.surface_points)
    hands = np.concatenate(m.hand_ids)
    sd = np.concatenate(m.hand_sdf(), 1)  # (T, n) in the order of ``hands``
    deepest = 0.0
    for t in np.flatnonzero(np.isfinite(z0)):
        v = m.vertices[t, hands]
        inside = np.all((v[:, :2] >= box[t, 0]) & (v[:, :2] <= box[t, 1]), axis=1) & (sd[t] < REACH)
        if inside.any():
            deepest = max(deepest, float(z0[t] - v[inside, 2].min()))
    return max(deepest, 0.0) * 1000


def wrist_range(poses: np.ndarray) -> dict[str, float]:
    """Wrist and forearm against their anatomical range (``body.joint_range``): the share (%) of
    (frame, hand) pairs beyond it and the largest excess (degrees)."""
    from .body.joint_range import wrist_excess
    from .rotations import axis_angle_to_matrix

    import torch

    R = axis_angle_to_matrix(torch.as_tensor(np.asarray(poses, np.float64).reshape(len(poses), -1, 3))).numpy()
    ex = np.stack([wrist_excess(R, s) for s in ("left", "right")], 1)  # (T, 2)
    return {"wrist_out_of_range_pct": float((ex > 0).mean() * 100), "wrist_excess_max_deg": float(ex.max(initial=0.0))}


# --- walking ---
STEP_LIFT_M = 0.03  # m: an ankle this far above its planted height has lifted (a step)
PLANTED_M = 0.01  # m: an ankle or toe within this of its planted height stands
LEG_JOINTS = (1, 2, 4, 5, 7, 8, 10, 11)  # hips, knees, ankles, feet (SMPL-X body joint order)


def walking_metrics(joints: np.ndarray, fps: float, pelvis: int = 0,
                    feet: tuple = ((7, 10), (8, 11))) -> dict[str, float]:
    """Steps, strides and planted feet of a motion, from its joints (T, J, 3), world z-up, at fps.
    - steps: foot lift-offs (an ankle more than STEP_LIFT_M above its planted height, the 5th
      percentile of its height);
    - stride_m: median horizontal distance between one foot's consecutive plants (its positions
      at the middle of each planted run); 0 without two plants of one foot;
    - foot_skate_planted_mm_s: mean horizontal speed of the ankles and toes over consecutive
      frames where the foot stands (its ankle within PLANTED_M of its planted height);
    - pelvis_travel_m: the pelvis's horizontal path length.
    ``feet``: (ankle, toe) joint indices of each foot (SMPL-X by default)."""
    jts = np.asarray(joints, np.float64)
    steps, skate, strides = 0, [], []
    for a, toe in feet:
        z = jts[:, a, 2]
        base = np.percentile(z, 5)
        lifted = z > base + STEP_LIFT_M
        steps += len(_runs(lifted))
        plants = [(s + e) // 2 for s, e in _runs(~lifted)]
        strides += [float(np.linalg.norm(jts[j, a, :2] - jts[i, a, :2])) for i, j in zip(plants[:-1], plants[1:])]
        planted = z < base + PLANTED_M
        both = planted[1:] & planted[:-1]
        for k in (a, toe):
            sp = np.linalg.norm(np.diff(jts[:, k, :2], axis=0), axis=-1) * fps
            skate.append(sp[both])
    skate = np.concatenate(skate) if skate else np.zeros(0)
    travel = float(np.linalg.norm(np.diff(jts[:, pelvis, :2], axis=0), axis=-1).sum()) if len(jts) > 1 else 0.0
    return {"steps": float(steps), "stride_m": float(np.median(strides)) if strides else 0.0,
            "foot_skate_planted_mm_s": float(skate.mean() * 1000) if len(skate) else 0.0,
            "pelvis_travel_m": travel}
