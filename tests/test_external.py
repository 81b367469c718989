"""GRAB and ARCTIC loaders on small files written here in those formats."""
import json

import numpy as np
import pytest
import trimesh

from diffgrasp_core.body.model import read_model_file
from diffgrasp_core.data.clips import Clip, DataError
from diffgrasp_core.data.external import fit_betas, prepare_arctic, prepare_grab

from .conftest import FREE_BODY


def _template(betas):
    d = read_model_file(FREE_BODY)
    return d.v_template + d.shapedirs @ betas, d


def _grab_fixture(root):
    rng = np.random.default_rng(0)
    (root / "tools" / "meshes").mkdir(parents=True)
    for name in ("mug", "apple"):
        trimesh.creation.cylinder(radius=0.04, height=0.1).export(root / "tools" / "meshes" / f"{name}.ply")
    truth = {}
    for subj in ("s1", "s9"):
        b = rng.standard_normal(10).astype(np.float32)
        v, d = _template(b)
        truth[subj] = b
        (root / "tools" / "subject_meshes").mkdir(parents=True, exist_ok=True)
        trimesh.Trimesh(v, d.faces, process=False).export(root / "tools" / "subject_meshes" / f"{subj}.ply")
        (root / "grab" / subj).mkdir(parents=True)
        for obj in ("mug", "apple"):
            T = 240
            full = (rng.standard_normal((1, 165)) * 0.1).repeat(T, 0).astype(np.float32)
            np.savez(root / "grab" / subj / f"{obj}_lift.npz", gender="neutral", sbj_id=subj, obj_name=obj, framerate=120.0,
                     body={"params": {"fullpose": full, "transl": np.zeros((T, 3), np.float32)},
                           "vtemp": f"tools/subject_meshes/{subj}.ply"},
                     object={"params": {"transl": np.linspace([0, -0.4, 0.8], [0, -0.4, 1.0], T).astype(np.float32),
                                        "global_orient": np.linspace([0.0, 0.0, 0.0], [0.6, -0.3, 0.9], T)
                                        .astype(np.float32)},
                             "object_mesh": f"tools/meshes/{obj}.ply"})
    return truth


def test_fit_betas_recovers_the_shape():
    b = np.random.default_rng(1).standard_normal(10).astype(np.float32)
    v, d = _template(b)
    assert np.allclose(fit_betas(d, v), b, atol=1e-3)
    with pytest.raises(DataError, match="SMPL-X topology"):
        fit_betas(d, v[:-5])


def test_prepare_grab(tmp_path):
    truth = _grab_fixture(tmp_path / "GRAB")
    with pytest.raises(DataError, match="--trust-dataset"):
        prepare_grab(tmp_path / "GRAB", tmp_path / "out", trust=False, progress=lambda *a: None)
    out = prepare_grab(tmp_path / "GRAB", tmp_path / "out", trust=True, progress=lambda *a: None)
    split = json.loads((out / "split.json").read_text())
    assert split["test_objects"] and all("apple" in c for c in split["test_objects"])  # the paper's held-out object
    assert split["test_subjects"] == ["s9_mug_lift"]
    c = Clip.load(out / "clips" / "s1_mug_lift.npz")
    assert c.fps == 15.0 and c.frames == 30  # 240 frames at 120 fps -> 2 s at 15 Hz
    assert np.allclose(c.betas, truth["s1"], atol=1e-3)
    assert np.allclose(c.obj_transl[-1], [0, -0.4, 0.8 + 0.2 * (29 / 15 * 120) / 239], atol=1e-4)  # resampled in time
    # GRAB's ObjectModel: world = v @ R(global_orient) + transl (row vectors); our clip's rotation
    # must put the mesh's vertices at the same places
    import torch

    from diffgrasp_core.rotations import axis_angle_to_matrix

    src = np.load(tmp_path / "GRAB" / "grab" / "s1" / "mug_lift.npz", allow_pickle=True)["object"].item()["params"]
    v = trimesh.load(tmp_path / "GRAB" / "tools" / "meshes" / "mug.ply", process=False).vertices
    R = axis_angle_to_matrix(torch.as_tensor(src["global_orient"][0:1])).numpy()[0]
    grab_world = v @ R + src["transl"][0]
    ours = v @ c.obj_rot[0].T + c.obj_transl[0]
    assert np.abs(grab_world - ours).max() < 1e-5
    last = int(round(29 / 15 * 120))  # the source frame of the clip's last frame
    R = axis_angle_to_matrix(torch.as_tensor(src["global_orient"][last:last + 1])).numpy()[0]
    assert np.abs((v @ R + src["transl"][last]) - (v @ c.obj_rot[-1].T + c.obj_transl[-1])).max() < 2e-3


def test_prepare_grab_from_the_grab_folder_itself(tmp_path):
    """--root pointing at GRAB/grab: the files' paths (tools/...) are relative to the folder above."""
    _grab_fixture(tmp_path / "GRAB")
    out = prepare_grab(tmp_path / "GRAB" / "grab", tmp_path / "out", trust=True, progress=lambda *a: None)
    assert (out / "clips" / "s1_mug_lift.npz").is_file()


def test_prepare_arctic_units_articulation_and_paths(tmp_path):
    root = tmp_path / "arctic"
    (root / "raw_seqs" / "s01").mkdir(parents=True)
    (root / "meta" / "object_vtemplates" / "box").mkdir(parents=True)
    (root / "meta" / "object_vtemplates" / "laptop").mkdir(parents=True)
    (root / "meta" / "subject_vtemplates").mkdir(parents=True)
    for o in ("box", "laptop"):
        trimesh.creation.box(extents=(100.0, 80.0, 60.0)).export(root / "meta" / "object_vtemplates" / o / "mesh.obj")  # mm
    v, d = _template(np.zeros(10, np.float32))
    trimesh.Trimesh(v, d.faces, process=False).export(root / "meta" / "subject_vtemplates" / "s01.obj")
    T = 60
    params = {k: np.zeros((T, n), np.float32) for k, n in (("global_orient", 3), ("body_pose", 63), ("jaw_pose", 3),
                                                             ("leye_pose", 3), ("reye_pose", 3), ("left_hand_pose", 45),
                                                             ("right_hand_pose", 45), ("transl", 3))}
    for o, art in (("box", 0.0), ("laptop", 1.2)):
        np.save(root / "raw_seqs" / "s01" / f"{o}_grab_01.smplx.npy", params, allow_pickle=True)
        obj = np.zeros((T, 7), np.float32)
        obj[:, 0] = np.linspace(0, art, T)
        obj[:, 4:7] = [0, -400, 900]  # mm
        np.save(root / "raw_seqs" / "s01" / f"{o}_grab_01.object.npy", obj)
    (root / "raw_seqs" / "s09").mkdir()
    trimesh.Trimesh(v, d.faces, process=False).export(root / "meta" / "subject_vtemplates" / "s09.obj")
    np.save(root / "raw_seqs" / "s09" / "box_use_01.smplx.npy", params, allow_pickle=True)
    np.save(root / "raw_seqs" / "s09" / "box_use_01.object.npy", np.load(root / "raw_seqs" / "s01" / "box_grab_01.object.npy"))
    msgs = []
    out = prepare_arctic(root, tmp_path / "out", trust=True, progress=msgs.append)
    assert any("skip s01/laptop_grab_01" in m for m in msgs)
    assert any("RMS residual 0.0 mm" in m for m in msgs)  # the template is exactly the body: a perfect fit
    assert json.loads((out / "split.json").read_text())["test_subjects"] == ["s09_box_use_01"]
    c = Clip.load(out / "clips" / "s01_box_grab_01.npz")
    assert np.allclose(c.obj_transl[0], [0, -0.4, 0.9]) and c.frames == 30
    mesh = trimesh.load(out / "objects" / "box.ply")
    assert abs(np.ptp(mesh.vertices, 0).max() - 0.1) < 1e-6  # millimetres -> metres
