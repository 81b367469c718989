"""Property-based tests: any request, motion file or mesh file ends in a result or a one-line
RequestError / GeometryError, never another exception, never a partial file."""
import json
import math
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from diffgrasp_core.api import GraspMotion, GraspRequest, Prepared, RequestError, object_track, prepare, read_motion_json
from diffgrasp_core.geometry import GeometryError, load_object, object_from_arrays

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                        HealthCheck.function_scoped_fixture])


def _box():
    import trimesh

    m = trimesh.creation.box((0.07, 0.07, 0.12))
    return np.asarray(m.vertices), np.asarray(m.faces)


V, F = _box()

finite = st.floats(-1e3, 1e3, allow_nan=False)
anything = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70), st.floats(allow_nan=True),
                     st.text(max_size=8), st.lists(st.floats(-5, 5), max_size=12), st.dictionaries(st.text(max_size=4),
                                                                                                  st.integers(), max_size=3))
quat = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4)
key = st.fixed_dictionaries({"frame": st.one_of(st.integers(-50, 400), st.floats(-50, 400)),
                             "location": st.lists(st.floats(-2, 2, allow_nan=False), min_size=3, max_size=3),
                             "rotation_quaternion": quat})
keyframes = st.one_of(st.lists(key, min_size=0, max_size=5), anything)


def _one_line(e: Exception) -> None:
    msg = str(e)
    assert msg and "\n" not in msg and "Traceback" not in msg


@FUZZ
@given(fps=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-5, 10**7), anything),
       keys=keyframes, betas=st.one_of(st.lists(st.floats(allow_nan=True), max_size=12), anything),
       seed=st.one_of(st.integers(-2**70, 2**70), anything), samples=st.one_of(st.just(1), st.integers(-3, 100), anything),
       gender=st.one_of(st.sampled_from(["neutral", "male", "female", "FEMALE", "robot"]), anything),
       hand=st.one_of(st.sampled_from(["auto", "left", "right", "both"]), anything),
       start=st.one_of(st.none(), st.lists(finite, min_size=0, max_size=4), anything),
       options=st.one_of(st.none(), st.dictionaries(st.sampled_from(["lock", "look", "steps", "overlap", "guide_at",
                                                                     "guide_contact_threshold", "nope"]), anything,
                                                    max_size=3), anything),
       steps=st.one_of(st.none(), st.integers(-5, 5000), anything),
       max_duration=st.one_of(st.none(), st.floats(-10, 1e4), anything))
def test_any_request_is_prepared_or_refused_in_one_line(fps, keys, betas, seed, samples, gender, hand, start, options,
                                                         steps, max_duration):
    req = GraspRequest(fps=fps, keyframes=keys, vertices=V, faces=F, betas=betas, seed=seed, samples=samples,
                       gender=gender, hand=hand, start=start, options=options, steps=steps,
                       max_duration=max_duration)
    try:
        p = prepare(req)
    except RequestError as e:
        _one_line(e)
        return
    assert isinstance(p, Prepared)
    assert np.isfinite(p.R).all() and np.isfinite(p.t).all() and np.isfinite(p.R15).all()
    assert len(p.t15) >= 2 and p.betas.shape == (10,)


@FUZZ
@given(fps=st.one_of(st.floats(1, 1000), st.sampled_from([24, 25, 30, 60])),
       locs=st.lists(st.lists(st.floats(-0.6, 0.6, allow_nan=False), min_size=3, max_size=3), min_size=2, max_size=5),
       quats=st.lists(quat.filter(lambda q: sum(x * x for x in q) > 1e-6), min_size=5, max_size=5),
       gaps=st.lists(st.floats(0.1, 3.0), min_size=5, max_size=5),
       betas=st.lists(st.floats(-5.5, 5.5), max_size=10), hand=st.sampled_from(["auto", "left", "right"]),
       scale=st.floats(0.1, 6.0))
def test_plausible_requests_are_prepared_or_refused_in_one_line(fps, locs, quats, gaps, betas, hand, scale):
    """Requests like a user's (any rate, keys anywhere, any shape, any object size): prepared with
    finite tracks inside the reach, or refused in one line."""
    t = np.cumsum([0.0] + gaps[:len(locs) - 1])
    keys = [{"frame": float(ti * fps), "location": [loc[0], loc[1], loc[2] + 1.0], "rotation_quaternion": q}
            for ti, loc, q in zip(t, locs, quats)]
    req = GraspRequest(fps=fps, keyframes=keys, vertices=V * scale, faces=F, betas=betas, hand=hand)
    try:
        p = prepare(req)
    except RequestError as e:
        _one_line(e)
        return
    c = np.einsum("tij,j->ti", p.R15, p.geom.centroid) + p.tr15
    assert np.isfinite(c).all() and len(p.frames) >= 2
    assert np.abs(p.betas).max(initial=0) <= 5.0


@FUZZ
@given(doc=st.one_of(st.dictionaries(st.sampled_from(["fps", "keyframes", "matrices", "first_frame", "comment", "x"]),
                                     st.one_of(anything, keyframes, st.lists(st.lists(st.lists(finite, max_size=5),
                                                                                      max_size=5), max_size=4)),
                                     max_size=5),
                     anything),
       raw=st.one_of(st.none(), st.binary(max_size=64)))
def test_any_motion_file_is_read_or_refused_in_one_line(tmp_path_factory, doc, raw):
    p = tmp_path_factory.mktemp("m") / "motion.json"
    if raw is not None:
        p.write_bytes(raw)
    else:
        try:
            p.write_text(json.dumps(doc))
        except (TypeError, ValueError):
            return
    try:
        d = read_motion_json(p)
        object_track(GraspRequest(fps=d["fps"], keyframes=d.get("keyframes"), matrices=d.get("matrices"),
                                  first_frame=d.get("first_frame", 0), vertices=V, faces=F))
    except RequestError as e:
        _one_line(e)


@FUZZ
@given(suffix=st.sampled_from([".obj", ".ply", ".stl", ".off", ".glb"]),
       body=st.one_of(st.binary(max_size=200),
                      st.lists(st.sampled_from(["v 0 0 0", "v 1 0 0", "v 0 1 0", "v 0 0 1", "v nan 0 0", "v 1e9 0 0",
                                                "f 1 2 3", "f 1 2 4", "f 1 1 1", "f 0 5 9", "f 2 3 4", "vn 0 0 1",
                                                "o part", "#", ""]), max_size=12).map("\n".join)))
def test_any_mesh_file_is_loaded_or_refused_in_one_line(tmp_path_factory, suffix, body):
    p = tmp_path_factory.mktemp("o") / f"mesh{suffix}"
    p.write_bytes(body if isinstance(body, bytes) else body.encode())
    try:
        g = load_object(p)
    except GeometryError as e:
        _one_line(e)
        return
    assert np.isfinite(g.vertices).all() and len(g.faces) and g.faces.max() < len(g.vertices)


@FUZZ
@given(v=st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=3, max_size=3),
                  max_size=8),
       f=st.lists(st.lists(st.integers(-2, 9), min_size=3, max_size=3), max_size=8))
def test_any_vertex_and_face_arrays_are_an_object_or_refused(v, f):
    try:
        g = object_from_arrays(np.array(v, dtype=np.float64).reshape(-1, 3), np.array(f, dtype=np.int64).reshape(-1, 3))
    except GeometryError as e:
        _one_line(e)
        return
    assert g.extent > 0 and math.isfinite(g.extent)


def _motion(T=5):
    return GraspMotion(fps=30.0, frames=np.arange(T), trans=np.zeros((T, 3)), poses=np.zeros((T, 165)),
                       betas=np.zeros(10), gender="neutral", contact=np.zeros((T, 2), bool),
                       object_poses=np.tile(np.eye(4), (T, 1, 1)), body_model="body", seed=0)


def test_a_failed_write_leaves_no_file_and_names_the_path(tmp_path, monkeypatch):
    """A full disk (the write fails): an OSError naming the user's path, the earlier file intact,
    no temporary file left."""
    out = tmp_path / "result.npz"
    _motion(3).save(out)
    before = out.read_bytes()
    real = os.fdopen

    class Full:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.fh.close()

        def write(self, data):
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fdopen", lambda fd, *a, **k: Full(real(fd, *a, **k)))
    with pytest.raises(OSError, match=f"cannot write {out}"):
        _motion(7).save(out)
    monkeypatch.undo()
    assert out.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.npz"]
