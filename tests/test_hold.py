"""The hold measure (metrics.hold_*) and the inference-time finger closure (finger_closure)."""
import numpy as np
import pytest
import torch

from diffgrasp_core.body.hand_parts import PART_NAMES, hand_parts
from diffgrasp_core.metrics import exact_normals, grid_normals, hold_frames, hold_summary, need_hand_frames


@pytest.fixture(scope="module")
def body():
    from diffgrasp_core.body.model import load_body_model

    return load_body_model()


def _obj(mesh, name):
    from diffgrasp_core.geometry import object_from_arrays

    return object_from_arrays(mesh.vertices, mesh.faces, name)


def _hand_points(hand, theta, R, t):
    from diffgrasp_core.data.hand import _to_obj

    return _to_obj(hand.local(torch.as_tensor(theta, dtype=torch.float32)[None]), R, t)[0].numpy()


def _held(body, g, side, pts, other=None):
    """hold_frames for one frame: hand `side` at object-frame points, the other hand far away
    (or at `other`)."""
    parts = hand_parts(body)
    h = 0 if side == "left" else 1
    sds = [np.ones((1, len(parts[0]))), np.ones((1, len(parts[1])))]
    locs = [np.zeros((1, len(parts[0]), 3)), np.zeros((1, len(parts[1]), 3))]
    sds[h], locs[h] = g.exact_sdf(pts)[None], pts[None]
    if other is not None:
        sds[1 - h], locs[1 - h] = g.exact_sdf(other)[None], other[None]
    return hold_frames(sds, locs, parts, np.eye(3)[None], exact_normals(g))


def test_part_labels_cover_palmar_side_only(body):
    for labels in hand_parts(body):
        counts = {PART_NAMES[k]: int((labels == k).sum()) for k in range(6)}
        assert all(c > 30 for c in counts.values()), counts
        assert (labels < 0).sum() > 0.4 * len(labels)  # the back of the hand, the wrist: hold nothing


def test_flat_hand_on_top_of_a_box_is_not_held_under_it_is(body):
    """A flat palm resting on a box's top face touches with palm and fingers but presses from one
    side only (not held); the same hand flat under the box carries it (support from below); the
    back of the hand under it holds nothing."""
    import trimesh

    from diffgrasp_core.data.hand import HandGeometry

    g = _obj(trimesh.creation.box((0.3, 0.3, 0.1)), "box")
    hand = HandGeometry(body, np.zeros(10), "right")
    rest = hand.local(torch.zeros(1, 15))[0].numpy()
    palm_y = rest[hand.segment == 0][:, 1].min()  # the palm's lowest point (palm normal is -y)
    # canonical -> object: palm facing down (-y -> -z): rotate +90 degrees about x
    down = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0.0]])
    on_top = _hand_points(hand, np.zeros(15), down, np.zeros(3))
    on_top[:, 2] += 0.05 - on_top[:, 2].min() + 0.001  # the hand's lowest vertex 1 mm above the top face
    on_top[:, 0] += 0.1 - on_top[:, 0].min() - 0.2  # over the box
    hf = _held(body, g, "right", on_top)
    assert hf["touching"][0, 1].sum() >= 2  # palm and fingers touch
    assert not hf["held"][0]
    up = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0.0]])  # palm facing up, under the box
    under = _hand_points(hand, np.zeros(15), up, np.zeros(3))
    under[:, 2] += -0.05 - under[:, 2].max() - 0.001
    under[:, 0] += 0.1 - under[:, 0].min() - 0.2
    hf = _held(body, g, "right", under)
    assert hf["supported"][0] and hf["held"][0]
    back = _hand_points(hand, np.zeros(15), down, np.zeros(3))  # palm down, under the box: its back touches
    back[:, 2] += -0.05 - back[:, 2].max() - 0.001
    back[:, 0] += 0.1 - back[:, 0].min() - 0.2
    hf = _held(body, g, "right", back)
    assert not hf["touching"][0, 1].any() and not hf["held"][0]


def test_open_fingers_on_one_side_of_a_cylinder_do_not_hold(body):
    import trimesh

    from diffgrasp_core.data.hand import HandGeometry, synthesize_grasp

    cyl = trimesh.creation.cylinder(radius=0.035, height=0.2, sections=48)
    cyl.apply_translation([0, 0, 0.1])
    g = _obj(cyl, "cyl")
    hand = HandGeometry(body, np.zeros(10), "right")
    gr = synthesize_grasp(hand, g.sdf_grid(64), np.ptp(g.vertices, 0), "power", np.array([1.0, 0, 0]),
                          np.random.default_rng(0))
    # the generator's power-grasp wrist with the fingers open: palm and thumb base touch one side only
    hf = _held(body, g, "right", _hand_points(hand, np.zeros(15), gr.R_ow, gr.t_ow))
    assert hf["touching"][0, 1].any() and not hf["held"][0]


def test_two_palms_on_opposite_faces_hold_one_does_not(body):
    import trimesh

    from diffgrasp_core.data.hand import HandGeometry

    g = _obj(trimesh.creation.box((0.3, 0.3, 0.3)), "box")
    hands = {s: HandGeometry(body, np.zeros(10), s) for s in ("left", "right")}
    pts = {}
    for side, sgn in (("left", -1.0), ("right", 1.0)):
        c, si = 0.0, -sgn  # palm normal (canonical -y) -> facing the box: +x for the left hand at -x
        R = np.array([[0, -si, 0], [si, 0, 0], [0, 0, 1.0]])  # about z by +-90 degrees
        p = _hand_points(hands[side], np.zeros(15), R, np.zeros(3))
        palm = p[hand_parts(body)[0 if side == "left" else 1] == 0]
        face = 0.15 * sgn
        p[:, 0] += (face - palm[:, 0].max() - 0.001) if side == "left" else (face - palm[:, 0].min() + 0.001)
        p[:, 1:] -= palm[:, 1:].mean(0)  # the palm over the face's centre
        pts[side] = p
    alone = _held(body, g, "left", pts["left"])
    assert alone["touching"][0, 0, 0] and not alone["held"][0]
    both = _held(body, g, "left", pts["left"], other=pts["right"])
    assert both["touching"][0, 1, 0] and both["held"][0]


def test_hold_summary_runs_and_hand_overs():
    T = 20
    held = np.ones(T, bool)
    held[8:12] = False
    touching = np.zeros((T, 2, 6), bool)
    touching[:10, 0, :2] = True
    touching[9:, 1, :2] = True  # left until 9, both at 9, right from 10: one hand-over
    need = np.ones(T, bool)
    need[:2] = False
    s = hold_summary({"held": held, "touching": touching}, need)
    assert s["hold_ratio"] == pytest.approx(14 / 18)
    assert s["hold_longest_unheld"] == 4
    assert s["hold_handovers"] == 1
    assert s["hold_handover_ratio"] == 0.0  # frames 8..10 are the hand-over, none held
    assert s["hold_two_hand_ratio"] == 0.0  # frame 9


def test_need_hand_frames_ignores_rest_on_a_shelf():
    T = 30
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.zeros((T, 3))
    t[5:10, 2] = np.linspace(0, 0.5, 5)  # lifted to a shelf at 0.5 m, then it rests there
    t[10:, 2] = 0.5
    need = need_hand_frames(R, t)
    assert need[5:10].all() and not need[:4].any() and not need[12:].any()
    t[20:25, 2] = np.linspace(0.5, 0.8, 5)  # taken again later: the pause in the air needs a hand
    t[25:, 2] = 0.8
    need = need_hand_frames(R, t)
    assert need[12:19].all()


def test_grid_normals_agree_with_exact():
    import trimesh

    g = _obj(trimesh.creation.icosphere(subdivisions=3, radius=0.05), "ball")
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    p = p / np.linalg.norm(p, axis=1, keepdims=True) * 0.052
    n_exact = exact_normals(g)(p)
    n_grid = grid_normals(g.sdf_grid(64))(p)
    radial = p / np.linalg.norm(p, axis=1, keepdims=True)
    assert (np.einsum("ij,ij->i", n_exact, radial) > 0.95).all()
    assert (np.einsum("ij,ij->i", n_grid, radial) > 0.95).all()


@pytest.mark.parametrize("shape", ["cylinder", "bottle", "can", "box", "slab", "ring"])
def test_closure_holds_from_a_wrist_near_the_object(body, shape):
    """From a wrist pose beside the object with the fingers splayed (not holding), the closure
    (with the generator's grasps as its search) ends in a hand that holds by the hold measure,
    sinking at most 3 mm."""
    import trimesh

    from diffgrasp_core.data.hand import _to_obj, rest_frame
    from diffgrasp_core.finger_closure import HandCloser
    from diffgrasp_core.rotations import matrix_to_axis_angle

    if shape == "cylinder":
        m = trimesh.creation.cylinder(radius=0.03, height=0.18, sections=40)
    elif shape == "bottle":  # 7.2 cm across: the plain power grasp's thumb lies beside the palm; the diagonal one holds
        m = trimesh.creation.cylinder(radius=0.036, height=0.24, sections=48)
    elif shape == "can":  # 10.4 cm across: only a thumb opposed round the far side from the fingers holds it
        m = trimesh.creation.cylinder(radius=0.052, height=0.14, sections=56)
    elif shape == "box":
        m = trimesh.creation.box((0.06, 0.08, 0.16))
    elif shape == "slab":
        m = trimesh.creation.box((0.07, 0.14, 0.012))
    else:
        m = trimesh.creation.annulus(r_min=0.035, r_max=0.05, height=0.02)
    m.apply_translation([0, 0, -m.bounds[0][2]])  # base at z = 0, centred in x, y
    g = _obj(m, shape)
    sdf = g.sdf_grid(64)
    closer = HandCloser(body, np.zeros(10), sdf, g)
    # the right hand approaching along +x, fingers forward, palm facing +y, 12 cm before the centre
    f, n = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    tdir = np.cross(f, n)
    R0 = np.stack([f, n, tdir], 1) @ rest_frame("right").T
    t0 = np.array([-0.12, -0.03, 0.5 * m.bounds[1][2]])
    with torch.no_grad():  # as the grasp lock calls it
        c = closer.close(1, R0, t0)
    assert c.holds, shape
    aa = matrix_to_axis_angle(torch.as_tensor(c.fingers)).float()
    pts = _to_obj(closer.hands[1].local_aa(aa[None]), c.rel_rot, c.rel_pos)[0].numpy()
    assert g.exact_sdf(pts).min() > -0.003
    assert _held(body, g, "right", pts)["held"][0]  # also with exact normals


def test_a_candidate_that_does_not_hold_never_ranks_first():
    from diffgrasp_core.api import rank_candidates

    sc = [{"score": 1.0, "hold_ratio": 0.3, "held_left": 0.9, "held_right": 0.0},
          {"score": 5.0, "hold_ratio": 0.97, "held_left": 0.9, "held_right": 0.0},
          {"score": 2.0, "hold_ratio": 0.95, "held_left": 0.0, "held_right": 0.9}]
    assert rank_candidates(sc)[0] == [2, 1, 0]
    assert rank_candidates(sc, "left")[0] == [1, 0, 2]  # the chosen hand first, then holding


def test_wrist_range_reads_flexion_deviation_and_twist():
    from diffgrasp_core.body import smplx_format as fmt
    from diffgrasp_core.body.joint_range import wrist_angles, wrist_excess
    from diffgrasp_core.metrics import wrist_range
    from diffgrasp_core.rotations import axis_angle_to_matrix

    T = 4
    aa = np.zeros((T, 55, 3))
    aa[1, fmt.RIGHT_WRIST] = [0, 0, np.radians(60)]  # right: +z bends the fingers to the palm (flexion)
    aa[2, fmt.RIGHT_WRIST] = [0, np.radians(40), 0]  # right: +y turns them to the thumb (radial), beyond 20
    aa[3, fmt.RIGHT_WRIST] = [-np.radians(50), 0, 0]  # twist about the forearm
    aa[3, fmt.JOINT_INDEX["right_elbow"]] = [-np.radians(45), 0, 0]  # and more at the elbow: 95 in all
    R = axis_angle_to_matrix(torch.as_tensor(aa)).numpy()
    a = wrist_angles(R, "right")
    assert a["flexion"][1] == pytest.approx(60, abs=0.1) and a["deviation"][2] == pytest.approx(40, abs=0.1)
    assert abs(a["twist"][3]) == pytest.approx(95, abs=0.1)
    ex = wrist_excess(R, "right")
    assert ex[0] == 0 and ex[1] == 0 and ex[2] == pytest.approx(20, abs=0.1) and ex[3] == pytest.approx(15, abs=0.1)
    aa_l = np.zeros((1, 55, 3))
    aa_l[0, fmt.LEFT_WRIST] = [0, 0, -np.radians(60)]  # the left hand flexes about -z
    assert wrist_angles(axis_angle_to_matrix(torch.as_tensor(aa_l)).numpy(), "left")["flexion"][0] == pytest.approx(60, abs=0.1)
    aa_l[0, fmt.LEFT_WRIST] = [0, 0, -np.radians(100)]  # bent past 90: still no deviation (not 180)
    a_l = wrist_angles(axis_angle_to_matrix(torch.as_tensor(aa_l)).numpy(), "left")
    assert a_l["flexion"][0] == pytest.approx(100, abs=0.1) and a_l["deviation"][0] == pytest.approx(0, abs=0.1)
    r = wrist_range(aa)
    assert r["wrist_out_of_range_pct"] == pytest.approx(2 / 8 * 100) and r["wrist_excess_max_deg"] == pytest.approx(20, abs=0.1)


def test_hands_through_a_resting_surface_are_measured():
    import trimesh

    from diffgrasp_core.metrics import MotionGeometry, resting_surface_depth

    g = _obj(trimesh.creation.box((0.1, 0.1, 0.1)), "box")
    T = 6
    R = np.tile(np.eye(3), (T, 1, 1))
    t = np.zeros((T, 3))
    t[:, 2] = 0.8  # on a table top at 0.75 m (its lowest point)
    t[3:, 2] = 0.8 + np.arange(1, 4) * 0.05  # lifted from frame 3
    V = np.zeros((T, 4, 3))
    V[:, :2] = [0.08, 0.0, 0.73]  # 2 cm under the table top, beside the box
    V[:, 2:] = [2.0, 0.0, 0.70]  # far from it (no table known there)
    V[:, 3] = [0.0, 0.0, 0.40]  # under the box's footprint but 35 cm below it (a hand hanging by a leg)
    mg = MotionGeometry(np.zeros((T, 55, 3)), V, (np.array([0, 2]), np.array([1, 3])), g, R, t)
    assert resting_surface_depth(mg) == pytest.approx(20.0, abs=0.5)
    V[:, :2, 2] = 0.76
    del mg._hand_sdf  # the hands moved: distances again
    assert resting_surface_depth(mg) == 0.0


def test_two_hands_on_a_large_box_are_closed_together(body):
    """Two hands near the sides of a 30 cm box with their palms facing forward (neither holds,
    alone or together): the pair closure presses the palms on the two opposite faces, the hold
    measure calls the pair held (with exact normals), neither hand sinks more than 3 mm."""
    import trimesh

    from diffgrasp_core.data.hand import rest_frame
    from diffgrasp_core.finger_closure import HandCloser

    m = trimesh.creation.box((0.3, 0.3, 0.3))
    m.apply_translation([0, 0, -m.bounds[0][2]])
    g = _obj(m, "box")
    closer = HandCloser(body, np.zeros(10), g.sdf_grid(64), g)
    anchors = []
    for h, side, y in ((0, "left", 0.19), (1, "right", -0.19)):
        fdir = np.array([1.0, 0, 0.0])  # fingers forward, palms turned toward the box and down, 4 cm off it
        n = np.array([0, -np.sign(y), 0.3])
        n -= (n @ fdir) * fdir
        n /= np.linalg.norm(n)
        tdir = np.cross(fdir, n) if side == "right" else np.cross(n, fdir)
        R = np.stack([fdir, n, tdir], 1) @ rest_frame(side).T
        anchors.append((R, np.array([-0.1, y, 0.15]), np.tile(np.eye(3), (15, 1, 1))))
    with torch.no_grad():
        assert not closer.pair_holds(anchors)
        got = closer.close_pair(anchors)
    assert got is not None
    pts = [closer._points(h, *a) for h, a in enumerate(got)]
    for p in pts:
        assert g.exact_sdf(p).min() > -0.003
    assert _held(body, g, "left", pts[0], other=pts[1])["held"][0]
    assert not _held(body, g, "left", pts[0])["held"][0]  # one palm alone does not hold it
    palms = [np.asarray(R) @ closer.hands[h].palm_centre + t for h, (R, t, _) in enumerate(got)]
    assert palms[0][1] > 0.14 and palms[1][1] < -0.14  # on the faces y = +-0.15


def test_a_hand_does_not_let_go_briefly_or_of_an_object_both_hands_carry():
    from diffgrasp_core.grasp_lock import bridge_gaps

    need = np.zeros(60, bool)
    need[10:50] = True
    held = np.zeros((60, 2), bool)
    held[10:20, 0] = held[26:50, 0] = True  # a 6-frame let-go of the left hand
    out = bridge_gaps(held, need, max_gap=10)
    assert out[10:50, 0].all() and not out[:, 1].any()
    assert np.array_equal(bridge_gaps(held, need, max_gap=5), held)  # longer than allowed, one hand only
    held[10:50, 1] = True  # the right hand holds all along: both carry it, the left's gap is closed at any length
    assert bridge_gaps(held, need, max_gap=5)[10:50, 0].all()
    hand_over = np.zeros((60, 2), bool)
    hand_over[10:30, 0] = hand_over[28:50, 1] = True
    assert np.array_equal(bridge_gaps(hand_over, need), hand_over)  # a hand-over stays one


def test_pair_segments_merge_the_holds_of_a_hand_inside_the_other_hands():
    from diffgrasp_core.grasp_lock import _close_pairs

    segs = {0: [(10, 80, 40)], 1: [(10, 30, 20), (45, 80, 60)]}
    st = {h: {"rot": np.tile(np.eye(3), (len(segs[h]), 1, 1)), "pos": np.arange(len(segs[h]) * 3.0).reshape(-1, 3),
              "fing": np.tile(np.eye(3), (len(segs[h]), 15, 1, 1)), "plain": {}} for h in (0, 1)}
    calls = []

    def close():
        pass

    close.pair = lambda a, z, left, right: calls.append((a, z, right[1].copy())) or "keep"
    done = _close_pairs(close, segs, st)
    assert segs[1] == [(10, 80, 60)] and len(st[1]["pos"]) == 1  # the right's two holds are one, the longest's anchor
    assert np.allclose(st[1]["pos"][0], [3, 4, 5])
    assert calls == [(10, 80, calls[0][2])] and done == {(0, 0), (1, 0)}


def test_a_pad_on_an_edge_presses_the_edge_not_the_face_it_nears():
    """A thin slab pinched at its two edges, each pad also passing 2-4 mm over the top face (as
    pads on a phone's edges do): the parts' normals are the edges' (the nearest vertices weigh
    most), so the pinch holds; pads only over the top face do not."""
    def normal_fn(p):
        p = np.asarray(p)
        return np.where((np.abs(p[:, 0]) >= 0.0375 - 1e-9)[:, None], np.sign(p[:, :1]) * [[1.0, 0, 0]], [[0, 0, 1.0]])

    def pad(x_edge):  # 8 vertices on the edge (0-0.5 mm), 8 passing 3.5-4.5 mm over the top face
        on_edge = np.array([[x_edge, y, z] for y in np.linspace(-0.01, 0.01, 4) for z in (0.003, 0.006)])
        over_top = np.array([[x_edge - np.sign(x_edge) * dx, y, 0.0125] for dx in (0.002, 0.004)
                             for y in np.linspace(-0.01, 0.01, 4)])
        return np.concatenate([on_edge, over_top]), np.r_[np.tile([0.0, 0.0005], 4), np.repeat([0.0035, 0.0045], 4)]

    (pt, dt), (pi, di) = pad(0.0375), pad(-0.0375)
    lab = np.r_[np.full(16, 1), np.full(16, 2)]  # thumb, index

    def held(pts, d, lab):
        return hold_frames([d[None], np.ones((1, 0))], [pts[None], np.zeros((1, 0, 3))], [lab, np.zeros(0, int)],
                           np.eye(3)[None], normal_fn)["held"][0]

    assert held(np.concatenate([pt, pi]), np.concatenate([dt, di]), lab)
    # the same pads over the top face only: nothing opposes
    assert not held(np.concatenate([pt[8:], pi[8:]]), np.concatenate([dt[8:], di[8:]]), lab[np.r_[8:16, 24:32]])


def test_the_opposed_thumb_spreads_in_the_palm_plane_mirrored_for_the_left_hand(body):
    """``opposed_thumb``: the thumb spreads in the palm's plane, away from the index finger, the
    same for both hands (mirrored in x); the fingers do not move."""
    from diffgrasp_core.data.hand import THUMB1, HandGeometry, opposed_thumb

    moves = {}
    for side in ("left", "right"):
        hand = HandGeometry(body, np.zeros(10, np.float32), side)
        flat = hand.local(torch.zeros(1, 15))[0].numpy()
        opp = hand.opposed(opposed_thumb(side, 0.8)).local(torch.zeros(1, 15))[0].numpy()
        thumb = np.isin(hand.segment, (14, 15))  # the thumb's two outer segments
        others = (hand.segment >= 1) & (hand.segment <= 12)  # the four fingers (the palm near the thumb is skinned to it)
        assert np.abs(opp[others] - flat[others]).max() < 1e-6
        moves[side] = (opp[thumb] - flat[thumb]).mean(0)
        assert abs(moves[side][1]) < 0.002 and np.linalg.norm(moves[side]) > 0.02  # in the palm's plane (normal y)
        index_dir = flat[np.isin(hand.segment, (1, 2, 3))].mean(0) - flat[np.isin(hand.segment, (13,))].mean(0)
        assert moves[side] @ index_dir < 0  # away from the index finger
        assert hand.flex_aa(torch.zeros(15)).shape == (15, 3) and THUMB1 == 12
    mirrored = moves["left"] * np.array([-1.0, 1.0, 1.0])
    assert np.linalg.norm(mirrored - moves["right"]) < 0.2 * np.linalg.norm(moves["right"])


def test_wrist_cost_reads_the_arm_solved_onto_a_held_wrist(body):
    """``grasp_lock._wrist_cost``: a wrist held where and as the arm already has it is within range;
    the same hand turned 170 degrees about the forearm is beyond it in every frame (on this straight
    arm a swing of up to 45 degrees takes up part of the twist, not all)."""
    from diffgrasp_core.grasp_lock import CHAINS, _wrist_cost

    T = 6
    rm = torch.eye(3).repeat(T, 55, 1, 1)
    rm[:, CHAINS[1][1]] = torch.as_tensor(np.array([[0.0, 1, 0], [-1, 0, 0], [0, 0, 1]]))  # right arm down
    tr = torch.zeros(T, 3)
    with torch.no_grad():
        out = body(rm, torch.zeros(1, 10), tr)
    R, t = torch.eye(3).repeat(T, 1, 1), torch.zeros(T, 3)
    rest = body.rest_joints(torch.zeros(1, 10))[0]
    cost = _wrist_cost(out, rm, R, t, 1, 0, T - 1, rest[CHAINS[1][3]] - rest[CHAINS[1][2]])
    w = CHAINS[1][3]
    G = out.transforms[0, w, :3, :3].double().numpy()
    P = out.joints[0, w].double().numpy()
    assert cost.frames == T
    assert np.allclose(cost(G, P), 0.0)
    fore = out.joints[0, w] - out.joints[0, CHAINS[1][2]]
    axis = (fore / fore.norm()).double().numpy()
    from scipy.spatial.transform import Rotation

    Rt = Rotation.from_rotvec(axis * np.radians(170)).as_matrix() @ G
    ex = cost(Rt, P)
    assert ex.shape == (T,) and (ex > 20).all()
    both = cost(np.stack([G, Rt]), np.stack([P, P]), [0, 3])  # batched, on chosen frames
    assert both.shape == (2, 2) and np.allclose(both[0], 0) and np.allclose(both[1], ex[[0, 3]])


def test_a_grip_beyond_the_wrists_range_is_replaced_by_one_that_holds_within_it(body):
    """``HandCloser.within_range``: given a holding grip of a cylinder whose wrist (by the given
    cost) is beyond its range, another grip is found that holds and whose wrist score is lower by
    at least ``WRIST_GAIN``; where every grip is as good, none is."""
    import trimesh

    from diffgrasp_core.data.hand import _to_obj, rest_frame
    from diffgrasp_core.finger_closure import WRIST_GAIN, HandCloser, _rot_angle, wrist_score
    from diffgrasp_core.rotations import matrix_to_axis_angle

    m = trimesh.creation.cylinder(radius=0.03, height=0.18, sections=40)
    m.apply_translation([0, 0, -m.bounds[0][2]])
    g = _obj(m, "cylinder")
    closer = HandCloser(body, np.zeros(10), g.sdf_grid(64), g)
    f, n = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    R0 = np.stack([f, n, np.cross(f, n)], 1) @ rest_frame("right").T
    with torch.no_grad():
        c0 = closer.close(1, R0, np.array([-0.12, -0.03, 0.09]))
    assert c0.holds
    # a wrist "in range" only with the fingers pointing along -y (a grip from the other side, 90 degrees round)
    want = np.array([0.0, -1.0, 0.0])

    def wrist(R, t, frames=None):
        R = np.asarray(R)
        fingers = R @ rest_frame("right")[:, 0]
        ang = np.degrees(np.arccos(np.clip(fingers @ want, -1, 1)))
        k = 8 if frames is None else len(frames)
        return np.repeat(np.maximum(ang - 40.0, 0.0)[..., None], k, -1)

    wrist.frames = 8
    with torch.no_grad():
        c = closer.within_range(1, c0.rel_rot, c0.rel_pos, wrist)
    assert c is not None and c.holds
    s0 = wrist_score(wrist, c0.rel_rot[None], c0.rel_pos[None])[0]
    s1 = wrist_score(wrist, c.rel_rot[None], c.rel_pos[None])[0]
    assert s1 <= s0 - WRIST_GAIN and _rot_angle(c.rel_rot.T @ c0.rel_rot) > 0.3
    aa = matrix_to_axis_angle(torch.as_tensor(c.fingers)).float()
    pts = _to_obj(closer.hands[1].local_aa(aa[None]), c.rel_rot, c.rel_pos)[0].numpy()
    assert _held(body, g, "right", pts)["held"][0] and g.exact_sdf(pts).min() > -0.003

    def flat(R, t, frames=None):  # every grip equally far beyond: nothing to gain
        k = 8 if frames is None else len(frames)
        return np.full(np.shape(R)[:-2] + (k,), 30.0)

    flat.frames = 8
    found = [(c.rel_rot, c.rel_pos, c.fingers), (c0.rel_rot, c0.rel_pos, c0.fingers)]
    closer._pinch_grasps = lambda *a, **k: iter(found)  # the two grips found above, and nothing else
    closer._generator_grasps = lambda *a, **k: iter(())
    with torch.no_grad():
        assert closer.within_range(1, c0.rel_rot, c0.rel_pos, flat) is None
        again = closer.within_range(1, c0.rel_rot, c0.rel_pos, wrist)
    assert again is not None and np.allclose(again.rel_rot, c.rel_rot)
