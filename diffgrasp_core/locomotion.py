"""Walking with the object: the body follows where the object goes, and steps.

The network, guidance, the grasp lock and the posture steps all know a standing body. A motion
whose object travels farther than a standing body reaches is therefore generated in a *carrier
frame* that travels with the body: ``carrier_path`` plans where the pelvis goes (x, y, heading
and a small drop while stepping), the object's poses are given to the sampler relative to that
path (``CarrierPath.to_carrier``), so that it sees a body standing while the object is held in
front of it, and the result is carried back along the path (``CarrierPath.body_to_world``; the
object keeps its own world poses, so every hold is kept exactly). ``walk_legs`` then replaces
the legs by walking ones: a footstep plan along the path, each foot planted flat where it lands
and still until it lifts, the swing lifted clear of the floor, by the posture step's two-bone leg
IK (``posture.leg_ik``). The upper body is the sampler's.

The path (``carrier_path``), at the sampler's 15 Hz:
- the body starts at the placement where the object is first taken and stands while the object
  stays within ``WALK_START_M`` of the pelvis (horizontally; ``LOOKAHEAD_S`` ahead: one starts
  walking as one lifts, not after the arms have run out);
- walking, the pelvis is at the place that keeps the object where it was relative to the body
  before it set off (forward within ``CARRY_FWD``, sideways within ``CARRY_SIDE``), turned to
  the object's direction of travel (held where it is slower than ``TRAVEL_SPEED``), blended in
  from the stand over ``RAMP_S``; the walk ends where the object has been slower than
  ``STOP_SPEED`` for ``SETTLE_S``, and a later walk starts from there;
- the path is smoothed (``SMOOTH_S``), so the pelvis has no corners.

Steps (``plan_steps``): over each stretch where a foot's place under the moving body travels
(walking, turning on the spot), steps alternate at a cadence that grows with speed (``cadence``:
about 1.5 steps/s at 0.5 m/s, 2 at 1.2 m/s); a foot swings for ``SWING_SHARE`` of a step's time
and lands where its place will be halfway through its stance (the last steps where the body
stops); the foot that has farthest to go moves first. While a foot stands the pelvis drops just
enough for the leg to reach it without straightening past ``REACH_SHARE`` of the leg
(``pelvis_drop``: the bob of a walk, lowest in double support).

World: metres, z-up, floor z = 0. Headings: radians from +x, the body's facing direction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

WALK_START_M = 0.6  # m: the object farther than this from the pelvis (horizontally) -> step after it
LOOKAHEAD_S = 0.5  # s: the start decision looks this far ahead
RAMP_S = 0.8  # s: from standing to carrying (position and heading)
SETTLE_S = 0.5  # s: the object slower than STOP_SPEED this long ends a walk
TRAVEL_SPEED = 0.3  # m/s: the object faster than this sets the direction of travel
STOP_SPEED = 0.1  # m/s
SMOOTH_S = 0.15  # s: Gaussian sigma of the path's smoothing
MAX_SPEED = 2.0  # m/s sustained for SUSTAIN_S: faster than a person carrying something walks
SUSTAIN_S = 1.0
CARRY_FWD = (0.30, 0.55)  # m: the object's forward offset from the pelvis kept while walking
CARRY_SIDE = 0.15  # m: its largest sideways offset
SWING_SHARE = 0.8  # of a step's time a foot is in the air (the rest: both feet down)
STANCE_SHARE = 1.2  # a foot's stance, in steps' times (a stride = two steps)
LIFT_M = 0.08  # m: the ankle's lift at mid-swing for a full step
REACH_SHARE = 0.97  # of the straight leg's hip-ankle length: the pelvis drops so no stance leg goes further
MAX_DROP = 0.07  # m: the pelvis drops at most this far (a longer step lands short)
STEP_MOVE_M = 0.03  # m: a foot whose place moves less than this in a stretch does not step
ACTIVE_SPEED = 0.06  # m/s: a foot's place moving faster than this -> a stepping stretch
HALF_STANCE = 0.09  # m: an ankle's largest sideways offset from the pelvis while walking
BLEND_S = 0.5  # s: mid-walk feet land on the rest stance's places, blended from the sampler's stand over this
FPS = 15.0


def cadence(speed: float) -> float:
    """Steps per second at a walking speed (m/s): 1.2 + 0.65 v, within 1.3..2.4 (about 1.5 at
    0.5 m/s, 2.0 at 1.2 m/s: step lengths 0.33 and 0.6 m, as people walk)."""
    return float(np.clip(1.2 + 0.65 * speed, 1.3, 2.4))


def _gauss(x: np.ndarray, sigma_frames: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with the ends held (no shrink toward zero)."""
    if sigma_frames <= 0 or len(x) < 3:
        return x.copy()
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(x, sigma_frames, axis=0, mode="nearest")


def _smoothstep(x):
    x = np.clip(x, 0, 1)
    return x * x * x * (10 - 15 * x + 6 * x * x)  # minimum jerk


def _rz(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def sustained_speed(times: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """The highest horizontal speed (m/s) of points c (T, 3) averaged over any SUSTAIN_S, and the
    time (s) that stretch starts; (0, 0) for a clip shorter than that (its mean speed then)."""
    xy = np.asarray(c)[:, :2]
    if len(times) < 2:
        return 0.0, 0.0
    dur = times[-1] - times[0]
    if dur <= SUSTAIN_S:
        return float(np.linalg.norm(xy[-1] - xy[0]) / max(dur, 1e-9)), float(times[0])
    arc = np.r_[0, np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))]
    end = np.searchsorted(times, times + SUSTAIN_S)
    ok = end < len(times)
    idx = np.flatnonzero(ok)
    sp = (arc[end[idx]] - arc[idx]) / (times[end[idx]] - times[idx])
    k = int(np.argmax(sp))
    return float(sp[k]), float(times[idx[k]])


@dataclass
class Step:
    foot: int  # 0 left, 1 right
    lift: float  # s
    land: float  # s
    aim: float  # s: the time whose foot place it lands on


@dataclass
class CarrierPath:
    """The body's planned travel (module doc), at ``times`` (15 Hz, from 0)."""
    times: np.ndarray  # (L,)
    xy: np.ndarray  # (L, 2) the pelvis's placement
    heading: np.ndarray  # (L,) unwrapped radians
    drop: np.ndarray = None  # (L,) the pelvis's drop while stepping (m, >= 0)
    steps: list = field(default_factory=list)
    walking: np.ndarray = None  # (L,) frames the pelvis travels
    stretches: list = field(default_factory=list)  # [(first s, last s)] where the feet step
    stance: np.ndarray = None  # (2, 3) the rest stance's ankles in the carrier frame (plan_walk)
    object_travel_m: float = 0.0  # the object's horizontal path length

    def sample(self, times: np.ndarray):
        """(xy (T, 2), heading (T,), drop (T,)) at other times (linear)."""
        t = np.clip(times, self.times[0], self.times[-1])
        xy = np.stack([np.interp(t, self.times, self.xy[:, k]) for k in (0, 1)], 1)
        drop = np.zeros(len(t)) if self.drop is None else np.interp(t, self.times, self.drop)
        return xy, np.interp(t, self.times, self.heading), drop

    def frame(self, times: np.ndarray, with_drop: bool = True):
        """World-from-carrier per time: (R (T, 3, 3), o (T, 3)) with p_world = R p_carrier + o;
        the identity at the first time (the carrier frame is the world where the body starts)."""
        xy, th, drop = self.sample(times)
        R = _rz(th - self.heading[0])
        b0 = np.r_[self.xy[0], 0.0]
        o = np.c_[xy, -drop if with_drop else np.zeros(len(xy))] - R @ b0
        return R, o

    def to_carrier(self, R: np.ndarray, t: np.ndarray, times: np.ndarray):
        """Object world poses (T, 3, 3), (T, 3) -> poses in the carrier frame."""
        Rf, o = self.frame(times)
        Rt = np.transpose(Rf, (0, 2, 1))
        return Rt @ R, np.einsum("tij,tj->ti", Rt, t - o)

    def body_to_world(self, poses: np.ndarray, trans: np.ndarray, pelvis_rest: np.ndarray, times: np.ndarray):
        """SMPL-X root in the carrier frame -> the world: poses (T, 55, 3) axis-angle (only the
        root changes), trans (T, 3); pelvis_rest the rest pelvis joint of the body's shape (the
        root rotates about it)."""
        from .rotations import axis_angle_to_matrix, matrix_to_axis_angle

        Rf, o = self.frame(times)
        go = axis_angle_to_matrix(torch.as_tensor(poses[:, 0], dtype=torch.float64)).numpy()
        poses = poses.copy()
        poses[:, 0] = matrix_to_axis_angle(torch.as_tensor(Rf @ go)).numpy()
        J0 = np.asarray(pelvis_rest, np.float64)
        trans = np.einsum("tij,tj->ti", Rf, trans + J0) + o - J0
        return poses, trans

    @property
    def travel_m(self) -> float:
        return float(np.linalg.norm(np.diff(self.xy, axis=0), axis=1).sum())


def carrier_path(times: np.ndarray, centre: np.ndarray, start: tuple[float, float, float]) -> CarrierPath:
    """The pelvis's path (module doc) for the object's centre (L, 3) at ``times`` (15 Hz), the
    body starting at ``start`` (x, y, heading)."""
    L = len(times)
    dt = 1.0 / FPS
    c = np.asarray(centre, np.float64)[:, :2]
    cs = _gauss(c, 0.15 * FPS)
    vel = np.gradient(cs, dt, axis=0) if L > 1 else np.zeros_like(cs)
    speed = np.linalg.norm(vel, axis=1)
    look, ramp, settle = int(round(LOOKAHEAD_S * FPS)), max(1, int(round(RAMP_S * FPS))), int(round(SETTLE_S * FPS))
    xy, hd, wk = np.zeros((L, 2)), np.zeros(L), np.zeros(L, bool)
    stand, th = np.array(start[:2], np.float64), float(start[2])
    t = 0
    while t < L:
        far = np.flatnonzero(np.linalg.norm(c[t:] - stand, axis=1) > WALK_START_M)
        if not len(far):
            xy[t:], hd[t:] = stand, th
            break
        leave = t + int(far[0])
        moving = np.flatnonzero(speed[t:leave + 1] > STOP_SPEED)
        ta = max(t, leave - look, t + int(moving[0]) if len(moving) else leave)
        xy[t:ta], hd[t:ta] = stand, th
        # the object's place in the body's frame when the walk starts: kept while walking
        f, lft = np.array([math.cos(th), math.sin(th)]), np.array([-math.sin(th), math.cos(th)])
        slow = np.flatnonzero(speed[t:ta + 1] < TRAVEL_SPEED)  # before it sets off (a lift, say)
        rel = c[t + int(slow[-1]) if len(slow) else ta] - stand
        off = np.array([np.clip(rel @ f, *CARRY_FWD), np.clip(rel @ lft, -CARRY_SIDE, CARRY_SIDE)])
        # the walk ends where the object has stopped for SETTLE_S (or the clip ends)
        quiet = speed < STOP_SPEED
        tb = L - 1
        for k in range(ta + ramp, L):
            if quiet[k:k + settle].all() and k + settle <= L:
                tb = k
                break
        # heading: the direction of travel, held where the object is slow; from the standing one
        want = np.full(tb - ta + 1, th)
        cur = th
        for k in range(ta, tb + 1):
            if speed[k] > TRAVEL_SPEED:
                cur = cur + _wrap(math.atan2(vel[k, 1], vel[k, 0]) - cur)
            want[k - ta] = cur
        w = _smoothstep(np.arange(tb - ta + 1) / ramp)
        head = th + w * (want - th)
        fw = np.stack([np.cos(head), np.sin(head)], 1)
        lw = np.stack([-np.sin(head), np.cos(head)], 1)
        carry = cs[ta:tb + 1] - off[0] * fw - off[1] * lw
        xy[ta:tb + 1] = (1 - w)[:, None] * stand + w[:, None] * carry
        hd[ta:tb + 1] = head
        wk[ta:tb + 1] = True
        stand, th, t = xy[tb].copy(), float(head[-1]), tb + 1
    xy = _gauss(xy, SMOOTH_S * FPS)
    hd = _gauss(np.unwrap(hd), SMOOTH_S * FPS)
    # the start exactly where it was placed (the smoothing moves only walking frames' neighbours)
    xy -= (xy[0] - np.asarray(start[:2]))[None] * (~wk.cumsum().astype(bool))[:, None]
    hd -= (hd[0] - start[2]) * (~wk.cumsum().astype(bool))
    travel = float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) if L > 1 else 0.0
    return CarrierPath(np.asarray(times, np.float64), xy, hd, np.zeros(L), [], wk, object_travel_m=travel)


def rest_stance(path: CarrierPath, body, betas: np.ndarray):
    """The body's walking stance where the path starts, in the carrier frame: (feet (2, 3) ankle
    positions, hips (2, 3), straight (2,) hip-ankle lengths): the ankles at their rest height
    above the floor, at most HALF_STANCE to the side of the pelvis, the hips REACH_SHARE of the
    leg above them."""
    from .posture import LEGS

    b = torch.as_tensor(np.asarray(betas), dtype=body.v_template.dtype).reshape(1, -1)
    with torch.no_grad():
        rest = body.rest_joints(b)[0].double().numpy()  # body frame: x left, y up, z forward
        eye = torch.eye(3, dtype=body.v_template.dtype).expand(1, 55, 3, 3)
        floor = float(body(eye, b, vertices="all").vertices[0, :, 1].min())
    x0, y0, h0 = float(path.xy[0, 0]), float(path.xy[0, 1]), float(path.heading[0])
    f, lft = np.array([math.cos(h0), math.sin(h0), 0.0]), np.array([-math.sin(h0), math.cos(h0), 0.0])
    pel = rest[0]
    feet, hips, straight = np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2)
    for k, side in enumerate(LEGS):
        hip, _, ankle, _ = LEGS[side]
        side_m = float(np.clip(rest[ankle, 0] - pel[0], -HALF_STANCE, HALF_STANCE))  # a walker's, not the rest's
        feet[k] = [x0, y0, 0] + lft * side_m + f * (rest[ankle, 2] - pel[2])
        feet[k, 2] = rest[ankle, 1] - floor
        straight[k] = float(np.linalg.norm(rest[ankle] - rest[hip]))
        hips[k] = [x0, y0, 0] + lft * (rest[hip, 0] - pel[0]) + f * (rest[hip, 2] - pel[2])
        side_gap = np.linalg.norm((hips[k] - feet[k])[:2])
        hips[k, 2] = feet[k, 2] + math.sqrt(max((REACH_SHARE * straight[k]) ** 2 - side_gap ** 2, 0.0))
    return feet, hips, straight


def plan_walk(path: CarrierPath, body, betas: np.ndarray) -> CarrierPath:
    """The path's steps and the pelvis's drop for this body (in place; returns the path)."""
    feet, hips, straight = rest_stance(path, body, betas)
    path.stance = feet
    path.steps = plan_steps(path, feet)
    path.drop = pelvis_drop(path, feet, hips, straight)
    return path


# --- steps ---
def foot_places(path: CarrierPath, feet_c: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Where each foot stands under the travelling body: feet_c (T, 2, 3) ankle positions in the
    carrier frame (or (2, 3) fixed) -> world (T, 2, 3), without the pelvis's drop."""
    R, o = path.frame(times, with_drop=False)
    feet_c = np.broadcast_to(feet_c, (len(times), 2, 3))
    return np.einsum("tij,tfj->tfi", R, feet_c) + o[:, None]


def _stretches(mask: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """[(first, last)] runs of mask, runs closer than ``gap`` frames merged."""
    idx = np.flatnonzero(mask)
    if not len(idx):
        return []
    runs, a, b = [], idx[0], idx[0]
    for i in idx[1:]:
        if i - b > gap:
            runs.append((a, b))
            a = i
        b = i
    runs.append((a, b))
    return runs


def plan_steps(path: CarrierPath, feet_c: np.ndarray) -> list[Step]:
    """Footsteps along the path (module doc) for feet standing at feet_c (2, 3) in the carrier
    frame (the rest stance; the timing does not depend on the exact feet)."""
    t = path.times
    places = foot_places(path, feet_c, t)[..., :2]
    if len(t) < 3:
        return []
    sp = np.linalg.norm(np.gradient(places, t, axis=0), axis=-1).max(1)
    active = _gauss(sp, 0.1 * FPS) > ACTIVE_SPEED
    steps = []
    end_t = float(t[-1])
    path.stretches = []
    for a, b in _stretches(active, int(0.4 * FPS)):
        ta, tb = float(t[a]), float(t[b])
        pa = places[a]
        if np.linalg.norm(places[b] - pa, axis=1).max() < STEP_MOVE_M and tb - ta < 0.5:
            continue
        path.stretches.append((ta, tb))
        planted = pa.copy()

        def at(x):
            return np.array([np.interp(x, t, places[:, f, k]) for f in (0, 1) for k in (0, 1)]).reshape(2, 2)

        def speed_at(x):
            return float(np.interp(x, t, sp))

        first = at(min(ta + 0.6, tb))
        foot = int(np.argmax(np.linalg.norm(first - planted, axis=1)))
        s = ta
        extra = 0
        while s < end_t - 0.1:
            T = 1.0 / cadence(speed_at(s))
            land = min(s + SWING_SHARE * T, end_t)
            aim = min(land + 0.5 * STANCE_SHARE * T, tb)
            goal = at(aim)[foot]
            if s >= tb:  # past the stretch: only steps that bring a foot to its final place
                if np.linalg.norm(goal - planted[foot]) < STEP_MOVE_M:
                    other = 1 - foot
                    if np.linalg.norm(at(tb)[other] - planted[other]) < STEP_MOVE_M:
                        break
                    foot = other
                    goal = at(aim)[foot]
                extra += 1
                if extra > 2:
                    break
            steps.append(Step(foot, s, land, aim))
            planted[foot] = goal
            s += T
            foot = 1 - foot
    return steps


def pelvis_drop(path: CarrierPath, feet_c: np.ndarray, hips_c: np.ndarray, straight: np.ndarray) -> np.ndarray:
    """(L,) how far the pelvis drops so that no standing leg reaches past REACH_SHARE of its
    straight length, from the path's steps with the feet standing at feet_c and the hips at hips_c
    ((2, 3) each, carrier frame; straight (2,) hip-ankle lengths, m); smoothed, at most MAX_DROP."""
    t = path.times
    L = len(t)
    places = foot_places(path, feet_c, t)
    R, o = path.frame(t, with_drop=False)
    hips = np.einsum("tij,fj->tfi", R, hips_c) + o[:, None]
    air = np.zeros((L, 2), bool)
    ankle = np.repeat(places[:1], L, 0)
    for s in sorted(path.steps, key=lambda s: s.lift):
        i0, i1 = np.searchsorted(t, s.lift), np.searchsorted(t, s.land)
        air[i0:i1, s.foot] = True
        ankle[i1:, s.foot] = [np.interp(s.aim, t, places[:, s.foot, k]) for k in range(3)]
    gap = hips - ankle
    reach = REACH_SHARE * np.asarray(straight, np.float64)[None]
    ok_vertical = np.sqrt(np.clip(reach ** 2 - np.linalg.norm(gap[..., :2], axis=-1) ** 2, 0, None))
    need = np.where(air, 0.0, np.clip(gap[..., 2] - ok_vertical, 0, None)).max(1)
    return _gauss(np.minimum(need, MAX_DROP), 0.07 * FPS)
