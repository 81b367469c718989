"""Guidance terms, the guided sampler (windows, inpainting, candidates), the public API and CLI."""
import json
import math
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import torch

from diffgrasp_core import api
from diffgrasp_core.api import GraspRequest, RequestError, generate, interpolate_poses, object_track
from diffgrasp_core.geometry import object_from_arrays
from diffgrasp_core.guidance import (FEET_DIMS, GS_DIMS, Cancelled, GuidanceConfig, GuidanceContext, guide,
                                     segment_starts)
from diffgrasp_core.representation import KAPPA, object_condition, pack_motion
from diffgrasp_core.rotations import axis_angle_to_matrix, rotation_about
from diffgrasp_core.sampling import FAST, Sampler, window_starts

from .conftest import REPO


@pytest.fixture(scope="module")
def box():
    import trimesh

    m = trimesh.creation.box((0.07, 0.07, 0.12))
    return np.asarray(m.vertices), np.asarray(m.faces)


def lift_keys(fps=15.0, seconds=3.0):
    n = int(round(seconds * fps))
    return [{"frame": 0, "location": [0.1, -0.45, 0.8], "rotation_quaternion": [1, 0, 0, 0]},
            {"frame": n // 4, "location": [0.1, -0.45, 0.8], "rotation_quaternion": [1, 0, 0, 0]},
            {"frame": n, "location": [0.0, -0.35, 1.15], "rotation_quaternion": [0.95, 0.31, 0, 0]}]


def request(tiny_model, box, **kw):
    base = dict(fps=15.0, keyframes=lift_keys(), vertices=box[0], faces=box[1], model=str(tiny_model))
    base.update(kw)
    return GraspRequest(**base)


# --- pieces ---
def test_window_starts_cover_the_clip_with_overlap():
    assert window_starts(20, 30, 10) == [0]
    for L in (30, 31, 49, 50, 51, 150, 900):
        s = window_starts(L, 30, 10)
        assert s[0] == 0 and s[-1] == L - 30
        assert all(0 < b - a <= 20 for a, b in zip(s, s[1:]))  # every pair overlaps by >= 10 frames


def test_segment_starts():
    c = torch.tensor([0, 1, 1, 0, 1, 1, 1, 0], dtype=torch.bool)
    got = segment_starts(torch.stack([c, ~c], -1)[None])[0]
    assert got[:, 0].tolist() == [-1, 1, 1, -1, 4, 4, 4, -1]
    assert got[:, 1].tolist() == [0, -1, -1, 3, -1, -1, -1, 7]


def _context(body, T=12, B=1, lift=0.0):
    import trimesh

    m = trimesh.creation.box((0.06, 0.06, 0.1))
    g = object_from_arrays(m.vertices, m.faces)
    R = torch.as_tensor(np.stack([rotation_about([0, 0, 1], 0.1 * t) for t in range(T)]), dtype=torch.float32)
    tr = torch.tensor([[0.0, -0.4, 0.9 + 0.02 * t] for t in range(T)])
    W = object_condition(R, tr, torch.as_tensor(g.centroid, dtype=torch.float32))[None].expand(B, -1, -1)
    ctx = GuidanceContext(body, torch.zeros(B, 10), W.contiguous(), g.sdf_grid(32),
                          {0: body.vertex_set("left_hand")[::8], 1: body.vertex_set("right_hand")[::8]},
                          body.vertex_set("soles"))
    from diffgrasp_core.data.ik import initial_stance

    transl, joints, _ = initial_stance(body, torch.zeros(1, 10))
    rm = torch.eye(3).repeat(T, 55, 1, 1)
    rm[:, 0] = axis_angle_to_matrix(torch.tensor([math.pi / 2, 0, 0]))
    tr_b = transl.expand(T, 3).clone()
    tr_b[:, 2] -= lift
    kappa = torch.zeros(T, 2, 3)
    kappa[:, 1] = torch.tensor([0.05, 0.0, 0.0])  # the right wrist predicted 5 cm beside the centroid
    x0 = pack_motion(tr_b, rm, kappa)[None].expand(B, -1, -1).contiguous()
    return ctx, x0


def test_feet_guidance_lifts_a_sunken_body_and_touches_only_translation():
    from diffgrasp_core.body.model import load_body_model

    body = load_body_model()
    ctx, x0 = _context(body, lift=0.03)
    cfg = GuidanceConfig(use_gs=False, use_ho=False, feet_iters=60, feet_lr=2e-3)
    x, rep = guide(x0, ctx, cfg)
    before, after = rep["feet"]
    assert after < 0.2 * before
    changed = (x - x0).abs().amax((0, 1)) > 0
    assert set(torch.nonzero(changed)[:, 0].tolist()) <= set(FEET_DIMS)


def test_grasp_stabilisation_keeps_the_wrist_fixed_on_the_object():
    from diffgrasp_core.body.model import load_body_model

    body = load_body_model()
    ctx, x0 = _context(body, T=12)
    known = torch.zeros(1, 12, dtype=torch.bool)
    known[:, :3] = True
    ctx.known = known
    cfg = GuidanceConfig(use_ho=False, use_feet=False, gs_iters=80, gs_lr=5e-3, contact_threshold=0.2)
    x, rep = guide(x0, ctx, cfg)
    assert rep["gs"][1] < 0.5 * rep["gs"][0]
    changed = torch.nonzero((x - x0).abs().amax((0, 1)) > 0)[:, 0].tolist()
    assert set(changed) <= set(GS_DIMS)
    assert torch.equal(x[:, :3], x0[:, :3])  # imposed frames never change
    # the predicted wrist (O + kappa) moves with the object: its object-frame position drifts less
    from diffgrasp_core.representation import split_object_condition, unpack_motion

    o = split_object_condition(ctx.obj)

    def drift(y):
        w = ctx.obj[..., None, 0:3] + unpack_motion(y)["kappa"]
        loc = torch.einsum("btji,btkj->btki", o["rotmats"], w - o["transl"][:, :, None])[0, :, 1]
        return float((loc - loc[0]).norm(dim=-1).max())

    assert drift(x) < 0.5 * drift(x0)
    assert KAPPA.start in changed


def test_guidance_honours_cancel():
    from diffgrasp_core.body.model import load_body_model

    body = load_body_model()
    ctx, x0 = _context(body)
    ctx.cancel = threading.Event()
    ctx.cancel.set()
    with pytest.raises(Cancelled):
        guide(x0, ctx, GuidanceConfig(use_ho=False, contact_threshold=0.2))


def test_interpolate_poses_slerp_and_lerp():
    R = np.stack([np.eye(3), rotation_about([0, 0, 1], 1.0)])
    t = np.array([[0, 0, 0], [1, 2, 3.0]])
    Ri, ti = interpolate_poses(R, t, np.array([0.0, 1.0]), np.array([0.0, 0.25, 1.0, 2.0]))
    assert np.allclose(ti[1], [0.25, 0.5, 0.75]) and np.allclose(ti[3], t[1])  # clamped at the end
    assert np.allclose(Ri[1], rotation_about([0, 0, 1], 0.25), atol=1e-6)


# --- requests ---
@pytest.mark.parametrize("fps", [24.0, 25.0, 29.97, 60.0])
def test_object_track_has_a_pose_for_every_input_frame(fps):
    req = GraspRequest(fps=fps, keyframes=lift_keys(fps, 2.0))
    frames, R, t = object_track(req)
    assert frames[0] == 0 and frames[-1] == int(round(2.0 * fps)) and len(frames) == frames[-1] + 1
    assert np.allclose(t[0], [0.1, -0.45, 0.8]) and np.allclose(t[-1], [0.0, -0.35, 1.15])


BAD = [
    (dict(keyframes=[{"frame": 0, "location": [0, 0, 1], "rotation_quaternion": [1, 0, 0, 0]}]), "at least two keyframes"),
    (dict(keyframes=[{"frame": 5, "location": [0, 0, 1], "rotation_quaternion": [1, 0, 0, 0]},
                     {"frame": 5, "location": [0, 0, 1.2], "rotation_quaternion": [1, 0, 0, 0]}]), "must increase"),
    (dict(keyframes=[{"frame": 0, "location": [0, float("nan"), 1], "rotation_quaternion": [1, 0, 0, 0]},
                     {"frame": 5, "location": [0, 0, 1.2], "rotation_quaternion": [1, 0, 0, 0]}]), "NaN"),
    (dict(keyframes=None, matrices=np.tile(np.diag([2.0, 2, 2, 1]), (5, 1, 1))), "not a rigid pose"),
    (dict(keyframes=None, matrices=np.tile(np.diag([0.0, 0, 0, 1]), (5, 1, 1))), "degenerate"),
    (dict(keyframes=[{"frame": 0, "location": [0, -0.4, 0.8], "rotation_quaternion": [1, 0, 0, 0]},
                     {"frame": 30, "location": [0, -0.4, 0.8], "rotation_quaternion": [1, 0, 0, 0]}]), "never moves"),
    (dict(start=(3.0, 3.0, 0.0)), "farther than any reach"),
    (dict(sampler="slow"), "unknown sampler"),
    (dict(options={"no_such_option": 1}), "unknown sampler option"),
    (dict(gender="robot"), "unknown gender"),
    (dict(fps=-1.0), "fps must be"),
    (dict(keyframes=[{"frame": 10.2, "location": [0, -0.4, 0.8], "rotation_quaternion": [1, 0, 0, 0]},
                     {"frame": 10.8, "location": [0, -0.4, 1.0], "rotation_quaternion": [1, 0, 0, 0]}]),
     "fewer than two whole frames"),
    (dict(options={"steps": 0}), "steps must be an integer in 1..1000"),
    (dict(options={"steps": 5000}), "steps must be an integer in 1..1000"),
    (dict(steps=5000), "steps must be an integer in 1..1000"),
    (dict(options=["steps", 10]), "options must be a dict"),
    (dict(seed=2**64), "seed must be an integer"),
    (dict(seed=1.5), "seed must be an integer"),
    (dict(seed="0"), "seed must be an integer"),
    (dict(seed=-1), "seed must be an integer"),
    (dict(guidance="no"), "guidance must be True or False"),
    (dict(sampler=["fast"]), "sampler must be a string"),
    (dict(fps=1e6), "resample the motion"),
    (dict(fps=1e3, keyframes=lift_keys(1e3, 0.3)), "too short"),
    (dict(keyframes="nope"), "keyframes must be a list"),
    (dict(mesh_path=123, vertices=None, faces=None), "mesh_path must be a path"),
    (dict(betas=5.0), "betas must be a list"),
    (dict(betas=[0.0, 1e9]), r"betas\[1\] = 1e\+09 is outside the body's shape range"),
    (dict(seed=True), "seed must be an integer"),
    (dict(samples="2"), "samples must be an integer"),
    (dict(start="0,0,0"), "start .* must be a list of numbers"),
    (dict(hand=None), "hand must be a string"),
    (dict(max_duration=0), "max_duration must be a positive number"),
    (dict(max_duration=1.0), "more than the limit of"),
    (dict(keyframes=[{"frame": 0, "location": [0.1, -0.45, -0.5], "rotation_quaternion": [1, 0, 0, 0]},
                     {"frame": 30, "location": [0.1, -0.45, 0.8], "rotation_quaternion": [1, 0, 0, 0]}]),
     "below the floor"),
    (dict(options={"lock": "no"}), "option lock must be True or False"),
    (dict(options={"look": 0}), "option look must be True or False"),
    (dict(options={"guide_contact_threshold": "0.1"}), "option guide_contact_threshold must be a number"),
    (dict(options={"overlap": True}), "option overlap must be a number"),
    (dict(options={"lock_lean": None}), "option lock_lean must be True or False"),
]


def test_options_documented_as_none_take_none():
    """An option whose default may be None (None: that step off) takes None; others do not."""
    from diffgrasp_core.api import GraspRequest, sampler_config

    req = GraspRequest(fps=15, keyframes=[{"frame": 0, "location": [0, -0.4, 0.8]}], mesh_path="x.ply",
                       options={"lock_settle": None})
    assert sampler_config(req).lock_settle is None


@pytest.mark.parametrize("change,message", BAD)
def test_bad_requests_fail_clearly(tiny_model, box, change, message):
    with pytest.raises(RequestError, match=message):
        generate(request(tiny_model, box, **change))


def test_numpy_scalars_inverted_normals_and_loose_vertices_are_fine(tiny_model, box):
    """fps and samples from numpy (e.g. an .npz's mocap_frame_rate), a mesh with its faces turned
    inside out, and a loose vertex far away (no face uses it) are all taken as meant."""
    from diffgrasp_core.geometry import object_from_arrays

    v, f = box
    inside = np.zeros((1, 3))
    assert object_from_arrays(v, f[:, ::-1]).exact_sdf(inside)[0] < 0  # inverted normals: still inside
    assert object_from_arrays(v, f).exact_sdf(inside)[0] < 0
    far = np.vstack([v, [[4.0, 4.0, 4.0]]])  # would read as a 4 m object (and stretch the SDF grid)
    g = object_from_arrays(far, f)
    assert len(g.vertices) == len(v) and np.ptp(g.vertices, 0).max() < 0.2
    m = generate(request(tiny_model, box, fps=np.float32(15.0), samples=np.int64(1), options={"steps": 5}))
    assert m.fps == 15.0 and np.isfinite(m.poses).all()


def test_object_scale_errors_name_the_scale(tiny_model, box):
    with pytest.raises(RequestError, match="centimetres"):
        generate(request(tiny_model, box, vertices=box[0] * 100))
    with pytest.raises(RequestError, match="mm across"):
        generate(request(tiny_model, box, vertices=box[0] * 0.01))
    with pytest.raises(RequestError, match="model folder"):
        generate(request(tiny_model, box, model=str(REPO / "no_such_model")))


# --- generation ---
def test_generate_long_clip_with_candidates(tiny_model, box):
    seen = []
    req = request(tiny_model, box, fps=24.0, keyframes=lift_keys(24.0, 6.0), samples=2, seed=3)
    m = generate(req, progress=lambda f, s: seen.append((f, s)))
    n = int(round(6.0 * 24)) + 1
    assert m.trans.shape == (n, 3) and m.poses.shape == (n, 165) and m.contact.shape == (n, 2)
    assert m.object_poses.shape == (n, 4, 4) and m.fps == 24.0 and np.isfinite(m.poses).all()
    assert len(m.alternatives) == 1 and m.score["score"] <= m.alternatives[0].score["score"]
    assert {m.seed, m.alternatives[0].seed} == {3, 4}
    fr = [f for f, _ in seen]
    assert fr == sorted(fr) and fr[-1] == 1.0 and {"denoising", "guidance", "metrics"} <= {s for _, s in seen}
    for k in ("support_ratio", "hand_penetration_p95_mm", "in_grasp_sliding_mm_s", "foot_skating"):
        assert k in m.metrics and np.isfinite(m.metrics[k])
    # the same request gives the same motion
    m2 = generate(request(tiny_model, box, fps=24.0, keyframes=lift_keys(24.0, 6.0), samples=1, seed=m.seed))
    m3 = generate(request(tiny_model, box, fps=24.0, keyframes=lift_keys(24.0, 6.0), samples=1, seed=m.seed))
    assert np.array_equal(m3.poses, m2.poses)


def test_inpainting_imposes_the_overlap(tiny_model, box):
    """Window k's first frames are exactly the previous window's (no seam by construction)."""
    req = request(tiny_model, box, keyframes=lift_keys(15.0, 4.0))
    calls = []
    orig = Sampler._window

    def spy(self, ctx, obj_n, bps_n, ident, gens, known, known_x, *a):
        out, rep = orig(self, ctx, obj_n, bps_n, ident, gens, known, known_x, *a)
        calls.append((known, known_x, out))
        return out, rep

    Sampler._window = spy
    try:
        generate(req)
    finally:
        Sampler._window = orig
    assert len(calls) >= 3 and calls[0][0] is None
    for known, known_x, out in calls[1:]:
        n = int(known[0].sum())
        assert n >= max(1, FAST.overlap - FAST.blend_frames) and torch.allclose(out[:, :n], known_x[:, :n])


def test_cancel_stops_generation(tiny_model, box):
    ev = threading.Event()

    def progress(f, stage):
        if stage == "denoising" and f > 0.1:
            ev.set()

    with pytest.raises(Cancelled):
        generate(request(tiny_model, box), progress=progress, cancel=ev)


def test_cancel_is_honoured_in_every_stage(tiny_model, box):
    """The event set as each stage starts: Cancelled, soon (a second on an idle machine; the bound
    here is loose for loaded test machines), in every stage but the last."""
    stages = []
    generate(request(tiny_model, box, steps=4), progress=lambda f, s: stages.append(s) if s not in stages else None)
    assert {"preparing", "object distance field", "denoising", "grasp lock", "ranking", "metrics"} <= set(stages)
    for stage in stages[:-1]:
        ev = threading.Event()
        when = []

        def progress(f, s, stage=stage, ev=ev, when=when):
            if s == stage and not ev.is_set():
                ev.set()
                when.append(time.perf_counter())

        with pytest.raises(Cancelled):
            generate(request(tiny_model, box, steps=4), progress=progress, cancel=ev)
        assert time.perf_counter() - when[0] < 5.0, stage


def test_placement_pins_the_start(tiny_model, box):
    x, y, heading = 0.3, -0.2, -1.2
    req = request(tiny_model, box, start=(x, y, heading))
    req.keyframes = [dict(k, location=[k["location"][0] + 0.2, k["location"][1] + 0.3, k["location"][2]])
                     for k in req.keyframes]
    m = generate(req)
    from diffgrasp_core.body.model import load_body_model

    body = load_body_model()
    J0 = body.rest_joints(torch.zeros(10))[0]
    # the body's orientation rotates about its rest pelvis: the canonical mapping keeps it there
    R0 = axis_angle_to_matrix(torch.as_tensor(m.poses[0, :3], dtype=torch.float32))
    fwd = R0[:, 2]
    assert np.isfinite(m.trans).all()
    assert abs(math.remainder(math.atan2(float(fwd[1]), float(fwd[0])) - heading, 2 * math.pi)) < 1.2  # untrained: roughly
    pelvis = m.trans[0] + J0.numpy()
    assert np.linalg.norm(pelvis[:2] - [x, y]) < 0.6


def test_choose_placement_faces_the_object():
    R = np.tile(np.eye(3), (20, 1, 1))
    t = np.array([[1.0, 2.0, 0.8 + (0.01 * max(0, i - 5))] for i in range(20)])
    x, y, h = api.choose_placement(R, t, np.zeros(3))
    d = np.array([1.0, 2.0]) - [x, y]
    assert abs(np.linalg.norm(d) - api.STAND_OFF) < 1e-6
    assert abs(math.remainder(math.atan2(d[1], d[0]) - h, 2 * math.pi)) < 1e-6


@pytest.mark.parametrize("hand,sign", [("left", 1.0), ("right", -1.0)])
def test_choose_placement_puts_the_object_on_the_chosen_hands_side(hand, sign):
    """In the model's canonical frame (the body facing -y, its left +x, as synth.choose_hand
    reads it) the object starts beyond the data's 6 cm ambiguity on the chosen side, also for a
    path that moves sideways (where the heading matters)."""
    from diffgrasp_core.representation import CanonicalFrame

    R = np.tile(np.eye(3), (30, 1, 1))
    for t in (np.array([[1.0, 2.0, 0.8 + (0.01 * max(0, i - 5))] for i in range(30)]),
              np.array([[1.0 + 0.012 * max(0, i - 5), 2.0 - 0.008 * max(0, i - 5), 0.8] for i in range(30)])):
        x, y, h = api.choose_placement(R, t, np.zeros(3), lateral=sign * api.HAND_SIDE)
        p = CanonicalFrame.placement(x, y, h).points(torch.as_tensor(t, dtype=torch.float32)).numpy()
        assert sign * p[0, 0] > 0.06 and abs(abs(p[0, 0]) - api.HAND_SIDE) < 1e-4, (hand, p[0])
        assert abs(p[0, 1] + api.STAND_OFF) < 1e-4  # in front (-y), at the stand-off
        x0, y0, h0 = api.choose_placement(R, t, np.zeros(3))
        p0 = CanonicalFrame.placement(x0, y0, h0).points(torch.as_tensor(t, dtype=torch.float32)).numpy()
        assert abs(p0[0, 0]) < 1e-4  # auto: centred


def test_rank_candidates_puts_the_chosen_hand_first():
    sc = [{"score": 1.0, "held_left": 0.9, "held_right": 0.0}, {"score": 2.0, "held_left": 0.1, "held_right": 0.8},
          {"score": 3.0, "held_left": 0.0, "held_right": 0.95}, {"score": 0.5, "held_left": 0.0, "held_right": 0.0},
          {"score": 0.1, "held_left": 0.4, "held_right": 0.6}]  # a hand-over: neither hand alone
    assert api.rank_candidates(sc) == ([4, 3, 0, 1, 2], False)
    assert api.rank_candidates(sc, "left") == ([0, 4, 3, 1, 2], False)
    assert api.rank_candidates(sc, "right") == ([1, 2, 4, 3, 0], False)
    assert api.rank_candidates(sc[:1] + sc[3:], "right") == ([2, 1, 0], True)
    barely = {"score": 0.05, "held_left": 0.05, "held_right": 0.0}  # drops it 95% of the time: not a left grasp
    assert api.rank_candidates(sc + [barely], "LEFT") == ([0, 5, 4, 3, 1, 2], False)
    still = {"score": 9.0, "held_left": None, "held_right": None}  # nothing to hold: follows any choice
    assert api.rank_candidates(sc[3:] + [still], "left") == ([2, 1, 0], False)
    with pytest.raises(ValueError, match="unknown hand"):
        api.rank_candidates(sc, "both")


def test_hand_choice_ranks_and_warns(tiny_model, box):
    with pytest.raises(RequestError, match="unknown hand"):
        generate(request(tiny_model, box, hand="both"))
    for hand in ("left", "right"):
        m = generate(request(tiny_model, box, hand=hand, samples=3))
        mine, other = ("held_left", "held_right") if hand == "left" else ("held_right", "held_left")
        keys = [(not (sc[mine] >= 0.5 and sc[mine] > sc[other] and sc[other] <= api.OTHER_HAND_SHARE), sc["score"])
                for sc in [m.score] + [a.score for a in m.alternatives]]
        assert keys == sorted(keys), keys  # holding with the chosen hand first, then by plausibility
        warned = any(f"the {hand} hand was asked for" in w for w in m.warnings)
        assert warned == keys[0][0], (hand, keys, m.warnings)  # it says so when no candidate holds with it
        assert not any("was asked for" in w for a in m.alternatives for w in a.warnings)


BUNDLED = REPO / "models" / "diffgrasp_small" / "config.json"


@pytest.mark.skipif(not BUNDLED.is_file(), reason="no bundled model")
def test_bundled_model_grasps_with_the_chosen_hand():
    """The example mug, lifted to the mouth: the chosen hand holds it (the body stands with the
    mug on that side), its wrist within range while the mug tips toward the face (keyed tipped
    away from the face, the holding wrist was beyond its range in 15-43% of the frames, by up to
    47 degrees)."""
    from diffgrasp_core.body.joint_range import wrist_excess

    mot = api.read_motion_json(REPO / "examples" / "mug" / "MOTION.json")
    for hand, h in (("left", 0), ("right", 1)):
        m = generate(GraspRequest(fps=mot["fps"], keyframes=mot.get("keyframes"), matrices=mot.get("matrices"),
                                  first_frame=int(mot.get("first_frame", 0)),
                                  mesh_path=str(REPO / "examples" / "mug" / "mug.ply"), hand=hand))
        c = m.contact.mean(0)
        assert c[h] >= 0.8 and c[1 - h] <= 0.1, (hand, c)
        ex = wrist_excess(axis_angle_to_matrix(torch.as_tensor(m.poses.reshape(-1, 55, 3))).numpy(), hand)
        assert (ex > 0).mean() <= 0.05 and ex.max() <= 10.0, (hand, (ex > 0).mean(), ex.max())


# --- CLI ---
def test_cli_hand_reaches_the_request(tmp_path):
    from diffgrasp_core.cli import _request_from_args, build_parser

    (tmp_path / "m.json").write_text(json.dumps({"fps": 30, "keyframes": lift_keys(30.0, 2.5)}))
    base = ["generate", "--object", "o.obj", "--motion", str(tmp_path / "m.json"), "--out", "o.npz"]
    assert _request_from_args(build_parser().parse_args(base)).hand == "auto"
    assert _request_from_args(build_parser().parse_args(base + ["--hand", "Left"])).hand == "left"


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "diffgrasp_core", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_generate_and_evaluate(tiny_model, box, tmp_path):
    import trimesh

    trimesh.Trimesh(box[0], box[1]).export(tmp_path / "box.obj")
    (tmp_path / "motion.json").write_text(json.dumps({"fps": 30, "keyframes": lift_keys(30.0, 2.5)}))
    out = tmp_path / "res" / "out.npz"
    r = _cli("generate", "--object", str(tmp_path / "box.obj"), "--motion", str(tmp_path / "motion.json"),
             "--out", str(out), "--model", str(tiny_model), "--samples", "2", "--steps", "10", "--quiet", "--hand", "left")
    assert r.returncode == 0, r.stderr
    assert out.is_file() and (tmp_path / "res" / "out_1.npz").is_file()
    with np.load(out) as z:
        assert z["poses"].shape == (76, 165) and z["trans"].shape == (76, 3) and float(z["mocap_frame_rate"]) == 30
        assert z["contact"].shape == (76, 2) and z["betas"].shape == (10,) and str(z["gender"]) == "neutral"
    r = _cli("evaluate", str(out), "--object", str(tmp_path / "box.obj"), "--motion", str(tmp_path / "motion.json"), "--json")
    assert r.returncode == 0, r.stderr
    js = json.loads(r.stdout, parse_constant=lambda c: pytest.fail(f"not strict JSON: {c}"))
    assert 0 <= js["support_ratio"] <= 1 and "gaze_deg" in js
    # bad input: one line on stderr, exit 2, no file written
    (tmp_path / "bad.json").write_text(json.dumps({"fps": 30, "keyframes": lift_keys(30.0, 2.5)[:1]}))
    bad = tmp_path / "bad.npz"
    r = _cli("generate", "--object", str(tmp_path / "box.obj"), "--motion", str(tmp_path / "bad.json"),
             "--out", str(bad), "--model", str(tiny_model), "--quiet")
    assert r.returncode == 2 and "at least two keyframes" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not bad.exists() and not list(tmp_path.glob(".bad*"))
    (tmp_path / "empty.obj").write_text("# nothing\n")
    r = _cli("generate", "--object", str(tmp_path / "empty.obj"), "--motion", str(tmp_path / "motion.json"),
             "--out", str(bad), "--model", str(tiny_model), "--quiet")
    assert r.returncode == 2 and "error:" in r.stderr and not bad.exists()
    r = _cli("generate", "--bogus")
    assert r.returncode == 2 and "unrecognized arguments" in r.stderr or "required" in r.stderr


def test_evaluation_and_retrieval_baseline(tiny_model):
    from diffgrasp_core.evaluation import PAPER_KEYS, PLAUS_KEYS, evaluate, retrieval_baseline

    data = tiny_model.parent
    r = evaluate(data, "val", model=str(tiny_model), n_clips=1, options={"steps": 10})
    assert set(PAPER_KEYS) | set(PLAUS_KEYS) <= set(r) and r["clips"] == 1 and 0 <= r["contact_f1"] <= 1
    # retrieving a training clip finds itself: no error against its own ground truth
    b = retrieval_baseline(data, "train", 1)
    assert b["hands_jpe"] < 0.05 and b["mpjpe"] < 0.05 and b["contact_f1"] == 1.0


def test_bf16_only_where_it_is_faster(tiny_model, monkeypatch):
    from diffgrasp_core.checkpoint import load_model
    from diffgrasp_core.sampling import bf16_is_faster

    from diffgrasp_core import sampling

    m = load_model(tiny_model)
    assert FAST.bf16 is None  # the default decides by measurement
    monkeypatch.delenv("DIFFGRASP_BF16", raising=False)
    for faster, dtype in ((True, torch.bfloat16), (False, torch.float32)):  # the measurement, cached per process
        monkeypatch.setitem(sampling._BF16_FASTER, "v", faster)
        assert bf16_is_faster() is faster and Sampler(m, FAST).dtype == dtype
    monkeypatch.setenv("DIFFGRASP_BF16", "0")
    assert Sampler(m, FAST).dtype == torch.float32
    monkeypatch.setenv("DIFFGRASP_BF16", "1")
    assert Sampler(m, FAST).dtype == torch.bfloat16
    assert Sampler(m, FAST.replace(bf16=False)).dtype == torch.float32  # an explicit choice wins


def test_generate_inside_a_callers_inference_mode(tiny_model, box):
    """Guidance and the grasp lock need gradients: generate switches them back on."""
    import torch

    with torch.inference_mode():
        m = generate(request(tiny_model, box))
    with torch.no_grad():
        m2 = generate(request(tiny_model, box))
    assert m.poses.shape == m2.poses.shape and np.isfinite(m.poses).all()


# --- a body whose origin is not at its pelvis (as real SMPL-X files: tens of cm from it) ---
def _offset_body(folder, offset):
    """The free body with its mesh (and so its joints) moved by ``offset`` in its own frame."""
    from diffgrasp_core.body.model import BUNDLED_BODY_DIR

    with np.load(BUNDLED_BODY_DIR / "smplx" / "SMPLX_NEUTRAL.npz", allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    d["v_template"] = d["v_template"] + np.asarray(offset, d["v_template"].dtype)
    (folder / "smplx").mkdir(parents=True)
    np.savez(folder / "smplx" / "SMPLX_NEUTRAL.npz", **d)
    return folder


@pytest.mark.parametrize("with_recorded_pelvis", [True, False])
def test_the_body_stands_where_the_model_put_it_whatever_its_origin(tiny_model, box, tmp_path, with_recorded_pelvis):
    """The network's root translation is relative to its training body's rest pelvis (smplx's
    transl convention); sampling with another body file must place that body's pelvis, hands and
    feet where the model meant, not shifted by the difference of the two origins. Checked with the
    free body moved 35 cm down in its own frame (an SMPL-X-like origin): same world pelvis and
    hands as with the free body itself, with the rest pelvis recorded in the model's config (new
    models) and derived from the free body (models trained before it was recorded)."""
    import shutil

    from diffgrasp_core.body import load_body_model
    from diffgrasp_core.body.model import BUNDLED_BODY_DIR

    model = tiny_model
    if not with_recorded_pelvis:
        model = tmp_path / "old_model"
        shutil.copytree(tiny_model, model)
        cfg = json.loads((model / "config.json").read_text())
        assert "rest_pelvis" in cfg  # training records it
        del cfg["rest_pelvis"]
        (model / "config.json").write_text(json.dumps(cfg))
    other = _offset_body(tmp_path / "other", (0.0, -0.35, 0.0))
    runs = {}
    for name, folder in (("free", None), ("other", str(other))):
        m = generate(request(model, box, body_model=folder, seed=3, start=(0.1, -0.95, math.pi / 2)))
        body = load_body_model(folder or BUNDLED_BODY_DIR)
        rm = axis_angle_to_matrix(torch.as_tensor(m.poses.reshape(-1, 55, 3), dtype=torch.float32))
        with torch.no_grad():
            out = body(rm, torch.as_tensor(m.betas, dtype=torch.float32)[None].expand(len(rm), -1),
                       torch.as_tensor(m.trans, dtype=torch.float32))
        runs[name] = out.joints.numpy()
    pelvis_gap = np.abs(runs["free"][:, 0] - runs["other"][:, 0]).max()
    wrist_gap = np.abs(runs["free"][:, [20, 21]] - runs["other"][:, [20, 21]]).max()
    assert pelvis_gap < 0.01 and wrist_gap < 0.02, (pelvis_gap, wrist_gap)


def test_prediction_is_scored_against_the_object_path_it_was_given(tiny_model):
    """The simplified-input experiment gives the model a keyframed object path: its hands are
    measured against that path, the ground truth's against its own (a ground-truth motion scored
    against a path 1 m away loses every contact; against its own it matches itself)."""
    from diffgrasp_core.api import cached_sdf, get_body
    from diffgrasp_core.data.clips import read_dataset
    from diffgrasp_core.evaluation import score_clip, test_clips
    from diffgrasp_core.geometry import load_object

    data = tiny_model.parent
    c = test_clips(data, "train")[0]  # the fixture: a body carrying a box
    g = load_object(read_dataset(data).object_path(c.object_id), name=c.object_id)
    body = get_body(None, "neutral")
    own = score_clip(body, c, g, cached_sdf(g), c.poses, c.transl, c.betas, 1.0)
    far = score_clip(body, c, g, cached_sdf(g), c.poses, c.transl, c.betas, 1.0,
                     object_path=(c.obj_rot, c.obj_transl + np.array([1.0, 0.0, 0.0], np.float32)))
    assert own["contact_f1"] == 1.0 and own["hands_jpe"] < 1e-6
    assert far["contact_f1"] == 0.0 and far["hands_jpe"] < 1e-6 and far["contact_dist"] > 50


def test_a_mesh_far_from_its_origin_is_grasped_as_the_same_mesh(tiny_model, box):
    """The same world motion of the same mesh, once with its origin at its base and once with the
    origin 1.2 m away (as after Blender's Apply Transforms): the same body motion, and the output
    object poses are the user's own."""
    v, f = box
    v_base = v + [0.0, 0.0, 0.06]  # origin at the base centre, as the training objects
    off = np.array([0.6, -0.5, -0.9])
    frames, R, t = object_track(GraspRequest(fps=15.0, keyframes=lift_keys()))
    M = np.tile(np.eye(4), (len(frames), 1, 1))
    M[:, :3, :3], M[:, :3, 3] = R, t
    M_far = M.copy()
    M_far[:, :3, 3] = t - np.einsum("tij,j->ti", R, off)  # world = R (v_base + off) + t_far = R v_base + t
    start = (0.1, -0.95, math.pi / 2)
    a = generate(GraspRequest(fps=15.0, matrices=M, vertices=v_base, faces=f, model=str(tiny_model), seed=5, start=start))
    b = generate(GraspRequest(fps=15.0, matrices=M_far, vertices=v_base + off, faces=f, model=str(tiny_model), seed=5,
                              start=start))
    assert np.abs(a.trans - b.trans).max() < 2e-3 and np.abs(a.poses - b.poses).max() < 2e-2
    assert np.allclose(b.object_poses, M_far, atol=1e-5) and np.allclose(a.object_poses, M, atol=1e-5)


def test_fractional_face_indices_and_a_directory_mesh_are_refused(tiny_model, box, tmp_path):
    with pytest.raises(RequestError, match="faces must be whole vertex indices"):
        generate(request(tiny_model, box, faces=box[1] + 0.5))
    with pytest.raises(RequestError, match="is a folder, not a file"):
        generate(request(tiny_model, box, vertices=None, faces=None, mesh_path=str(tmp_path)))


def test_cli_ctrl_c_exits_130_with_one_line_and_writes_nothing(tiny_model, box, tmp_path):
    import signal
    import trimesh

    trimesh.Trimesh(*box).export(tmp_path / "box.ply")
    (tmp_path / "m.json").write_text(json.dumps({"fps": 30, "keyframes": lift_keys(30.0, 20.0)}))
    out = tmp_path / "o.npz"
    p = subprocess.Popen([sys.executable, "-m", "diffgrasp_core", "generate", "--object", str(tmp_path / "box.ply"),
                          "--motion", str(tmp_path / "m.json"), "--model", str(tiny_model), "--out", str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         # a shell's background job starts with Ctrl-C ignored: restore it for the child
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.time() + 120
    err = ""
    while time.time() < deadline:  # wait until it is generating (the progress bar shows a stage)
        line = p.stderr.read(1)
        err += line
        if "%" in err or p.poll() is not None:
            break
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    _, rest = p.communicate(timeout=60)
    assert p.returncode == 130, err + rest
    assert "cancelled: nothing was written" in rest and "Traceback" not in rest
    assert not out.exists() and not [f for f in tmp_path.iterdir() if f.name.startswith(".o.npz")]


def test_the_rankings_scores_are_measured_in_parts_with_the_same_result(tiny_model, box, monkeypatch):
    """``sampling.quick_scores`` skins and measures a long clip in parts of ``SCORE_CHUNK`` frames
    (bounded memory) keeping per-frame summaries: the scores are those of one part, sliding
    included (its frame pairs across a part boundary count), and each part checks cancel."""
    from diffgrasp_core import sampling

    seen = {}
    real = sampling.quick_scores

    def capture(scene, res, cancel=None):
        seen["args"] = (scene, res)
        return real(scene, res, cancel)

    monkeypatch.setattr(api, "quick_scores", capture)
    generate(request(tiny_model, box, seed=2, samples=2, model=None))  # the bundled model: hands that touch
    scene, res = seen["args"]
    L = res.transl.shape[1]
    monkeypatch.setattr(sampling, "SCORE_CHUNK", 10 ** 6)
    whole = real(scene, res)
    assert any(s["sliding_mm_s"] > 0 for s in whole) and all(0 < s["hold_ratio"] <= 1 for s in whole)
    monkeypatch.setattr(sampling, "SCORE_CHUNK", 7)
    calls = []

    class Event:  # counts the cancel checks
        def is_set(self):
            calls.append(1)
            return False

    parts = real(scene, res, Event())
    assert len(calls) >= 2 * (L // 7)
    for w, p in zip(whole, parts):
        assert w.keys() == p.keys()
        for k in w:
            assert w[k] == pytest.approx(p[k], rel=1e-5, abs=1e-6), k
