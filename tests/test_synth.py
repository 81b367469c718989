"""The synthetic generator: grasps close on the surface, IK reaches, clips pass the gate, the
command is resumable and deterministic, and its output feeds the training data loader."""
import json

import numpy as np
import pytest
import torch

from diffgrasp_core.body.model import load_body_model
from diffgrasp_core.data.hand import HandGeometry, synthesize_grasp
from diffgrasp_core.data.objects import HELD_OUT, catalogue, catalogue_mesh
from diffgrasp_core.geometry import object_from_arrays


@pytest.fixture(scope="module")
def body():
    return load_body_model()


def test_catalogue_and_held_out_objects():
    cat = catalogue()
    assert len(cat) >= 60 and all(h in cat for h in HELD_OUT)
    assert {o.grasp for o in cat.values()} >= {"power", "flat", "large", "pinch"}
    for oid in ("ycb_025_mug", "phone", "toothbrush"):
        m = catalogue_mesh(oid)
        assert abs(m.vertices[:, 2].min()) < 1e-9 and np.ptp(m.vertices, 0).max() < 0.5  # on its base, metres
    assert all(o.license in ("CC-BY-4.0", "CC0-1.0") for o in cat.values())


@pytest.mark.parametrize("oid,kind", [("bottle", "power"), ("ycb_013_apple", "power"), ("phone", "top")])
def test_grasps_touch_without_penetrating(body, oid, kind):
    m = catalogue_mesh(oid)
    g = object_from_arrays(m.vertices, m.faces, oid)
    sdf = g.sdf_grid(64)
    for side, approach in (("right", np.array([0.0, 1.0, 0.0])), ("left", np.array([0.3, 1.0, 0.0]))):
        hand = HandGeometry(body, np.zeros(10), side)
        gr = synthesize_grasp(hand, sdf, np.ptp(m.vertices, 0), kind, approach, np.random.default_rng(0), tries=10,
                              prefer_hold=True)  # as the generator asks
        assert gr is not None, (oid, side)
        # the exact SDF agrees with the grid: nothing deeper than 2 mm, many vertices on the surface
        loc = hand.local_aa(torch.as_tensor(gr.fingers, dtype=torch.float32)[None])[0].numpy()
        exact = g.exact_sdf(loc @ gr.R_ow.T + gr.t_ow)
        assert exact.min() > -0.0025 and (exact < 0.003).sum() > 20 and gr.contacts >= 3


def test_generator_grasps_prefer_holding(body):
    """A can: with prefer_hold the power grasp's thumb and fingers oppose (the hold measure)."""
    from diffgrasp_core.data.hand import _to_obj, holds_alone

    m = catalogue_mesh("can_tall")
    g = object_from_arrays(m.vertices, m.faces, "can_tall")
    sdf = g.sdf_grid(64)
    hand = HandGeometry(body, np.zeros(10), "right")
    held = 0
    for k in range(3):
        gr = synthesize_grasp(hand, sdf, np.ptp(m.vertices, 0), "power", np.array([0.0, 1.0, 0.0]),
                              np.random.default_rng(k), tries=10, prefer_hold=True)
        pts = _to_obj(hand.local_aa(torch.as_tensor(gr.fingers, dtype=torch.float32)[None]), gr.R_ow, gr.t_ow)[0].numpy()
        held += holds_alone(hand, sdf, pts, sdf.query(torch.as_tensor(pts)).numpy())
    assert held >= 2


def test_synth_command_resumable_deterministic_and_loadable(tmp_path):
    from diffgrasp_core.data.clips import Clip
    from diffgrasp_core.data.dataset import WindowDataset
    from diffgrasp_core.data.synth import synth

    out = synth(tmp_path / "a", clips=3, seed=7, workers=1, batch=3, objects=["bottle", "ycb_013_apple"],
                progress=lambda *a: None)
    m = json.loads((out / "manifest.json").read_text())
    assert m["attempts"] == 3 and m["clips"] + m["rejected"] == 3 and m["clips"] >= 1
    files = sorted((out / "clips").glob("*.npz"))
    mtimes = [f.stat().st_mtime for f in files]
    synth(out, clips=3, seed=7, workers=1, batch=3, objects=["bottle", "ycb_013_apple"], progress=lambda *a: None)
    assert [f.stat().st_mtime for f in files] == mtimes  # resumed: nothing regenerated
    c = Clip.load(files[0])
    assert c.fps == 15.0 and 4 <= c.frames / 15 <= 12.5 and c.contact is not None and c.contact.any()
    # the same seed and index give the same clip
    out_b = synth(tmp_path / "b", clips=1, seed=7, workers=1, batch=1, objects=["bottle", "ycb_013_apple"],
                  progress=lambda *a: None)
    name = "c007_000000.npz"
    assert (out_b / "clips" / name).exists() == (out / "clips" / name).exists()  # the same verdict
    if (out / "clips" / name).exists():
        a, b = Clip.load(out / "clips" / name), Clip.load(out_b / "clips" / name)
        assert np.allclose(a.poses, b.poses, atol=1e-4) and np.allclose(a.obj_transl, b.obj_transl, atol=1e-5)
    split = json.loads((out / "split.json").read_text())
    name = next(k for k, v in split.items() if v)
    ds = WindowDataset(out, name, cache_dir=tmp_path / "cache")
    it = ds[0]
    assert it["motion"].shape == (30, 339) and torch.isfinite(it["motion"]).all()


def test_open_containers_are_grasped_on_their_plugged_hull(body):
    from diffgrasp_core.data.objects import HOLLOW, grasp_mesh

    assert "ycb_025_mug" in HOLLOW
    m, h = catalogue_mesh("ycb_025_mug"), grasp_mesh("ycb_025_mug")
    assert h.is_watertight and len(h.faces) < len(m.faces)
    hull = object_from_arrays(h.vertices, h.faces, "mug_hull")
    hand = HandGeometry(body, np.zeros(10), "right")
    gr = synthesize_grasp(hand, hull.sdf_grid(64), np.ptp(m.vertices, 0), "power", np.array([0.0, 1.0, 0.0]),
                          np.random.default_rng(0))
    assert gr is not None
    v = hand.local_aa(torch.as_tensor(gr.fingers, dtype=torch.float32)[None])[0].numpy() @ gr.R_ow.T + gr.t_ow
    assert hull.exact_sdf(v).min() > -0.0025  # no finger inside the hull, so none in the cup


def _orange_clip(body, monkeypatch, switch: float, regrasp: float):
    """Attempt 3 of seed 9 on the YCB orange, with the program shares forced (no hand-overs)."""
    from diffgrasp_core.data import synth as S

    monkeypatch.setattr(S, "SWITCH_SHARE", switch)
    monkeypatch.setattr(S, "HANDOVER_SHARE", 0.0)
    monkeypatch.setattr(S, "REGRASP_SHARE", regrasp)
    cat = catalogue()
    m = catalogue_mesh("ycb_017_orange")
    geoms = {"ycb_017_orange": object_from_arrays(m.vertices, m.faces, "ycb_017_orange")}
    (clip, info), = S.make_clips([3], 9, body, {"ycb_017_orange": cat["ycb_017_orange"]}, geoms)
    assert clip is not None, info
    return clip, info


def test_switching_hands_through_the_table(body, monkeypatch):
    """Release and regrasp with the other hand: one hand holds, then nobody, then the other."""
    clip, info = _orange_clip(body, monkeypatch, switch=1.0, regrasp=0.0)
    assert info["program"] == "switch" and clip.extra["hands"] in ("left+right", "right+left")
    first = 0 if clip.extra["hands"].startswith("left") else 1
    c = clip.contact
    on_first, on_second = np.nonzero(c[:, first])[0], np.nonzero(c[:, 1 - first])[0]
    assert len(on_first) > 10 and len(on_second) > 10 and on_first.mean() < on_second.mean()
    assert info["sliding_mm_s"] < 1.0 and info["support"] == 1.0


def test_same_hand_regrasp(body, monkeypatch):
    """Put down, let go and take again with the same hand: two contact intervals of one hand with
    a gap in which the object rests; it moves only while held."""
    clip, info = _orange_clip(body, monkeypatch, switch=0.0, regrasp=1.0)
    assert info["program"] == "regrasp" and clip.extra["hands"] in ("left", "right")
    h = 0 if clip.extra["hands"] == "left" else 1
    c = clip.contact
    assert not c[:, 1 - h].any()
    on = np.nonzero(c[:, h])[0]
    gaps = np.nonzero(np.diff(on) > 1)[0]
    assert len(gaps) == 1, "one hand, two grasps"
    lo, hi = on[gaps[0]], on[gaps[0] + 1]
    assert hi - lo > 8  # released for more than half a second
    still = np.linalg.norm(np.diff(clip.obj_transl[lo + 2:hi - 1], axis=0), axis=1)
    assert still.max() < 1e-4  # resting on the table while nobody holds it
    assert info["sliding_mm_s"] < 1.0 and info["support"] == 1.0


def test_reach_goes_around_a_resting_object():
    """A wrist path straight through a box gets a via pose that clears it; a clear path none."""
    import trimesh

    from diffgrasp_core.data.synth import CLEAR_M, _clear_path

    m = trimesh.creation.box((0.3, 0.3, 0.3))
    m.apply_translation((0, 0, 0.15))
    g = object_from_arrays(m.vertices, m.faces, "box")
    sdf = g.sdf_grid(64)
    P = np.eye(4)
    A, B = np.eye(4), np.eye(4)
    A[:3, 3], B[:3, 3] = (0.0, 0.5, 0.15), (0.0, -0.4, 0.15)  # through the box
    finger = np.array([0.0, -0.1, 0.0])
    V = _clear_path(A, B, P, sdf, np.array([1.0, 0.0, 0.0]), finger)
    assert V is not None
    q = np.stack([V[:3, 3], V[:3, 3] + finger])
    assert sdf.query(torch.as_tensor(q, dtype=torch.float32)).numpy().min() >= CLEAR_M - 0.01
    A[:3, 3], B[:3, 3] = (0.6, 0.5, 0.15), (0.6, -0.4, 0.15)  # beside it
    assert _clear_path(A, B, P, sdf, np.array([1.0, 0.0, 0.0]), finger) is None
