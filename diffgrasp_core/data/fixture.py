"""A tiny fixture dataset for tests: a body whose right palm rests on a box (or a can) and
carries it through a swinging arm motion. Made with our skinning only; the object is attached
rigidly to the wrist, so there is contact without sliding."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import trimesh

from ..body import smplx_format as fmt
from ..body.model import BodyModel, load_body_model
from ..rotations import axis_angle_to_matrix, matrix_to_axis_angle, rotation_about
from .clips import Clip, write_objects_json

J = fmt.JOINT_INDEX
X90 = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # body y-up -> world z-up (rotation about x by +90)




def make_fixture_clip(body: BodyModel, mesh: trimesh.Trimesh, clip_id: str, object_id: str, subject: str,
                      betas: np.ndarray, frames: int, rng: np.random.Generator) -> Clip:
    t = np.arange(frames) / 15.0
    ph = rng.uniform(0, 2 * np.pi)
    poses = np.zeros((frames, 55, 3), np.float32)
    poses[:, J["right_shoulder"], 1] = 1.1 + 0.25 * np.sin(2 * np.pi * 0.4 * t + ph)
    poses[:, J["right_shoulder"], 2] = 0.35 + 0.25 * np.sin(2 * np.pi * 0.3 * t + ph)
    poses[:, J["right_elbow"], 1] = 0.5
    poses[:, J["left_shoulder"], 2] = -1.2  # left arm down
    heading = rng.uniform(-np.pi, np.pi)
    go = rotation_about([0, 0, 1], heading) @ X90
    poses[:, 0] = matrix_to_axis_angle(torch.as_tensor(go, dtype=torch.float32)).numpy()
    rm = axis_angle_to_matrix(torch.as_tensor(poses))
    b = torch.as_tensor(betas, dtype=torch.float32)[None]
    with torch.no_grad():
        out = body(rm, b, torch.zeros(frames, 3), vertices="all")
    verts = out.vertices.numpy()
    floor = verts[:, :, 2].min()
    xy = rng.uniform(-1, 1, 2)
    transl = np.tile(np.array([xy[0], xy[1], -floor], np.float32), (frames, 1))
    verts = verts + transl[:, None]
    Rw = out.transforms[:, J["right_wrist"], :3, :3].numpy()
    tw = out.transforms[:, J["right_wrist"], :3, 3].numpy() + transl
    # frame 0: the object's axes = the wrist's, its top face 1 mm beyond the palm side of the hand
    hand = verts[0, body.vertex_set("right_hand").numpy()]
    n = Rw[0] @ np.array([0, -1.0, 0])  # palm normal
    lo = mesh.vertices @ Rw[0].T  # object vertices rotated, object frame origin at 0
    top = (lo @ n).min()  # the object's face nearest the palm, along n
    s_top = (hand @ n).max() + 0.001
    c = hand.mean(0)
    c = c - (c @ n) * n  # lateral position: under the hand's centre
    origin = c + n * (s_top - top)
    pose0 = np.eye(4)
    pose0[:3, :3], pose0[:3, 3] = Rw[0], origin
    W0 = np.eye(4)
    W0[:3, :3], W0[:3, 3] = Rw[0], tw[0]
    obj_rot = np.zeros((frames, 3, 3), np.float32)
    obj_tr = np.zeros((frames, 3), np.float32)
    for f in range(frames):
        Wf = np.eye(4)
        Wf[:3, :3], Wf[:3, 3] = Rw[f], tw[f]
        P = Wf @ np.linalg.inv(W0) @ pose0
        obj_rot[f], obj_tr[f] = P[:3, :3], P[:3, 3]
    return Clip(clip_id, object_id, subject, "neutral", np.asarray(betas, np.float32), 15.0, transl,
                poses, obj_rot, obj_tr)


def write_fixture_dataset(root: str | Path, n_clips: int = 4, frames: int = 40, seed: int = 0,
                          body: BodyModel | None = None) -> Path:
    root = Path(root)
    (root / "clips").mkdir(parents=True, exist_ok=True)
    (root / "objects").mkdir(exist_ok=True)
    body = body or load_body_model()
    meshes = {"box": trimesh.creation.box(extents=(0.16, 0.10, 0.08)),
              "can": trimesh.creation.cylinder(radius=0.04, height=0.12, sections=24)}
    objects = {}
    for k, m in meshes.items():
        m.export(root / "objects" / f"{k}.ply")
        objects[k] = {"file": f"objects/{k}.ply", "source": "trimesh.creation primitive", "license": "CC0-1.0"}
    write_objects_json(root, objects)
    rng = np.random.default_rng(seed)
    ids = []
    for i in range(n_clips):
        obj = list(meshes)[i % len(meshes)]
        subject = f"s{i % 2 + 1}"
        betas = rng.standard_normal(10).astype(np.float32) * 0.5
        clip = make_fixture_clip(body, meshes[obj], f"fx{i:02d}", obj, subject, betas, frames, rng)
        clip.save(root / "clips" / f"{clip.clip_id}.npz")
        ids.append(clip.clip_id)
    split = {"train": ids[: max(1, n_clips - 1)], "val": ids[max(1, n_clips - 1):] or ids[:1]}
    (root / "split.json").write_text(json.dumps(split))
    return root
