"""Fingers closed on the object at inference, with opposition.

The network's fingers near an object are an average of the grasps it saw: often splayed on one
side of it, or resting flat on it. For every interval a hand holds (the grasp lock's segments),
this stage checks the network's hand at the segment's anchor frame with the hold measure
(``metrics.hold_frames``: two palmar parts pressing from opposing sides, or a palm under the
object; with the other hand when it holds all along). A hand that holds is kept. One that does
not is opened, backed out of the object and closed on its SDF with the data generator's closure
(``data.hand.close_fingers``) from the network's wrist; then pinches across the object near the
hand are searched (the thumb's and index's pads fitted onto two opposing surface points); then
the generator's own grasps of the object. The first that holds, nearest the network's wrist, is
kept; the lock carries that wrist and those fingers (the arm follows by its IK).

While the object rests on a surface (a table) in a segment, the surface is an obstacle: fingers
stop on it instead of passing through, and hands that go through it are not chosen.

A grip, kept or found, whose wrist would leave its anatomical range over much of the segment (the
arm solved onto it as the lock solves it, the elbow swung as ``grasp_lock.swivel_arms`` may:
``grasp_lock._wrist_cost``) is exchanged for another that holds with the wrist nearer its range
(``HandCloser.within_range``): pinches near the hand ranked by both. A person turns the hand
round the object to hold it comfortably; the network often holds a thing it turns with the wrist
twisted past what a forearm allows.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .body.hand_parts import hand_part_labels
from .data.hand import (DIAGONAL_TILT, FINGERS, OPPOSED_THUMB, PRE_SHAPE, HandGeometry, _to_obj, close_fingers,
                        joint_axes, rest_frame)
from .grasp_lock import depenetrate
from .metrics import exact_near, exact_normals, hold_frames
from .rotations import axis_angle_to_matrix

SURFACE_ALLOW = 0.003  # m: how far below a resting surface's plane a hand vertex may be


@dataclass
class Closure:
    """A closed hand in the object frame: the wrist's rotation and position (wrist-local ->
    object), the 15 finger rotations (15, 3, 3), whether it holds, and what was tried."""
    rel_rot: np.ndarray
    rel_pos: np.ndarray
    fingers: np.ndarray
    holds: bool
    moved: bool  # the wrist was moved from the network's pose
    tried: int


class HandCloser:
    """Closes one body's hands on one object (SDF grid in the object frame)."""

    def __init__(self, body, betas, sdf, geom, side_names=("left", "right")):
        self.sdf = sdf
        self.vertices = np.asarray(geom.vertices, np.float64)  # the object's mesh, its frame
        # area-uniform surface samples (the pinch search's contact candidates)
        self.surface = np.asarray(geom.surface_points, np.float64)
        b = np.asarray(torch.as_tensor(betas).reshape(-1).cpu().numpy(), np.float32)
        self.hands = [HandGeometry(body, b, s) for s in side_names]
        self.labels = [hand_part_labels(body, s) for s in side_names]
        self.axes = [torch.as_tensor(joint_axes(s), dtype=torch.float32) for s in side_names]
        self.normal_fn = exact_normals(geom)  # as the hold measure's (the grid's round off edges)
        self.geom = geom

    def finger_rotmats(self, h: int, theta: np.ndarray) -> np.ndarray:
        """(15,) flexion angles -> (15, 3, 3) local finger rotations."""
        aa = torch.as_tensor(theta, dtype=torch.float32)[:, None] * self.axes[h]
        return axis_angle_to_matrix(aa.double()).numpy()

    def _holds(self, h: int, pts: np.ndarray, other: np.ndarray | None) -> tuple[bool, int]:
        """Does hand h (object-frame vertices (n, 3)) hold, alone or with the other hand's
        vertices (or None)? Also the number of its parts touching."""
        sds = [np.ones((1, len(self.labels[0]))), np.ones((1, len(self.labels[1])))]
        locs = [np.zeros((1, len(self.labels[0]), 3)), np.zeros((1, len(self.labels[1]), 3))]
        for hh, p in ((h, pts), (1 - h, other)):
            if p is None:
                continue
            with torch.no_grad():
                d = self.sdf.query(torch.as_tensor(p, dtype=torch.float32)).numpy()
            sds[hh] = exact_near(d, p, self.geom)[None]  # contact in millimetres, as the hold measure's
            locs[hh] = p[None]
        hf = hold_frames(sds, locs, self.labels, np.eye(3)[None], self.normal_fn)
        return bool(hf["held"][0]), int(hf["touching"][0, h].sum())

    def _close_at(self, h: int, R: np.ndarray, t: np.ndarray, obstacle, other):
        hand = self.hands[h]
        theta = close_fingers(hand, self.sdf, R, t, active_fingers=FINGERS, start=PRE_SHAPE.copy(), obstacle=obstacle)
        pts = _to_obj(hand.local(torch.as_tensor(theta, dtype=torch.float32)[None]), R, t)[0].numpy()
        held, parts = self._holds(h, pts, other)
        return theta, held, parts, self._sinks(pts, obstacle)

    def _sinks(self, pts: np.ndarray, obstacle=None) -> float:
        """m: how deep the points (N, 3) go into the object, or below the resting surface by more
        than SURFACE_ALLOW (0 when neither)."""
        with torch.no_grad():
            d = self.sdf.query(torch.as_tensor(pts, dtype=torch.float32)).numpy()
        pen = float(max(0.0, -d.min()))
        if obstacle is not None:
            pen = max(pen, float(max(0.0, -(obstacle(pts) + SURFACE_ALLOW).min())))
        return pen

    def holds_as_is(self, h: int, rel_rot: np.ndarray, rel_pos: np.ndarray, fingers: np.ndarray, obstacle=None,
                    other: np.ndarray | None = None) -> bool:
        """Does hand h already hold with these fingers (15, 3, 3) at this wrist pose, sinking no
        deeper than 3 mm into the object or the resting surface?"""
        pts = self._points(h, np.asarray(rel_rot), np.asarray(rel_pos), fingers)
        return self._sinks(pts, obstacle) <= 0.003 and self._holds(h, pts, other)[0]

    def lift_clear(self, h: int, rel_rot, rel_pos, fingers, obstacle, max_lift: float = 0.05) -> np.ndarray | None:
        """The object-frame shift (3,) that lifts the hand (these fingers) clear of the resting
        surface ``obstacle`` (straight up from it, 2 mm of clearance), or None when it is clear or
        would need more than ``max_lift``."""
        pts = self._points(h, np.asarray(rel_rot), np.asarray(rel_pos), fingers)
        low = float(obstacle(pts).min())
        if low >= -SURFACE_ALLOW or -low > max_lift:
            return None
        return obstacle.up * (0.002 - low)

    def close(self, h: int, rel_rot: np.ndarray, rel_pos: np.ndarray, obstacle=None, other: np.ndarray | None = None,
              search: bool = True) -> Closure:
        """Close hand h at the wrist pose (rel_rot (3, 3), rel_pos (3,), object frame); ``obstacle``
        object-frame points (N, 3) -> clearance (N,) (a resting surface), ``other`` the other
        hand's object-frame vertices where it holds too. See the module doc."""
        hand = self.hands[h]
        R0 = np.asarray(rel_rot, np.float64)
        pre = _to_obj(hand.local(torch.as_tensor(PRE_SHAPE, dtype=torch.float32)[None]), R0, rel_pos)[0]
        t0 = np.asarray(rel_pos, np.float64) + depenetrate(pre, self.sdf, allow=0.001, max_shift=0.05)
        theta, held, parts, pen = self._close_at(h, R0, t0, obstacle, other)
        ok = held and pen <= 0.003
        best = ((not ok, -parts, pen), R0, t0, self.finger_rotmats(h, theta), ok)
        tried = 1
        if not ok and search:  # pinches on opposing faces near the hand, then the generator's grasps
            for R, t, fingers in self._pinch_grasps(h, R0, t0, obstacle, other):
                tried += 1
                cost = _rot_angle(R.T @ R0) + float(np.linalg.norm(t - t0)) / 0.05
                best = ((False, cost, 0.0), R, t, fingers, True)
                ok = True
                break
        if not ok and search:
            for R, t, fingers in self._generator_grasps(h, R0, t0, obstacle, other=other):
                tried += 1
                pts = self._points(h, R, t, fingers)
                held, parts = self._holds(h, pts, other)
                if not held:
                    continue
                cost = _rot_angle(R.T @ R0) + float(np.linalg.norm(t - t0)) / 0.05
                key = (False, cost, 0.0)
                if key < best[0]:
                    best = (key, R, t, fingers, True)
        key, R, t, fingers, ok = best
        moved = not (np.allclose(R, R0) and np.allclose(t, t0))
        return Closure(R, t, fingers, ok, moved, tried)

    def within_range(self, h: int, rel_rot: np.ndarray, rel_pos: np.ndarray, wrist, obstacle=None,
                     other: np.ndarray | None = None) -> Closure | None:
        """A holding grip for hand h whose wrist stays nearer its range than the one at (rel_rot,
        rel_pos) over the segment (``wrist``: (rotation, position) -> degrees beyond the range per
        frame): pinches near the hand ranked by nearness and range (the hand turned round the
        object), the best by ``wrist_score`` plus nearness if its ``wrist_score`` is lower by
        ``WRIST_GAIN``, else None. (The generator's grasps approached from round the object were
        tried too: on held-out clips they bent no wrist less than the pinches and broke
        two-handed holds.)"""
        R0 = np.asarray(rel_rot, np.float64)
        t0 = np.asarray(rel_pos, np.float64)
        before = wrist_score(wrist, R0[None], t0[None])[0]
        best, tried = None, 0

        def consider(grips):
            nonlocal best, tried
            for R, t, fingers in grips:
                tried += 1
                score = wrist_score(wrist, R[None], t[None])[0]
                if score > before - WRIST_GAIN or not self._holds(h, self._points(h, R, t, fingers), other)[0]:
                    continue
                cost = score + _rot_angle(R.T @ R0) + float(np.linalg.norm(t - t0)) / 0.05
                if best is None or cost < best[0]:
                    best = (cost, R, t, fingers)

        consider(self._pinch_grasps(h, R0, t0, obstacle, other, max_close=WRIST_CLOSE, wrist=wrist))
        if best is None:
            return None
        return Closure(best[1], best[2], best[3], True, True, tried)

    def pair_holds(self, anchors, obstacle=None) -> bool:
        """Do the two hands (anchors [(rel_rot, rel_pos, fingers (15, 3, 3))] left, right) hold the
        object together, neither sinking deeper than 3 mm into it or the resting surface?"""
        pts = [self._points(h, np.asarray(r), np.asarray(p), f) for h, (r, p, f) in enumerate(anchors)]
        if max(self._sinks(p, obstacle) for p in pts) > 0.003:
            return False
        return self._holds(0, pts[0], pts[1])[0]

    def close_pair(self, anchors, obstacle=None):
        """Both palms pressed on opposite sides of the object (a box, a large cylinder carried with
        two hands): the side each hand is on is read from the line between the two palms; each
        palm goes onto the surface point of its side nearest to it (or level with it at the
        middle of that side), fingers along the network's, closed on the surface. Returns two
        anchors (rel_rot, rel_pos, fingers) that hold together, or None."""
        from .data.hand import frame_from, place_along_normal

        palms = [np.asarray(r) @ self.hands[h].palm_centre + np.asarray(p) for h, (r, p, _) in enumerate(anchors)]
        u = palms[1] - palms[0]
        if np.linalg.norm(u) < 1e-6:
            return None
        u /= np.linalg.norm(u)
        N = self.normal_fn(self.surface)
        centre = self.surface.mean(0)
        choices = []
        for h, sign in ((0, -1.0), (1, 1.0)):
            facing = np.flatnonzero(N @ (sign * u) > 0.8)  # the side of the object this hand is on
            if len(facing) == 0:
                return None
            S = self.surface[facing]
            near = facing[np.argmin(np.linalg.norm(S - palms[h], axis=1))]
            off = S - centre
            level = facing[np.argmin(np.linalg.norm(off - (off @ u)[:, None] * u, axis=1)
                                     + np.abs((S - palms[h]) @ np.array([0, 0, 1.0])))]
            choices.append([near] if near == level else [near, level])
        for i0 in choices[0]:
            for i1 in choices[1]:
                got = []
                for h, i in ((0, i0), (1, i1)):
                    hand = self.hands[h]
                    n_in = -N[i]  # the palm's normal, into the object
                    f = np.asarray(anchors[h][0]) @ rest_frame(hand.side)[:, 0]
                    f = f - (f @ n_in) * n_in
                    if np.linalg.norm(f) < 1e-3:
                        f = np.cross(n_in, [0, 0, 1.0]) if abs(n_in[2]) < 0.9 else np.array([1.0, 0, 0])
                    R = frame_from(f, n_in, hand.side)
                    t = place_along_normal(hand, self.sdf, R, self.surface[i], n_in, clearance=0.002, theta=PRE_SHAPE,
                                           obstacle=obstacle)
                    theta = close_fingers(hand, self.sdf, R, t, active_fingers=FINGERS, start=PRE_SHAPE.copy(),
                                          obstacle=obstacle)
                    got.append((R, t, self.finger_rotmats(h, theta)))
                if self.pair_holds(got, obstacle):
                    return got
        return None

    def _points(self, h: int, R: np.ndarray, t: np.ndarray, fingers: np.ndarray) -> np.ndarray:
        from .rotations import matrix_to_axis_angle

        aa = matrix_to_axis_angle(torch.as_tensor(np.asarray(fingers), dtype=torch.float64)).float()
        return _to_obj(self.hands[h].local_aa(aa[None]), R, t)[0].numpy()

    def _pinch_grasps(self, h: int, R0: np.ndarray, t0: np.ndarray, obstacle, other, radius: float = 0.11,
                      max_close: int = 6, wrist=None):
        """Holding (R, t, fingers) pinches near the network's hand: pairs of surface points with
        opposing normals (thumb on one, index and middle on the other) within reach of its palm,
        the hand rotated onto each pair's axis (rolled so its palm faces the way the network's
        does), those that sink into the object or the resting surface dropped, the nearest to the
        network's wrist closed first (``wrist``: also the least beyond the wrist's range, see
        ``wrist_score``); yields those that hold."""
        hand = self.hands[h]
        lab = self.labels[h]
        palm = R0 @ hand.palm_centre + t0
        S = self.surface[np.linalg.norm(self.surface - palm, axis=1) < radius]
        if len(S) < 8:
            return
        rng = np.random.default_rng(0)
        N = self.normal_fn(S)
        P1 = rng.choice(len(S), min(len(S), 160), replace=False)
        v = S[None] - S[P1, None]  # (p, s, 3)
        d = np.linalg.norm(v, axis=-1)
        along = np.einsum("psc,pc->ps", v, -N[P1]) / np.maximum(d, 1e-9)  # p2 straight across, inward
        opp = np.einsum("sc,pc->ps", N, N[P1])
        valid = (along > 0.9) & (opp < -0.8) & (d > 0.004) & (d < 0.1)
        pi, si = np.nonzero(valid)
        if len(pi):  # the pinch closes across the object, not across a groove or a gap between two parts
            mid = torch.as_tensor((S[P1[pi]] + S[si]) / 2, dtype=torch.float32)
            with torch.no_grad():
                valid[pi, si] = self.sdf.query(mid).numpy() < -0.001
        score = np.where(valid, d, np.inf)
        j = score.argmin(1)
        keep = np.isfinite(score[np.arange(len(P1)), j])
        pairs = [(S[a], S[b], float(d[i, b])) for i, (a, b) in enumerate(zip(P1, j)) if keep[i]]
        if not pairs:
            return
        cands = []
        n0 = R0 @ rest_frame(hand.side)[:, 1]  # the network's palm normal
        for shape in PINCH_SHAPES:
            th = torch.as_tensor(shape, dtype=torch.float32)
            loc = hand.local(th[None])[0].numpy()
            tp = loc[(hand.segment == 15) & (lab == 1)].mean(0)
            ip = loc[(hand.segment == 3) & (lab == 2)].mean(0)
            ap = float(np.linalg.norm(ip - tp))
            ul = (ip - tp) / ap
            for p1, p2, dist in pairs:
                if not dist + 0.008 < ap < dist + 0.045:
                    continue
                for thumb, index in ((p1, p2), (p2, p1)):
                    u = (index - thumb) / dist
                    Ra = _align(ul, u)
                    for roll in np.linspace(-np.pi, np.pi, 12, endpoint=False):
                        R = _about(u, roll) @ Ra
                        if (R @ rest_frame(hand.side)[:, 1]) @ n0 < 0.0:  # the palm turned away from the network's
                            continue
                        t = (thumb + index) / 2 - R @ ((tp + ip) / 2)
                        cost = _rot_angle(R.T @ R0) + float(np.linalg.norm(t - t0)) / 0.05
                        cands.append((cost, R, t, shape, loc, thumb, index))
        if not cands:
            return
        if wrist is not None:  # ranked with the wrist's range: the 400 nearest, then by both
            cands.sort(key=lambda c: c[0])
            cands = cands[:400]
            ws = wrist_score(wrist, np.stack([c[1] for c in cands]), np.stack([c[2] for c in cands]))
            cands = [(c[0] + w, *c[1:]) for c, w in zip(cands, ws)]
        cands.sort(key=lambda c: c[0])
        cands = cands[:1500]
        # the open pinch must not sink into the object or the surface (batched, every 3rd vertex)
        dd = []
        for s0 in range(0, len(cands), 250):
            chunk = cands[s0:s0 + 250]
            pts = np.stack([c[4][::3] @ c[1].T + c[2] for c in chunk])  # (C, n/3, 3)
            with torch.no_grad():
                dd.append(self.sdf.query(torch.as_tensor(pts, dtype=torch.float32)).numpy().min(1))
        dd = np.concatenate(dd)
        closed = 0
        for c, dmin in zip(cands, dd):
            if dmin < -0.003:
                continue
            if obstacle is not None and (obstacle(c[4] @ c[1].T + c[2]) + SURFACE_ALLOW).min() < 0:
                continue
            cost, R, t, shape, _, thumb_pt, index_pt = c
            theta, t = self._place_pads(h, R, t, shape, thumb_pt, index_pt)
            theta = close_fingers(hand, self.sdf, R, t, active_fingers=("middle", "ring", "pinky"), start=theta,
                                  obstacle=obstacle)
            fingers = self.finger_rotmats(h, theta)
            p = self._points(h, R, t, fingers)
            closed += 1
            if self._sinks(p) <= 0.003 and self._holds(h, p, other)[0]:
                yield R, t, fingers
                return
            if closed >= max_close:
                return

    def _place_pads(self, h: int, R: np.ndarray, t: np.ndarray, shape: np.ndarray, thumb_pt: np.ndarray,
                    index_pt: np.ndarray, iters: int = 40) -> tuple[np.ndarray, np.ndarray]:
        """Flexion angles (15,) and wrist position (3,) that put the thumb's and the index's pads on
        their two surface points (Adam on the skinned hand: pads to points, no vertex inside the
        object, angles within the finger limits, the wrist moved at most a few centimetres). Works
        inside a caller's ``no_grad`` (the lock plans under it)."""
        from .body import smplx_format as fmt
        from .data.hand import LIMITS

        hand = self.hands[h]
        seg, lab = torch.as_tensor(hand.segment), torch.as_tensor(self.labels[h])
        pad_t, pad_i = (seg == 15) & (lab == 1), (seg == 3) & (lab == 2)
        lim = torch.as_tensor([LIMITS[f][k] for f in FINGERS for k in range(3)], dtype=torch.float32)
        free = torch.zeros(15, dtype=torch.bool)
        free[[0, 1, 2, 12, 13, 14]] = True  # index and thumb
        th0 = torch.as_tensor(shape, dtype=torch.float32)
        Rt, t_ = torch.as_tensor(R, dtype=torch.float32), torch.as_tensor(t, dtype=torch.float32)
        tp, ip = torch.as_tensor(thumb_pt, dtype=torch.float32), torch.as_tensor(index_pt, dtype=torch.float32)

        def angles(dth):
            return torch.minimum(torch.maximum(th0 + dth * free, torch.full_like(lim, -0.5)), lim)

        with torch.inference_mode(False), torch.enable_grad():
            dth = torch.zeros(15, requires_grad=True)
            dt = torch.zeros(3, requires_grad=True)
            opt = torch.optim.Adam([{"params": [dth], "lr": 0.05}, {"params": [dt], "lr": 0.002}])
            for _ in range(iters):
                rm = torch.eye(3).expand(1, fmt.NUM_JOINTS, 3, 3).clone()
                rm[0, hand.joints] = axis_angle_to_matrix(angles(dth)[:, None] * self.axes[h])
                w = (hand.body(rm, hand.betas, vertices=hand.ids).vertices[0] - hand.wrist_rest) @ Rt.T + t_ + dt
                loss = ((w[pad_t].mean(0) - tp).pow(2).sum() + (w[pad_i].mean(0) - ip).pow(2).sum()) / 0.01 ** 2
                loss = loss + (torch.relu(-self.sdf.query(w)) / 0.002).pow(2).sum() + (dt / 0.03).pow(2).sum()
                opt.zero_grad()
                loss.backward()
                opt.step()
            return angles(dth).detach().numpy().astype(np.float64), np.asarray(t, np.float64) + dt.detach().numpy()

    def _generator_grasps(self, h: int, R0: np.ndarray, t0: np.ndarray, obstacle, tries: int = 3, other=None):
        """(R, t, fingers (15, 3, 3)) grasps of the data generator's kinds for this object's size
        (``data.hand.synthesize_grasp``: power, top, pinch, or palms pressing on a large one),
        approached from where the network's wrist is, in the object's frame."""
        from .data.hand import synthesize_grasp
        from .data.teacher import LARGE
        from .geometry import SDFGrid

        lo, hi = self.vertices.min(0), self.vertices.max(0)
        extent = hi - lo
        o = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, lo[2]])  # its frame: centred in x, y, base at 0
        o_t = torch.as_tensor(o, dtype=self.sdf.lo.dtype)
        gsdf = SDFGrid(self.sdf.values, self.sdf.lo - o_t, self.sdf.hi - o_t)
        a = -(t0 - o)
        a[2] = 0.0
        if np.linalg.norm(a) < 1e-6:
            a = np.array([1.0, 0.0, 0.0])
        a /= np.linalg.norm(a)
        if extent[:2].max() >= LARGE:
            kinds = ("press",)
        elif extent[2] < 0.045:
            kinds = ("top", "pinch")
        else:
            kinds = ("power", "top", "pinch")
        obst = None if obstacle is None else (lambda p: obstacle(np.asarray(p) + o))
        rng = np.random.default_rng(0)
        tries_of = [(kind, {}) for kind in kinds]
        if "power" in kinds:  # then a diagonal power grip (fingers up, the thumb round the front): wider objects,
            # and the same with the thumb spread to close round the far side from the fingers (a can, a wide jar;
            # twice the tries: a smaller hand holds one in about half of them)
            tries_of[1:1] = [("power", {"tilt": DIAGONAL_TILT}),
                             ("power", {"tilt": DIAGONAL_TILT, "thumb": OPPOSED_THUMB, "tries": 2 * tries})]
        for kind, kw in tries_of:
            kw = dict(kw)
            g = synthesize_grasp(self.hands[h], gsdf, extent, kind, a, rng, tries=kw.pop("tries", tries), obstacle=obst,
                                 prefer_hold=True, hold_check=lambda pts, d: self._holds(h, pts + o, other)[0], **kw)
            if g is not None:
                yield g.R_ow, g.t_ow + o, axis_angle_to_matrix(torch.as_tensor(g.fingers)).numpy()


# pinch pre-shapes: index and middle flexed (index-to-thumb pad apertures ~5.5, ~6.5, ~7.5 cm), or
# nearly straight with the thumb spread (~8.4, ~8.7, ~10, ~10.8 cm: a can held across); ring and little
# relaxed, or as open as the index in the widest (they then close onto the object with the middle)
PINCH_SHAPES = [np.array([f, 0.8 * f, 0.5 * f] * 2 + ([0.84, 1.08, 0.6] if f >= 0.3 else [f, 0.8 * f, 0.5 * f]) * 2
                         + [thumb, 0.0, 0.0])
                for f, thumb in ((0.9, 0.0), (0.6, 0.0), (0.3, 0.0), (0.1, -0.3), (0.0, -0.5), (0.2, -0.8), (0.3, -1.0))]


WRIST_OK_PCT = 10.0  # % of a segment's frames a kept grip's wrist may be beyond its range before others are sought
WRIST_GAIN = 0.25  # a grip found instead has a ``wrist_score`` lower by at least this
WRIST_SCALE_DEG = 10.0  # degrees beyond the range (mean over the frames) that weigh as 1 rad of turn from the network's
WRIST_CLOSE = 4  # pinches closed (the best first) in the search for one nearer the wrist's range


def wrist_score(wrist, Rs: np.ndarray, ts: np.ndarray, frames: int = 12) -> np.ndarray:
    """(C,) cost of C candidate wrist poses (C, 3, 3), (C, 3) (``wrist``: ``grasp_lock._wrist_cost``):
    the share of the segment's frames (``frames`` of them, evenly spread) a wrist held so is beyond
    its range, plus its mean excess over ``WRIST_SCALE_DEG``."""
    n = wrist.frames
    pick = np.unique(np.linspace(0, n - 1, min(n, frames)).round().astype(int))
    ex = np.concatenate([wrist(Rs[i:i + 250], ts[i:i + 250], pick) for i in range(0, len(Rs), 250)])
    return (ex > 0).mean(1) + ex.mean(1) / WRIST_SCALE_DEG


def _align(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    v = np.cross(a, b)
    c = float(a @ b)
    if np.linalg.norm(v) < 1e-9:
        if c > 0:
            return np.eye(3)
        perp = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return _about(perp / np.linalg.norm(perp), np.pi)
    return _about(v / np.linalg.norm(v), float(np.arctan2(np.linalg.norm(v), c)))


def _about(axis: np.ndarray, angle: float) -> np.ndarray:
    from .rotations import rotation_about

    return rotation_about(axis, angle)


def _rot_angle(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))


def surface_obstacle(obj_rot: np.ndarray, obj_transl: np.ndarray, planes: tuple, frames: np.ndarray):
    """The resting surface under the object in the given frames, as an obstacle for the closure:
    object-frame points (N, 3) -> height above the plane (N,) where it is known to be there (near
    the object's footprint), or None when the object rests on a surface in none of those frames.
    ``planes``: ``resting_surface.resting_planes`` of the motion (heights (T,), extents (T, 2, 2))."""
    z0, box = planes
    resting = [int(f) for f in frames if np.isfinite(z0[int(f)])]
    if not resting:
        return None
    f = resting[0]
    R, t, z, (lo, hi) = obj_rot[f], obj_transl[f], float(z0[f]), box[f]

    def clearance(pts: np.ndarray) -> np.ndarray:
        w = np.asarray(pts, np.float64) @ R.T + t
        inside = np.all((w[:, :2] >= lo) & (w[:, :2] <= hi), axis=1)
        return np.where(inside, w[:, 2] - z, 1.0)

    clearance.up = R.T @ np.array([0.0, 0.0, 1.0])  # world up in the object's frame, while it rests
    return clearance


def plan_closer(scene, search: bool = True):
    """The ``close`` callback of ``grasp_lock.plan`` for a sampling scene (15 Hz object poses,
    SDF, body, betas): each segment's anchor hand closed with opposition, the resting surface
    of the segment's still frames an obstacle."""
    from .metrics import moving_frames
    from .resting_surface import resting_planes

    closer = HandCloser(scene.body, scene.betas, scene.sdf, scene.geom)
    R = scene.obj_rot.double().numpy()
    t = scene.obj_transl.double().numpy()
    moving = moving_frames(R, t)
    planes = resting_planes(R, t, np.asarray(scene.geom.surface_points, np.float64))
    stats = {"segments": 0, "held": 0, "moved": 0, "tried": 0, "pairs": 0, "range_tried": 0, "range": 0}

    def close(h, a, z, k, rel_rot, rel_pos, fingers, other, wrist=None):
        got = _close(h, a, z, rel_rot, rel_pos, fingers, other)
        if wrist is None or got is None:
            return got
        if isinstance(got, str) or isinstance(got[0], str):  # "keep" / ("span", f, g): the network's hand
            R1, t1, span = rel_rot, rel_pos, (None if isinstance(got, str) else got)
        else:  # a new hand, (rot, pos, fingers[, ("span", f, g)])
            R1, t1, span = got[0], got[1], (got[3] if len(got) == 4 else None)
        if (wrist(R1, t1) > 0).mean() * 100 <= WRIST_OK_PCT:
            return got
        # a grip whose wrist leaves its range: another that holds with the wrist nearer its range
        obstacle = None if span is not None else surface_obstacle(R, t, planes, np.arange(a, z + 1))
        c = closer.within_range(h, R1, t1, wrist, obstacle=obstacle, other=other)
        stats["range_tried"] += 1
        if c is None:
            return got
        stats["range"] += 1
        return (c.rel_rot, c.rel_pos, c.fingers) + ((span,) if span is not None else ())

    def _close(h, a, z, rel_rot, rel_pos, fingers, other):
        obstacle = surface_obstacle(R, t, planes, np.arange(a, z + 1))
        stats["segments"] += 1
        if closer.holds_as_is(h, rel_rot, rel_pos, fingers, obstacle, other):
            stats["held"] += 1
            return "keep"  # the network's hand already holds: kept as it is
        if obstacle is not None and closer.holds_as_is(h, rel_rot, rel_pos, fingers, None, other):
            # it holds but would go through the table while the object rests there: held as it is
            # while the object moves (before and after, the hand arrives and leaves, and the lock's
            # surface pass keeps it above the table)
            mv = [f for f in range(a, z + 1) if moving[f]]
            if mv:
                stats["held"] += 1
                return ("span", mv[0], mv[-1])
        if obstacle is not None:  # through the resting surface: the same hand lifted clear of it, if that holds
            lift = closer.lift_clear(h, rel_rot, rel_pos, fingers, obstacle)
            if lift is not None:
                rel_pos = rel_pos + lift
                if closer.holds_as_is(h, rel_rot, rel_pos, fingers, obstacle, other):
                    stats["held"] += 1
                    stats["moved"] += 1
                    return rel_rot, rel_pos, fingers
        c = closer.close(h, rel_rot, rel_pos, obstacle=obstacle, other=other, search=search)
        if not c.holds and obstacle is not None:
            # nothing holds above the table (a phone lying flat: every grip reaches under it): a grip
            # that holds it once it is off the table, held while it moves (before, the hand arrives
            # and the lock's surface pass keeps the fingers above the table)
            mv = [f for f in range(a, z + 1) if moving[f]]
            c2 = closer.close(h, rel_rot, rel_pos, obstacle=None, other=other, search=search) if mv else None
            if c2 is not None and c2.holds:
                stats["held"] += 1
                stats["moved"] += int(c2.moved)
                stats["tried"] += c.tried + c2.tried
                return c2.rel_rot, c2.rel_pos, c2.fingers, ("span", mv[0], mv[-1])
        if not c.holds:  # nothing found that holds: the lock takes its own anchor
            stats["tried"] += c.tried
            return None
        stats["held"] += int(c.holds)
        stats["moved"] += int(c.moved)
        stats["tried"] += c.tried
        return c.rel_rot, c.rel_pos, c.fingers

    def pair(a, z, left, right):
        obstacle = surface_obstacle(R, t, planes, np.arange(a, z + 1))
        stats["pairs"] += 1
        if closer.pair_holds([left, right], obstacle):
            return "keep"
        return closer.close_pair([left, right], obstacle)

    close.pair = pair
    close.stats = stats
    close.geom = scene.geom
    close.normal_fn = closer.normal_fn
    return close
