"""Walking with the object: the walking metrics, the carrier path, the footstep plan, the
refusals, and a box carried 4 m by the bundled model."""
import math

import numpy as np
import pytest

from diffgrasp_core import locomotion
from diffgrasp_core.api import DEFAULT_MODEL, GraspRequest, RequestError, generate, prepare
from diffgrasp_core.metrics import walking_metrics

FPS = 30


def _gait(steps: int, stride: float, fps: float = 30.0, skate: float = 0.0):
    """Joints (T, 12, 3) of a hand-made walk along +x: pelvis 0, ankles 7/8, toes 10/11; the feet
    alternate, each lifting 10 cm mid-swing and planted flat between; ``skate`` m/s drifts a
    planted foot along +y."""
    step_t = 0.5
    T = int(round((steps + 2) * step_t * fps))
    t = np.arange(T) / fps
    J = np.zeros((T, 12, 3))
    J[:, 0, 0] = t * stride / (2 * step_t)
    J[:, 0, 2] = 0.9
    for f, (a, toe) in enumerate(((7, 10), (8, 11))):
        x = np.zeros(T)
        z = np.full(T, 0.08)
        y = np.full(T, 0.09 if f == 0 else -0.09)
        for k in range(f, steps, 2):  # foot f takes steps k = f, f+2, ...
            s0 = (k + 0.5) * step_t
            s1 = s0 + 0.8 * step_t
            x0 = max(0.0, (k - 1) * stride / 2) if k else 0.0
            x1 = k * stride / 2 + stride / 2
            sw = (t >= s0) & (t < s1)
            u = (t[sw] - s0) / (s1 - s0)
            x[sw] = x0 + (x1 - x0) * u
            z[sw] = 0.08 + 0.10 * np.sin(np.pi * u)
            x[t >= s1] = x1
        y = y + skate * t * (z < 0.085)
        J[:, a] = np.c_[x, y, z]
        J[:, toe] = np.c_[x + 0.12, y, z - 0.05]
    return J


def test_walking_metrics_count_steps_and_strides_of_a_hand_made_walk():
    m = walking_metrics(_gait(6, 1.2), FPS)
    assert m["steps"] == 6
    assert m["stride_m"] == pytest.approx(1.2, abs=0.05)
    assert m["foot_skate_planted_mm_s"] < 1.0
    assert m["pelvis_travel_m"] > 3.0


def test_walking_metrics_see_a_planted_foot_that_slides():
    m = walking_metrics(_gait(6, 1.2, skate=0.05), FPS)
    assert 25 < m["foot_skate_planted_mm_s"] < 60
    still = walking_metrics(np.repeat(_gait(0, 1.2)[:1], 60, 0), FPS)
    assert still["steps"] == 0 and still["stride_m"] == 0 and still["foot_skate_planted_mm_s"] == 0


def _straight_carry(dist=4.0, speed=1.0, fps=15.0):
    """Centre (L, 3) of an object resting 1 s at the origin, then carried along +x at ``speed``,
    then resting 1.5 s."""
    walk = dist / speed
    t = np.arange(int((2.5 + walk) * fps) + 1) / fps
    u = np.clip((t - 1.0) / walk, 0, 1)
    x = dist * u * u * (3 - 2 * u)
    return t, np.c_[x, np.zeros_like(x), np.full_like(x, 0.95)]


def test_carrier_path_keeps_the_object_in_front_while_walking():
    t, c = _straight_carry()
    start = (-0.5, 0.0, 0.0)  # facing +x, the object 0.5 m in front
    p = locomotion.carrier_path(t, c, start)
    assert np.allclose(p.xy[0], start[:2]) and p.heading[0] == pytest.approx(0.0)
    assert p.walking.any() and not p.walking[0] and not p.walking[-1]
    R, o = p.frame(t)
    local = np.einsum("tji,tj->ti", R, c - o)  # the object in the carrier frame
    rel = local[:, :2] - np.asarray(start[:2])
    assert np.abs(rel[:, 0] - 0.5).max() < 0.12 and np.abs(rel[:, 1]).max() < 0.05
    assert p.xy[-1, 0] == pytest.approx(4.0 - 0.5, abs=0.1)  # stops behind where the object stops
    assert np.abs(p.heading).max() < math.radians(3)


def test_carrier_path_turns_round_with_the_object():
    fps = 15.0
    t = np.arange(int(12 * fps)) / fps
    # out 4 m along +x, a half circle of radius 0.5 m, back along -x
    s = np.clip((t - 1.0) / 10.0, 0, 1)
    s = s * s * (3 - 2 * s) * (8 + math.pi * 0.5)
    x = np.where(s < 4, s, np.where(s < 4 + math.pi * 0.5, 4 + 0.5 * np.sin((s - 4) / 0.5), 4 - (s - 4 - math.pi * 0.5)))
    y = np.where(s < 4, 0, np.where(s < 4 + math.pi * 0.5, 0.5 - 0.5 * np.cos((s - 4) / 0.5), 1.0))
    c = np.c_[x, y, np.full_like(x, 1.0)]
    p = locomotion.carrier_path(t, c, (-0.5, 0.0, 0.0))
    assert locomotion._wrap(p.heading[-1] - math.pi) == pytest.approx(0.0, abs=math.radians(10))
    R, o = p.frame(t)
    local = np.einsum("tji,tj->ti", R, c - o)
    assert np.linalg.norm(local[:, :2] - [-0.5, 0.0], axis=1).max() < 0.8


def test_footsteps_alternate_at_a_walking_cadence_and_end_where_the_body_stops():
    t, c = _straight_carry(dist=4.0, speed=1.0)
    p = locomotion.carrier_path(t, c, (-0.5, 0.0, 0.0))
    feet = np.array([[-0.5, 0.09, 0.08], [-0.5, -0.09, 0.08]])
    steps = locomotion.plan_steps(p, feet)
    assert 6 <= len(steps) <= 14
    assert all(a.foot != b.foot for a, b in zip(steps[:-1], steps[1:]))
    assert all(s.land > s.lift for s in steps)
    places = locomotion.foot_places(p, feet, t)
    final = places[-1, :, :2]
    last = {s.foot: s for s in steps}
    for f, s in last.items():
        aim = np.array([np.interp(s.aim, t, places[:, f, k]) for k in (0, 1)])
        assert np.linalg.norm(aim - final[f]) < 0.03
    dt = np.diff([s.lift for s in steps[1:-2]])
    assert np.all((dt > 1 / 2.5) & (dt < 1 / 1.2))  # 1.2 .. 2.5 steps per second


def _carry_request(dist: float, seconds: float, **kw):
    """A box lifted from a table, carried ``dist`` m along +x in ``seconds``, set down (30 fps)."""
    import trimesh

    m = trimesh.creation.box((0.32, 0.24, 0.2))
    m.apply_translation([0, 0, 0.1])
    keys = [(0, 0.0, 0.75), (20, 0.0, 0.75), (45, 0.0, 0.95), (45 + int(seconds * FPS), dist, 0.95),
            (65 + int(seconds * FPS), dist, 0.75), (80 + int(seconds * FPS), dist, 0.75)]
    M = np.tile(np.eye(4), (keys[-1][0] + 1, 1, 1))
    for (f0, x0, z0), (f1, x1, z1) in zip(keys[:-1], keys[1:]):
        for f in range(f0, f1 + 1):
            u = (f - f0) / (f1 - f0)
            w = u * u * (3 - 2 * u)
            M[f, :3, 3] = [x0 + w * (x1 - x0), 0.0, z0 + w * (z1 - z0)]
    return GraspRequest(fps=FPS, matrices=M, vertices=np.asarray(m.vertices), faces=np.asarray(m.faces),
                        name="box", **kw)


def test_a_long_carry_is_accepted_and_walks():
    p = prepare(_carry_request(4.0, 4.0))
    assert p.walk is not None and p.walk.travel_m > 3.0


@pytest.mark.parametrize("dist,seconds", [(100.0, 4.0), (12.0, 4.0)])  # 100 m in 4 s: no one walks that
def test_a_carry_faster_than_walking_is_refused_with_its_speed(dist, seconds):
    import re

    with pytest.raises(RequestError, match=r"travels at \d+\.\d m/s") as e:
        prepare(_carry_request(dist, seconds))
    speed = float(re.search(r"travels at (\d+\.\d) m/s", str(e.value)).group(1))
    assert locomotion.MAX_SPEED < speed <= 1.5 * dist / seconds + 0.05  # the eased keys' fastest second


def test_a_brisk_carry_is_accepted():
    p = prepare(_carry_request(6.0, 5.0))  # its fastest second 1.7 m/s
    assert p.walk is not None


def test_a_pinned_start_far_from_where_the_object_is_taken_is_refused():
    with pytest.raises(RequestError, match="farther than any reach"):
        prepare(_carry_request(4.0, 4.0, start=(-3.0, 3.0, 0.0)))


@pytest.mark.skipif(not (DEFAULT_MODEL / "model.safetensors").exists(), reason="no bundled model")
def test_bundled_model_carries_a_box_four_metres_walking():
    m = generate(_carry_request(4.0, 4.0))
    k = m.metrics
    assert k["pelvis_travel_m"] > 3.0  # the body walks with the box
    assert k["steps"] >= 4
    assert k["foot_skate_planted_mm_s"] <= 20.0  # 14.5 here; the walking stretch alone is what the plan holds still
    assert k["floor_penetration_mm"] <= 10.0
    assert k["hold_ratio"] >= 0.95
    assert np.allclose(m.object_poses[:, :3, 3], _carry_request(4.0, 4.0).matrices[:, :3, 3], atol=1e-6)


def _walked_stand(body, dist=4.0, speed=1.0):
    """A standing body (arms lowered to the sides) carried along a straight carry's path and
    stepped by ``walk_legs``: (poses (T, 55, 3), trans (T, 3), path, times) at 15 Hz."""
    import torch

    from diffgrasp_core import walking

    t, c = _straight_carry(dist=dist, speed=speed)
    p = locomotion.plan_walk(locomotion.carrier_path(t, c, (-0.5, 0.0, 0.0)), body, np.zeros(10))
    from scipy.spatial.transform import Rotation

    T = len(t)
    poses = np.zeros((T, 55, 3))
    # upright (SMPL-X is y-up) and facing +x, the path's heading at the start
    poses[:, 0] = (Rotation.from_euler("z", 90, degrees=True) * Rotation.from_euler("x", 90, degrees=True)).as_rotvec()
    poses[:, 16, 2], poses[:, 17, 2] = -1.2, 1.2  # the arms down (about z: the left -, the right +)
    J0 = body.rest_joints(torch.zeros(1, 10, dtype=body.v_template.dtype))[0].double().numpy()
    P = _joints(body, poses[:1], np.zeros((1, 3)))[0]
    trans = np.tile([-0.5 - P[0, 0], -P[0, 1], 0.08 - P[7, 2]], (T, 1))  # the pelvis over the start, ankles 8 cm up
    poses, trans = p.body_to_world(poses, trans, J0[0], t)
    poses, _ = walking.walk_legs(body, np.zeros(10), poses, trans, p, t)
    return poses, trans, p, t, c


def _joints(body, poses, trans):
    import torch

    from diffgrasp_core.rotations import axis_angle_to_matrix

    with torch.no_grad():
        return body(axis_angle_to_matrix(torch.as_tensor(poses, dtype=torch.float32)), torch.zeros(1, 10),
                    torch.as_tensor(trans, dtype=torch.float32)).joints.double().numpy()


def test_free_arms_swing_against_the_legs_and_the_head_looks_ahead():
    from diffgrasp_core import walking
    from diffgrasp_core.api import get_body
    from diffgrasp_core.geometry import cached_sdf, object_from_arrays
    import trimesh

    body = get_body(None, "neutral")
    poses, trans, p, t, c = _walked_stand(body)
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    sdf = cached_sdf(object_from_arrays(box.vertices, box.faces))
    T = len(t)
    R = np.tile(np.eye(3), (T, 1, 1))
    far = c + [0.0, 3.0, 0.0]  # the object 3 m to the side: both hands free
    out, rep = walking.walk_upper(body, np.zeros(10), poses, trans, p, t, R, far, sdf)
    P0, P1 = _joints(body, poses, trans), _joints(body, out, trans)
    mid = walking.walking_weight(p, t) >= 0.99
    assert mid.sum() > 20
    fwd = np.array([1.0, 0.0])  # the carry goes along +x
    lead = (P1[:, 8, :2] - P1[:, 7, :2]) @ fwd  # > 0: the right foot leads
    for wrist, sign in ((20, 1.0), (21, -1.0)):  # the left arm forward as the right foot leads, and back
        swing = (P1[:, wrist, :2] - P1[:, 0, :2]) @ fwd - (P0[:, wrist, :2] - P0[:, 0, :2]) @ fwd
        r = np.corrcoef(swing[mid], sign * lead[mid])[0, 1]
        assert r > 0.8
        assert 0.05 < np.abs(swing[mid]).max() < 0.35  # metres at the wrist: a swing, not a flail
    assert min(rep["swing_deg"]) > 10
    still = ~(walking.walking_weight(p, t) > 0)
    assert np.allclose(out[still], poses[still])  # standing frames are untouched
    # the head: its forward direction within 30 degrees of the heading, pitched down, mid-walk
    from diffgrasp_core.posture import look_at  # noqa: F401  (the head turns by it)
    import torch

    from diffgrasp_core.rotations import axis_angle_to_matrix

    rest = body.rest_joints(torch.zeros(1, 10, dtype=body.v_template.dtype))[0]
    ahead = mid & (t < p.stretches[-1][1] - walking.PUT_DOWN_S)  # before it turns to the put-down place
    rm = axis_angle_to_matrix(torch.as_tensor(out[ahead], dtype=rest.dtype))
    _, A = body.forward_kinematics(rm[:, :22], rest[None, :22].expand(int(ahead.sum()), -1, -1))
    face = A[:, 15, :3, 2].double().numpy()
    yaw = np.degrees(np.arctan2(face[:, 1], face[:, 0]))
    assert np.abs(yaw).max() < 30 and (face[:, 2] < 0).mean() > 0.9


def test_a_hand_that_holds_does_not_swing():
    from diffgrasp_core import walking
    from diffgrasp_core.api import get_body
    from diffgrasp_core.geometry import cached_sdf, object_from_arrays
    import trimesh

    body = get_body(None, "neutral")
    poses, trans, p, t, c = _walked_stand(body)
    P0 = _joints(body, poses, trans)
    ball = trimesh.creation.icosphere(radius=0.05)
    sdf = cached_sdf(object_from_arrays(ball.vertices, ball.faces))
    T = len(t)
    at_right = P0[:, 21] + [0.0, 0.0, -0.06]  # the ball against the right wrist
    out, rep = walking.walk_upper(body, np.zeros(10), poses, trans, p, t, np.tile(np.eye(3), (T, 1, 1)), at_right, sdf)
    P1 = _joints(body, out, trans)
    assert rep["swing_deg"][1] == 0.0 and rep["swing_deg"][0] > 10
    assert np.abs(P1[:, 21] - P0[:, 21]).max() < 1e-4  # the holding hand stays where it holds
