import numpy as np
import pytest
import torch
import trimesh

from diffgrasp_core.geometry import (GeometryError, bps_encode, load_object, make_bps_basis,
                                     object_from_arrays)
from diffgrasp_core.rotations import axis_angle_to_matrix


@pytest.fixture(scope="module")
def sphere():
    m = trimesh.creation.icosphere(4, radius=0.05)
    return object_from_arrays(m.vertices, m.faces, "sphere")


@pytest.fixture(scope="module")
def box():
    m = trimesh.creation.box(extents=(0.2, 0.1, 0.06))
    return object_from_arrays(m.vertices, m.faces, "box")


def _box_sdf(p, half):
    q = np.abs(p) - half
    return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(1), 0)


def test_bps_matches_brute_force(box):
    basis = make_bps_basis(256, 0.3, seed=3)
    assert basis.shape == (256, 3) and np.linalg.norm(basis, axis=1).max() <= 0.3
    assert np.array_equal(basis, make_bps_basis(256, 0.3, seed=3))  # seeded
    rng = np.random.default_rng(0)
    R = axis_angle_to_matrix(torch.as_tensor(rng.standard_normal((5, 3)))).numpy()
    t = rng.standard_normal((5, 3))
    out = bps_encode(box, basis, R, t)
    for f in range(5):
        surf = box.surface_points @ R[f].T + t[f]
        b = basis + (R[f] @ box.centroid + t[f])
        d = np.linalg.norm(b[:, None] - surf[None], axis=2)
        ref = surf[d.argmin(1)] - b
        assert np.allclose(out[f], ref, atol=1e-5)


def test_sdf_exact_and_grid_on_analytic_shapes(sphere, box):
    rng = np.random.default_rng(1)
    P = rng.uniform(-0.12, 0.12, (3000, 3))
    ref_s = np.linalg.norm(P, axis=1) - 0.05
    # the icosphere is a polyhedron inside the true sphere: within its chord error
    assert np.abs(sphere.exact_sdf(P) - ref_s).max() < 1e-3
    ref_b = _box_sdf(P, np.array([0.1, 0.05, 0.03]))
    assert np.abs(box.exact_sdf(P) - ref_b).max() < 1e-6
    grid = box.sdf_grid(64)
    q = grid.query(torch.as_tensor(P, dtype=torch.float32)).numpy()
    near = np.abs(ref_b) < 0.05
    assert np.abs(q - ref_b)[near].max() < 4e-3  # grid spacing ~ 5 mm
    assert (np.sign(q[np.abs(ref_b) > 0.005]) == np.sign(ref_b[np.abs(ref_b) > 0.005])).all()
    # far outside the grid box the query still grows with distance
    far = torch.tensor([[1.0, 0.0, 0.0], [0.0, -2.0, 0.0]])
    assert np.allclose(grid.query(far).numpy(), [0.9, 1.95], atol=0.01)


def test_sdf_sign_on_an_open_mesh():
    """A box with one face (2 triangles) missing: winding numbers still say inside."""
    m = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    top = np.nonzero(m.triangles_center[:, 2] > 0.049)[0]
    geom = object_from_arrays(m.vertices, np.delete(m.faces, top, 0), "open_box")
    inside = np.array([[0, 0, 0], [0.03, -0.02, 0.01], [0, 0, -0.04]])
    outside = np.array([[0, 0, -0.08], [0.07, 0, 0], [0, 0.0, 0.2]])
    assert (geom.exact_sdf(inside) < 0).all()
    assert (geom.exact_sdf(outside) > 0).all()
    g = geom.sdf_grid(32)
    assert (g.query(torch.as_tensor(inside, dtype=torch.float32)) < 0).all()


def test_grid_gradient_points_outward(box):
    grid = box.sdf_grid(48)
    p = torch.tensor([[0.12, 0.0, 0.0], [0.0, 0.0, -0.045]], requires_grad=True)
    grid.query(p).sum().backward()
    assert p.grad[0, 0] > 0.5 and p.grad[1, 2] < -0.5


def test_load_object_and_errors(tmp_path):
    m = trimesh.creation.cylinder(radius=0.04, height=0.12)
    for ext in ("obj", "ply", "stl", "off", "glb"):
        path = tmp_path / f"can.{ext}"
        m.export(path)
        g = load_object(path)
        assert g.name == "can" and abs(g.extent - 0.12) < 1e-4 and g.surface_points.shape == (4000, 3)
        assert np.abs(g.centroid).max() < 2e-3
    with pytest.raises(GeometryError, match="does not exist"):
        load_object(tmp_path / "none.obj")
    (tmp_path / "bad.obj").write_text("this is not a mesh")
    with pytest.raises(GeometryError, match="bad.obj"):
        load_object(tmp_path / "bad.obj")
    (tmp_path / "x.fbx").write_text("")
    with pytest.raises(GeometryError, match="unsupported mesh format"):
        load_object(tmp_path / "x.fbx")
    big = trimesh.creation.box(extents=(120, 60, 40))  # millimetres
    with pytest.raises(GeometryError, match="metres"):
        object_from_arrays(big.vertices, big.faces)
    assert load_object(tmp_path / "can.obj", scale=0.5).extent == pytest.approx(0.06, abs=1e-4)


def test_metrics_sdf_takes_the_sign_from_the_grid_only_where_it_is_certain():
    """MotionGeometry.sdf skips the winding number where the grid is farther from 0 than a cell
    diagonal: the result equals the exact SDF everywhere near the object."""
    import trimesh

    from diffgrasp_core.geometry import object_from_arrays
    from diffgrasp_core.metrics import MotionGeometry

    m = trimesh.creation.cylinder(radius=0.04, height=0.11, sections=24)
    g = object_from_arrays(m.vertices, m.faces)
    grid = g.sdf_grid(32)
    pts = np.random.default_rng(3).uniform(-0.08, 0.08, (4000, 3))
    mg = MotionGeometry(np.zeros((1, 55, 3)), np.zeros((1, 10, 3)), (np.arange(2), np.arange(2, 4)), g,
                        np.eye(3)[None], np.zeros((1, 3)), grid=grid)
    fast = mg.sdf(pts)
    exact = g.exact_sdf(pts)
    near = exact < 0.025
    assert near.sum() > 1000 and (exact[near] < 0).sum() > 100
    assert np.allclose(fast[near], exact[near], atol=1e-9)
    # a wrong hint would show: the hint is taken as given
    assert np.allclose(g.exact_sdf(pts[:5], sign=-np.ones(5)), -np.abs(exact[:5]))


def test_a_dense_mesh_is_simplified_and_its_distance_field_leaves_other_threads_running(tmp_path):
    """A mesh over MAX_FACES triangles is simplified (shape kept to about a millimetre) and its
    distance field is computed in chunks: a thread standing in for Blender's UI keeps ticking,
    and cancel stops the work."""
    import threading
    import time

    import trimesh

    from diffgrasp_core.geometry import MAX_FACES, cached_sdf, object_from_arrays
    from diffgrasp_core.guidance import Cancelled, check_cancel

    m = trimesh.creation.icosphere(subdivisions=7, radius=0.05)
    assert len(m.faces) > MAX_FACES
    ticks, done = [], threading.Event()
    box = {}

    def work():
        try:
            g = object_from_arrays(m.vertices, m.faces)
            box["g"], box["grid"] = g, cached_sdf(g, cache_dir=tmp_path)
        finally:
            done.set()

    th = threading.Thread(target=work)
    th.start()
    while not done.is_set():
        ticks.append(time.perf_counter())
        time.sleep(0.01)
    th.join()
    g = box["g"]
    assert g.simplified_from == len(m.faces) and len(g.faces) <= MAX_FACES
    r = np.linalg.norm(g.vertices, axis=1)
    assert np.abs(r - 0.05).max() < 1e-3
    gaps = np.diff(ticks)
    assert len(gaps) > 5 and gaps.max() < 2.0, gaps.max()
    ev = threading.Event()
    ev.set()
    g2 = object_from_arrays(m.vertices * 1.01, m.faces)
    with pytest.raises(Cancelled):
        cached_sdf(g2, cache_dir=tmp_path, cancel=lambda: check_cancel(ev))
    calls = []

    def check():  # the simplification too stops when cancelled: here at its second check
        calls.append(1)
        if len(calls) >= 2:
            check_cancel(ev)

    with pytest.raises(Cancelled):
        object_from_arrays(m.vertices, m.faces, check=check)
    assert len(calls) == 2
