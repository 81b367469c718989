"""Metrics on hand-made cases with known answers."""
import numpy as np
import pytest
import trimesh

from diffgrasp_core.geometry import object_from_arrays
from diffgrasp_core.metrics import MotionGeometry, foot_sliding, paper_metrics, plausibility_metrics


@pytest.fixture(scope="module")
def cube():
    m = trimesh.creation.box(extents=(0.2, 0.2, 0.2))  # faces at +-0.1
    return object_from_arrays(m.vertices, m.faces, "cube")


def _motion(cube, hand_x, T=4, obj_z=None, shift=0.0):
    """One vertex per hand at x = hand_x[t, h] on the cube's +x axis (sdf = x - 0.1)."""
    V = np.zeros((T, 6, 3))
    V[:, 0, 0] = hand_x[:, 0]
    V[:, 1, 0] = hand_x[:, 1]
    V[:, 1, 1] = 0.05
    V[:, 2:, 2] = 1.0  # other body vertices far above
    V[:, :, 0] += shift
    J = np.zeros((T, 55, 3))
    J[:, :, 2] = 1.0
    J[..., 0] += shift
    rot = np.tile(np.eye(3), (T, 1, 1))
    tr = np.zeros((T, 3))
    if obj_z is not None:
        tr[:, 2] = obj_z
        V[:, :2, 2] += obj_z[:, None]
    return MotionGeometry(J, V, (np.array([0]), np.array([1])), cube, rot, tr, fps=15.0)


def test_errors_in_cm_for_a_constant_offset(cube):
    x = np.full((4, 2), 0.2)
    true = _motion(cube, x)
    pred = _motion(cube, x, shift=0.01)
    m = paper_metrics(pred, true)
    assert m["hands_jpe"] == pytest.approx(1.0) and m["mpjpe"] == pytest.approx(1.0)
    assert m["mpvpe"] == pytest.approx(1.0)


def test_collision_and_contact(cube):
    # frames x hands: sdf = x - 0.1
    true_x = np.array([[0.102, 0.30], [0.102, 0.30], [0.30, 0.103], [0.30, 0.30]])  # true contacts: (0,L),(1,L),(2,R)
    pred_x = np.array([[0.09, 0.30], [0.30, 0.30], [0.103, 0.30], [0.104, 0.30]])  # pred contacts: (0,L),(2,L),(3,L)
    true, pred = _motion(cube, true_x), _motion(cube, pred_x)
    m = paper_metrics(pred, true)
    # one of 8 hand-vertex samples is 1 cm inside (> 5 mm): 12.5 %, depth 1 cm
    assert m["collision_pct"] == pytest.approx(12.5) and m["collision_depth"] == pytest.approx(1.0, abs=1e-6)
    # TP = 1 (0,L), FP = 2, FN = 2 -> F1 = 2 / (2 + 4) = 1/3
    assert m["contact_f1"] == pytest.approx(1 / 3)
    # over the 3 true contact pairs, predicted distances: 0 (inside), 0.2 m, 0.2 m -> mean 13.33 cm
    assert m["contact_dist"] == pytest.approx((0 + 20 + 20) / 3, abs=1e-4)


def test_foot_sliding():
    """OMOMO's definition: weighted horizontal motion of ankles (below 8 cm) and toes (below 4 cm),
    summed over the frames, divided by all frames, averaged over the four joints."""
    T = 5
    J = np.zeros((T, 55, 3))
    J[:, :, 0] = np.arange(T)[:, None] * 0.01  # 1 cm per frame
    assert foot_sliding(J) == pytest.approx(4 / 5)  # 4 moves over 5 frames, weight 1 on the floor
    J[:, :, 2] = 0.1  # feet 10 cm up: no sliding counted
    assert foot_sliding(J) == 0.0
    J[:, :, 2] = 0.06  # 6 cm: the ankles (7, 8) count with weight 2 - 2^(6/8), the toes (10, 11) not
    assert foot_sliding(J) == pytest.approx(4 / 5 * (2 - 2 ** 0.75) * 2 / 4)


def test_collision_depth_is_pooled_over_clips():
    from diffgrasp_core.evaluation import mean_rows

    rows = [{"collision_pct": 1.0, "collision_depth": 2.0, "collision_count": 10, "collision_depth_total_cm": 20.0},
            {"collision_pct": 0.0, "collision_depth": 0.0, "collision_count": 0, "collision_depth_total_cm": 0.0}]
    m = mean_rows(rows)
    assert m["collision_depth"] == pytest.approx(2.0) and m["collision_pct"] == pytest.approx(0.5)


def test_plausibility(cube):
    T = 4
    # right hand touches (sdf 1 mm) and slides 1 mm per frame along y in the object frame
    x = np.array([[0.30, 0.101]] * T)
    m = _motion(cube, x, T=T, obj_z=np.array([0.0, 0.05, 0.10, 0.15]))  # lifted while held
    m.vertices[:, 1, 1] += np.arange(T) * 0.001
    p = plausibility_metrics(m)
    assert p["in_grasp_sliding_mm_s"] == pytest.approx(15.0, rel=1e-6)
    assert p["support_ratio"] == 1.0
    assert p["floor_penetration_mm"] == 0.0 and p["hand_penetration_mean_mm"] == 0.0
    assert p["jerk"] == pytest.approx(0.0, abs=1e-9)
    far = _motion(cube, np.full((T, 2), 0.5), T=T, obj_z=np.array([0.0, 0.05, 0.10, 0.15]))
    assert plausibility_metrics(far)["support_ratio"] == 0.0  # a floating object
    sink = _motion(cube, np.array([[0.08, 0.5]] * T), T=T)
    sink.vertices[:, 3, 2] = -0.01
    p = plausibility_metrics(sink, body_ids_no_hands=np.array([2, 3]))
    assert p["hand_penetration_mean_mm"] == pytest.approx(20.0, abs=1e-3)
    assert p["floor_penetration_mm"] == pytest.approx(10.0)
